"""The plant emulator against an independent integration and against physical facts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ecu.params import ParameterSet, load_parameters
from sim_bus.plant import ClutchPlant, CoSimulationError, PlantDivergedError
from tests.reference_model import simulate_reference

MS = 1e-3


def run_plant(params: ParameterSet, commands: list[tuple[float, bool, bool]], t_end: float,
              y0: float = 0.0, z0: float = 0.0) -> tuple[np.ndarray, np.ndarray, ClutchPlant]:
    """Drive the plant with commands at 1 ms boundaries; states sampled every 1 ms."""
    plant = ClutchPlant(params, noise=False, y0_m=y0, z0=z0)
    cmds = dict((round(t / MS), (s, e)) for t, s, e in commands)
    n = round(t_end / MS)
    ts, xs = [], []
    for k in range(n):
        if k in cmds:
            plant.set_inputs(*cmds[k])
        ts.append(plant.t)
        xs.append((plant.y, plant.v, plant.z, plant.p_a, plant.p_b))
        plant.do_step(k * MS, MS)
    return np.array(ts), np.array(xs), plant


def compare(params: ParameterSet, commands: list[tuple[float, bool, bool]], t_end: float,
            y0: float = 0.0, z0: float = 0.0) -> tuple[float, float, float]:
    ts, xs, _ = run_plant(params, commands, t_end, y0, z0)
    plant = ClutchPlant(params, noise=False, y0_m=y0, z0=z0)
    ref = simulate_reference(params, commands, t_end, y0, z0, plant.p_a, plant.p_b, ts)
    dy = np.max(np.abs(xs[:, 0] - ref[:, 0]))
    dpa = np.max(np.abs(xs[:, 3] - ref[:, 3]))
    dpb = np.max(np.abs(xs[:, 4] - ref[:, 4]))
    return dy, dpa, dpb


# Tolerances: explicit Euler at 0.1 ms is first order; against LSODA (rtol 1e-10) the global
# error over these ~0.1-0.2 s runs stays below 20 µm in position and 2 kPa in pressure.
Y_TOL_M = 20e-6
P_TOL_PA = 2000.0


def test_supply_from_rest_matches_lsoda(params: ParameterSet) -> None:
    dy, dpa, dpb = compare(params, [(0.0, True, False)], 0.1)
    assert dy < Y_TOL_M and dpa < P_TOL_PA and dpb < P_TOL_PA, (dy, dpa, dpb)


def test_exhaust_from_held_position_matches_lsoda(params: ParameterSet) -> None:
    dy, dpa, dpb = compare(params, [(0.0, False, True)], 0.15, y0=0.010, z0=1.0)
    assert dy < Y_TOL_M and dpa < P_TOL_PA and dpb < P_TOL_PA, (dy, dpa, dpb)


def test_mixed_valve_sequence_matches_lsoda(params: ParameterSet) -> None:
    commands = [(0.0, True, False), (0.030, False, False), (0.050, False, True),
                (0.058, True, False), (0.062, False, False), (0.090, True, True),
                (0.100, False, True), (0.120, False, False)]
    dy, dpa, dpb = compare(params, commands, 0.16, y0=0.002, z0=0.0)
    assert dy < Y_TOL_M and dpa < P_TOL_PA and dpb < P_TOL_PA, (dy, dpa, dpb)


def test_supply_for_100ms_lands_where_the_parameter_notes_say(params: ParameterSet) -> None:
    """An LSODA run of the parameter set: y = 8.45 mm, p_A = 4.70 bar, p_B = 1.33 bar at t = 0.1 s."""
    _, _, plant = run_plant(params, [(0.0, True, False)], 0.1)
    assert plant.y == pytest.approx(8.45e-3, abs=0.05e-3)
    assert plant.p_a == pytest.approx(4.70e5, abs=0.02e5)
    assert plant.p_b == pytest.approx(1.33e5, abs=0.02e5)


def test_nothing_moves_at_ambient_with_valves_closed(params: ParameterSet) -> None:
    _, xs, plant = run_plant(params, [(0.0, False, False)], 1.0)
    p0 = params.actuator.ambient_pressure_pa
    assert np.all(xs[:, 0] == 0.0) and np.all(xs[:, 1] == 0.0)
    assert plant.p_a == pytest.approx(p0, rel=1e-12)
    assert plant.p_b == pytest.approx(p0, rel=1e-12)


@pytest.mark.parametrize(("y_mm", "p_bar"),
                         [(1.0, 2.28), (2.5, 3.29), (4.0, 3.76), (6.0, 4.01), (10.0, 4.08)])
def test_holding_pressure_is_the_static_force_balance(params: ParameterSet, y_mm: float,
                                                      p_bar: float) -> None:
    """A_A·p_A = φ(y)ᵀθ + A_A·P_0 (p_B = P_0, no friction): the notes' table, and it holds."""
    plant = ClutchPlant(params, noise=False, y0_m=y_mm * MS)
    assert plant.p_a / 1e5 == pytest.approx(p_bar, abs=0.006)
    for k in range(500):
        plant.do_step(k * MS, MS)
    assert abs(plant.y - y_mm * MS) < 1e-9
    # 2 % less air and the same piston is no longer held: it moves by more than 10 µm
    plant = ClutchPlant(params, noise=False, y0_m=y_mm * MS)
    plant.p_a *= 0.98  # isothermal: 2 % less air is 2 % less pressure
    for k in range(500):
        plant.do_step(k * MS, MS)
    assert plant.y < y_mm * MS - 10e-6


def test_air_mass_changes_exactly_by_the_integrated_valve_flow(params: ParameterSet) -> None:
    commands = [(0.0, True, False), (0.02, False, False), (0.03, False, True), (0.05, True, True)]
    plant = ClutchPlant(params, noise=False, y0_m=0.003)
    m_a0, m_b0 = plant.m_a, plant.m_b
    _, _, plant = run_plant(params, commands, 0.08, y0=0.003)
    assert plant.supplied_kg > 0 and plant.exhausted_kg > 0
    assert plant.m_a - m_a0 == pytest.approx(plant.supplied_kg - plant.exhausted_kg, rel=1e-12)
    assert plant.m_b - m_b0 == pytest.approx(plant.vented_kg, rel=1e-12, abs=1e-18)


def test_supply_acts_2ms_and_exhaust_3_5ms_after_the_command(params: ParameterSet) -> None:
    h = params.simulation.integration_step_s
    plant = ClutchPlant(params, noise=False)
    plant.set_inputs(True, False)
    t_open = None
    for k in range(100):
        plant.do_step(k * h, h)
        if t_open is None and plant.m_a > ClutchPlant(params, noise=False).m_a:
            t_open = k * h  # the step that started with the valve open
    assert t_open == pytest.approx(0.002, abs=h / 2)

    plant = ClutchPlant(params, noise=False, y0_m=0.006, z0=1.0)
    m0 = plant.m_a
    plant.set_inputs(False, True)
    t_open = None
    for k in range(100):
        plant.do_step(k * h, h)
        if t_open is None and plant.m_a < m0:
            t_open = k * h
    assert t_open == pytest.approx(0.0035, abs=h / 2)


def test_sensor_noise_has_the_stated_variance_and_is_sampled_and_held(
        params: ParameterSet) -> None:
    plant = ClutchPlant(params, seed=7, noise=True, y0_m=0.004)
    h = params.simulation.integration_step_s
    ys, ps = [], []
    held_ok = True
    for k in range(20000):
        before = plant.y_measured
        for j in range(9):  # inside a 1 ms sample the measurement is held
            plant.do_step((10 * k + j) * h, h)
            held_ok &= plant.y_measured == before
        plant.do_step((10 * k + 9) * h, h)
        ys.append(plant.y_measured - plant.y)
        ps.append(plant.p_a_measured - plant.p_a)
    assert held_ok
    # variance estimate of N = 20000 samples: relative std sqrt(2/N) = 1 %; allow 5 %
    assert np.var(ys) == pytest.approx(params.sensor.position_noise_variance_m2, rel=0.05)
    assert np.var(ps) == pytest.approx(params.sensor.pressure_noise_variance_pa2, rel=0.05)
    assert abs(np.mean(ys)) < 5 * math.sqrt(1.7e-12 / 20000)


def test_same_seed_same_noise_other_seed_other_noise(params: ParameterSet) -> None:
    def trace(seed: int) -> list[float]:
        plant = ClutchPlant(params, seed=seed, y0_m=0.004)
        out = []
        for k in range(50):
            plant.do_step(k * MS, MS)
            out.append(plant.y_measured)
        return out

    assert trace(3) == trace(3)
    assert trace(3) != trace(4)


def test_end_stops_hold(params: ParameterSet) -> None:
    _, xs, plant = run_plant(params, [(0.0, True, False)], 0.5)
    assert xs[:, 0].max() <= params.actuator.stroke_m
    assert plant.y == params.actuator.stroke_m and plant.v == 0.0
    _, xs, plant = run_plant(params, [(0.0, False, True)], 1.0, y0=0.010, z0=1.0)
    assert xs[:, 0].min() >= 0.0
    assert xs[:, 3].min() > 0 and xs[:, 4].min() > 0
    # thrown at the lower stop at 0.5 m/s from 0.2 mm: it stops there (inelastic)
    plant = ClutchPlant(params, noise=False, y0_m=0.0002)
    plant.v = -0.5
    h = params.simulation.integration_step_s
    at_stop = []
    for k in range(100):
        plant.do_step(k * h, h)
        assert plant.y >= 0.0
        if plant.y == 0.0:
            at_stop.append(plant.v)
    assert at_stop and min(at_stop) >= 0.0


def test_state_round_trip_replays_identically(params: ParameterSet) -> None:
    plant = ClutchPlant(params, seed=1, y0_m=0.003)
    plant.set_inputs(True, False)
    for k in range(10):
        plant.do_step(k * MS, MS)
    snap = plant.get_state()
    plant.set_inputs(False, True)
    for k in range(10, 30):
        plant.do_step(k * MS, MS)
    first = plant.outputs()
    plant.set_state(snap)
    plant.set_inputs(False, True)
    for k in range(10, 30):
        plant.do_step(k * MS, MS)
    assert plant.outputs() == first


def test_a_state_restored_in_another_plant_draws_the_same_sensor_noise(
        params: ParameterSet) -> None:
    """The noise is drawn in blocks (``ClutchPlant.NOISE_BLOCK``): a snapshot taken inside a
    block and restored in a fresh plant gives the same sensor readings, on across the next
    block's draw, as the plant it was taken from; and the readings are the stream of
    one-at-a-time draws of the seed."""
    plant = ClutchPlant(params, seed=3, y0_m=0.004)
    n_block = plant.NOISE_BLOCK // 2  # two draws a sample
    for k in range(n_block // 2):
        plant.do_step(k * MS, MS)
    snap = plant.get_state()
    readings = []
    for k in range(n_block // 2, 2 * n_block):
        plant.do_step(k * MS, MS)
        readings.append((plant.y_measured, plant.p_a_measured))
    other = ClutchPlant(params, seed=99)
    other.set_state(snap)
    again = []
    for k in range(n_block // 2, 2 * n_block):
        other.do_step(k * MS, MS)
        again.append((other.y_measured, other.p_a_measured))
    assert again == readings
    rng = np.random.default_rng(3)
    draws = [rng.standard_normal() for _ in range(4 * n_block)]
    sigma = plant.position_sigma_m
    first = ClutchPlant(params, seed=3, y0_m=0.004)  # its first reading at t = 0
    for k in range(2 * n_block):  # past the first block
        assert first.y_measured == pytest.approx(first.y + sigma * draws[2 * k], abs=1e-15)
        assert first.p_a_measured == pytest.approx(
            first.p_a + first.pressure_sigma_pa * draws[2 * k + 1], abs=1e-6)
        first.do_step(k * MS, MS)


def test_a_command_queued_for_a_later_tick_acts_as_one_given_there(params: ParameterSet) -> None:
    """``set_inputs(..., tick)`` ahead of the plant (what the actuator node does with a
    ValveCommand between two samples): the same state, bit for bit, at every sample as when
    the plant is integrated to that tick and commanded there; a tick behind it is refused."""
    h = params.simulation.integration_step_s
    edges = [(0.0004, True, False), (0.0127, False, False), (0.0209, False, True),
             (0.0301, True, False), (0.0413, False, False)]  # between the 1 ms samples
    given_there = ClutchPlant(params, seed=3)
    queued = ClutchPlant(params, seed=3)
    states = []
    for k in range(60):
        for plant, integrate in ((given_there, True), (queued, False)):
            for t_s, supply, exhaust in edges:
                if k * MS <= t_s < (k + 1) * MS:
                    tick = round(t_s / h)
                    if integrate:
                        plant.do_step(plant.t, tick * h - plant.t)
                        plant.set_inputs(supply, exhaust)
                    else:
                        plant.set_inputs(supply, exhaust, tick)
            plant.do_step(plant.t, (k + 1) * MS - plant.t)
        states.append((given_there.x.tolist(), given_there.y_measured,
                       queued.x.tolist(), queued.y_measured))
    for k, (x_there, y_there, x_queued, y_queued) in enumerate(states):
        assert x_queued == x_there and y_queued == y_there, k
    assert given_there.y > 0.001  # the commands moved it
    with pytest.raises(CoSimulationError, match="plant is at tick 600"):
        queued.set_inputs(True, False, 599)


def test_do_step_refuses_a_time_the_plant_is_not_at(params: ParameterSet) -> None:
    plant = ClutchPlant(params)
    with pytest.raises(CoSimulationError, match="plant is at 0"):
        plant.do_step(0.005, MS)
    with pytest.raises(CoSimulationError, match="multiple"):
        plant.do_step(0.0, 0.25e-4)


def test_a_diverging_state_names_the_state_and_the_time(params: ParameterSet) -> None:
    stiff = load_parameters(overrides={"actuator.mass_kg": 1e-4})
    plant = ClutchPlant(stiff, noise=False)
    plant.set_inputs(True, False)
    with pytest.raises(PlantDivergedError, match=r"(y|v|z|p_A|p_B|m_A|m_B) .* at t = "):
        for k in range(2000):
            plant.do_step(k * MS, MS)
    del params


def test_a_preloaded_piston_on_its_stop_starts_vented_and_lifts_once_the_air_outweighs_it(
        ) -> None:
    """At y = 0 the end stop carries the clutch's preload (2 kN here) and chamber A starts
    at ambient (a truck at key-on), not at the pressure that would balance the preload.
    With the supply open the piston leaves the stop only once A_A·(p_A - P_0) has built up
    past the preload (at the first sample it has, within the friction and one sample of
    filling)."""
    from sim_bus.scenario import ReferencePoint, Scenario, scenario_parameters

    table = [[y, 2000.0 + 400.0 * y] for y in (0.0, 5.0, 25.0)]
    plant_params, _ = scenario_parameters(Scenario(
        name="preloaded", duration_s=0.1, reference=(ReferencePoint(0.0, 0.0),),
        plant={"effects": {"load": {"table": table}}}))
    a = plant_params.actuator
    _, xs, _ = run_plant(plant_params, [(0.0, True, False)], 0.1)
    assert xs[0, 3] == pytest.approx(a.ambient_pressure_pa)
    lifted = int(np.argmax(xs[:, 0] > 1e-6))
    assert lifted > 0, "the piston never left the stop"
    net_air_n = a.area_a_m2 * (xs[:, 3] - a.ambient_pressure_pa)
    assert net_air_n[lifted - 1] < 2000.0 + a.coulomb_friction_n
    assert net_air_n[lifted] > 2000.0 - a.coulomb_friction_n

"""The truck actuator's effects, each against the independent LSODA integration of
``tests/reference_model.py`` where one applies, else against the physical fact it models."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from ecu.params import ParameterError, ParameterSet, load_parameters
from sim_bus.plant import ClutchPlant
from tests.reference_model import simulate_reference

MS = 1e-3
MIXED = [(0.0, True, False), (0.030, False, False), (0.050, False, True),
         (0.058, True, False), (0.062, False, False), (0.090, True, True),
         (0.100, False, True), (0.120, False, False)]
# explicit Euler at 0.1 ms against LSODA at rtol 1e-10 (as in test_plant.py)
Y_TOL_M = 20e-6
P_TOL_PA = 2000.0


def with_effects(effects: dict[str, Any], **actuator: Any) -> ParameterSet:
    overrides: dict[str, Any] = {"effects": effects}
    if actuator:
        overrides["actuator"] = actuator
    return load_parameters(overrides=overrides)


def run(params: ParameterSet, commands: list[tuple[float, bool, bool]], t_end: float,
        y0: float = 0.0, z0: float = 0.0) -> tuple[np.ndarray, np.ndarray, ClutchPlant]:
    plant = ClutchPlant(params, noise=False, y0_m=y0, z0=z0)
    cmds = {round(t / MS): (s, e) for t, s, e in commands}
    ts, xs = [], []
    for k in range(round(t_end / MS)):
        if k in cmds:
            plant.set_inputs(*cmds[k])
        ts.append(plant.t)
        xs.append((plant.y, plant.v, plant.z, plant.p_a, plant.p_b, plant.supply_line_pa))
        plant.do_step(k * MS, MS)
    return np.array(ts), np.array(xs), plant


def deviation(params: ParameterSet, commands: list[tuple[float, bool, bool]], t_end: float,
              y0: float = 0.0, z0: float = 0.0) -> tuple[float, float, float, int]:
    """Largest |plant - reference| of y [m], p_A, p_B [Pa], and the samples compared."""
    ts, xs, _ = run(params, commands, t_end, y0, z0)
    start = ClutchPlant(params, noise=False, y0_m=y0, z0=z0)
    ref = simulate_reference(params, commands, t_end, y0, z0, start.p_a, start.p_b, ts)
    ok = ~np.isnan(ref[:, 0])
    return (float(np.max(np.abs(xs[ok, 0] - ref[ok, 0]))),
            float(np.max(np.abs(xs[ok, 3] - ref[ok, 3]))),
            float(np.max(np.abs(xs[ok, 4] - ref[ok, 4]))), int(ok.sum()))


def assert_matches(params: ParameterSet, commands: list[tuple[float, bool, bool]],
                   t_end: float, y0: float = 0.0, z0: float = 0.0, min_samples: int = 20) -> None:
    dy, dpa, dpb, n = deviation(params, commands, t_end, y0, z0)
    assert n >= min_samples, f"only {n} samples compared"
    assert dy < Y_TOL_M and dpa < P_TOL_PA and dpb < P_TOL_PA, (dy, dpa, dpb)


# a diaphragm-spring curve unlike φ(y): rises, peaks near 6 mm, falls (positions mm, force N)
DIAPHRAGM = [[0.0, 0.0], [2.0, 1900.0], [4.0, 2900.0], [6.0, 3200.0], [8.0, 3000.0],
             [12.0, 2300.0], [25.0, 1500.0]]


def test_defaults_are_the_papers_model(params: ParameterSet) -> None:
    assert params.effects.structural == []
    assert_matches(params, MIXED, 0.16, y0=0.002)


def test_adiabatic_air_matches_lsoda_and_pushes_harder_on_filling() -> None:
    adiabatic = with_effects({"air": {"polytropic_exponent": 1.4}})
    assert_matches(adiabatic, MIXED, 0.16, y0=0.002)
    # the same 10 ms of supply from rest: a polytropic fill raises p_A faster (n R T0 w / V)
    _, iso, _ = run(load_parameters(), [(0.0, True, False), (0.012, False, False)], 0.013)
    _, adi, _ = run(adiabatic, [(0.0, True, False), (0.012, False, False)], 0.013)
    assert adi[-1, 3] > iso[-1, 3] + 0.2e5


def test_valve_lag_matches_lsoda_and_delays_the_flow() -> None:
    lagged = with_effects({"valves": {"supply_lag_s": 0.001, "exhaust_lag_s": 0.0015}})
    assert_matches(lagged, MIXED, 0.16, y0=0.002)
    # 1 ms after the supply acts, a lagged valve (63 % open after τ) has let in less air
    sharp = ClutchPlant(load_parameters(), noise=False)
    slow = ClutchPlant(lagged, noise=False)
    for plant in (sharp, slow):
        plant.set_inputs(True, False)
        for k in range(3):
            plant.do_step(k * MS, MS)
    assert slow.supplied_kg < 0.7 * sharp.supplied_kg


def test_supply_line_sags_while_the_valve_is_open_and_recovers() -> None:
    line = with_effects({"supply": {"line_volume_m3": 5e-4, "feed_cda_m2": 1e-5}})
    assert_matches(line, [(0.0, True, False), (0.040, False, False)], 0.12)
    _, xs, plant = run(line, [(0.0, True, False), (0.040, False, False)], 0.4)
    p_s = line.actuator.supply_pressure_pa
    assert xs[:, 5].min() < p_s - 0.3e5  # sags by more than 0.3 bar while filling
    assert plant.supply_line_pa == pytest.approx(p_s, rel=0.01)  # recovered


def test_load_table_matches_lsoda_and_holds_at_its_own_force() -> None:
    table = with_effects({"load": {"table": DIAPHRAGM}})
    assert_matches(table, MIXED, 0.16, y0=0.002)
    a = table.actuator
    plant = ClutchPlant(table, noise=False, y0_m=0.005)
    assert plant.p_a == pytest.approx(3050.0 / a.area_a_m2 + a.ambient_pressure_pa)
    for k in range(300):
        plant.do_step(k * MS, MS)
    assert abs(plant.y - 0.005) < 1e-9


def test_stick_slip_holds_below_the_breakaway_force_and_slides_above_it() -> None:
    params = with_effects({"friction": {"model": "stick_slip", "static_friction_n": 200.0,
                                        "stribeck_velocity_m_s": 0.005}})
    a = params.actuator
    for extra_n, moves in ((190.0, False), (210.0, True)):
        plant = ClutchPlant(params, noise=False, y0_m=0.004)
        plant.p_a += extra_n / a.area_a_m2  # net force extra_n up, valves closed
        for k in range(50):
            plant.do_step(k * MS, MS)
        assert (plant.y > 0.004 + 1e-6) is moves, (extra_n, plant.y)
    # the paper's pre-sliding seal creeps under the same 190 N
    creep = ClutchPlant(load_parameters(), noise=False, y0_m=0.004)
    creep.p_a += 190.0 / a.area_a_m2
    for k in range(50):
        creep.do_step(k * MS, MS)
    assert creep.y > 0.004 + 1e-6


def test_stick_slip_sliding_matches_lsoda_until_the_piston_stops() -> None:
    params = with_effects({"friction": {"model": "stick_slip", "static_friction_n": 180.0,
                                        "stribeck_velocity_m_s": 0.01}})
    assert_matches(params, [(0.0, True, False), (0.015, False, False)], 0.1, min_samples=15)
    # after the pulse the piston comes to rest and stays there, valves closed
    _, xs, plant = run(params, [(0.0, True, False), (0.015, False, False)], 0.3)
    assert plant.v == 0.0 and np.all(xs[-100:, 0] == xs[-1, 0]) and xs[-1, 0] > 0.0005


def test_all_effects_together_match_lsoda() -> None:
    params = with_effects({
        "friction": {"model": "stick_slip", "static_friction_n": 150.0},
        "air": {"polytropic_exponent": 1.3},
        "valves": {"supply_lag_s": 0.0008, "exhaust_lag_s": 0.0012},
        "supply": {"line_volume_m3": 1e-3},
        "load": {"table": DIAPHRAGM}})
    assert sorted(params.effects.structural) == ["air", "friction", "load", "supply", "valves"]
    assert_matches(params, [(0.0, True, False), (0.020, False, False)], 0.1, min_samples=15)


def test_delay_jitter_is_bounded_seeded_and_only_on_edges() -> None:
    params = with_effects({"valves": {"delay_jitter_s": 0.0005}})
    h = params.simulation.integration_step_s

    def supply_delays(seed: int) -> list[int]:
        plant = ClutchPlant(params, seed=seed, noise=False)
        due = []
        for k in range(40):  # an edge every 2nd command, the others repeat the value
            plant.set_inputs(k % 4 < 2, False)
            due.append(plant.valves.supply_queue[-1][0] - plant.tick)
            plant.do_step(plant.t, MS)
        return due

    nominal = round(params.actuator.supply_delay_s / h)
    d = supply_delays(3)
    edges = d[::2]
    assert all(nominal - 5 <= x <= nominal + 5 for x in edges)
    assert len(set(edges)) > 3  # it varies
    assert d == supply_delays(3) and d != supply_delays(4)
    # a command that repeats the last value is no edge: nothing to draw, the nominal delay
    assert all(rep == nominal for rep in d[1::2])


def test_sensor_resolution_and_drift() -> None:
    params = with_effects({"sensor": {"resolution_m": 1e-5, "drift_m_per_s": 1e-4}})
    plant = ClutchPlant(params, noise=True, seed=1, y0_m=0.004)
    offsets = []
    for k in range(2000):
        plant.do_step(k * MS, MS)
        steps = plant.y_measured / 1e-5
        assert abs(steps - round(steps)) < 1e-6
        offsets.append(plant.y_measured - plant.y)
    # after 2 s the offset is the drift, 0.2 mm, to within the quantisation and the noise
    assert np.mean(offsets[-100:]) == pytest.approx(2e-4, abs=1e-5)


@pytest.mark.parametrize(("effects", "key"), [
    ({"friction": {"model": "stick_slip", "static_friction_n": 50.0}},
     "effects.friction.static_friction_n"),
    ({"friction": {"model": "stribeck"}}, "effects.friction.model"),
    ({"air": {"polytropic_exponent": 1.6}}, "effects.air.polytropic_exponent"),
    ({"load": {"table": [[0, 0], [5, 100], [4, 200]]}}, "effects.load.table[2]"),
    ({"load": {"table": [[0, 0, 1], [5, 100]]}}, "effects.load.table[0]"),
    ({"load": {"table": [[0, -5000], [25, -3000]]}}, "effects.load.table[0]"),
    ({"valves": {"lag_s": 0.001}}, "effects.valves.lag_s"),
])
def test_a_bad_effect_names_its_key(effects: dict[str, Any], key: str) -> None:
    with pytest.raises(ParameterError) as err:
        load_parameters(overrides={"effects": effects}, override_source="scenario.yaml: plant")
    assert err.value.key == key


def test_a_scenario_may_set_effects_for_the_plant_but_not_for_the_ecu(tmp_path: Any) -> None:
    from sim_bus.scenario import load_scenario, scenario_parameters

    path = tmp_path / "s.yaml"
    body = ("name: s\nduration_s: 0.5\nreference: [{t_s: 0.0, position_mm: 0.0}]\n"
            "plant: {effects: {air: {polytropic_exponent: 1.3}}}\n")
    path.write_text(body)
    plant, ecu = scenario_parameters(load_scenario(path))
    assert plant.effects.structural == ["air"] and ecu.effects.structural == []
    path.write_text(body + "ecu: {effects: {air: {polytropic_exponent: 1.3}}}\n")
    with pytest.raises(ParameterError) as err:
        scenario_parameters(load_scenario(path))
    assert err.value.key == "ecu.effects.air.polytropic_exponent"

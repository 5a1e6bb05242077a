"""The adaptive observer with the true plant states known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ecu.observer import AdaptiveObserver, AlphaBetaFilter
from ecu.params import ParameterSet, load_parameters
from sim_bus.plant import ClutchPlant

MS = 1e-3


def excite(params: ParameterSet, observer: AdaptiveObserver, plant: ClutchPlant, n_ms: int,
           pattern: list[tuple[int, bool, bool]]) -> list[tuple[float, float, float, float]]:
    """Drive plant and observer with the same commands (the observer is told them at the
    moment they are given, and assumes the bus latency); return per-ms errors
    (|ỹ|, |ṽ|, |p̃_A|, |p̃_B|)."""
    schedule = {k: (s, e) for k, s, e in pattern}
    errors = []
    transport = round(params.observer.transport_delay_s / params.simulation.integration_step_s)
    for k in range(n_ms):
        tick = 10 * k
        if k in schedule:
            observer.command(tick, *schedule[k])
        observer.update(plant.y_measured, tick)
        # the plant receives the command after the bus latency the observer assumes
        plant.do_step(k * MS, transport * 1e-4)
        if k in schedule:
            plant.set_inputs(*schedule[k])
        plant.do_step(k * MS + transport * 1e-4, MS - transport * 1e-4)
        s = observer.state
        errors.append((abs(plant.y - s.y_m), abs(plant.v - s.v_m_s),
                       abs(plant.p_a - observer.p_a_pa), abs(plant.p_b - observer.p_b_pa)))
    return errors


# short supply and exhaust pulses every 80 ms: the piston moves between ~4 and ~6 mm
PATTERN = [item for k in range(0, 2400, 80)
           for item in ((k, True, False), (k + 4, False, False), (k + 40, False, True),
                        (k + 45, False, False))]


def test_velocity_and_position_errors_shrink_and_pressure_converges_under_excitation() -> None:
    """Theorem (paper section 3): ṽ, ỹ -> 0; with PE also m̃_A -> 0. With θ and D known
    (adaptation off, so a pressure error cannot hide in θ̂), p̂_A starts 40 kPa off. The air
    estimate rests mostly on the integrated valve flow (l_m is small against l_v, see the
    parameter file): each 80 ms cycle removes ~1/6 of the error."""
    params = load_parameters(overrides={"observer.gamma_theta": 0.0, "observer.gamma_d": 0.0})
    plant = ClutchPlant(params, noise=False, y0_m=0.004, z0=1.0)
    obs = AdaptiveObserver(params, 0.004, theta0=params.load.theta,
                           d0=params.actuator.damping_n_s_per_m)
    obs.state.z = 1.0
    obs.state.m_a_kg = plant.m_a + 40e3 * plant.volume_a(0.004) / plant.rt
    err = np.array(excite(params, obs, plant, 2400, PATTERN))
    assert err[0, 2] == pytest.approx(40e3, rel=0.05)
    # at rest friction hides the pressure error; each pulse removes part of it
    per_cycle = err[79::80, 2]
    assert np.all(np.diff(per_cycle) < 0)
    assert np.all(per_cycle[1:] < 0.9 * per_cycle[:-1])
    assert err[-60:, 2].max() < 1e3  # p_A within 1 kPa after 30 cycles
    # ṽ and ỹ shrink: the last cycle's worst errors are well below the first cycle's
    assert err[-80:, 1].max() < 0.5 * err[:80, 1].max()
    assert err[-80:, 0].max() < 0.5 * err[:80, 0].max()


@pytest.mark.parametrize("seed", range(6))
def test_standing_still_for_seconds_nothing_walks(params: ParameterSet, seed: int) -> None:
    """5 s at rest in the area with the sensor's noise: the noise opens the adaptation gate
    now and then (about 4 sigma of the filtered velocity), but θ̂ and D̂ move by less than
    2 %, p̂_A by less than 2 kPa, and ẑ stays bounded, whatever the seed."""
    plant = ClutchPlant(params, noise=True, seed=seed, y0_m=0.005, z0=1.0)
    obs = AdaptiveObserver(params, 0.005)
    theta0, d0 = np.array(obs.state.theta), obs.state.d_n_s_per_m
    p_start = None
    for k in range(5000):
        obs.update(plant.y_measured, 10 * k)
        plant.do_step(k * MS, MS)
        assert -1.0 <= obs.state.z <= 1.0
        if k == 500:
            p_start = obs.p_a_pa
    assert np.all(np.abs(obs.state.theta - theta0) < 0.02 * np.abs(theta0))
    assert abs(obs.state.d_n_s_per_m - d0) < 0.02 * d0
    assert p_start is not None and abs(obs.p_a_pa - p_start) < 2e3
    assert abs(obs.state.v_m_s) < 1e-3


def test_observer_applies_the_command_after_valve_and_bus_delay(params: ParameterSet) -> None:
    obs = AdaptiveObserver(params, 0.0)
    m0 = obs.state.m_a_kg
    obs.command(0, True, False)
    obs.update(0.0, 0)
    obs.update(0.0, 10)
    assert obs.state.m_a_kg == m0  # 2 ms + 0.5 ms: nothing yet at 2 ms
    obs.update(0.0, 20)
    assert obs.state.m_a_kg > m0  # supply acting from 2.5 ms


def test_alpha_beta_filter_tracks_a_ramp_without_lag_and_reduces_noise() -> None:
    f = AlphaBetaFilter(0.8, 0.5, MS)
    for k in range(200):
        f.update(0.05 * k * MS)  # 50 mm/s ramp
    assert f.velocity == pytest.approx(0.05, rel=1e-6)
    rng = np.random.default_rng(0)
    f = AlphaBetaFilter(0.8, 0.5, MS)
    sigma = math.sqrt(1.7e-12)
    v = [f.update(sigma * rng.standard_normal()) for _ in range(20000)]
    raw = sigma * math.sqrt(2) / MS  # the plain 1 ms difference
    # sigma_v = sigma_y/T * sqrt(2 beta^2 / (alpha (4 - 2 alpha - beta))) = 0.57 sigma_y / T
    assert np.std(v[100:]) == pytest.approx(0.5735 * sigma / MS, rel=0.05)
    assert np.std(v[100:]) < 0.5 * raw


def test_committed_air_counts_the_commands_in_flight(params: ParameterSet) -> None:
    obs = AdaptiveObserver(params, 0.004)
    obs.update(0.004, 0)
    obs.command(10, True, False)  # acts from tick 35
    full = obs.committed_air_j(10, 40)
    assert obs.committed_air_j(10, 25) == 0.0
    ph = obs.physics
    expected = ph.supply(ph.p.supply_pressure_pa, obs.p_a_pa) * 15 * 1e-4 * ph.rt
    assert full == pytest.approx(expected, rel=1e-9)


def test_at_a_constant_measured_position_the_estimate_stays_there() -> None:
    """Fed a constant position (the observer's own initial equilibrium), ŷ stays on it even
    with a friction value in the model that differs from the default (ẑ starts at 0, so the
    friction term is idle here: this checks the equilibrium, not robustness to friction)."""
    p = load_parameters(overrides={"actuator.coulomb_friction_n": 150.0})
    obs = AdaptiveObserver(p, 0.003)
    for k in range(300):
        obs.update(0.003, 10 * k)
    assert abs(obs.state.y_m - 0.003) < 1e-6

"""The ECU with its nominal parameter file against truck actuators that are not its design
model: each plant effect alone and all together, on the shipped Fig. 3 scenarios and the
area sequence, in virtual time. Every step must meet the requirement, no fault may latch,
and no step may end in a limit cycle."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim_bus.cosim import run_cosimulation
from sim_bus.report import judge_steps
from sim_bus.scenario import load_scenario, scenario_parameters

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
# a linear-segment spring curve, 8-12 % below the design model's φ(y)ᵀθ (positions mm, N)
WORN_SPRING = [[0.0, 0.0], [2.0, 2100.0], [4.0, 3000.0], [6.0, 3400.0], [8.0, 3500.0],
               [12.0, 3300.0], [25.0, 2600.0]]
EFFECTS: dict[str, dict[str, Any]] = {
    "stick_slip": {"friction": {"model": "stick_slip", "static_friction_n": 150.0,
                                "stribeck_velocity_m_s": 0.01}},
    "adiabatic_air": {"air": {"polytropic_exponent": 1.4}},
    "valve_lag": {"valves": {"supply_lag_s": 0.001, "exhaust_lag_s": 0.001}},
    "delay_jitter": {"valves": {"delay_jitter_s": 0.0005}},
    "supply_line": {"supply": {"line_volume_m3": 5e-4, "feed_cda_m2": 1e-5}},
    "load_table": {"load": {"table": WORN_SPRING}},
    "sensor": {"sensor": {"resolution_m": 6e-6, "drift_m_per_s": 1e-5}},
}
EFFECTS["stick_slip_and_adiabatic_air"] = {**EFFECTS["stick_slip"], **EFFECTS["adiabatic_air"]}
EFFECTS["all_together"] = {
    **EFFECTS["stick_slip"], **EFFECTS["adiabatic_air"],
    "valves": {**EFFECTS["valve_lag"]["valves"], **EFFECTS["delay_jitter"]["valves"]},
    **EFFECTS["supply_line"], **EFFECTS["load_table"], **EFFECTS["sensor"]}
FILES = ("fig3-nominal.yaml", "fig3-perturbed.yaml", "area-sequence.yaml")
# The observer gain, the detuning and the nudge intervals were chosen on seeds 1-3 of
# these files, and the nudge interval also on these two (see ecu/data/actuator.yaml): these
# are regression points, the campaign (python -m sim_bus campaign) is the unseen test.
SEEDS = (11, 12)


def limit_cycle(t: np.ndarray, y: np.ndarray, supply: np.ndarray, exhaust: np.ndarray,
                start_s: float, end_s: float) -> str | None:
    """A limit cycle in [start_s, end_s): the valves alternating supply <-> exhaust more
    than twice while the piston swings by more than 0.1 mm; None when there is none."""
    window = (t >= start_s) & (t < end_s)
    direction = np.where(supply[window] > 0, 1, np.where(exhaust[window] > 0, -1, 0))
    moves = direction[direction != 0]
    reversals = int(np.count_nonzero(np.diff(moves)))
    swing_mm = float(np.ptp(y[window])) * 1e3 if window.any() else 0.0
    if reversals > 2 and swing_mm > 0.1:
        return f"{reversals} valve reversals, swing {swing_mm:.2f} mm in [{start_s}, {end_s}) s"
    return None


@pytest.mark.parametrize("effect", list(EFFECTS))
@pytest.mark.parametrize("seed", SEEDS)
def test_the_nominal_ecu_meets_every_step_against_the_effect(effect: str, seed: int) -> None:
    failures = requirement_failures(seed, {"effects": EFFECTS[effect]})
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("seed", (11, 12, 13))
def test_a_lightly_damped_heavy_actuator_does_not_swing_around_the_target(seed: int) -> None:
    """A hot truck at a corner of the default fleet: thin grease (D = 1000 N·s/m against the
    design model's 2000), a heavy release (13 kg), air at 75 °C that is adiabatic (n = 1.4,
    a stiffer air spring): the mass on its air spring rings at ~40 Hz with little damping.
    Swinging through the target at more than 0.1 m/s took the loop to w2, which has no
    velocity term, and the piston swung ±0.8 mm for 50-100 ms (4 of these 63 steps failed,
    settling in 101-107 ms; an independent probe found 19 of 78 random steps in the area
    failing on such a truck). Every step must meet the requirement, with no limit cycle."""
    plant = {"actuator": {"temperature_k": 348.0, "coulomb_friction_n": 80.0,
                          "damping_n_s_per_m": 1000.0, "supply_pressure_pa": 9.25e5,
                          "mass_kg": 13.0},
             "effects": {"air": {"polytropic_exponent": 1.4}}}
    failures = requirement_failures(seed, plant)
    assert not failures, "\n".join(failures)


def requirement_failures(seed: int, plant_overrides: dict[str, Any]) -> list[str]:
    """What fails on ``FILES`` with this plant (scenario ``plant:`` keys) and seed: steps
    that miss the requirement, latched faults, limit cycles in the last 100 ms of a step."""
    failures = []
    for name in FILES:
        base = load_scenario(SCENARIOS / name)
        scenario = dataclasses.replace(base, seed=seed, plant=plant_overrides)
        plant, ecu = scenario_parameters(scenario)
        # the effects reach the plant; the ECU keeps its design model
        assert plant.effects.structural and ecu.effects.structural == []
        result = run_cosimulation(scenario, plant, ecu)
        tr = result.trace
        steps = judge_steps(scenario, tr["t_s"], tr["y_m"])
        failures += [f"{name}: {s}" for s in steps if not s.passed]
        if result.ecu_node.counters.latched_faults:
            failures.append(f"{name}: {result.ecu_node.counters.as_dict()}")
        ends = [p.t_s for p in scenario.reference[1:]] + [scenario.duration_s]
        for step, end in zip(steps, ends, strict=True):
            # the last 100 ms before the next request: the piston holds, no cycle
            cycle = limit_cycle(tr["t_s"], tr["y_m"], tr["supply"], tr["exhaust"],
                                max(step.t_s, end - 0.1), end)
            if cycle:
                failures.append(f"{name}: step at {step.t_s} s: {cycle}")
    return failures


def test_worn_and_cold_trucks_settle_after_long_strokes() -> None:
    """After a 0 -> 13 mm stroke chamber B, compressed by it, relaxes through its vent for a
    few hundred ms (A_B ~ A_A: 10 kPa is ~115 N), and a worn or cold truck's seal sticks and
    slips: the piston must still be inside the relaxed band within 0.3 s and stay there. The
    first 8 worn or cold trucks of the default fleet's campaign seed 3 (a seed not used
    while choosing the controller's settings); at most one may miss. (With the code of
    2026-12-14 afternoon HOLD's pulses that keep A_A·p_A - A_B·p̂_B were what made them
    settle: 8 of 8 with them, at most 4 without. With the nudges at the stuck-load rate and
    the brakes judged against the friction, 7 of 8 settle with them and 8 of 8 without: this
    test no longer shows what the tracking is for; tests/test_controller.py checks its
    pulses, and a 1000-run campaign with it off failed 6 strict and 78 relaxed steps of
    seed 1 against 8 and 76 with it.)"""
    from sim_bus.campaign import RunSpec, draw_run
    from sim_bus.scenario import ReferencePoint
    from sim_bus.spread import load_spread

    spread = load_spread(None)
    passed, trucks, index = 0, 0, 0
    while trucks < 8:
        scenario, truck, _ = draw_run(RunSpec(3, index, spread, None, False))
        index += 1
        if truck not in ("worn", "cold"):
            continue
        trucks += 1
        scenario = dataclasses.replace(scenario, duration_s=0.5,
                           reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 13.0)))
        plant, ecu = scenario_parameters(scenario)
        trace = run_cosimulation(scenario, plant, ecu).trace
        passed += judge_steps(scenario, trace["t_s"], trace["y_m"])[1].passed
    assert passed >= 7, f"{passed} of 8 long strokes settled"


def test_in_a_long_hold_the_valves_rest() -> None:
    """A clutch held for seconds (a truck at a standstill with the clutch slipping, a
    shift held) must not keep pulsing its valves: every opening wears the solenoid and
    spends air, and a controller that hunts a stuck seal or chatters in its dead band does
    so for as long as the hold lasts. Worn, cold and hot trucks of the default fleet (seed
    4, not used while choosing the controller's settings), holds of 2 s in and beyond the
    area: in the last second of each, at most 2 valve openings. (Measured 2026-12-15: 150
    holds of 3 s on seed 1's first 30 trucks, at most 1 opening in the last 2 s of any.)"""
    from sim_bus.campaign import RunSpec, draw_run
    from sim_bus.scenario import ReferencePoint
    from sim_bus.spread import load_spread

    spread = load_spread(None)
    targets = (4.5, 12.0, 3.5)
    busy: list[str] = []
    trucks, index = 0, 0
    while trucks < 6:
        scenario, truck, _ = draw_run(RunSpec(4, index, spread, None, False))
        index += 1
        if truck not in ("worn", "cold", "hot"):
            continue
        trucks += 1
        reference = (ReferencePoint(0.0, 0.0), *(
            ReferencePoint(round(0.1 + 2.0 * k, 2), x) for k, x in enumerate(targets)))
        scenario = dataclasses.replace(scenario, reference=reference,
                                       duration_s=round(0.1 + 2.0 * len(targets), 2))
        plant, ecu = scenario_parameters(scenario)
        tr = run_cosimulation(scenario, plant, ecu).trace
        for point in reference[1:]:
            last_second = (tr["t_s"] >= point.t_s + 1.0) & (tr["t_s"] < point.t_s + 2.0)
            # an opening: closed one sample, open the next (np.diff of booleans is their
            # XOR, which counted every closing as an opening too)
            openings = 0
            for valve in ("supply", "exhaust"):
                open_ = tr[valve][last_second] > 0.5
                openings += int(np.count_nonzero(~open_[:-1] & open_[1:]))
            if openings > 2:
                busy.append(f"run {index - 1} ({truck}), hold at {point.position_mm} mm: "
                            f"{openings} valve openings in its last second")
    assert not busy, "\n".join(busy)


@pytest.mark.parametrize("theta1", (0.0, 0.5))
def test_from_too_low_a_load_estimate_the_piston_still_reaches_its_targets(
        theta1: float) -> None:
    """With θ̂1 = 0 (no clutch spring at all in the design model) w2 stops the supply at a
    far too low x3*, the exhaust it then asks for would pull the piston away from the
    target, and the adaptation needs motion: the piston rested 4 mm short of a 4 mm target
    for 1.6 s (θ̂1 = 0; for ever from θ̂1 ≤ -2), found by a control-engineer probe. At rest
    short of the target with the model content, position feedback nudges it on: every step
    settles, and after the first (which moved θ̂) every one meets the requirement. (From
    starts of the wrong sign, θ̂1 = -0.5 or -1, ŷ runs 4.4-4.8 mm ahead of the piston in the
    first step, near the 5 mm divergence limit: not a start to rely on; from these two,
    3.5-3.9 mm.)"""
    from sim_bus.scenario import ObserverInitial, ReferencePoint

    base = load_scenario(SCENARIOS / "fig3-nominal.yaml")
    scenario = dataclasses.replace(
        base, duration_s=2.2, observer_initial=ObserverInitial(theta=(theta1, 6.0), D=2500.0),
        reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.2, 4.0), ReferencePoint(1.0, 5.5),
                   ReferencePoint(1.4, 3.2), ReferencePoint(1.8, 12.0)))
    plant, ecu = scenario_parameters(scenario)
    tr = run_cosimulation(scenario, plant, ecu).trace
    steps = judge_steps(scenario, tr["t_s"], tr["y_m"])
    assert all(s.settle_s is not None for s in steps), steps
    assert steps[1].settle_s is not None and steps[1].settle_s < 0.6, steps[1]
    assert all(s.passed for s in steps[2:]), steps[2:]


@pytest.mark.parametrize(("theta", "D", "target_mm"), (
    ((1.14, 8.31), 5972.0, 5.72), ((1.0, 8.0), 4000.0, 5.0), ((1.0, 9.0), 6000.0, 4.0)))
def test_from_too_low_a_spring_estimate_a_creeping_piston_is_pulsed_on_to_its_target(
        theta: tuple[float, float], D: float, target_mm: float) -> None:
    """With θ̂ well below the true spring, w2 and then W1 are content with a piston that
    creeps towards the target at 6-15 mm/s: faster than "at rest", so the nudges came
    one per 7 ms and the first step took 0.3-0.4 s from each of these starts, failing
    the relaxed 0.3 s. A piston that in creep_horizon_s would still be short of the
    target by more than half Ω1's radius gets a pulse every sample: the step arrives
    within 0.3 s (0.23-0.28 s), and the next, in the area, meets the strict requirement
    (the paper's actuator, three noise seeds)."""
    from sim_bus.scenario import ObserverInitial, ReferencePoint

    base = load_scenario(SCENARIOS / "fig3-nominal.yaml")
    for seed in (1, 2, 3):
        scenario = dataclasses.replace(
            base, seed=seed, duration_s=0.9,
            observer_initial=ObserverInitial(theta=theta, D=D),
            reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, target_mm),
                       ReferencePoint(0.5, 4.5)))
        plant, ecu = scenario_parameters(scenario)
        tr = run_cosimulation(scenario, plant, ecu).trace
        first, second = judge_steps(scenario, tr["t_s"], tr["y_m"])[1:]
        assert first.passed and first.limit_s == 0.3, (seed, first)
        assert second.in_area and second.passed, (seed, second)


def test_a_piston_driven_on_past_the_end_of_a_long_stroke_is_braked_in_time() -> None:
    """0 -> 20 mm: with the supply closed, chamber B (compressed by the stroke to 2-2.5 bar,
    venting) pushes the piston on at 20-40 mm/s, driven rather than slowed by its friction;
    braked only when it would pass the band even against its friction (as in the precise
    area), the exhaust opened 0.4 mm past the target and the piston stood beyond the band
    for 0.1-0.3 s. 8 trucks of each of the default fleet's campaign seeds 6-9 (not used to
    choose the controller's settings): 5 of 32 settled within the relaxed 0.3 s / 0.5 mm
    then, 23 of 32 with the brake judged on the free coast."""
    from sim_bus.campaign import RunSpec, draw_run
    from sim_bus.scenario import ReferencePoint
    from sim_bus.spread import load_spread

    spread = load_spread(None)
    settled = []
    for seed in (6, 7, 8, 9):
        for index in range(8):
            scenario = dataclasses.replace(
                draw_run(RunSpec(seed, index, spread, None, False))[0], duration_s=0.8,
                expect=(), faults=(),
                reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 20.0)))
            plant, ecu = scenario_parameters(scenario)
            trace = run_cosimulation(scenario, plant, ecu).trace
            step = judge_steps(scenario, trace["t_s"], trace["y_m"])[1]
            settled.append(step.passed)
    assert sum(settled) >= 18, f"{sum(settled)} of 32 settled within 0.3 s / 0.5 mm"

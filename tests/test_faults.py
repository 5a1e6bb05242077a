"""Fault injection in virtual time: the injector does what each kind says, every shipped
fault scenario meets its expectations (over several seeds), and the judges of steps and
expectations work on synthetic traces."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ecu.contract import BusContract, CrcError
from ecu.safety import Fault
from sim_bus.cosim import SimResult, run_cosimulation
from sim_bus.driver import BusRecord
from sim_bus.faults import FaultInjector
from sim_bus.report import build_report, ecu_faults, judge_expectations, judge_steps
from sim_bus.scenario import (
    FAULT_KINDS,
    Expectation,
    FaultSpec,
    ParameterError,
    ReferencePoint,
    Scenario,
    load_scenario,
    scenario_parameters,
)

FAULT_DIR = Path(__file__).resolve().parent.parent / "scenarios" / "faults"
FAULT_FILES = sorted(FAULT_DIR.glob("*.yaml"))


def position_frame(contract: BusContract, y_mm: float, counter: int) -> bytes:
    return contract.encode("ClutchPosition", {"SensorStatus": 0, "PistonPosition": y_mm}, counter)


def injector(contract: BusContract, **spec: object) -> FaultInjector:
    return FaultInjector([FaultSpec(**spec)], contract, 1.0, seed=7)  # type: ignore[arg-type]


def test_drop_loses_every_frame_in_its_window_only(contract: BusContract) -> None:
    inj = injector(contract, t_s=0.1, duration_s=0.01, kind="drop", message="ClutchPosition")
    fid = contract["ClutchPosition"].frame_id
    kept = [inj.outgoing("actuator", fid, position_frame(contract, 1.0, k), k * 1e-3) is not None
            for k in range(200)]
    assert kept.count(False) == 10 and not any(kept[100:110])


def test_seeded_drop_is_reproducible_and_near_its_probability(contract: BusContract) -> None:
    fid = contract["ClutchPosition"].frame_id

    def lost(seed: int) -> list[int]:
        inj = FaultInjector([FaultSpec(t_s=0.0, kind="drop", message="ClutchPosition",
                                       probability=0.1)], contract, 10.0, seed)
        return [k for k in range(5000)
                if inj.outgoing("actuator", fid, position_frame(contract, 1.0, k), k * 1e-3) is None]

    assert lost(1) == lost(1) and lost(1) != lost(2)
    assert 400 < len(lost(1)) < 600  # 10 % of 5000, well inside 4 sigma (21)


def test_corrupt_gives_a_frame_whose_crc_fails(contract: BusContract) -> None:
    inj = injector(contract, t_s=0.0, kind="corrupt", message="ClutchPosition")
    codec = contract["ClutchPosition"]
    out = inj.outgoing("actuator", codec.frame_id, position_frame(contract, 1.0, 3), 0.0)
    assert out is not None
    with pytest.raises(CrcError):
        codec.decode(out[1])


def test_repeat_counter_repeats_the_last_counter_before_the_fault(contract: BusContract) -> None:
    inj = injector(contract, t_s=0.005, kind="repeat_counter", message="ClutchPosition")
    codec = contract["ClutchPosition"]
    counters = []
    for k in range(10):
        out = inj.outgoing("actuator", codec.frame_id, position_frame(contract, 1.0, k), k * 1e-3)
        assert out is not None
        counters.append(int(codec.decode(out[1])["AliveCounter"]))  # CRC still valid
    assert counters == [0, 1, 2, 3, 4, 4, 4, 4, 4, 4]


def test_set_writes_a_value_outside_the_dbc_range_with_a_valid_crc(contract: BusContract) -> None:
    inj = injector(contract, t_s=0.0, kind="set", message="PositionRequest",
                   signal="TargetPosition", value=60.0)
    codec = contract["PositionRequest"]
    data = codec.encode({"Enable": 1, "TargetPosition": 4.0}, 5)
    out = inj.outgoing("driver", codec.frame_id, data, 0.0)
    assert out is not None
    values = codec.decode(out[1])  # CRC and counter valid
    assert values["TargetPosition"] == pytest.approx(60.0) and values["AliveCounter"] == 5


def positions_through(inj: FaultInjector, contract: BusContract, n: int) -> list[float]:
    """PistonPosition of the ClutchPosition frames k mm, k = 0..n-1 (one per ms), as they
    leave the actuator through the injector (none may be lost)."""
    codec = contract["ClutchPosition"]
    seen = []
    for k in range(n):
        out = inj.outgoing("actuator", codec.frame_id, position_frame(contract, float(k), k), k * 1e-3)
        assert out is not None
        seen.append(codec.decode(out[1])["PistonPosition"])
    return seen


def test_freeze_holds_the_last_value_before_the_fault(contract: BusContract) -> None:
    inj = injector(contract, t_s=0.003, duration_s=0.003, kind="freeze", message="ClutchPosition",
                   signal="PistonPosition")
    assert positions_through(inj, contract, 8) == [0.0, 1.0, 2.0, 2.0, 2.0, 2.0, 6.0, 7.0]


def test_delay_holds_a_frame_back(contract: BusContract) -> None:
    inj = injector(contract, t_s=0.0, duration_s=0.1, kind="delay", message="ValveCommand",
                   delay_s=0.002)
    codec = contract["ValveCommand"]
    out = inj.outgoing("ecu", codec.frame_id, codec.encode({"SupplyValve": 1, "ExhaustValve": 0}, 0),
                       0.05)
    assert out is not None and out[0] == pytest.approx(0.052)


def test_frames_after_a_delay_window_do_not_overtake_the_delayed_ones(
        contract: BusContract) -> None:
    """A delay of 2 ms ending at 0.1 s: the frames sent just after it leave no earlier
    than the last delayed one, in their order, as from one CAN transmit queue (before,
    the 0.1 s frame left at 0.1 s, ahead of the 0.099 s frame held to 0.101 s, and the
    ECU saw its alive counter go back: an E2E fault at the end of every delay)."""
    inj = injector(contract, t_s=0.0, duration_s=0.1, kind="delay", message="ValveCommand",
                   delay_s=0.002)
    codec = contract["ValveCommand"]
    releases = []
    for k in range(95, 106):
        out = inj.outgoing("ecu", codec.frame_id,
                           codec.encode({"SupplyValve": 1, "ExhaustValve": 0}, k % 16), k * 1e-3)
        assert out is not None
        releases.append(out[0])
    assert releases == sorted(releases)
    assert releases[4] == pytest.approx(0.101)  # sent at 0.099 s, delayed
    assert releases[5] == pytest.approx(0.101)  # sent at 0.100 s: held behind it
    assert releases[7] == pytest.approx(0.102)  # sent at 0.102 s: on time again


def test_a_delay_window_ends_without_an_e2e_fault() -> None:
    """The shipped delay-valves scenario's window, and one on the position frames: no
    counter fault at their ends (the actuator's and the ECU's E2E counters)."""
    base = load_scenario(FAULT_DIR / "delay-valves.yaml")
    for message in ("ValveCommand", "ClutchPosition"):
        scenario = dataclasses.replace(base, expect=(), faults=(
            FaultSpec(t_s=0.6, duration_s=0.05, kind="delay", message=message, delay_s=0.002),))
        plant, ecu = scenario_parameters(scenario)
        result = run_cosimulation(scenario, plant, ecu)
        flags = [f for _, _, f in result.driver.record.status]
        assert not any(f & Fault.POSITION_E2E for f in flags), message
        assert result.plant_node.stale_frames == 0, message  # a counter gone back


@pytest.mark.parametrize("jump_mm", (0.8, 1.08))
def test_a_short_position_spike_at_a_hold_is_rejected_not_taken_for_motion(
        jump_mm: float) -> None:
    """A sensor spike of 0.8-1.08 mm for 5 ms while the ECU holds 4.5 mm: no piston here
    moves that fast (0.24 m/s at most over 200 trucks of the default fleet, 0.24 mm per
    sample), so the first samples of it are implausible, rejected with the valves closed,
    and the ECU stays armed. With the rate limit at 1 m/s the 1.08 mm spike was accepted
    and read as the piston rising at 0.156 m/s with no air to push it: NOT_FOLLOWING,
    latched, the ECU disarmed for the rest of the run (a test engineer's check)."""
    base = load_scenario(FAULT_DIR / "freeze-position.yaml")
    scenario = dataclasses.replace(
        base, duration_s=1.0, expect=(),
        reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 4.5)))
    plant, ecu = scenario_parameters(scenario)
    held = run_cosimulation(scenario, plant, ecu).trace
    at = float(held["y_measured_m"][np.searchsorted(held["t_s"], 0.6)]) * 1e3
    scenario = dataclasses.replace(scenario, faults=(FaultSpec(
        t_s=0.6, duration_s=0.005, kind="set", message="ClutchPosition",
        signal="PistonPosition", value=round(at + jump_mm, 3)),))
    result = run_cosimulation(scenario, plant, ecu)
    flags = [f for _, _, f in result.driver.record.status]
    assert any(f & Fault.IMPLAUSIBLE_POSITION for f in flags)
    assert not result.ecu_node.latched, Fault(result.ecu_node.latched)
    assert result.ecu_node.counters.not_following == 0


def test_rejected_samples_do_not_double_the_valve_command_rate() -> None:
    """50 ms of CRC-valid but implausible positions (the shipped set-position scenario):
    each rejected sample is answered with valves closed, and once the watchdog has tripped
    the tick sent its own valves-closed frame too, 2 ValveCommands a millisecond (+13 % of
    a 500 kbit/s bus, which the bus-load table does not count). One a sample period, and
    still at least one every period while blind, lost samples and all."""
    scenario = load_scenario(FAULT_DIR / "set-position.yaml")
    plant, ecu = scenario_parameters(scenario)
    valves = run_cosimulation(scenario, plant, ecu).driver.record.valves
    times = np.array([t for t, _, _ in valves])
    during = times[(times >= 0.305) & (times < 0.35)]
    assert len(during) <= 46, len(during)  # 45 sample periods
    assert np.diff(during).max() < 1.5e-3
    lost = dataclasses.replace(scenario, expect=(), faults=(FaultSpec(
        t_s=0.3, duration_s=0.05, kind="drop", message="ClutchPosition"),))
    valves = run_cosimulation(lost, plant, ecu).driver.record.valves
    times = np.array([t for t, _, _ in valves])
    during = times[(times >= 0.305) & (times < 0.35)]
    assert 44 <= len(during) <= 46 and np.diff(during).max() < 1.5e-3, len(during)


def test_silence_and_stall_are_per_node(contract: BusContract) -> None:
    inj = FaultInjector([FaultSpec(t_s=0.1, kind="silence", node="driver"),
                         FaultSpec(t_s=0.2, duration_s=0.02, kind="stall", node="ecu")],
                        contract, 1.0, 0)
    fid = contract["PositionRequest"].frame_id
    data = contract.encode("PositionRequest", {"Enable": 1, "TargetPosition": 4.0}, 0)
    assert inj.outgoing("driver", fid, data, 0.05) is not None
    assert inj.outgoing("driver", fid, data, 0.5) is None
    assert inj.stall_end("ecu", 0.21) == pytest.approx(0.22)
    assert inj.stall_end("ecu", 0.23) is None and inj.stall_end("actuator", 0.21) is None
    # counted: the silenced frame, and the one event the stall held
    assert [c["injected"] for c in inj.counts()] == [1, 1]


def test_a_stuck_valve_counts_as_injected_once_it_acted(contract: BusContract) -> None:
    """The report's ``injected`` of a stuck valve (once 0 although the valve stuck)."""
    inj = FaultInjector([FaultSpec(t_s=0.3, kind="stuck_valve", valve="supply", state="open")],
                        contract, 1.0, 0)
    assert inj.stuck_valves(0.1) == {"supply": None, "exhaust": None}
    assert inj.counts()[0]["injected"] == 0
    assert inj.stuck_valves(0.35) == {"supply": True, "exhaust": None}
    assert inj.counts()[0]["injected"] == 1


def test_the_shipped_fault_scenarios_cover_every_kind() -> None:
    kinds = {f.kind for path in FAULT_FILES for f in load_scenario(path).faults}
    assert kinds == set(FAULT_KINDS)


@pytest.mark.parametrize("path", FAULT_FILES, ids=[p.stem for p in FAULT_FILES])
@pytest.mark.parametrize("seed", [None, 11, 12])
def test_a_fault_scenario_meets_its_expectations(path: Path, seed: int | None) -> None:
    scenario = load_scenario(path)
    if seed is not None:
        scenario = dataclasses.replace(scenario, seed=seed)
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    report = build_report(scenario, result.trace, result.wall_s, result.driver.record)
    assert report["expectations"], "a fault scenario without expectations judges nothing"
    failed = [e for e in report["expectations"] if not e["passed"]]
    assert not failed, failed
    assert report["passed"], [s for s in report["steps"] if s["judged"] and not s["passed"]]


def test_a_stalled_ecu_is_cut_off_by_the_actuator_command_timeout() -> None:
    scenario = load_scenario(FAULT_DIR / "stall-ecu.yaml")
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    assert result.plant_node.command_timeouts >= 1


@pytest.mark.parametrize("stall_s", (0.15, 0.3))
def test_after_a_stall_the_ecu_reads_the_newest_sample_not_every_stale_one(
        stall_s: float) -> None:
    """An ECU stalled at a 4.5 mm hold wakes to ~stall_s/1 ms queued position samples. It
    answers the newest, as a CAN controller's mailbox keeps an identifier's newest frame
    (answering each put ~150 valve commands on the bus at once after 150 ms: the piston
    fell from 4.7 to 3.4 mm; after 300 ms the burst held the requests off the bus for
    120 ms, and the ECU timed the requests out and disarmed itself; a test-engineer probe)."""
    base = load_scenario(FAULT_DIR / "stall-ecu.yaml")
    scenario = dataclasses.replace(
        base, duration_s=1.0, seed=3, reference=(ReferencePoint(0.0, 0.0),
                                                 ReferencePoint(0.1, 4.5)),
        faults=(FaultSpec(t_s=0.3, kind="stall", node="ecu", duration_s=stall_s),), expect=())
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu, record_frames=True)
    wake = 0.3 + stall_s
    valve_id = result.ecu_node.valve_codec.frame_id
    burst = [t for t, sender, i, _ in result.frames
             if sender == "ecu" and i == valve_id and wake <= t < wake + 0.01]
    assert len(burst) <= 12, f"{len(burst)} ValveCommands in the 10 ms after the stall"
    t, y = result.trace["t_s"], result.trace["y_m"]
    after = (t >= wake) & (t < wake + 0.15)
    assert np.all(np.abs(y[after] - 4.5e-3) < 0.5e-3), (y[after].min(), y[after].max())
    assert result.ecu_node.counters.request_timeouts == 0
    assert result.ecu_node.armed


def with_stuck_valve(base: Scenario, valve: str, target_mm: float, t_s: float,
                     duration_s: float, run_s: float) -> tuple[SimResult, list[float]]:
    """``base`` asked for 0 -> ``target_mm`` at 0.1 s for ``run_s``, ``valve`` stuck open from
    ``t_s`` for ``duration_s``, no expectations: the run, and the times of the status frames
    that flag NOT_FOLLOWING."""
    scenario = dataclasses.replace(
        base, duration_s=run_s, expect=(),
        reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, target_mm)),
        faults=(FaultSpec(t_s=t_s, kind="stuck_valve", valve=valve, state="open",
                          duration_s=duration_s),))
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    return result, [t for t, _, f in result.driver.record.status if f & Fault.NOT_FOLLOWING]


@pytest.mark.parametrize("seed", (1, 2, 3, 4, 5))
def test_an_exhaust_stuck_open_in_the_area_never_drains_the_piston_unnoticed(seed: int) -> None:
    """An exhaust valve stuck open at a 4.5 mm hold: the ECU's supply pulses fight the
    leak, and the fall, slowed below the speed limit now and then, came in runs of ~0.6 mm
    each; the monitor measured its 1 mm of travel within one run and the piston fell 3 mm
    unnoticed (a test-engineer probe). Measured from where it stood when the exhaust's air
    had settled, the fall is flagged NOT_FOLLOWING before the piston has dropped 2.5 mm
    (measured: 1.8 mm at most over these seeds; or the ECU holds it, as seed 1's supply
    pulses do, 0.5 mm low)."""
    base = dataclasses.replace(load_scenario(FAULT_DIR / "stuck-supply.yaml"), seed=seed)
    result, flagged = with_stuck_valve(base, "exhaust", 4.5, t_s=0.4, duration_s=0.4, run_s=1.0)
    t, y = result.trace["t_s"], result.trace["y_m"]
    unnoticed = (t >= 0.4) & (t < (flagged[0] if flagged else 0.8))
    assert y[unnoticed].min() > 2.0e-3, (f"fell to {y[unnoticed].min() * 1e3:.2f} mm before "
                                         f"NOT_FOLLOWING ({flagged[:1]})")


def fleet_truck(seed: int, index: int) -> Scenario:
    """Truck ``index`` of campaign ``seed`` of the default fleet (its scenario)."""
    from sim_bus.campaign import RunSpec, draw_run
    from sim_bus.spread import load_spread

    return draw_run(RunSpec(seed, index, load_spread(), None, False))[0]


@pytest.mark.parametrize("index", range(8))
def test_a_healthy_truck_carried_on_by_its_own_air_on_long_strokes_is_not_flagged(
        index: int) -> None:
    """Past ~9 mm the clutch spring's force falls with the stroke, and chamber B,
    compressed by a long stroke, relaxes through its vent: with the supply closed, the air
    already in chamber A carries the piston on at 25-35 mm/s. That is no valve stuck open,
    and must not latch NOT_FOLLOWING (it once did on 44 of 280 such runs of 40 healthy
    trucks: the clutch held open, disarmed, until the next Enable edge)."""
    scenario = dataclasses.replace(
        fleet_truck(2, index), duration_s=2.0, expect=(), faults=(),
        reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 24.5),
                   ReferencePoint(0.6, 3.0), ReferencePoint(1.0, 22.5),
                   ReferencePoint(1.5, 25.0)))
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    assert result.ecu_node.counters.not_following == 0
    assert not result.ecu_node.latched, Fault(result.ecu_node.latched)
    # nor do its holds, chamber B relaxing after the long strokes, look like an air leak
    assert result.ecu_node.counters.air_leaks == 0


@pytest.mark.parametrize("seed", (9, 12))
def test_a_healthy_truck_creeping_on_past_a_long_stroke_while_the_ecu_vents_is_not_flagged(
        seed: int) -> None:
    """After a stroke to 21 mm a worn truck with a weaker spring than the design model and
    stick-slip friction overshoots and creeps on at 20-40 mm/s, carried by chamber B
    relaxing through its vent, while the ECU pulses the exhaust against it. The observer
    reckons those pulses let out more air than they do (its p̂_A stands 10-23 % above
    p_A): counted off the coast excuse, that latched NOT_FOLLOWING on 2 of these 16 trucks
    (seed 9 index 3, seed 12 index 1; 4 of 960 such runs of 160 trucks)."""
    for index in range(8):
        scenario = dataclasses.replace(
            fleet_truck(seed, index), duration_s=1.2, expect=(), faults=(),
            reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 21.0)))
        plant, ecu = scenario_parameters(scenario)
        result = run_cosimulation(scenario, plant, ecu)
        assert not result.ecu_node.latched, (seed, index, Fault(result.ecu_node.latched))


@pytest.mark.parametrize(("seed", "index"), [(53, 7), (54, 5)])
def test_a_long_release_carried_down_by_the_closed_chamber_is_not_flagged(
        seed: int, index: int) -> None:
    """Pressure-sensor feedback, long strokes (0 -> 21 -> 4.5 -> 24.5 -> 12 -> 25 -> 0 ->
    23 -> 8 mm): from the 25 mm stop towards 12 mm the ECU closes the exhaust early, and
    the piston falls on under the spring at ~23 mm/s with the exhaust closed, the fall the
    ECU vented for. Judged as an exhaust stuck open, that latched NOT_FOLLOWING at
    ~16.5 mm on these two healthy trucks (2 of 160 such runs, fleet seeds 40-59); a fall
    slower than 50 mm/s is now judged only within 1 mm above the target and below."""
    reference = [(0.0, 0.0), (0.1, 21.0), (0.6, 4.5), (1.1, 24.5), (1.6, 12.0), (2.1, 25.0),
                 (2.6, 0.0), (3.1, 23.0), (3.6, 8.0)]
    scenario = dataclasses.replace(
        fleet_truck(seed, index), duration_s=4.1, expect=(), faults=(),
        feedback="pressure_sensor",
        reference=tuple(ReferencePoint(t, y) for t, y in reference))
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    assert result.ecu_node.counters.not_following == 0
    assert not result.ecu_node.latched, flags_first_seen(result)


@pytest.mark.parametrize(("seed", "index", "target_mm"), [(1, 4, 4.5), (6, 1, 8.0)])
def test_an_exhaust_stuck_open_during_a_release_is_flagged_on_the_way_down(
        seed: int, index: int, target_mm: float) -> None:
    """Pressure-sensor feedback: 0 -> 21 mm, then a release to ``target_mm`` at 0.6 s with
    the exhaust stuck open from then on. The piston falls at ~90 mm/s, faster than the
    closed chamber's own fall (~23 mm/s), so the excuse for the fall the ECU vented for
    does not hold: NOT_FOLLOWING 271-321 ms after the stick, before anything else
    (measured, these trucks). With that excuse unbounded by the speed (bfa7ad7) truck 1/4
    was never flagged in 3 s and 6/1 only ESTIMATE_DIVERGED, 160 ms later."""
    scenario = dataclasses.replace(
        fleet_truck(seed, index), duration_s=1.2, expect=(), feedback="pressure_sensor",
        reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 21.0),
                   ReferencePoint(0.6, target_mm)),
        faults=(FaultSpec(t_s=0.6, kind="stuck_valve", valve="exhaust", state="open"),))
    plant, ecu = scenario_parameters(scenario)
    first = flags_first_seen(run_cosimulation(scenario, plant, ecu))
    assert 0.6 < first.get("NOT_FOLLOWING", 2.0) < 1.0, first
    assert "ESTIMATE_DIVERGED" not in first or first["ESTIMATE_DIVERGED"] > first[
        "NOT_FOLLOWING"], first


def test_a_supply_stuck_open_during_a_fall_is_flagged_not_following() -> None:
    """A fall from 21 mm towards 4.5 mm, the supply sticking open 50 ms into it (8 trucks):
    the piston turns round below where the air of the settling would hold it and rises;
    NOT_FOLLOWING within 100 ms of the stick (measured, 72 runs of seeds 4-6: 41-71 ms;
    with the air of the settling kept whole, trucks 4/1 and 4/4 were caught only by
    ESTIMATE_DIVERGED, 151-181 ms after the stick, the piston 3-4 mm further on)."""

    for index in range(8):
        scenario = dataclasses.replace(
            fleet_truck(4, index), duration_s=0.8, expect=(),
            reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 21.0),
                       ReferencePoint(0.5, 4.5)),
            faults=(FaultSpec(t_s=0.55, kind="stuck_valve", valve="supply", state="open",
                              duration_s=0.25),))
        plant, ecu = scenario_parameters(scenario)
        result = run_cosimulation(scenario, plant, ecu)
        flagged = [t for t, _, f in result.driver.record.status if f & Fault.NOT_FOLLOWING]
        assert flagged and 0.55 < flagged[0] <= 0.65, (index, flagged[:1])


@pytest.mark.parametrize("target_mm", (4.5, 12.0, 21.0))
@pytest.mark.parametrize("index", range(3))
def test_a_supply_stuck_open_at_a_hold_is_flagged_before_the_piston_runs_far(
        index: int, target_mm: float) -> None:
    """A supply valve that sticks open while the ECU holds a position pushes the piston on
    past where the air the ECU let in could hold it: on these trucks NOT_FOLLOWING within
    60 ms, before the piston has gone 4.5 mm (51 ms, 3.2 mm at most over 10 trucks of seed 1
    and holds of 3-21 mm; an independent review saw up to 91 ms and 10 mm past 9-15 mm holds
    on other trucks, as before the excuse for chamber A's own air)."""
    result, flagged = with_stuck_valve(fleet_truck(3, index), "supply", target_mm, t_s=0.5,
                                       duration_s=0.4, run_s=1.0)
    assert flagged and 0.5 <= flagged[0] <= 0.56, flagged[:1]
    t, y = result.trace["t_s"], result.trace["y_m"]
    assert y[(t >= 0.5) & (t <= flagged[0])].max() < (target_mm + 4.5) * 1e-3


@pytest.mark.parametrize("index", range(4))
def test_a_supply_stuck_open_during_a_long_stroke_is_flagged_not_excused_as_its_own_air(
        index: int) -> None:
    """A supply that sticks open in the middle of a stroke to 18 mm drives the piston on
    fast (100-160 mm/s in the shipped stuck-supply scenario). Right after such a stroke the
    air in chamber A could carry the piston to the stroke's end, so the excuse for a coast
    on that air must not cover it: it holds only below ``not_following_coast_speed_m_s``.
    NOT_FOLLOWING within 250 ms of the fault (at most 196 ms over 12 trucks); without the
    bound none of 12 was flagged."""
    _, flagged = with_stuck_valve(fleet_truck(8, index), "supply", 18.0, t_s=0.15,
                                  duration_s=0.5, run_s=0.8)
    assert flagged and 0.15 <= flagged[0] <= 0.4, flagged[:1]


def flags_first_seen(result: SimResult) -> dict[str, float]:
    """Each flag the ECU's status frames carried, with the time of the first that did (the
    report's ``ecu_faults`` ``seen``)."""
    seen: dict[str, float] = ecu_faults(result.scenario, result.driver.record)["seen"]
    return seen


@pytest.mark.parametrize("index", range(4))
def test_a_sensor_frozen_during_a_step_is_caught_before_the_piston_runs_past_the_target(
        index: int) -> None:
    """The position frames keep saying 0 mm while the ECU supplies towards 4.5 mm: the
    air let in changes the estimated air force and the observer's ŷ leaves the frozen
    reading, and the reading does not move: NO_RESPONSE, valves closed, 40-50 ms after the
    freeze; the piston, on the air already in, stops at 1.8-3.3 mm (the paper's actuator
    and trucks 1-3 of fleet seed 5). Before NO_RESPONSE only ``max_position_error_m``
    caught it, ŷ 5 mm away after ~130 ms, with the piston at ~9.5 mm; with that limit
    at 10 mm the piston ran to 17 mm unflagged (a test-engineer probe)."""
    base = (load_scenario(FAULT_DIR / "freeze-position.yaml") if index == 0
            else fleet_truck(5, index))
    scenario = dataclasses.replace(
        base, duration_s=0.6, expect=(),
        reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 4.5)),
        faults=(FaultSpec(t_s=0.1, kind="freeze", message="ClutchPosition",
                          signal="PistonPosition", duration_s=0.4),))
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    first = flags_first_seen(result)
    assert 0.1 < first.get("NO_RESPONSE", 1.0) < 0.2, first
    t, y = result.trace["t_s"], result.trace["y_m"]
    assert y[(t >= 0.1) & (t < 0.5)].max() < 4.5e-3


def stuck_reading_at_a_hold(index: int, stuck_mm: float, duration_s: float,
                            feedback: str = "observer", seed: int = 3, hold_mm: float = 4.5,
                            stuck_s: float = 0.3) -> tuple[SimResult, dict[str, float]]:
    """Truck ``index`` of fleet ``seed`` asked for 0 -> ``hold_mm`` at 0.1 s, its position
    reading set to ``stuck_mm`` from ``stuck_s`` on (CRC and status valid), re-armed by
    the driver after a latched fault: the run, and each flag with the time it was first
    seen."""
    scenario = dataclasses.replace(
        fleet_truck(seed, index), duration_s=duration_s, expect=(), arm="rearm",
        feedback=feedback, reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, hold_mm)),
        faults=(FaultSpec(t_s=stuck_s, kind="set", message="ClutchPosition",
                          signal="PistonPosition", value=stuck_mm),))
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    return result, flags_first_seen(result)


@pytest.mark.parametrize(("stuck_mm", "index"), [(5.5, 0), (5.5, 1), (8.0, 2), (12.0, 3)])
def test_a_sensor_stuck_above_the_piston_is_caught_and_not_rearmed_blind(
        stuck_mm: float, index: int) -> None:
    """Held at 4.5 mm, the sensor jumps to a plausible ``stuck_mm`` and stays there (CRC
    and status valid). A 1 mm jump is taken as a move after two rejected samples (the rate
    limit allows 0.5 mm a sample of the gap); after a 3.5 or 7.5 mm jump the ECU
    re-synchronises to the steady readings after 100 ms (IMPLAUSIBLE_POSITION, latched)
    and the transmission controller re-arms it (``arm: rearm``). Reading the piston above
    its target, the ECU vents; the piston falls, the reading does not: NO_RESPONSE 150-280
    ms after the jump and the piston stopped at 1.4-2.6 mm for these four; over 8 trucks
    of fleet seeds 3, 4 and 7 each stuck at 5.5, 6.5, 8, 10 and 12 mm (120 runs) 91-271 ms
    and 0.35-3.04 mm, so the bound is 0.3 mm; every later arming edge is refused while the
    reading stays put, so the valves stay closed.
    Before NO_RESPONSE (223cf42) the ECU vented these trucks' pistons to 0.05-0.26 mm, a
    5.5 mm reading was never flagged after its IMPLAUSIBLE_POSITION, and 8 or 12 mm ones
    only ESTIMATE_DIVERGED 360-520 ms after the jump, each re-arming venting again."""
    from ecu.controller import Mode

    result, first = stuck_reading_at_a_hold(index, stuck_mm, 1.0)
    assert "ESTIMATE_DIVERGED" not in first, first
    tripped = first.get("NO_RESPONSE", 1.0)
    assert 0.3 < tripped < 0.6, first
    assert result.ecu_node.counters.refused_armings >= 1
    modes = {Mode(m).name for t_s, m, _ in result.driver.record.status if t_s > tripped}
    assert modes <= {"FAULT", "DISARMED", "OFF"}, modes  # OFF: the re-arming Enable = 0
    t, y = result.trace["t_s"], result.trace["y_m"]
    assert y[t >= 0.3].min() > 0.3e-3
    after = [(s, e) for t_s, s, e in result.driver.record.valves if t_s > tripped]
    assert after and not any(s or e for s, e in after)


@pytest.mark.parametrize("feedback", ["observer", "pressure_sensor"])
@pytest.mark.parametrize(("seed", "index"), [(1, 3), (4, 1), (2, 2)])
def test_a_sensor_stuck_above_a_long_hold_of_a_strong_truck_is_no_response_not_a_blind_vent(
        seed: int, index: int, feedback: str) -> None:
    """Trucks of the default fleet whose observer holds 4-5.6 kN of air at 12-20 mm holds
    (the highest of seeds 1-4), the reading set 1 mm above the hold at 0.4 s and the
    driver re-arming after a latched fault. Reading the piston high, the ECU vents; the
    reading does not move: NO_RESPONSE must come before ESTIMATE_DIVERGED, after which
    re-arming is allowed and the ECU vents again on the stuck reading. Measured on these
    trucks (and 3/5, 4/6; 30 runs): NO_RESPONSE 91-511 ms after the jump, the piston
    stopped at 4.25-14.9 mm. A force limit raised with the observer's air force where the
    reading settled (6f3ee9e, reverted) made 9 of these 18 runs ESTIMATE_DIVERGED and
    vented the clutch to 0.6-2.7 mm (an independent review)."""
    for hold_mm in (12.0, 16.0, 20.0):
        result, first = stuck_reading_at_a_hold(index, hold_mm + 1.0, 1.0, feedback, seed,
                                                hold_mm, 0.4)
        assert "ESTIMATE_DIVERGED" not in first, (hold_mm, first)
        assert 0.4 < first.get("NO_RESPONSE", 2.0) < 1.0, (hold_mm, first)
        t, y = result.trace["t_s"], result.trace["y_m"]
        assert y[t >= 0.4].min() > 3.5e-3, (hold_mm, y[t >= 0.4].min())


@pytest.mark.parametrize("feedback", ["observer", "pressure_sensor"])
@pytest.mark.parametrize(("seed", "index"), [(1, 3), (4, 1), (2, 2)])
def test_after_the_estimate_diverged_off_a_standing_reading_re_arming_is_refused(
        seed: int, index: int, feedback: str) -> None:
    """Held at 23 mm, the reading set to 24 mm from 0.4 s: within 1 mm of the stroke's
    end, where NO_RESPONSE does not judge (a piston pressed against the stop, at a stroke
    drawn as short as 24.1 mm, reads there). The ECU vents, the piston falls, the reading
    stands, and ŷ walks off it until ESTIMATE_DIVERGED (5 mm), 400-490 ms after the jump.
    Re-arming was allowed after it, and a re-arming driver let the ECU vent on: these
    trucks ended at 0.59-6.7 mm. As after NO_RESPONSE, an arming edge is now refused while
    the reading stays where ŷ left it, and no valve opens again (the piston stopped at
    4.0-12.4 mm)."""
    result, first = stuck_reading_at_a_hold(index, 24.0, 1.0, feedback, seed, 23.0, 0.4)
    diverged = first.get("ESTIMATE_DIVERGED", 2.0)
    assert 0.4 < diverged < 1.0, first
    assert result.ecu_node.counters.refused_armings >= 1
    after = [(s, e) for t_s, s, e in result.driver.record.valves if t_s > diverged + 0.002]
    assert after and not any(s or e for s, e in after)


@pytest.mark.parametrize("feedback", ["observer", "pressure_sensor"])
@pytest.mark.parametrize("index", range(4))
def test_a_sensor_stuck_below_the_piston_is_caught_before_the_clutch_runs_open(
        index: int, feedback: str) -> None:
    """Held at 4.5 mm, the sensor jumps to a plausible 2.5 mm and stays there. Reading
    the piston low, the ECU fills; the piston rises, the reading does not, and the
    observer's output injection takes out of m̂_A the air the reading does not show, so
    the observer's air force alone changed only ~600 N: before the monitor counted the
    valves' air while filling, ESTIMATE_DIVERGED ended it 141-251 ms after the jump with
    the piston at 12.4-15.8 mm (one truck NO_RESPONSE after 231 ms, 9.5 mm; these trucks,
    both feedbacks). Now NO_RESPONSE 51-131 ms after it, the piston stopped at 6.1-7.6 mm
    (stuck 1 mm under: 81-151 ms and 6.4-7.9 mm, before 101-191 ms and 7.0-9.4 mm)."""
    result, first = stuck_reading_at_a_hold(index, 2.5, 0.8, feedback)
    assert "ESTIMATE_DIVERGED" not in first, first
    assert 0.3 < first.get("NO_RESPONSE", 1.0) < 0.5, first
    assert result.trace["y_m"].max() < 9.0e-3


@pytest.mark.parametrize(("valve", "index"), [("supply", 0), ("supply", 1), ("exhaust", 2),
                                            ("exhaust", 3)])
def test_a_valve_stuck_closed_is_no_response_when_it_is_asked_to_move_the_piston(
        valve: str, index: int) -> None:
    """A supply stuck closed from the start, asked for 0 -> 4.5 mm at 0.1 s; an exhaust
    stuck closed at a 4.5 mm hold, asked for 3.0 mm at 0.5 s. The ECU opens the valve and
    the piston does not move, so the observer's air goes where the real air does not:
    NO_RESPONSE within 150 ms of the request (supply 41 ms, exhaust 81-121 ms over trucks
    0-3 of fleet seed 3), and nothing else latched. Before NO_RESPONSE a supply stuck
    closed was ESTIMATE_DIVERGED 160-180 ms after the request (its estimate 5 mm off),
    and an exhaust stuck closed was not flagged at all (the same trucks)."""
    requested = 0.1 if valve == "supply" else 0.5
    scenario = dataclasses.replace(
        fleet_truck(3, index), duration_s=0.8, expect=(),
        reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 4.5),
                   ReferencePoint(0.5, 3.0)),
        faults=(FaultSpec(t_s=0.0 if valve == "supply" else 0.3, kind="stuck_valve",
                          valve=valve, state="closed"),))
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    first = flags_first_seen(result)
    assert requested < first.get("NO_RESPONSE", 1.0) < requested + 0.15, first
    assert result.ecu_node.latched == Fault.NO_RESPONSE, first


def preloaded_clutch(preload_n: float, faults: tuple[FaultSpec, ...],
                     weak_supply_pa: float | None = None) -> SimResult:
    """A clutch whose spring presses the piston onto the 0 mm stop with ``preload_n`` (the
    ECU's load model knows it: a constant term), chamber A vented there, asked for 0 ->
    4.5 mm at 0.1 s; ``weak_supply_pa``: that supply pressure and both valves at 0.8 x
    their nominal size (the worn and low-supply classes' bounds; the ECU assumes 9.5 bar
    and the nominal valves)."""
    weak = {} if weak_supply_pa is None else {
        "actuator.supply_pressure_pa": weak_supply_pa,
        "actuator.supply_valve_cda_m2": 0.8 * 5.6e-6,
        "actuator.exhaust_valve_cda_m2": 0.8 * 5.6e-6}
    basis = [{"kind": "saturating_exp", "gain_n": 1000.0, "rate_per_m": 500.0},
             {"kind": "linear", "gain_n_per_m": -4000.0},
             {"kind": "constant", "gain_n": 1000.0}]
    table = [[y, 4000.0 * (1.0 - np.exp(-0.5 * y)) - 20.0 * y + preload_n]
             for y in (0.0, 0.2, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 25.0)]
    scenario = Scenario(
        name="preloaded", duration_s=0.5, seed=1, faults=faults,
        reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 4.5)),
        plant={"effects": {"load": {"table": table}}, **weak},
        ecu={"load": {"basis": basis, "theta": [4.0, 5.0, preload_n / 1000.0]},
             "observer": {"theta0": [3.0, 6.0, preload_n / 1000.0]}})
    plant, ecu = scenario_parameters(scenario)
    return run_cosimulation(scenario, plant, ecu)


@pytest.mark.parametrize(("preload_n", "weak_supply_pa"),
                         [(1000.0, None), (3000.0, None), (5000.0, None), (3000.0, 8.5e5),
                          (5000.0, 8.5e5), (2000.0, 7.0e5)])
def test_a_healthy_preloaded_clutch_filling_off_its_stop_is_not_no_response(
        preload_n: float, weak_supply_pa: float | None) -> None:
    """On the 0 mm stop with its chamber vented, a preloaded piston lifts only once the
    air let in outweighs the preload (11-67 ms after the request for 0-5 kN). With the
    preload on top of the force limit there, nothing is flagged and the step arrives;
    without it a 2.5 or 3 kN preload tripped NO_RESPONSE 41 ms in, and every later arming
    was refused with the reading on the stop (found by a review). The observer starts on
    the stop vented too: started with the air that balances the preload, its ŷ rose at
    once, and with weak valves on 8.5 or 7 bar (the model's flow ~1.4-1.7 x the real)
    3-5 kN at 8.5 bar were ESTIMATE_DIVERGED and 2 kN at 7 bar NO_RESPONSE. Still
    latched, open: 3-5 kN on 7 bar (the model's air reaches preload + 1.2 kN before the
    real lifts the piston)."""
    result = preloaded_clutch(preload_n, (), weak_supply_pa)
    assert not result.ecu_node.latched, flags_first_seen(result)
    assert abs(result.trace["y_m"][-1] - 4.5e-3) < 0.2e-3


def test_a_sensor_frozen_on_the_stop_of_a_preloaded_clutch_is_still_no_response() -> None:
    """The same 3 kN clutch with its position frames frozen at 0 mm from the request on:
    NO_RESPONSE within 100 ms (71 ms; 41 ms with no preload), the piston stopped below
    2 mm (1.53 mm; 1.93 mm with no preload). With the observer starting on the stop
    vented (0-5 kN: 41-91 ms, 1.24-1.93 mm); when it started with the air that balances
    the preload: 41-91 ms and 0.84-1.93 mm, and at 5 kN only ESTIMATE_DIVERGED, 111 ms."""
    result = preloaded_clutch(3000.0, (FaultSpec(t_s=0.1, kind="freeze",
                                                 message="ClutchPosition",
                                                 signal="PistonPosition"),))
    first = flags_first_seen(result)
    assert 0.1 < first.get("NO_RESPONSE", 1.0) < 0.2, first
    assert result.trace["y_m"].max() < 2.0e-3


def test_superseded_frames_are_the_stale_ones_with_a_newer_one_of_their_identifier() -> None:
    from ecu.runner import superseded

    waiting = [(0.0, 7), (0.001, 9), (0.002, 7), (0.0085, 7), (0.0098, 9), (0.0099, 7)]
    # at 10 ms, period 1 ms, 7 and 9 both samples: 7 at 0 and 2 ms superseded by 7 at 9.9 ms,
    # not 7 at 8.5 ms (1.5 periods late: a busy machine, not a backlog); 9 at 1 ms by 9 at 9.8
    assert superseded(waiting, 0.010, 0.001, frozenset({7, 9})) == [
        True, True, True, False, False, False]
    assert superseded(waiting, 0.010, 0.001, frozenset({7})) == [
        True, False, True, False, False, False]  # 9 is not a sample: a request, a claim
    assert superseded(waiting, 0.010, 0.001, frozenset()) == [False] * 6  # a recorder
    assert superseded([(0.0, 1), (0.0, 2)], 0.010, 0.001, frozenset({1, 2})) == [False, False]
    # the priority is not part of the sample: a newer one sent at another priority replaces it
    position = 0x0CFF1021 & 0x03FFFFFF
    assert superseded([(0.0, (3 << 26) | position), (0.0099, (6 << 26) | position)], 0.010,
                      0.001, frozenset({position})) == [True, False]


def test_a_stuck_supply_is_detected_in_virtual_time_only_when_stuck() -> None:
    scenario = load_scenario(FAULT_DIR / "stuck-supply.yaml")
    plant, ecu = scenario_parameters(scenario)
    stuck = run_cosimulation(scenario, plant, ecu)
    assert stuck.ecu_node.counters.not_following >= 1
    healthy = run_cosimulation(dataclasses.replace(scenario, faults=()), plant, ecu)
    assert healthy.ecu_node.counters.not_following == 0


# --------------------------------------------------------------------- judges
def scenario_with(**kw: object) -> Scenario:
    base = {"name": "synthetic", "duration_s": 1.0,
            "reference": (ReferencePoint(0.0, 0.0), ReferencePoint(0.2, 4.0),
                          ReferencePoint(0.6, 5.0))}
    return Scenario(**{**base, **kw})  # type: ignore[arg-type]


def trace_of(t: np.ndarray, y_mm: np.ndarray) -> dict[str, np.ndarray]:
    return {"t_s": t, "y_m": y_mm * 1e-3}


def test_judge_steps_on_a_synthetic_trace() -> None:
    t = np.arange(0, 1.0, 1e-3)
    y = np.where(t < 0.25, 0.0, 4.0)            # 0 -> 4 mm: enters the band at 0.25 s
    y = np.where(t >= 0.6, np.where(t < 0.75, 4.5, 5.1), y)  # 4 -> 5: in the band from 0.75
    y[(t > 0.9) & (t < 0.905)] = 5.5            # but leaves it again at 0.9: not settled
    steps = judge_steps(scenario_with(), t, y * 1e-3)
    assert steps[1].settle_s == pytest.approx(0.05) and steps[1].passed  # relaxed, 300 ms
    assert steps[2].in_area and steps[2].settle_s == pytest.approx(0.305)
    assert not steps[2].passed


def test_a_step_overlapped_by_a_fault_or_disabled_is_not_judged() -> None:
    s = scenario_with(faults=(FaultSpec(t_s=0.3, duration_s=0.01, kind="drop",
                                        message="ClutchPosition"),),
                      reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.2, 4.0),
                                 ReferencePoint(0.6, 5.0, enable=False)))
    t = np.arange(0, 1.0, 1e-3)
    steps = judge_steps(s, t, np.zeros_like(t))
    assert [x.judged for x in steps] == [True, False, False]


def test_a_step_held_shorter_than_its_limit_is_not_judged_and_says_why() -> None:
    """A request every 10 ms, or one 50 ms before the end of the run, cannot show that it
    settles within 100 ms, and its 20 ms "steady state" would be its transient (such steps
    once failed as never settled, or read "settled, ss error 3x the band: FAIL"). A step
    held exactly its limit (Fig. 3's 300 ms 12 -> 6 mm) and a rest that moves nothing are
    still judged."""
    s = scenario_with(duration_s=0.95, reference=(
        ReferencePoint(0.0, 0.0), ReferencePoint(0.05, 0.0), ReferencePoint(0.1, 4.0),
        ReferencePoint(0.4, 4.3), ReferencePoint(0.41, 4.6), ReferencePoint(0.5, 5.0),
        ReferencePoint(0.9, 4.0)))
    t = np.arange(0, 0.95, 1e-3)
    y = np.interp(t, [0.0, 0.1, 0.15, 0.4, 0.45, 0.5, 0.52, 0.9, 0.95],
                  [0.0, 0.0, 4.0, 4.0, 4.6, 4.6, 5.0, 5.0, 4.5])
    steps = judge_steps(s, t, y * 1e-3)
    assert [x.judged for x in steps] == [True, True, True, False, False, True, False]
    assert steps[3].not_judged == "held 10 ms, less than its 100 ms settle limit"
    assert steps[6].not_judged == "held 50 ms, less than its 100 ms settle limit"
    assert steps[2].limit_s == 0.3 and steps[2].judged and steps[2].passed  # held 300 ms
    assert steps[5].passed and steps[1].not_judged is None


def test_an_absent_fault_is_expected_on_every_status_of_its_window() -> None:
    """``no_fault: NAME`` holds when no status frame of the window carries the flag (in the
    event form too: an absence is never shown by one frame), and fails on the first that
    does; with no status frame it fails (nothing seen, nothing shown). Once a scenario
    injects a fault, this is how it says which flags must not come."""
    record = BusRecord(valves=[], status=[(0.105, 2, 0), (0.115, 4, 4), (0.125, 2, 0)])
    expect = tuple(Expectation(**e) for e in (  # type: ignore[arg-type]
        {"from_s": 0.1, "to_s": 0.11, "no_fault": "REQUEST_TIMEOUT"},
        {"from_s": 0.1, "to_s": 0.13, "no_fault": "REQUEST_TIMEOUT"},
        {"t_s": 0.1, "within_s": 0.03, "no_fault": "REQUEST_TIMEOUT"},
        {"t_s": 0.1, "within_s": 0.03, "no_fault": "NOT_FOLLOWING"},
        {"from_s": 0.5, "to_s": 0.6, "no_fault": "NOT_FOLLOWING"}))
    results = judge_expectations(scenario_with(expect=expect), record, trace_of(
        np.array([0.0]), np.array([0.0])))
    assert [r["passed"] for r in results] == [True, False, False, True, False]
    assert results[1]["seen"] == [{"t_s": 0.115, "mode": "Fault", "faults": ["REQUEST_TIMEOUT"]}]


def test_judge_expectations_event_and_window_forms() -> None:
    record = BusRecord(valves=[(0.100, True, False), (0.101, False, False), (0.102, False, False)],
                       status=[(0.105, 4, 1), (0.115, 2, 0)])
    t = np.arange(0, 0.2, 1e-3)
    trace = trace_of(t, np.full_like(t, 4.0))
    s = scenario_with(expect=(
        Expectation(t_s=0.1, within_s=0.005, valves="closed"),        # 0.101: yes
        Expectation(from_s=0.1, to_s=0.102, valves="closed"),         # 0.100 open: no
        Expectation(t_s=0.1, within_s=0.01, fault="POSITION_TIMEOUT"),  # yes
        Expectation(from_s=0.1, to_s=0.12, mode="Fault"),             # 0.115 W1: no
        Expectation(from_s=0.0, to_s=0.2, position_mm=(3.9, 4.1)),    # yes
        Expectation(t_s=0.5, within_s=0.01, valves="closed"),         # nothing seen: no
    ))
    results = judge_expectations(s, record, trace)
    assert [r["passed"] for r in results] == [True, False, True, False, True, False]
    assert results[5]["seen"] == ["no ValveCommand in the window"]


def test_an_expectation_that_observes_nothing_says_so() -> None:
    """Status frames dropped over a window: a mode or no_fault expectation fails (nothing
    shows it), and says there was no ClutchECUStatus in the window instead of seen: []
    (a test engineer's check); "valves closed throughout" passes, nothing having opened
    one."""
    record = BusRecord(valves=[], status=[(0.105, 4, 1)])
    t = np.arange(0, 0.2, 1e-3)
    s = scenario_with(expect=(
        Expectation(from_s=0.15, to_s=0.19, mode="Fault"),
        Expectation(from_s=0.15, to_s=0.19, no_fault="POSITION_TIMEOUT"),
        Expectation(from_s=0.15, to_s=0.19, valves="closed"),
    ))
    results = judge_expectations(s, record, trace_of(t, np.full_like(t, 4.0)))
    assert [r["passed"] for r in results] == [False, False, True]
    assert results[0]["seen"] == results[1]["seen"] == ["no ClutchECUStatus in the window"]
    assert results[2]["seen"] == ["no ValveCommand in the window"]


@pytest.mark.parametrize("edit,key", [
    ({"kind": "drop"}, "faults[0].message"),
    ({"kind": "drop", "message": "NoSuchFrame"}, "faults[0].message"),
    ({"kind": "set", "message": "ClutchPosition", "signal": "Nope", "value": 1}, "faults[0].signal"),
    ({"kind": "stall", "node": "ecu"}, "faults[0].duration_s"),
    ({"kind": "stuck_valve", "valve": "supply"}, "faults[0].state"),
    ({"kind": "explode"}, "faults[0].kind"),
])
def test_a_bad_fault_names_its_key(tmp_path: Path, edit: dict[str, object], key: str) -> None:
    import yaml

    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"name": "x", "duration_s": 1.0,
                                    "reference": [{"t_s": 0.0, "position_mm": 0.0}],
                                    "faults": [{"t_s": 0.1, **edit}]}))
    with pytest.raises(ParameterError) as exc:
        load_scenario(path)
    assert exc.value.key == key and str(path) in str(exc.value)


def test_a_bad_expectation_names_its_key(tmp_path: Path) -> None:
    import yaml

    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"name": "x", "duration_s": 1.0,
                                    "reference": [{"t_s": 0.0, "position_mm": 0.0}],
                                    "expect": [{"t_s": 0.1, "within_s": 0.01,
                                                "fault": "NO_SUCH_FLAG"}]}))
    with pytest.raises(ParameterError) as exc:
        load_scenario(path)
    assert exc.value.key == "expect[0].fault" and "POSITION_TIMEOUT" in str(exc.value)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_fig3_steps_hold_through_the_stalls_of_a_noisy_machine(seed: int) -> None:
    """A VM's scheduling, deterministically: the ECU and the actuator emulator each stall
    30 times for 1-8 ms and once for 17 ms (a p99.9 like the one measured on the CI
    machine's sleep loop) at seeded random times; every Fig. 3 step still meets the
    requirement (judged as if no fault were injected)."""
    rng = np.random.default_rng(seed)
    base = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "fig3-perturbed.yaml")
    stalls = []
    for node in ("ecu", "actuator"):
        starts = np.sort(rng.uniform(0.05, base.duration_s - 0.05, 31))
        lengths = [*rng.uniform(0.001, 0.008, 30), 0.017]
        rng.shuffle(lengths)
        stalls += [FaultSpec(t_s=round(float(t), 4), duration_s=round(float(d), 4), kind="stall",
                             node=node) for t, d in zip(starts, lengths, strict=True)]
    scenario = dataclasses.replace(base, faults=tuple(stalls), seed=seed)
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    steps = judge_steps(dataclasses.replace(scenario, faults=()), result.trace["t_s"],
                        result.trace["y_m"])
    assert all(s.passed for s in steps), [s for s in steps if not s.passed]
    assert result.ecu_node.counters.latched_faults == 0


def test_a_set_value_beyond_the_signals_bits_is_refused_at_load(tmp_path: Path) -> None:
    import yaml

    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({
        "name": "x", "duration_s": 1.0, "reference": [{"t_s": 0.0, "position_mm": 0.0}],
        "faults": [{"t_s": 0.1, "kind": "set", "message": "PositionRequest",
                    "signal": "TargetPosition", "value": 70.0}]}))  # 16 bits of 1 µm: 65.535
    with pytest.raises(ParameterError) as exc:
        load_scenario(path)
    assert exc.value.key == "faults[0].value" and "16 bits" in str(exc.value)


def test_freeze_from_the_first_frame_holds_the_first_value(contract: BusContract) -> None:
    inj = injector(contract, t_s=0.0, kind="freeze", message="ClutchPosition",
                   signal="PistonPosition")
    assert positions_through(inj, contract, 4) == [0.0, 0.0, 0.0, 0.0]


def test_an_empty_window_of_no_opening_valve_passes_and_says_so() -> None:
    """A stalled ECU sends no ValveCommand: "no ValveCommand opens a valve" holds."""
    s = scenario_with(expect=(Expectation(from_s=0.1, to_s=0.2, valves="closed"),
                              Expectation(from_s=0.1, to_s=0.2, mode="Fault")))
    t = np.arange(0, 0.3, 1e-3)
    results = judge_expectations(s, BusRecord(), trace_of(t, np.zeros_like(t)))
    assert results[0]["passed"] and "no ValveCommand" in str(results[0]["seen"])
    assert not results[1]["passed"]  # a mode needs a status frame that shows it


def test_with_manual_arming_steps_before_the_first_edge_are_not_judged() -> None:
    s = scenario_with(arm="manual", reference=(
        ReferencePoint(0.0, 0.0), ReferencePoint(0.2, 4.0),            # no edge: not judged
        ReferencePoint(0.5, 4.0, enable=False), ReferencePoint(0.6, 5.0)))  # the edge
    t = np.arange(0, 1.0, 1e-3)
    steps = judge_steps(s, t, np.zeros_like(t))
    assert [x.judged for x in steps] == [False, False, False, True]


def test_manual_arming_without_an_edge_moves_nothing() -> None:
    """arm: manual, Enable = 1 from the first request on: the ECU never arms, no valve
    opens, the piston stays; nothing is judged but the expectations."""
    s = scenario_with(arm="manual", seed=4,
                      reference=(ReferencePoint(0.0, 4.0), ReferencePoint(0.3, 5.0)),
                      expect=(Expectation(from_s=0.0, to_s=1.0, valves="closed"),
                              Expectation(from_s=0.0, to_s=1.0, position_mm=(-0.01, 0.01))))
    plant, ecu = scenario_parameters(s)
    result = run_cosimulation(s, plant, ecu)
    report = build_report(s, result.trace, result.wall_s, result.driver.record)
    assert report["passed"] and all(e["passed"] for e in report["expectations"])
    assert not any(st["judged"] for st in report["steps"])
    assert result.driver.record.status[-1][1] == 5  # Disarmed


def test_rearm_recovers_after_a_latched_fault_auto_does_not() -> None:
    base = load_scenario(FAULT_DIR / "corrupt-request.yaml")
    plant, ecu = scenario_parameters(base)
    for arm, reopened in (("rearm", True), ("auto", False)):
        s = dataclasses.replace(base, arm=arm)
        result = run_cosimulation(s, plant, ecu)
        opened_after = any(sup or exh for t, sup, exh in result.driver.record.valves if t > 0.6)
        assert opened_after == reopened, arm


def test_an_exhaust_stuck_open_while_the_ecu_still_holds_the_piston_is_reported_as_an_air_leak(
        ) -> None:
    """Exhaust stuck open at holds of 4.5 and 5.5 mm (16 trucks of two fleet seeds). While
    the ECU's supply pulses keep the piston within 1 mm of the target, NOT_FOLLOWING cannot
    see it (the piston does not run away; it came 0.37-0.7 s later, or never, in 12 of these
    runs). AIR_LEAK reports the air the hold needs within 200 ms, as a warning: the ECU
    stays in control (Mode not Fault, nothing latched) while it reports it, and its DM1
    carries SPN 520199 FMI 31. Every run is reported within 200 ms, one way or the other.
    (A slower fall at 3-4.5 mm, where the ECU's pulses slow the piston below the speed
    limit, is reported only as ESTIMATE_DIVERGED ~0.3 s later: not these runs.)"""
    from ecu.controller import Mode
    from ecu.diagnostics import DTC_OF_FAULT

    held = 0
    for seed, index, target in [(1, i, t) for i in range(8) for t in (4.5, 5.5)] + [
            (5, i, 5.5) for i in range(8)]:
        result, not_following = with_stuck_valve(fleet_truck(seed, index), "exhaust", target,
                                                 t_s=0.5, duration_s=0.3, run_s=0.8)
        status = result.driver.record.status
        leak = [t for t, _, f in status if f & Fault.AIR_LEAK]
        case = (f"seed {seed} truck {index} at {target} mm: AIR_LEAK {leak[:1]}, "
                f"NOT_FOLLOWING {not_following[:1]}")
        assert min(leak[:1] + not_following[:1], default=9.0) < 0.7, case
        t, y = result.trace["t_s"], result.trace["y_m"]
        window = (t >= 0.5) & (t < 0.7)
        if np.abs(y[window] - target * 1e-3).max() < 1e-3:  # the ECU held it
            held += 1
            assert leak and leak[0] < 0.7, case
            warned = [(m, f) for t_s, m, f in status if f & Fault.AIR_LEAK
                      and not f & Fault.NOT_FOLLOWING]
            # carried by the status frames while it lasts (not one frame), as a warning
            assert len(warned) >= 3 and all(m != Mode.FAULT and not f & ~int(Fault.AIR_LEAK)
                                            for m, f in warned), case
            assert result.ecu_node.dm1.occurrences.get(DTC_OF_FAULT[Fault.AIR_LEAK]), case
    assert held >= 8, held  # else the test says little of a held piston

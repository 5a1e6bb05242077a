"""Closed loop in virtual time over the simulated bus: the paper's requirement, and the bus."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ecu.contract import BusContract, frame_time_s
from ecu.valves import ValveDelayLine
from sim_bus.cosim import NS, CoSimulation, SimulatedBus, run_cosimulation
from sim_bus.report import build_report
from sim_bus.scenario import load_scenario, scenario_parameters

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def run(name: str, **changes: object) -> tuple[dict, dict]:  # type: ignore[type-arg]
    scenario = load_scenario(SCENARIOS / name)
    if changes:
        scenario = replace(scenario, **changes)  # type: ignore[arg-type]
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    return build_report(scenario, result.trace, result.wall_s, result.driver.record), result.trace


@pytest.mark.parametrize("name", ["fig3-nominal.yaml", "fig3-perturbed.yaml",
                                  "fig3-pressure-sensor.yaml"])
def test_fig3_sequence_meets_the_requirement(name: str) -> None:
    report, _ = run(name)
    table = [(s["target_mm"], s["settle_s"], s["ss_error_mm"], s["passed"]) for s in report["steps"]]
    assert report["passed"], table
    strict = [s for s in report["steps"] if s["in_area"]]
    assert len(strict) >= 2 and all(s["settle_s"] <= 0.1 and s["ss_error_mm"] < 0.2 for s in strict)


def test_from_the_perturbed_start_the_force_estimate_converges_in_the_area() -> None:
    report, trace = run("fig3-perturbed.yaml")
    t = trace["t_s"]
    lo, hi = 3e-3, 6e-3
    # the estimated load + damping + friction force, at rest in the area at the end of holds
    holds = [0.88, 1.18]
    errors = [abs(trace["load_force_hat_n"][t.searchsorted(h)] - trace["load_force_n"][t.searchsorted(h)])
              for h in holds]
    assert all(lo <= trace["y_m"][t.searchsorted(h)] <= hi + 0.5e-3 for h in holds)
    assert max(errors) < 120.0, errors  # the wrong θ0 = [5, 9] is ~800 N off in this area
    assert report["observer"]["pA_rms_error_kPa"] < 10.0


def test_same_seed_same_report_other_seed_other_noise() -> None:
    a, ta = run("fig3-perturbed.yaml")
    b, tb = run("fig3-perturbed.yaml")
    c, tc = run("fig3-perturbed.yaml", seed=99)
    for r in (a, b, c):
        r.pop("timing")
    assert a == b
    assert np.array_equal(ta["y_m"], tb["y_m"])
    assert not np.array_equal(ta["y_m"], tc["y_m"])


def test_a_worn_clutch_still_meets_the_requirement() -> None:
    """The plant's load θ = [5, 5] against the file's [4, 5] (the saturating term 25 %
    stronger), from the perturbed start θ̂0 = [5, 9]: θ̂1 starts right, θ̂2 far off."""
    report, _ = run("fig3-perturbed.yaml", plant={"load": {"theta": [5.0, 5.0]}})
    assert report["passed"], [(s["target_mm"], s["settle_s"], s["ss_error_mm"]) for s in report["steps"]]


@pytest.mark.parametrize("seed", (1, 2))
def test_a_request_to_the_end_of_the_stroke_is_held_without_a_fault(seed: int) -> None:
    """TargetPosition 25 mm is the stroke's end: the piston rests against the stop with
    ~600 kPa of air behind it, and the stop takes the force. The observer's estimate must
    rest there too (without the end stop in its model v̂ rose to ~F/l_v ≈ 0.1 m/s, ŷ ran
    ~10 mm past the stroke, and the ECU latched ESTIMATE_DIVERGED with the clutch held
    open, while the run said PASSED). And the release that follows must bring it back."""
    from sim_bus.scenario import ReferencePoint

    report, trace = run("fig3-nominal.yaml", seed=seed, duration_s=1.6, reference=(
        ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 25.0), ReferencePoint(0.8, 0.0)))
    assert report["ecu_faults"]["seen"] == {}, report["ecu_faults"]
    at_stop = (trace["t_s"] > 0.5) & (trace["t_s"] < 0.8)
    assert np.all(trace["y_m"][at_stop] == 25e-3)
    assert np.all(np.abs(trace["y_hat_m"][at_stop] - 25e-3) < 0.1e-3)
    assert report["steps"][1]["passed"]
    assert report["steps"][2]["settle_s"] is not None  # released: back to 0 mm and held
    # no air stored behind the stop: while chamber B, compressed by the stroke, relaxes,
    # HOLD lets out what A_A·p_A - A_B·p_B no longer needs (without it ~200 kPa too much
    # stayed, and the release waited ~180 ms for the exhaust before the piston moved)
    left = trace["t_s"][(trace["t_s"] > 0.8) & (trace["y_m"] < 24.5e-3)][0]
    assert left - 0.8 < 0.08, f"the piston left the stop {left - 0.8:.3f} s after the release"


def test_a_fault_the_ecu_latches_fails_a_run_that_injects_none() -> None:
    """The run's verdict also reads the ECU's status frames: a latching fault seen after the
    arming in a fault-free scenario fails it (steps may all pass when the fault comes after
    the last was judged); a watchdog trip alone (a late sample on a loaded machine), or a
    flag from before the arming, is reported but does not; where faults are injected the
    expectations judge."""
    from ecu.safety import Fault
    from sim_bus.driver import BusRecord
    from sim_bus.scenario import FaultSpec

    scenario = load_scenario(SCENARIOS / "fig3-nominal.yaml")
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    clean = result.driver.record
    assert build_report(scenario, result.trace, 1.0, clean)["passed"]

    def with_flags(flags: int) -> BusRecord:
        status = [*clean.status, (scenario.duration_s - 0.01, 4, flags)]
        return BusRecord(valves=clean.valves, status=status, requests_sent=clean.requests_sent)

    diverged = build_report(scenario, result.trace, 1.0, with_flags(Fault.ESTIMATE_DIVERGED))
    assert not diverged["passed"] and diverged["failed_steps"] == 0
    assert diverged["ecu_faults"]["unexpected"] == ["ESTIMATE_DIVERGED"]
    late = build_report(scenario, result.trace, 1.0, with_flags(Fault.POSITION_TIMEOUT))
    assert late["passed"] and "POSITION_TIMEOUT" in late["ecu_faults"]["seen"]
    # before this run armed the ECU: a latch an earlier run left in an ECU process, or the
    # wait for the first request, is reported, not failed
    left_over = BusRecord(valves=clean.valves, status=[(0.0, 5, int(Fault.REQUEST_TIMEOUT)),
                                                       *clean.status],
                          requests_sent=clean.requests_sent)
    carried = build_report(scenario, result.trace, 1.0, left_over)
    assert carried["passed"] and carried["ecu_faults"]["unexpected"] == []
    assert carried["ecu_faults"]["seen"] == {"REQUEST_TIMEOUT": 0.0}
    # but a latching fault raised during the run before the arming is this run's
    raised = BusRecord(valves=clean.valves, status=[clean.status[0], (0.005, 5, int(
        Fault.ESTIMATE_DIVERGED)), *clean.status[1:]], requests_sent=clean.requests_sent)
    assert build_report(scenario, result.trace, 1.0, raised)["ecu_faults"]["unexpected"] == [
        "ESTIMATE_DIVERGED"]
    faulted = replace(scenario, faults=(FaultSpec(t_s=1.0, kind="stall", node="ecu",
                                                  duration_s=0.01),))
    assert build_report(faulted, result.trace, 1.0, with_flags(Fault.NOT_FOLLOWING)
                        )["ecu_faults"]["unexpected"] == []


def test_a_run_whose_ecu_never_armed_says_so() -> None:
    """arm: auto with the first request (its Enable = 0) corrupted: the ECU sees no
    Enable 0 -> 1 edge and stays Disarmed, and every step fails "never" with nothing
    saying why (a test engineer's check). The report says the ECU never armed; a run that
    armed does not."""
    from sim_bus.report import format_table
    from sim_bus.scenario import FaultSpec

    scenario = load_scenario(SCENARIOS / "fig3-nominal.yaml")
    plant, ecu = scenario_parameters(scenario)
    lost = replace(scenario, faults=(FaultSpec(t_s=0.0, duration_s=0.005, kind="corrupt",
                                               message="PositionRequest"),))
    result = run_cosimulation(lost, plant, ecu)
    report = build_report(lost, result.trace, 1.0, result.driver.record)
    assert report["ecu_faults"]["armed"] is False
    assert "the ECU was never armed" in format_table(report)
    result = run_cosimulation(scenario, plant, ecu)
    report = build_report(scenario, result.trace, 1.0, result.driver.record)
    assert report["ecu_faults"]["armed"] is True
    assert "never armed" not in format_table(report)


def test_a_plant_that_leaves_its_domain_ends_the_run_with_the_state_named(
        caplog: pytest.LogCaptureFixture) -> None:
    """A diverged plant model is the end of the run (``sim_bus run`` exits 3 with one line),
    not a frame the actuator's J1939 layer loses and logs every sample from then on."""
    from sim_bus import plant_kernels as pk
    from sim_bus.plant import PlantDivergedError

    scenario = load_scenario(SCENARIOS / "fig3-nominal.yaml")
    sim = CoSimulation(scenario, *scenario_parameters(scenario))
    sim.run_until(0.2)
    sim.plant.x[pk.P_A] = -1.0e5  # what a load table pulling the piston out did at rest
    with pytest.raises(PlantDivergedError, match="p_A"):
        sim.run_until(0.3)
    assert sim.plant_j1939.counters.internal_errors == 0
    assert "J1939 layer" not in caplog.text


def test_simulated_bus_arbitrates_by_id_and_occupies_bit_time() -> None:
    bus = SimulatedBus(500_000)
    bus.queue("a", 0x1CFF1521, bytes(8))
    bus.queue("b", 0x08FF1021, bytes(4))
    bus.queue("c", 0x0CFF1203, bytes(4))
    order, t = [], 0
    bus.start_next(0)
    while bus.in_flight is not None:
        t, sender, _, _ = bus.finish()
        order.append((sender, t))
        bus.start_next(t)
    assert [s for s, _ in order] == ["b", "c", "a"]  # lowest identifier first
    expected = np.cumsum([frame_time_s(4, 500_000), frame_time_s(4, 500_000),
                          frame_time_s(8, 500_000)]) * NS
    assert [t for _, t in order] == [round(x) for x in expected]


def test_valve_frames_reach_the_plant_after_the_bus_latency_the_observer_assumes(
        contract: BusContract) -> None:
    """At 500 kbit/s: position (240 µs) + valves (200 µs) = 0.44 ms: the plant applies each
    answer at the next 0.1 ms tick, 0.5 ms after its sample, the observer's transport_delay_s."""
    scenario = load_scenario(SCENARIOS / "fig3-nominal.yaml")
    plant_params, ecu = scenario_parameters(scenario)
    applied: list[float] = []
    sim = CoSimulation(replace(scenario, duration_s=0.2), plant_params, ecu, contract)
    plant_valves = sim.plant.valves  # the plant's valves, not the observer's copy
    original = ValveDelayLine.command

    # recorded where the plant's valves take each command: ValveDelayLine is Python in
    # both builds (a method of a mypyc-compiled class could not be replaced, ecu.native)
    def recording(self: ValveDelayLine, tick: int, *args: Any) -> None:
        if self is plant_valves:
            applied.append(tick * sim.plant.dt)
        original(self, tick, *args)

    ValveDelayLine.command = recording  # type: ignore[method-assign]
    try:
        sim.run_until(0.2)
    finally:
        ValveDelayLine.command = original  # type: ignore[method-assign]
    result = sim.result()
    after_sample = Counter(round((t % 1e-3) * 1e4) for t in applied if t > 0.005)
    nominal = round(ecu.observer.transport_delay_s * 1e4)
    # 8 answers in 10 reach the plant exactly when the observer assumes; the two that share
    # their millisecond with the 10 ms frames (request and truth, status and estimates) wait
    # for the wire, up to 0.3 ms more (the observer's fixed transport delay does not know)
    assert after_sample[nominal] >= 0.75 * sum(after_sample.values()), after_sample
    assert max(after_sample) <= nominal + 3, after_sample
    # every position sample was answered, every answer decoded by the plant
    # (the sample at t = 0 is not sent: the actuator's J1939 address claim goes first)
    assert result.ecu_node.counters.positions == 199
    assert result.plant_node.valve_frames == 199
    assert result.ecu_node.counters.bad_frames == {}
    assert result.ecu_node.counters.lost_frames == {}
    assert result.ecu_node.counters.requests == 20
    assert result.ecu_node.counters.unknown_frames == 0
    assert result.ecu_node.counters.ignored_frames == 19  # PlantTruth (test tools only), from 10 ms


def test_the_actuator_queues_a_command_at_its_tick_and_runs_on_to_a_late_one(
        contract: BusContract) -> None:
    """A ValveCommand between two samples is queued at the tick it reached the actuator, to
    act a valve delay later, without integrating the plant up to it; one handled late (the
    emulator was stalled) finds the plant run on to the handling time, and the sample of a
    deadline it missed, sent then, reads the plant as it is then."""
    from sim_bus.plant import ClutchPlant
    from sim_bus.plant_node import PlantNode

    scenario = load_scenario(SCENARIOS / "fig3-nominal.yaml")
    plant_params, _ = scenario_parameters(scenario)
    node = PlantNode(ClutchPlant(plant_params, noise=False), contract)
    valves, position = contract["ValveCommand"], contract["ClutchPosition"]
    for k in range(11):
        node.on_tick(k * 1e-3)
    plant = node.plant
    assert plant.tick == 100
    delay = plant.valves.supply_delay_ticks
    frame = valves.encode({"SupplyValve": 1, "ExhaustValve": 0}, 1)
    node.on_frame(valves.frame_id, frame, 0.01044)
    assert plant.tick == 100  # not integrated up to the frame
    assert plant.valves.supply_queue == [(105 + delay, True)]
    # a stall: the next command, received at 11.4 ms, is handled at 15.0 ms, then the
    # missed 14 ms deadline
    frame = valves.encode({"SupplyValve": 0, "ExhaustValve": 0}, 2)
    node.on_frame(valves.frame_id, frame, 0.0114, 0.0150)
    assert plant.tick == 150
    assert plant.valves.supply_queue[-1] == (150 + delay, False)
    y_then = plant.y_measured
    (frame_id, data), = node.on_tick(0.014)
    assert frame_id == position.frame_id
    assert position.decode(data)["PistonPosition"] == pytest.approx(y_then * 1e3, abs=0.01)
    assert plant.tick == 150


def test_compiled_and_plain_python_kernels_agree(tmp_path: Path) -> None:
    """The numba-compiled kernels and the same functions run as Python give the same run."""
    import json
    import os
    import subprocess
    import sys

    from ecu.jit import JIT_ENABLED

    if not JIT_ENABLED:
        pytest.skip("numba is not available: only the plain Python kernels run here")
    scenario_file = SCENARIOS / "fig3-perturbed.yaml"
    reports = []
    for no_jit in ("0", "1"):
        out = tmp_path / f"r{no_jit}.json"
        env = {**os.environ, "CLUTCH_NO_JIT": no_jit}
        subprocess.run([sys.executable, "-m", "sim_bus", "run", str(scenario_file),
                        "--report", str(out)], env=env, check=True, capture_output=True,
                       timeout=300)
        report = json.loads(out.read_text())
        report.pop("timing")
        reports.append(report)
    for a, b in zip(reports[0]["steps"], reports[1]["steps"], strict=True):
        assert a["settle_s"] == b["settle_s"]
        assert a["ss_error_mm"] == pytest.approx(b["ss_error_mm"], abs=1e-3)
    assert reports[0]["observer"]["pA_rms_error_kPa"] == pytest.approx(
        reports[1]["observer"]["pA_rms_error_kPa"], abs=1e-2)


@pytest.mark.parametrize("truck", ["fig3-perturbed", "worn stick-slip"])
def test_each_trace_row_is_what_the_plant_and_the_observer_say(truck: str) -> None:
    """The co-simulation writes its 1 ms trace rows in one compiled call; each column must
    be what the plant's and the observer's own properties give at that instant, exactly
    (the derived ones too: p̂_A, p̂_B, the true load + friction, a stick-slip seal at rest
    holding the net pressure force, and the estimated φᵀθ̂ + D̂·v̂ + F·ẑ at the true
    position). Checked right after the actuator's tick at 60 instants of a run."""
    from test_faults import fleet_truck

    from ecu.controller import Mode
    from sim_bus.scenario import ReferencePoint

    scenario = load_scenario(truck) if truck == "fig3-perturbed" else replace(
        fleet_truck(9, 3), duration_s=0.6, expect=(), faults=(),
        reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.05, 4.5),
                   ReferencePoint(0.3, 12.0)))
    plant_params, ecu_params = scenario_parameters(scenario)
    sim = CoSimulation(scenario, plant_params, ecu_params)
    observer, plant, node = sim.core.observer, sim.plant, sim.ecu_node
    stuck = 0
    for k in np.linspace(10, scenario.duration_s * 1e3 - 10, 60).round().astype(int):
        sim.run_until(k * 1e-3 + 1e-9)  # the actuator's tick at k ms and the row it wrote
        row = {name: column[-1] for name, column in sim.trace.array().items()}
        theta = observer.state.theta
        t_s = int(k) * 1_000_000 / NS
        expected = {
            "t_s": t_s, "target_m": scenario.target_at(t_s) * 1e-3, "y_m": plant.y,
            "y_measured_m": plant.y_measured, "v_m_s": plant.v, "p_a_pa": plant.p_a,
            "p_b_pa": plant.p_b, "z": plant.z, "y_hat_m": observer.state.y_m,
            "v_hat_m_s": observer.state.v_m_s, "p_a_hat_pa": observer.p_a_pa,
            "p_b_hat_pa": observer.p_b_pa, "d_hat": observer.state.d_n_s_per_m,
            "theta1_hat": theta[0], "theta2_hat": theta[1] if len(theta) > 1 else np.nan,
            "supply": float(node.supply), "exhaust": float(node.exhaust),
            "mode": float(Mode(node.mode())),
            "load_force_n": plant.load_and_friction_force_n(),
            "load_force_hat_n": observer.load_and_friction_force_n(plant.y)}
        assert row.keys() == expected.keys()
        for name, value in expected.items():
            assert row[name] == value or (np.isnan(value) and np.isnan(row[name])), (k, name)
        stuck += plant.v == 0.0 and plant.y > 0.0
    if truck != "fig3-perturbed":
        assert stuck > 0  # the stick-slip seal's branch of the true load was among them


def test_the_trace_table_grows_as_a_run_goes_on_without_allocating_its_whole_duration(
        ) -> None:
    """An open-ended rig (a scenario of 1e5 s) must not allocate its trace for the whole
    duration up front (16 GB: an independent review found the MemoryError); the table
    grows by doubling, every row kept in order, also past its first allocation (8192
    rows)."""
    from sim_bus.rig import ClutchRig

    with ClutchRig.virtual(seed=2) as rig:
        assert rig.sim.trace.buffer.nbytes < 2 << 20
        rig.request(4.0)
        rig.arm()
        rig.run_for(9.0)
        trace, now_s = rig.trace, rig.now()
    assert abs(len(trace["t_s"]) - now_s * 1e3) <= 1 and len(trace["t_s"]) > 9000
    assert np.all(np.diff(trace["t_s"]) > 0)
    assert abs(trace["y_m"][-1] * 1e3 - 4.0) < 0.2 and not np.isnan(trace["y_m"]).any()


def test_the_report_says_why_the_force_error_in_the_area_is_missing() -> None:
    """In virtual time the true load + friction force is in the trace: a run that never
    holds the piston in the 3-6 mm area reports its force error as missing for that reason
    (with the error at the end), not as a force the bus does not carry."""
    from sim_bus.report import format_table
    from sim_bus.scenario import ReferencePoint

    scenario = replace(load_scenario("fig3-perturbed"), duration_s=0.8, expect=(),
                       reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 12.0),
                                  ReferencePoint(0.4, 15.0)))
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu)
    report = build_report(scenario, result.trace, result.wall_s, result.driver.record)
    assert report["observer"]["load_force_rms_error_in_area_N"] is None
    assert report["observer"]["load_force_error_N"] is not None
    text = format_table(report)
    assert "no sample there after the first step" in text and "not on the bus" not in text

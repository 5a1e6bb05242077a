"""Scenario files: the format, its errors, and the run command."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ecu.params import ParameterError
from sim_bus.scenario import ReferencePoint, load_scenario, scenario_parameters

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"

GOOD = """\
name: t
duration_s: 0.5
seed: 3
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 5.0}
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "s.yaml"
    path.write_text(text)
    return path


def test_defaults_fill_in(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, GOOD))
    assert s.requirement.settle_s == 0.1 and s.requirement.area_mm == (3.0, 6.0)
    assert s.feedback == "observer" and s.bitrate == 500_000 and s.observer_initial is None
    assert s.target_at(0.05) == 0.0 and s.target_at(0.1) == 5.0 and s.target_at(0.4) == 5.0


def test_each_request_holds_until_the_next_on_a_long_drive_cycle() -> None:
    """A 60 s drive cycle of 6000 requests (one per 10 ms): at every reference time, just
    before it and between two, the request in force is the last one at or before t, with
    its enable; before the first, the initial position, enabled."""
    rng = np.random.default_rng(4)
    times = np.round(np.cumsum(rng.integers(1, 4, 6000)) * 0.01, 9)
    points = tuple(ReferencePoint(float(t), float(rng.uniform(0, 15)), bool(rng.random() > 0.1))
                   for t in times)
    s = dataclasses.replace(load_scenario(SCENARIOS / "fig3-nominal.yaml"), reference=points,
                            duration_s=float(times[-1]) + 1.0, initial_position_mm=2.0)
    assert s.request_at(float(times[0]) - 1e-6) == (2.0, True)
    for k in rng.integers(0, len(points), 500):
        p = points[k]
        assert s.request_at(p.t_s) == (p.position_mm, p.enable)
        if k + 1 < len(points):
            assert s.request_at((p.t_s + points[k + 1].t_s) / 2) == (p.position_mm, p.enable)
            assert s.request_at(points[k + 1].t_s - 1e-6) == (p.position_mm, p.enable)


@pytest.mark.parametrize(("edit", "message"), [
    (GOOD + "colour: red\n", r"colour: unknown key"),
    (GOOD.replace("seed: 3", "seed: three"), r"seed: expected an integer"),
    (GOOD.replace("seed: 3", "seed: -1"), r"seed: -1 is out of range \[0, "),
    (GOOD.replace("duration_s: 0.5", "duration_s: -1"), r"duration_s: -1.0 s is out of range"),
    (GOOD.replace("name: t\n", ""), r"name: missing key"),
    (GOOD + "feedback: telepathy\n", r"feedback: 'telepathy' is not one of"),
    (GOOD.replace("t_s: 0.1", "t_s: 0.0"), r"reference\[1\].t_s: 0.0 s is not after"),
    (GOOD.replace("t_s: 0.1", "t_s: 0.7"), r"reference\[1\].t_s: 0.7 s is not before duration_s"),
    (GOOD.replace("position_mm: 5.0", "position_mm: five"), r"reference\[1\].position_mm: expected a number"),
    (GOOD + "requirement: {band_mm: 0.2, area_mm: [6, 3]}\n", r"requirement.area_mm: must be \[low, high\]"),
    (GOOD + "requirement: {area_mm: [0.003, 0.006]}\n",  # metres: nothing was strict
     r"requirement.area_mm: \[0.003, 0.006\] mm is narrower than band_mm \(0.2 mm\)"),
    (GOOD + "expect: [{from_s: 0.3, to_s: 0.8, valves: closed}]\n",
     r"expect\[0\].to_s: the window ends at 0.8 s, after duration_s \(0.5 s\)"),
    (GOOD + "expect: [{t_s: 0.45, within_s: 0.1, fault: POSITION_TIMEOUT}]\n",
     r"expect\[0\].within_s: the window ends at 0.55 s, after duration_s"),
    (GOOD + "observer_initial: {theta: [1, 2]}\n", r"observer_initial.D: missing key"),
    (GOOD + "faults: [{t_s: 0.6, kind: drop, message: ClutchPosition}]\n",
     r"faults\[0\].t_s: 0.6 s is not before duration_s \(0.5 s\): the fault would never act"),
    (GOOD + "faults: [{t_s: 0.2, kind: drop, message: ClutchPosition, valve: supply}]\n",
     r"faults\[0\].valve: kind drop has no valve \(its keys: duration_s, message, probability, t_s\)"),
    (GOOD + "faults: [{t_s: 0.2, kind: stall, node: ecu, duration_s: 0.01, probability: 0.5}]\n",
     r"faults\[0\].probability: kind stall has no probability"),
    # given at the value that every frame would have (1.0): still a key that does nothing
    (GOOD + "faults: [{t_s: 0.2, kind: stuck_valve, valve: supply, state: open, probability: 1.0}]\n",
     r"faults\[0\].probability: kind stuck_valve has no probability"),
    (GOOD.replace("t_s: 0.1", "t_s: 0.105"),
     r"reference\[1\].t_s: 0.105 s is not on the driver's 10 ms request grid \(PositionRequest's "
     r"cycle time\): the request would go out at 0.110 s while the step is judged from 0.105 s"),
    (GOOD + "faults: [{t_s: 0.2, kind: drop, message: ClutchPosition, duration_s: 0}]\n",
     r"faults\[0\].duration_s: 0.0 s is out of range: must be above 0.0"),
    (GOOD + "expect: [{from_s: 0.1, to_s: 0.2, no_fault: SPARKS}]\n",
     r"expect\[0\].no_fault: unknown fault 'SPARKS' \(known: POSITION_TIMEOUT"),
    (GOOD + "expect: [{from_s: 0.1, to_s: 0.2, fault: INTERNAL, no_fault: INTERNAL}]\n",
     r"expect\[0\]: needs exactly one of valves, fault, no_fault, mode, position_mm"),
    # the ECU refuses such a bus at its start: a run on it failed every step, unexplained
    (GOOD + "bitrate: 250000\n", r"bitrate: 250000 bit/s: the ECU's periodic frames need "
                                  r"106 % of it, more than the 80 %"),
    (GOOD + "expect: [{from_s: 0.6, to_s: 0.7, valves: closed}]\n",
     r"expect\[0\].from_s: 0.6 s is not before duration_s \(0.5 s\): nothing would be observed"),
    # sent as 2 (Fault) without a word: the value on the bus was not the file's
    (GOOD + "faults: [{t_s: 0.2, kind: set, message: ClutchPosition, signal: SensorStatus, "
            "value: 2.5}]\n",
     r"faults\[0\].value: 2.5 is not a value ClutchPosition.SensorStatus carries: it comes in "
     r"steps of 1 from 0 \(it would be sent as 2\)"),
    (GOOD + "faults: [{t_s: 0.2, kind: set, message: ClutchPosition, signal: PistonPosition, "
            "value: 4.0004}]\n",
     r"faults\[0\].value: 4.0004 mm is not a value ClutchPosition.PistonPosition carries: it "
     r"comes in steps of 0.001 mm"),
    # observer feedback: the actuator never sends it, and the run reported injected: 0
    (GOOD + "faults: [{t_s: 0.2, kind: corrupt, message: PressureSensor}]\n",
     r"faults\[0\].message: PressureSensor is sent only with feedback: pressure_sensor \(this "
     r"scenario's feedback is observer\): the fault would never act"),
    # Off is a mode's name, but unquoted it is YAML's false
    (GOOD + "expect: [{t_s: 0.2, within_s: 0.02, mode: Off}]\n",
     r"expect\[0\].mode: expected a string, got bool False \(YAML reads an unquoted yes, no, "
     r"on, off, true or false as a boolean: put the word in quotes, e.g. 'Off'\)"),
    (GOOD + "faults: [{t_s: 0.2, kind: drop, message: ClutchPosition, duration_s: 0.01}, "
            "{t_s: 0.2, kind: drop, message: ClutchPosition, duration_s: 0.01}]\n",
     r"faults\[1\]: the same fault as faults\[0\]"),
])
def test_bad_scenarios_name_the_file_and_key(tmp_path: Path, edit: str, message: str) -> None:
    path = write(tmp_path, edit)
    with pytest.raises(ParameterError, match=message) as info:
        load_scenario(path)
    assert str(path) in str(info.value)


def test_faults_that_stack_may_be_given_twice(tmp_path: Path) -> None:
    """Two delays add up and two random drops draw each on its own: not refused as the
    same fault given twice (an independent review)."""
    for fault in ("{t_s: 0.2, kind: delay, message: ValveCommand, delay_s: 0.002, "
                  "duration_s: 0.05}",
                  "{t_s: 0.2, kind: drop, message: ClutchPosition, probability: 0.05, "
                  "duration_s: 0.05}"):
        assert len(load_scenario(write(tmp_path, GOOD + f"faults: [{fault}, {fault}]\n")).faults) == 2


def test_a_plant_with_a_higher_supply_than_the_ecus_file_runs(tmp_path: Path) -> None:
    """The ECU's pressure bound is checked against the ECU's supply only: a truck whose
    supply is above it (1.25 MPa against the bound's 1.2) loaded before, and does."""
    scenario = load_scenario(write(tmp_path, GOOD + "plant: {actuator: {supply_pressure_pa: "
                                                    "1.25e6}}\n"))
    plant, ecu = scenario_parameters(scenario)
    assert plant.actuator.supply_pressure_pa == 1.25e6 and ecu.safety.pressure_max_pa == 1.2e6
    from sim_bus.cosim import CoSimulation

    CoSimulation(scenario, plant, ecu).run_until(0.01)


def test_bad_plant_override_names_the_scenario(tmp_path: Path) -> None:
    path = write(tmp_path, GOOD + "plant: {actuator: {coulomb_friction: 150}}\n")
    scenario = load_scenario(path)
    with pytest.raises(ParameterError, match=rf"{path}: plant: actuator.coulomb_friction: unknown key"):
        scenario_parameters(scenario)
    path = write(tmp_path, GOOD + "plant: {actuator: {coulomb_friction_n: -3}}\n")
    with pytest.raises(ParameterError, match=rf"{path}: plant: actuator.coulomb_friction_n: -3.0 N"):
        scenario_parameters(load_scenario(path))
    # the ECU's own settings under plant: would do nothing; refused, pointing to ecu:
    path = write(tmp_path, GOOD + "plant: {safety: {watchdog_s: 0.5}}\n")
    with pytest.raises(ParameterError, match=rf"{path}: plant.safety.watchdog_s: the emulated "
                                             r"actuator has no safety settings .* under ecu:"):
        scenario_parameters(load_scenario(path))
    path = write(tmp_path, GOOD.replace("position_mm: 5.0", "position_mm: 24.0"))
    with pytest.raises(ParameterError, match=r"reference\[1\].position_mm: 24.0 mm is beyond "
                                             r"the plant stroke \(20.0 mm\)"):
        scenario_parameters(dataclasses.replace(load_scenario(path),
                                                plant={"actuator": {"stroke_m": 0.02}}))


@pytest.mark.parametrize(("edit", "message"), [
    # the bus cannot carry it, whatever the stroke of the parameter file (a longer stroke
    # once passed the scenario check and failed inside the run, naming neither)
    (GOOD.replace("position_mm: 5.0", "position_mm: 30.0")
     + "plant: {actuator: {stroke_m: 0.04, volume_b0_m3: 4.9e-4}}\n"
     + "ecu: {actuator: {stroke_m: 0.04, volume_b0_m3: 4.9e-4}}\n",
     r"reference\[1\].position_mm: 30.0 mm is more than PositionRequest.TargetPosition carries "
     r"\(0-25 mm, the DBC\)"),
    (GOOD + "initial_position_mm: 30.0\n", r"initial_position_mm: 30.0 mm is beyond the plant "
                                           r"stroke \(25.0 mm\)"),
    # the observer's projection bounds hold for a scenario's start as for the file's
    (GOOD + "observer_initial: {theta: [50.0, 9.0], D: 2500}\n",
     r"observer_initial.theta: \[50.0, 9.0\] must lie within the ECU's observer.theta_bounds"),
    (GOOD + "observer_initial: {theta: [5.0, 9.0], D: 0.0}\n",
     r"observer_initial.D: 0 N·s/m must lie within the ECU's \[observer.d_min"),
])
def test_values_the_bus_or_the_ecu_cannot_take_name_the_key(tmp_path: Path, edit: str,
                                                             message: str) -> None:
    path = write(tmp_path, edit)
    with pytest.raises(ParameterError, match=message) as info:
        scenario_parameters(load_scenario(path))
    assert str(path) in str(info.value)


def test_run_command_prints_the_table_writes_the_report_and_the_plot(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "sim_bus", "run", str(SCENARIOS / "fig3-perturbed.yaml"),
         "--report", str(tmp_path / "r.json"), "--plot", str(tmp_path / "r.png")],
        capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "PASSED" in out.stdout
    report = json.loads((tmp_path / "r.json").read_text())
    assert {"scenario", "passed", "steps", "observer", "timing"} <= set(report)
    assert {"t_s", "target_mm", "in_area", "settle_s", "ss_error_mm", "passed"} <= set(report["steps"][0])
    assert {"pA_rms_error_kPa", "load_force_error_N"} <= set(report["observer"])
    assert {"simulated_s", "wall_s"} <= set(report["timing"])
    assert (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG"


def test_run_command_fails_when_the_requirement_is_not_met(tmp_path: Path) -> None:
    """A requirement no actuator can meet (10 ms settling) must fail the run."""
    text = (SCENARIOS / "fig3-nominal.yaml").read_text() + "requirement: {settle_s: 0.01}\n"
    path = write(tmp_path, text)
    out = subprocess.run([sys.executable, "-m", "sim_bus", "run", str(path)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 1
    assert "FAIL" in out.stdout


def test_run_command_reports_a_bad_scenario_without_a_traceback(tmp_path: Path) -> None:
    path = write(tmp_path, GOOD + "colour: red\n")
    out = subprocess.run([sys.executable, "-m", "sim_bus", "run", str(path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "colour: unknown key" in out.stderr and "Traceback" not in out.stderr


def test_the_plot_has_the_papers_panels_and_none_empty_in_a_real_time_run(tmp_path: Path) -> None:
    import numpy as np

    from sim_bus.cosim import run_cosimulation
    from sim_bus.report import write_plot

    scenario = load_scenario("fig3-nominal")
    plant, ecu = scenario_parameters(scenario)
    trace = run_cosimulation(scenario, plant, ecu).trace
    assert write_plot(scenario, trace, tmp_path / "v.png") == [
        "position", "pressure", "valves", "adaptation", "force"]
    # what a real-time run's trace has: no force on the bus
    real_time = {k: v for k, v in trace.items() if not k.startswith("load_force")}
    real_time["load_force_hat_n"] = np.full_like(trace["t_s"], np.nan)
    assert write_plot(scenario, real_time, tmp_path / "r.png") == [
        "position", "pressure", "valves", "adaptation"]
    assert (tmp_path / "r.png").stat().st_size > 20_000


def test_a_step_after_a_point_the_ecu_was_not_asked_to_follow_starts_where_the_piston_is(
        tmp_path: Path) -> None:
    """4 mm requested with Enable = 0, then 5 mm enabled: the piston never left 0 mm, so the
    5 mm step is a stroke from 0 into the area (the relaxed limit), not a 4 -> 5 mm step of
    the area judged strictly."""
    from sim_bus.cosim import run_cosimulation
    from sim_bus.report import judge_steps

    path = write(tmp_path, "name: t\nduration_s: 0.9\nseed: 3\nreference:\n"
                 "  - {t_s: 0.0, position_mm: 0.0}\n"
                 "  - {t_s: 0.1, position_mm: 4.0, enable: false}\n"
                 "  - {t_s: 0.5, position_mm: 5.0}\n")
    scenario = load_scenario(path)
    trace = run_cosimulation(scenario, *scenario_parameters(scenario)).trace
    steps = judge_steps(scenario, trace["t_s"], trace["y_m"])
    assert steps[1].not_judged == "requested with enable false"
    assert abs(steps[2].from_mm) < 0.05 and not steps[2].in_area
    assert steps[2].judged and steps[2].passed, steps[2]


def test_a_plot_matplotlib_cannot_write_is_refused_before_the_run(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "sim_bus", "run", "fig3-nominal", "--plot",
                          str(tmp_path / "r.pgn")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "matplotlib writes" in out.stderr and "'pgn'" in out.stderr
    assert "PASSED" not in out.stdout  # said before the run, not after it

"""Shadow replay of bus logs in virtual time: the ECU's valve commands reproduced exactly
from a log of this ECU, a disagreement found and shown with its context."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ecu.contract import frame_time_s
from sim_bus.buslog import write_log
from sim_bus.cosim import run_cosimulation
from sim_bus.scenario import load_scenario, scenario_parameters
from sim_bus.shadow import read_log, shadow

ROOT = Path(__file__).resolve().parent.parent


def recorded(tmp_path: Path, name: str, suffix: str = ".log") -> tuple[Path, object]:
    scenario = load_scenario(ROOT / "scenarios" / f"{name}.yaml")
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu, record_frames=True)
    path = tmp_path / f"{name}{suffix}"
    write_log(path, ((t, i, d) for t, _, i, d in result.frames))
    return path, result


def test_a_virtual_time_log_of_this_ecu_replays_to_the_same_valve_commands(
        tmp_path: Path) -> None:
    path, result = recorded(tmp_path, "fig3-perturbed")
    scenario = load_scenario(ROOT / "scenarios" / "fig3-perturbed.yaml")
    _, ecu = scenario_parameters(scenario)
    init = scenario.observer_initial
    assert init is not None
    report = shadow(read_log(path), ecu, init.theta, init.D)
    positions = result.ecu_node.counters.positions  # type: ignore[attr-defined]
    assert report["compared"] >= positions - 1 and report["agreed"] == report["compared"]
    assert report["agreement_pct"] == 100.0 and report["first_disagreement"] is None
    est = report["estimates"]
    assert len(est["t_s"]) >= 180 and max(est["y_hat_mm"]) > 10.0  # the 12 mm stroke is there


def test_another_observer_start_disagrees_and_the_first_disagreement_has_its_context(
        tmp_path: Path) -> None:
    path, _ = recorded(tmp_path, "fig3-perturbed")
    _, ecu = scenario_parameters(load_scenario(ROOT / "scenarios" / "fig3-perturbed.yaml"))
    report = shadow(read_log(path), ecu)  # the file's θ0, D0: not what the log's ECU had
    assert report["agreed"] < report["compared"]
    d = report["first_disagreement"]
    assert d is not None and d["this_ecu"] != d["recorded"]
    messages = [c.get("message") for c in d["context"]]
    assert "ValveCommand" in messages and "ClutchPosition" in messages
    assert any(abs(c["t_s"] - d["t_s"]) < 1e-9 for c in d["context"])
    assert d["estimates"] is not None and "y_hat_mm" in d["estimates"]


def test_the_cli_writes_report_and_plot_and_says_what_is_wrong_with_a_bad_log(
        tmp_path: Path) -> None:
    path, _ = recorded(tmp_path, "fig3-nominal")
    out = subprocess.run([sys.executable, "-m", "sim_bus", "shadow", str(path), "--scenario",
                          str(ROOT / "scenarios" / "fig3-nominal.yaml"), "--report",
                          str(tmp_path / "s.json"), "--plot", str(tmp_path / "s.png"),
                          "--min-agreement", "100"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads((tmp_path / "s.json").read_text())
    assert report["agreement_pct"] == 100.0 and (tmp_path / "s.png").stat().st_size > 10_000
    worse = subprocess.run([sys.executable, "-m", "sim_bus", "shadow", str(path), "--set",
                            "observer.theta0=[5.0, 9.0]",  # not what the log's ECU had
                            "--min-agreement", "100"], capture_output=True, text=True,
                           timeout=120)
    assert worse.returncode == 1 and "first disagreement" in worse.stdout
    empty = tmp_path / "empty.log"
    empty.write_text("")
    bad = subprocess.run([sys.executable, "-m", "sim_bus", "shadow", str(empty)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "empty.log: no CAN frames in the log" in bad.stderr
    damaged = tmp_path / "damaged.blf"  # python-can's BLF parser raised struct.error
    damaged.write_bytes(b"x\n")
    bad = subprocess.run([sys.executable, "-m", "sim_bus", "shadow", str(damaged)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "damaged.blf: cannot read the log: " in bad.stderr
    assert "Traceback" not in bad.stderr


def test_a_stalled_ecu_is_replayed_exactly_up_to_its_stall_and_closely_after(
        tmp_path: Path) -> None:
    """stall-ecu (20 ms at 0.12 s): the recorded ECU handled frames late and its ticks acted
    at its wake-up, which the log cannot tell exactly; everything before is exact."""
    path, result = recorded(tmp_path, "faults/stall-ecu")
    scenario = load_scenario(ROOT / "scenarios" / "faults" / "stall-ecu.yaml")
    _, ecu = scenario_parameters(scenario)
    init = scenario.observer_initial
    report = shadow(read_log(path), ecu, init.theta if init else None, init.D if init else None)
    assert result.ecu_node.counters.late_answers > 0  # type: ignore[attr-defined]
    d = report["first_disagreement"]
    assert d is None or d["t_s"] >= scenario.faults[0].t_s
    assert report["agreement_pct"] is not None and report["agreement_pct"] >= 95.0


def test_an_asc_log_replays_exactly(tmp_path: Path) -> None:
    """python-can's ASC writer stamps frames relative to its first event: with the time
    origin written as an event of its own (virtual time's 0), the stamps keep their phase
    within the 0.1 ms integration step and the replay is exact, as from a candump log."""
    path, _ = recorded(tmp_path, "fig3-perturbed", ".asc")
    messages = read_log(path)
    assert abs(messages[0].timestamp - frame_time_s(8, 500_000)) < 2e-6  # not 0: the origin
    scenario = load_scenario(ROOT / "scenarios" / "fig3-perturbed.yaml")
    _, ecu = scenario_parameters(scenario)
    init = scenario.observer_initial
    assert init is not None
    report = shadow(messages, ecu, init.theta, init.D)
    assert report["compared"] >= 1890 and report["agreement_pct"] == 100.0


def test_a_log_without_position_frames_compares_nothing_and_fails_the_gate(
        tmp_path: Path) -> None:
    """With no ClutchPosition in the log the replayed ECU makes no decision: the recorded
    ValveCommands are not compared with its watchdog's closed frames (they once all agreed:
    100 %, and --min-agreement passed on a log with nothing to agree on)."""
    scenario = load_scenario(ROOT / "scenarios" / "fig3-nominal.yaml")
    plant, ecu = scenario_parameters(scenario)
    result = run_cosimulation(scenario, plant, ecu, record_frames=True)
    position_id = result.ecu_node.position_codec.frame_id
    path = tmp_path / "no-positions.log"
    write_log(path, ((t, i, d) for t, _, i, d in result.frames if i != position_id))
    report = shadow(read_log(path), ecu)
    assert report["compared"] == 0 and report["agreement_pct"] is None
    out = subprocess.run([sys.executable, "-m", "sim_bus", "shadow", str(path),
                          "--min-agreement", "0"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "nothing was compared" in out.stderr

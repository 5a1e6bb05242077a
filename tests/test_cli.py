"""The command-line tools as a user runs them: real subprocesses, real output."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          timeout=120)


def test_openloop_json_supply_from_rest() -> None:
    out = run("sim_bus", "openloop", "--valve", "supply", "--duration", "0.1", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert {"t_s", "y_mm", "v_m_s", "pA_bar", "pB_bar"} <= set(d)
    assert d["t_s"] == pytest.approx(0.1)
    assert d["y_mm"] == pytest.approx(8.45, abs=0.05)
    assert d["pA_bar"] == pytest.approx(4.70, abs=0.02)


@pytest.mark.parametrize(("option", "value"), [("--from-mm", "30"), ("--mark", "40")])
def test_openloop_refuses_a_position_off_the_stroke_naming_the_option(option: str,
                                                                      value: str) -> None:
    out = run("sim_bus", "openloop", "--valve", "supply", "--duration", "0.1", option, value)
    assert out.returncode == 2 and f"error: {option} {value}: the stroke is 0..25 mm" in out.stderr


def test_openloop_hold_from_a_held_position_stays_there() -> None:
    out = run("sim_bus", "openloop", "--valve", "hold", "--duration", "0.5", "--from-mm", "4",
              "--json")
    d = json.loads(out.stdout)
    assert d["y_mm"] == pytest.approx(4.0, abs=1e-6) and d["v_m_s"] == pytest.approx(0, abs=1e-9)


def test_openloop_exhaust_times_match_the_parameter_notes() -> None:
    """An independent LSODA run of the parameter set: full exhaust from a held 10 mm
    reaches 8/6/3/1 mm at ~48/76/135/224 ms."""
    out = run("sim_bus", "openloop", "--valve", "exhaust", "--duration", "0.3", "--from-mm",
              "10", "--mark", "8", "--mark", "6", "--mark", "3", "--mark", "1", "--json")
    crossings = json.loads(out.stdout)["crossings_s"]
    for mark, expected_ms in (("8.0", 48), ("6.0", 76), ("3.0", 135), ("1.0", 224)):
        assert crossings[mark] * 1e3 == pytest.approx(expected_ms, abs=2), mark


def test_bad_override_is_an_error_naming_the_key() -> None:
    out = run("sim_bus", "openloop", "--valve", "supply", "--duration", "0.1",
              "--set", "actuator.mass_kg=heavy")
    assert out.returncode == 2
    assert "--set: actuator.mass_kg: expected a number, got str 'heavy'" in out.stderr


def test_busload_prints_each_message_and_the_total() -> None:
    out = run("sim_bus", "busload", "--bitrate", "250000")
    assert out.returncode == 0
    lines = out.stdout.splitlines()
    assert any(line.startswith("ClutchPosition") and "48.00%" in line for line in lines)
    assert any(line.startswith("total, production ") and "105.66%" in line for line in lines)  # incl. DM1


def test_no_realtime_scheduling_keeps_a_run_on_the_bus() -> None:
    """``run --realtime --no-realtime``: play on the bus, without SCHED_FIFO. With nobody on
    the bus it must fail for want of the plant and the ECU, never fall back to a virtual-time
    run that passes (the two options once shared one argparse dest)."""
    out = run("sim_bus", "run", "fig3-nominal", "--realtime", "-i", "virtual", "-c",
              "no-one-here", "--wait", "0.5", "--no-realtime")
    assert out.returncode == 2, out.stdout
    assert "no frames from the plant (ClutchPosition)" in out.stderr
    assert "PASSED" not in out.stdout


def test_the_ecus_timeout_options_are_parameters_with_their_ranges() -> None:
    """``--watchdog-ms``, ``--request-timeout-ms`` and ``--on-request-timeout`` set
    ``safety.*`` as the parameter file does, and a value out of the key's range is refused
    naming the option (a negative watchdog was once accepted and the ECU started)."""
    from ecu.__main__ import build_parser, load_with_options

    args = build_parser().parse_args(["--watchdog-ms", "5", "--request-timeout-ms", "250",
                                      "--on-request-timeout", "keep",
                                      "--set", "safety.watchdog_s=0.002"])
    safety = load_with_options(args).safety
    assert (safety.watchdog_s, safety.request_timeout_s, safety.request_timeout_action) == (
        pytest.approx(0.005), pytest.approx(0.25), "keep")
    for option, value, key in (("--watchdog-ms", "-3", "safety.watchdog_s"),
                               ("--request-timeout-ms", "0", "safety.request_timeout_s")):
        out = run("ecu", "-i", "virtual", "-c", "cli-test", option, value, "--duration", "0.2")
        assert out.returncode == 2
        assert f"error: {option}: {key}: " in out.stderr and "out of range" in out.stderr
        assert f"(given: {float(value)} ms)" in out.stderr  # the key's unit is s


def test_an_override_that_is_not_yaml_is_an_error_naming_it() -> None:
    for module in ("sim_bus", "ecu"):
        args = (("openloop", "--valve", "supply", "--duration", "0.1") if module == "sim_bus"
                else ("-i", "virtual", "-c", "cli-test", "--duration", "0.2"))
        out = run(module, *args, "--set", "observer.theta0=[5,9")
        assert out.returncode == 2 and "Traceback" not in out.stderr
        assert "error: --set: observer.theta0: '[5,9' is not a YAML value" in out.stderr


@pytest.mark.parametrize(("text", "message"), [
    ("name: t\nduraton_s: 0.5\nreference: [{t_s: 0.0, position_mm: 0.0}]\n",
     "duraton_s: unknown key"),
    ("name: t\nduration_s: 0.5\nreference: [{t_s: 0.0, position_mm: 0.0}]\n"
     "plant: {actuator: {coulomb_frction_n: 150}}\n", "plant: actuator.coulomb_frction_n: unknown key"),
])
def test_demo_refuses_a_bad_scenario_before_starting_processes(tmp_path: Path, text: str,
                                                               message: str) -> None:
    """The demo checks the scenario and its overrides first: an error naming the file and
    the key, exit 2 (once a traceback, or a plant process that died and a 20 s wait)."""
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    out = run("sim_bus", "demo", str(path), "--out", str(tmp_path / "out"), "--no-realtime")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert f"error: {path}: {message}" in out.stderr
    assert "demo: hub on" not in out.stdout  # no process was started


def test_a_clutch_bus_that_is_not_there_fails_with_one_line(tmp_path: Path) -> None:
    """pytest ``--clutch-bus`` at a port nobody listens on: the clutch_bus test fails with
    the reason in one line within ``--clutch-bus-wait``, not python-can's 10 s timeout and
    a traceback."""
    from ecu.busconfig import free_port

    test_file = Path(__file__).resolve().parent / "test_rig_api.py"
    port = free_port()
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          str(test_file), "-m", "clutch_bus", "--clutch-bus-wait", "0.5",
                          f"--clutch-bus=socketcand:clutch@127.0.0.1:{port}"],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 1, out.stdout[-2000:]
    assert f"no socketcand server at 127.0.0.1:{port} after 0.5 s" in out.stdout
    assert "Traceback" not in out.stdout and "TimeoutError" not in out.stdout


@pytest.mark.parametrize(("spec", "said"), [
    # malformed: the command line's error, once, before any test
    ("socketcand:clutch@127.0.0.1", "ERROR: --clutch-bus socketcand:clutch@127.0.0.1: "
                                    "expected INTERFACE:CHANNEL@HOST:PORT"),
    # a ~/.canrc section that is not there: python-can's error in one line, with the hint
    ("nosuchsection", "--clutch-bus nosuchsection: CanInterfaceNotImplementedError"),
])
def test_a_clutch_bus_python_can_cannot_open_is_one_line(tmp_path: Path, spec: str,
                                                         said: str) -> None:
    test_file = Path(__file__).resolve().parent / "test_rig_api.py"
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          str(test_file), "-m", "clutch_bus", f"--clutch-bus={spec}"],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path,
                         env={**os.environ, "HOME": str(tmp_path)})  # no ~/.canrc of ours
    text = out.stdout + out.stderr
    assert out.returncode in (1, 4), text[-2000:]  # failed tests / a usage error
    assert said in text and "Traceback" not in text, text[-2000:]


def test_a_plant_process_that_diverges_prints_and_writes_its_summary_and_exits_3(
        tmp_path: Path) -> None:
    """A supply stuck open into a chamber A of 10 ml with a valve 30x the usual one: the
    plant leaves its domain at once. The process ends with its summary printed and written
    (``node_halted``), the error in one line and exit code 3, not a traceback and no
    summary (the layer used to swallow it every sample; then it escaped the runner)."""
    import json
    import time

    faults = tmp_path / "stuck.yaml"
    faults.write_text("name: stuck\nduration_s: 100.0\nreference: [{t_s: 0.0, position_mm: 0.0}]"
                      "\nfaults: [{t_s: 0.0, duration_s: 99.0, kind: stuck_valve, valve: supply,"
                      " state: open}]\n")
    epoch = tmp_path / "epoch"
    epoch.write_text(str(time.time()))
    summary = tmp_path / "plant.json"
    out = run("sim_bus", "plant", "--interface", "virtual", "--channel", f"diverge-{os.getpid()}",
              "--no-realtime", "--duration", "60", "--faults", str(faults),
              "--faults-epoch-file", str(epoch), "--set", "actuator.volume_a0_m3=1e-8",
              "--set", "actuator.supply_valve_cda_m2=1e-3", "--summary-json", str(summary))
    assert out.returncode == 3, out.stderr[-2000:]
    assert "error: the plant emulator diverged: PlantDivergedError: plant state p_A" in out.stderr
    assert "Traceback" not in out.stderr and "plant summary:" in out.stdout
    assert json.loads(summary.read_text())["runner"]["node_halted"].startswith(
        "PlantDivergedError: plant state p_A")


def test_a_socketcan_channel_that_cannot_be_opened_says_what_is_missing() -> None:
    """Here the kernel has no AF_CAN; where it has, the channel does not exist: either way
    one line that names the channel and how to get it (once a bare '[Errno 97]')."""
    from ecu.busconfig import can_bus

    with pytest.raises(ConnectionError, match=r"cannot open socketcan channel nosuchcan0: "
                       r"(this kernel has no SocketCAN|no network interface nosuchcan0)"):
        can_bus({"interface": "socketcan", "channel": "nosuchcan0"}, 1.0)
    out = run("ecu", "-i", "socketcan", "-c", "nosuchcan0", "--duration", "0.1")
    assert out.returncode == 2 and "error: cannot open socketcan channel nosuchcan0" in out.stderr
    # the same from python-can's environment variables: the channel is named, not None
    env = {**os.environ, "CAN_INTERFACE": "socketcan", "CAN_CHANNEL": "nosuchcan0"}
    out = subprocess.run([sys.executable, "-m", "ecu", "--duration", "0.1"], capture_output=True,
                         text=True, timeout=120, env=env)
    assert out.returncode == 2 and "error: cannot open socketcan channel nosuchcan0" in out.stderr


def test_a_number_option_refuses_nan_and_infinity() -> None:
    """nan passes every comparison: ``--duration nan`` once ran the ECU until killed."""
    import argparse

    from ecu.cliconfig import number

    for text in ("nan", "inf", "-inf"):
        with pytest.raises(argparse.ArgumentTypeError, match="is not a finite number"):
            number(float, 0.0, lo_open=True)(text)
    assert number(float, 0.0, lo_open=True)("2.5") == 2.5


def test_a_campaign_exits_by_its_thresholds(tmp_path: Path) -> None:
    """Exit 0 when the failed strict and relaxed steps are within ``--max-strict-failed`` and
    ``--max-relaxed-failed`` (defaults 1 % and 2 %, the requirement's), 1 when above, in
    the report's own counts (it once exited 1 on any failed step, i.e. on every large run)."""
    from sim_bus.campaign import verdict

    report = tmp_path / "c.json"
    out = run("sim_bus", "campaign", "--runs", "3", "--seed", "5", "--workers", "1",
              "--max-strict-failed", "0", "--max-relaxed-failed", "0", "--report", str(report))
    c = json.loads(report.read_text())
    assert not c["errors"]
    assert out.returncode == (1 if c["strict_failed"] or c["relaxed_failed"] else 0), out.stdout
    # the verdict on made-up counts: each limit, errors and ECU faults
    ok = {"strict_failed": 10, "strict_steps": 1000, "relaxed_failed": 20,
          "relaxed_steps": 1000, "errors": [], "runs_with_ecu_faults": []}
    assert verdict(ok)[0] and "PASSED" in verdict(ok)[1]
    assert not verdict({**ok, "strict_failed": 11})[0]
    assert not verdict({**ok, "relaxed_failed": 21})[0]
    assert verdict({**ok, "relaxed_failed": 21}, 1.0, 2.1)[0]
    assert not verdict({**ok, "errors": [{"index": 3, "error": "x"}]})[0]
    assert not verdict({**ok, "runs_with_ecu_faults": [{"index": 4}]})[0]
    out = run("sim_bus", "campaign", "--runs", "3", "--seed", "5", "--workers", "1",
              "--max-strict-failed", "100", "--max-relaxed-failed", "100")
    assert out.returncode == 0 and "campaign: PASSED" in out.stdout
    for bad, message in (("--runs=0", "argument --runs: 0 is out of range: must be at least 1"),
                         ("--max-strict-failed=101", "argument --max-strict-failed: 101 is out")):
        out = run("sim_bus", "campaign", bad)
        assert out.returncode == 2 and message in out.stderr


def test_a_bad_clutch_rig_marker_fails_its_test_in_one_line(tmp_path: Path) -> None:
    (tmp_path / "test_marker.py").write_text(
        "import pytest\n\n\n@pytest.mark.clutch_rig(sed=1)\n"
        "def test_typo(clutch_rig):\n    pass\n")
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 1
    assert ("@pytest.mark.clutch_rig: got an unexpected keyword argument "
            "'sed'") in out.stdout
    assert "Traceback" not in out.stdout and "During handling" not in out.stdout


def test_an_unwritable_summary_file_is_refused_at_start_and_the_summary_is_strict_json(
        tmp_path: Path) -> None:
    """--summary-json into a folder that does not exist is a start error (exit 2, which
    systemd does not restart), not a traceback and exit 1 after the whole run; a summary
    written holds no NaN (a node that answered nothing has no latency: null)."""
    missing = tmp_path / "no" / "such" / "s.json"
    out = run("ecu", "-i", "virtual", "-c", "cli-test", "--no-realtime", "--duration", "5",
              "--summary-json", str(missing))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "--summary-json" in out.stderr and "does not exist" in out.stderr
    good = tmp_path / "s.json"
    out = run("ecu", "-i", "virtual", "-c", "cli-test", "--no-realtime", "--duration", "0.1",
              "--summary-json", str(good))
    assert out.returncode == 0, out.stderr
    doc = json.loads(good.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert doc["runner"]["latency_p50_us"] is None

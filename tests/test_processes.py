"""Hub, plant and ECU as real processes, a scenario played through them in real time.

Judged on the requirement, never on a tight timing (the machine is shared). The same test
runs over SocketCAN on vcan0 where the kernel has CAN, and skips with the reason elsewhere.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from dbc import DBC_PATH
from ecu.busconfig import free_port, wait_for_port

pytestmark = pytest.mark.realtime

SCENARIO = Path(__file__).resolve().parent / "data" / "rt-short.yaml"


def vcan_reason() -> str | None:
    """None when vcan0 is usable, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"the kernel has no CAN sockets ({exc})"
    if not Path("/sys/class/net/vcan0").exists():
        return "no vcan0 interface (modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0)"
    return None



def start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)


def stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> tuple[int, str, str]:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


@pytest.fixture(params=["hub", "vcan"])
def bus_setup(request: pytest.FixtureRequest) -> Iterator[tuple[list[str], dict[str, object]]]:
    if request.param == "vcan":
        reason = vcan_reason()
        if reason:
            pytest.skip(f"SocketCAN tests skipped: {reason}")
        yield ["-i", "socketcan", "-c", "vcan0"], {"interface": "socketcan", "channel": "vcan0"}
        return
    port = free_port()
    hub = start("-m", "sim_bus", "hub", "--port", str(port))
    wait_for_port("127.0.0.1", port, 10)
    yield (["-i", "socketcand", "-c", "clutch", "--bus-arg", f"port={port}"],
           {"interface": "socketcand", "channel": "clutch", "host": "127.0.0.1", "port": port,
            "tcp_tune": True})
    code, out, _ = stop(hub, signal.SIGINT)
    assert code == 0 and "channel clutch:" in out


def test_a_realtime_scenario_passes_through_separate_processes(
        bus_setup: tuple[list[str], dict[str, object]], tmp_path: Path) -> None:
    bus_args, bus_kwargs = bus_setup
    plant = start("-m", "sim_bus", "plant", *bus_args, "--seed", "4")
    ecu = start("-m", "ecu", *bus_args, "--set", "observer.theta0=[5, 9]",
                "--set", "observer.d0_n_s_per_m=4500")
    recorder = can.Bus(**bus_kwargs)  # type: ignore[arg-type]
    log_file = tmp_path / "bus.log"
    logger = can.Logger(str(log_file))
    notifier = can.Notifier(recorder, [logger])
    try:
        report_file = tmp_path / "report.json"
        run = subprocess.run([sys.executable, "-m", "sim_bus", "run", str(SCENARIO),
                              "--realtime", *bus_args, "--report", str(report_file)],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stdout + run.stderr
        report = json.loads(report_file.read_text())
        assert report["passed"] and report["mode"] == "realtime"
        assert any(s["in_area"] for s in report["steps"])
        ecu_code, ecu_out, ecu_err = stop(ecu)
        assert ecu_code == 0, ecu_err
        assert "ECU summary" in ecu_out and "rx -> tx latency" in ecu_out
        time.sleep(0.2)  # the final valves-closed frame reaches the recorder
    finally:
        notifier.stop()
        logger.stop()
        recorder.shutdown()
        for p in (ecu, plant):
            stop(p)

    # the recording is a candump log that cantools decodes with our DBC
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                             stdin=log_file.open(), capture_output=True, text=True, timeout=120)
    assert decoded.returncode == 0, decoded.stderr
    text = decoded.stdout
    for name in ("ClutchPosition(", "ValveCommand(", "PositionRequest(", "ClutchECUStatus(",
                 "ObserverEstimates(", "PlantTruth("):
        assert name in text, name
    # the ECU's last word after SIGTERM: both valves closed
    valves = [line for line in text.splitlines() if "ValveCommand(" in line]
    last = valves[-1]
    assert "SupplyValve: Closed" in last and "ExhaustValve: Closed" in last, last

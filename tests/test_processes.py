"""Hub, plant and ECU as real processes on the wall clock.

These tests assert function (frames flow, arming, the safe state, SIGTERM, the log decodes),
never control quality or timing on the wall clock: the machine is shared. The scenario test
runs over SocketCAN on vcan0 where the kernel has CAN, and skips with the reason elsewhere.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from dbc import DBC_PATH
from ecu.busconfig import free_port, wait_for_port
from ecu.contract import FrameError, load_contract
from ecu.params import yaml_load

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
        # the verdict on the requirement is the demo's business (make demo, judged over
        # many runs); here: the run completed and produced a report of every step
        assert run.returncode in (0, 1), run.stdout + run.stderr
        report = json.loads(report_file.read_text())
        assert report["mode"] == "realtime" and len(report["steps"]) == 4
        assert all(s["settle_s"] is not None or not s["passed"] for s in report["steps"])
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


class Collector(can.Listener):
    """Every frame a stock client receives, decoded where the DBC knows it."""

    def __init__(self) -> None:

        self.contract = load_contract()
        self.frames: list[tuple[float, str, dict[str, float]]] = []
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        codec = self.contract.by_frame_id(msg.arbitration_id)
        if codec is None or codec.name not in ("ValveCommand", "ClutchECUStatus"):
            return
        try:
            values = codec.decode(bytes(msg.data))
        except FrameError:
            return  # the fuzzing client's frames with this identifier
        with self.lock:
            self.frames.append((time.monotonic(), codec.name, values))

    def since(self, t: float, name: str) -> list[dict[str, float]]:
        with self.lock:
            return [v for tm, n, v in self.frames if tm >= t and n == name]


def test_an_ecu_process_arms_only_on_an_edge_closes_when_blind_and_survives_random_frames(
        tmp_path: Path) -> None:
    """A stock socketcand client plays the actuator and the transmission beside an ECU
    process: no valve opens before the Enable 0 -> 1 edge; after it the supply opens; when
    the position frames stop, valves-closed frames and no opening until they resume; 10 s of
    random frames at ~2 kHz from another client leave it serving; SIGTERM: exit 0 and a
    last valves-closed frame."""
    from ecu.contract import AliveCounter
    from sim_bus.fuzz import FrameSource

    contract = load_contract()
    port = free_port()
    hub = start("-m", "sim_bus", "hub", "--port", str(port))
    wait_for_port("127.0.0.1", port, 10)
    kwargs = {"interface": "socketcand", "channel": "clutch", "host": "127.0.0.1", "port": port,
              "tcp_tune": True}
    ecu_log = (tmp_path / "ecu.log").open("w")  # a pipe nobody reads would block the ECU
    ecu = subprocess.Popen([sys.executable, "-m", "ecu", "-i", "socketcand", "-c", "clutch",
                            "--bus-arg", f"port={port}"], stdout=ecu_log, stderr=subprocess.STDOUT,
                           text=True, stdin=subprocess.DEVNULL)
    tester = can.Bus(**kwargs)  # type: ignore[arg-type]
    collector = Collector()
    notifier = can.Notifier(tester, [collector])
    pos, req = contract["ClutchPosition"], contract["PositionRequest"]
    pos_counter, req_counter = AliveCounter(), AliveCounter()

    def play(seconds: float, enable: int | None, positions: bool = True) -> float:
        """1 ms position frames at 0 mm and a 10 ms request for 10 mm; returns the start."""
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            if positions:
                tester.send(can.Message(arbitration_id=pos.frame_id, is_extended_id=True, data=pos.encode(
                    {"SensorStatus": 0, "PistonPosition": 0.0}, pos_counter.next())))
            if enable is not None and k % 10 == 0:
                tester.send(can.Message(arbitration_id=req.frame_id, is_extended_id=True, data=req.encode(
                    {"Enable": enable, "TargetPosition": 10.0}, req_counter.next())))
            k += 1
            time.sleep(max(0.0, t0 + k * 0.001 - time.monotonic()))
        return t0

    def opened(frames: list[dict[str, float]]) -> bool:
        return any(v["SupplyValve"] or v["ExhaustValve"] for v in frames)

    try:
        deadline = time.monotonic() + 20
        while not collector.since(0, "ClutchECUStatus") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert collector.since(0, "ClutchECUStatus"), "the ECU process sent no status"
        # Enable = 1 without an edge: nothing opens, the status says Disarmed
        t = play(0.3, enable=1)
        assert collector.since(t, "ValveCommand") and not opened(collector.since(t, "ValveCommand"))
        assert collector.since(t + 0.1, "ClutchECUStatus")[-1]["Mode"] == 5
        # the edge: the supply opens towards 10 mm (the piston "stays" at 0)
        play(0.05, enable=0)
        t = play(0.1, enable=1)
        assert opened(collector.since(t, "ValveCommand"))
        # the positions stop: closed frames keep coming, none opens, Mode Fault
        t_stop = play(0.3, enable=1, positions=False)
        blind = collector.since(t_stop + 0.05, "ValveCommand")
        assert blind and not opened(blind)
        assert collector.since(t_stop + 0.05, "ClutchECUStatus")[-1]["Mode"] == 4
        # the positions resume: control resumes. (This scripted actuator never moves while
        # the supply is open, so the ECU may rightly find its estimate diverged from the
        # measurements and latch that; a new edge re-arms it either way.)
        play(0.02, enable=0)
        t = play(0.1, enable=1)
        assert opened(collector.since(t, "ValveCommand"))
        # 10 s of random frames at ~2 kHz from another client, the actuator still talking
        fuzz = can.Bus(**kwargs)  # type: ignore[arg-type]
        source = FrameSource(contract, seed=5)
        t_fuzz = time.monotonic()
        sent = 0
        try:
            while time.monotonic() - t_fuzz < 10.0:
                frame_id, data = source.valid_frame() if sent % 3 else source.random_frame()
                fuzz.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=True))
                while fuzz.recv(timeout=0.0) is not None:
                    pass  # a client that never reads is dropped by the hub
                sent += 1
                time.sleep(max(0.0, t_fuzz + sent * 0.0005 - time.monotonic()))
        finally:
            fuzz.shutdown()
        assert ecu.poll() is None, "the ECU process ended under random frames"
        # still serving: every position frame answered (what it answers depends on the
        # estimates the random positions left behind), status every 10 ms
        t = play(0.2, enable=1)
        assert len(collector.since(t, "ValveCommand")) >= 100
        assert len(collector.since(t, "ClutchECUStatus")) >= 10
        t_term = time.monotonic()
        code, _, _ = stop(ecu)
        ecu_log.close()
        out = (tmp_path / "ecu.log").read_text()
        assert code == 0, out[-2000:]
        assert "ECU summary" in out
        time.sleep(0.2)
        last = collector.since(t_term, "ValveCommand")
        assert last and (last[-1]["SupplyValve"], last[-1]["ExhaustValve"]) == (0, 0)
    finally:
        notifier.stop()
        tester.shutdown()
        stop(ecu)
        ecu_log.close()
        stop(hub, signal.SIGINT)


@pytest.mark.parametrize("name", ["drop-position", "stuck-supply"])
def test_a_fault_scenario_runs_on_the_processes(tmp_path: Path, name: str) -> None:
    """``demo`` with a fault scenario: the plant (its own frames, stuck valves) and the hub
    (the other message faults) inject the faults on the wall clock, and the ECU process sees
    them. Function
    only: whether each expectation's window is met on a shared machine is a figure of the
    closing notes, not of this test."""
    scenario = Path(__file__).resolve().parent.parent / "scenarios" / "faults" / f"{name}.yaml"
    run = subprocess.run([sys.executable, "-m", "sim_bus", "demo", str(scenario), "--out",
                          str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert run.returncode in (0, 1), run.stdout[-2000:] + run.stderr[-2000:]
    report = json.loads((tmp_path / "demo.json").read_text())
    assert len(report["expectations"]) == len(yaml_load(scenario.read_text())["expect"])
    if name == "drop-position":  # position frames dropped at the plant (20 ms of them)
        assert report["processes"]["plant"]["node"]["faulted_frames"] >= 1
    else:  # the plant's supply valve stuck open: the ECU saw the piston not following
        assert report["processes"]["ecu"]["node"]["not_following"] >= 1

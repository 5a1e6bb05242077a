"""Hub, plant and ECU as real processes on the wall clock.

These tests assert function (frames flow, arming, the safe state, SIGTERM, the log decodes),
never control quality or timing on the wall clock: the machine is shared. The scenario test
runs over SocketCAN on vcan0 where the kernel has CAN, and skips with the reason elsewhere.
"""

from __future__ import annotations

import itertools
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import can
import pytest

from dbc import DBC_PATH
from ecu.busconfig import free_port, wait_for_port
from ecu.contract import FrameError, load_contract
from ecu.params import yaml_load
from sim_bus.scenario import load_scenario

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


ECU_PERTURBED_START = ["--set", "observer.theta0=[5.0,9.0]", "--set",
                       "observer.d0_n_s_per_m=4500.0"]


@contextmanager
def hub_plant_and_ecu(on_hub: Callable[[int], None] | None = None,
                      ecu_args: Sequence[str] = ()
                      ) -> Iterator[tuple[int, list[str], list[subprocess.Popen[str]]]]:
    """A hub on a free port, then a plant and an ECU (perturbed observer start, and
    ``ecu_args``) on it: (port, the bus options, the node processes, to which a test may add
    its own). ``on_hub`` runs with the port before the nodes start (a client that must hear
    their claims). Every process is stopped at the end, the hub last."""
    port = free_port()
    bus = ["-i", "socketcand", "-c", "clutch", "--bus-arg", f"port={port}"]
    hub = start("-m", "sim_bus", "hub", "--port", str(port))
    procs: list[subprocess.Popen[str]] = []
    try:
        wait_for_port("127.0.0.1", port, 10)
        if on_hub is not None:
            on_hub(port)
        procs.append(start("-m", "sim_bus", "plant", *bus, "--no-realtime"))
        procs.append(start("-m", "ecu", *bus, "--no-realtime", *ECU_PERTURBED_START, *ecu_args))
        yield port, bus, procs
    finally:
        for proc in procs:
            stop(proc)
        stop(hub, signal.SIGINT)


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

    def play(seconds: float, enable: int | None, positions: bool = True,
             y_mm: float = 0.0) -> float:
        """1 ms position frames at ``y_mm`` and a 10 ms request for 10 mm; returns the start."""
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            if positions:
                tester.send(can.Message(arbitration_id=pos.frame_id, is_extended_id=True, data=pos.encode(
                    {"SensorStatus": 0, "PistonPosition": y_mm}, pos_counter.next())))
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
        # the positions resume: control resumes. (This scripted actuator never moved while
        # the supply was open, so the ECU rightly latched NO_RESPONSE, or ESTIMATE_DIVERGED
        # if its estimate got 5 mm away first, and refuses to re-arm while the reading stays
        # at 0 mm: the reading resumes 0.5 mm higher, and a new edge re-arms it.)
        play(0.02, enable=0, y_mm=0.5)
        t = play(0.1, enable=1, y_mm=0.5)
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


def _bam_payloads(frames: list[can.Message]) -> list[tuple[float, int, bytes]]:
    """(time, PGN, payload) of every BAM in ``frames``, reassembled here by hand (TP.CM
    control 32 announces size and PGN; TP.DT carries 7 bytes after a sequence number)."""
    out: list[tuple[float, int, bytes]] = []
    open_: dict[int, tuple[int, int, bytearray]] = {}
    for m in frames:
        sa, pf = m.arbitration_id & 0xFF, (m.arbitration_id >> 16) & 0xFF
        if pf == 0xEC and m.data[0] == 32:
            open_[sa] = (int.from_bytes(m.data[1:3], "little"),
                         int.from_bytes(m.data[5:8], "little"), bytearray())
        elif pf == 0xEB and sa in open_:
            size, pgn, buf = open_[sa]
            buf += m.data[1:8]
            if len(buf) >= size:
                out.append((m.timestamp, pgn, bytes(buf[:size])))
                del open_[sa]
    return out


def test_on_the_hub_a_stock_client_sees_the_claims_and_a_dm1_every_second(tmp_path: Path) -> None:
    """``demo --log`` of a 20 ms position drop: read back with python-can's LogReader and
    cantools only. The nodes claim their addresses first; the ECU sends DM1 about once a
    second; one after the drop carries SPN 520192 FMI 9 (position timeout). Every DM1
    carries that DTC exactly when a ClutchECUStatus frame of the second before it flagged
    POSITION_TIMEOUT (the DTC's 1 s hold; ±100 ms for the frames' times on the bus): on a
    shared machine a stall can trip the watchdog again at any time, and then the DTC is
    rightly active, so each DM1 is judged against the status frames around it."""
    import cantools

    db = cantools.database.load_file(str(DBC_PATH))
    log = tmp_path / "run.log"
    scenario = Path(__file__).resolve().parent / "data" / "rt-dm1.yaml"
    run = subprocess.run([sys.executable, "-m", "sim_bus", "demo", str(scenario), "--out",
                          str(tmp_path), "--log", str(log)], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode in (0, 1), run.stdout[-2000:] + run.stderr[-2000:]
    frames = list(can.LogReader(str(log)))
    for sa, message in ((0x20, "AddressClaimedECU"), (0x21, "AddressClaimedActuator")):
        first = next(m for m in frames if m.arbitration_id & 0xFF == sa)
        assert first.arbitration_id == db.get_message_by_name(message).frame_id, (
            hex(first.arbitration_id), run.stdout[-1500:])
        assert db.decode_message(first.arbitration_id, first.data)["IndustryGroup"] == 1
    dm1_id = db.get_message_by_name("DM1").frame_id
    dm1 = [(m.timestamp, bytes(m.data)) for m in frames if m.arbitration_id == dm1_id]
    dm1 += [(t, p) for t, pgn, p in _bam_payloads(frames) if pgn == 0xFECA]
    dm1.sort()
    assert len(dm1) >= 3, run.stdout[-1500:]
    # periodic: never more than a second (and a loaded machine's lateness) apart
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(dm1)]
    assert max(gaps) < 1.25, gaps

    def dtcs(payload: bytes) -> set[tuple[int, int]]:
        found = set()
        for k in range(2, len(payload) - 3, 4):
            v = db.decode_message("DM1", payload[:2] + payload[k:k + 4] + b"\xff\xff")
            spn = v["DTC1_SPN_Low"] + (v["DTC1_SPN_High"] << 16)
            if spn or v["DTC1_FMI"]:
                found.add((spn, v["DTC1_FMI"]))
        return found

    status_id = db.get_message_by_name("ClutchECUStatus").frame_id
    timeouts = [m.timestamp for m in frames if m.arbitration_id == status_id
                and db.decode_message(status_id, m.data)["FaultFlags"] & 1]  # POSITION_TIMEOUT
    # ±100 ms: on a loaded machine (CI on 43133c6 with another process's simulations on the
    # second core) a DM1 stamped 1.092 s after the last status frame that flagged the
    # timeout still carried the DTC: the ECU's clock for the flag and the bus stamps of
    # the two frames differ by its lateness, which reaches tens of ms there (30 ms failed)
    tol = 0.1
    for t, payload in dm1:
        flagged = [tf for tf in timeouts if t - 1.0 - tol <= tf <= t + tol]
        surely = [tf for tf in timeouts if t - 1.0 + tol <= tf <= t - tol]
        active = (520192, 9) in dtcs(payload)
        where = (round(t - frames[0].timestamp, 3), sorted(dtcs(payload)), run.stdout[-800:])
        assert not active or flagged, where  # active: flagged within the second before
        assert active or not surely, where   # flagged well inside that second: active
    # the injected drop happened (the plant dropped its frames), a status after it flagged
    # the position timeout and the DM1 after it carries the DTC (held for a second); the
    # driver's first request is the scenario's t = 0. Function only, as for the fault
    # scenarios: whether the flag comes within the expectation's 15 ms is a figure of a
    # shared machine (two CI runs on a loaded one, the sleep loop at p99 1.5 ms, missed it,
    # once in the log's stamps and once on the driver's clock).
    report = json.loads((tmp_path / "demo.json").read_text())
    assert report["processes"]["plant"]["node"]["faulted_frames"] >= 1
    request_id = db.get_message_by_name("PositionRequest").frame_id
    t_driver = next(m.timestamp for m in frames if m.arbitration_id == request_id)
    assert any(t_driver + 0.4 <= tf <= t_driver + 1.0 for tf in timeouts), run.stdout[-800:]
    assert any(t > t_driver + 0.5 and (520192, 9) in dtcs(p) for t, p in dm1)
    cleared = [(t, p) for t, p in dm1 if not dtcs(p)]
    for _, payload in cleared:  # an empty DM1 has its lamps off
        lamps = db.decode_message("DM1", payload)
        assert lamps["AmberWarningLampStatus"] == 0 and lamps["RedStopLampStatus"] == 0


def test_a_listen_only_ecu_beside_a_live_one_transmits_nothing_and_reports_agreement(
        tmp_path: Path) -> None:
    """On the hub: plant, a controlling ECU, a listen-only ECU and the scenario driver. A
    stock client sees one ECU only: one Address Claimed from 0x20, and ValveCommand frames
    with one alive-counter sequence (a second sender answering the same samples would
    repeat each counter). The listen-only ECU's runner sent 0 frames; it printed its agreement."""
    heard: list[can.Message] = []
    clients: list[tuple[can.BusABC, can.Notifier]] = []

    def listen(port: int) -> None:  # before the nodes: it must hear their claims
        client = can.Bus(interface="socketcand", channel="clutch", host="127.0.0.1", port=port,
                         tcp_tune=True)
        clients.append((client, can.Notifier(client, [heard.append])))

    live_json = tmp_path / "live.json"
    with hub_plant_and_ecu(listen, ("--summary-json", str(live_json))) as (_, bus, procs):
        listen_json, listen_err = tmp_path / "listen.json", tmp_path / "listen.err"
        with listen_err.open("w") as err_file:
            listener = subprocess.Popen(
                [sys.executable, "-m", "ecu", *bus, "--no-realtime", "--listen-only",
                 "--listen-log", str(tmp_path / "listen.log"), "--summary-json", str(listen_json),
                 *ECU_PERTURBED_START],
                stdout=subprocess.PIPE, stderr=err_file, text=True, stdin=subprocess.DEVNULL)
        procs.append(listener)
        deadline = time.monotonic() + 30  # its runner is serving: the scenario may start
        while "ECU running" not in listen_err.read_text() and time.monotonic() < deadline:
            assert listener.poll() is None, listen_err.read_text()[-2000:]
            time.sleep(0.05)
        run = subprocess.run([sys.executable, "-m", "sim_bus", "run", "--realtime", str(SCENARIO),
                              *bus, "--no-realtime"], capture_output=True, text=True, timeout=120)
        assert run.returncode in (0, 1), run.stdout[-2000:] + run.stderr[-2000:]
        code, out, _ = stop(procs.pop())  # the listen-only ECU
        assert code == 0, listen_err.read_text()[-2000:]
        assert stop(procs[1])[0] == 0  # the live ECU: its summary
        for client, notifier in clients:
            notifier.stop()
            client.shutdown()
    summary = json.loads(listen_json.read_text())
    assert summary["runner"]["frames_out"] == 0
    # it decided the samples of the scenario (1.3 s at 1 ms; a loaded machine starts it late)
    assert summary["listen"]["transmitted"] == 0 and summary["listen"]["compared"] > 500
    assert "listen-only: 0 frames transmitted" in out and "agreed with the bus's on" in out
    contract = load_contract()
    claims = [m for m in heard if m.arbitration_id == contract["AddressClaimedECU"].frame_id]
    assert len(claims) == 1
    valve, position = contract["ValveCommand"], contract["ClutchPosition"]
    valves = [m for m in heard if m.arbitration_id == valve.frame_id]
    positions = [m for m in heard if m.arbitration_id == position.frame_id]
    # while the live ECU served, it answered every position sample but those a newer one
    # superseded after its process was held up for more than two periods (the newest is
    # answered): how many those are depends on the machine's load, the sum does not
    assert valves, "the live ECU sent no ValveCommand"
    served = [m for m in positions if valves[0].timestamp <= m.timestamp <= valves[-1].timestamp]
    superseded = json.loads(live_json.read_text())["runner"]["frames_superseded"]
    print(f"live ECU: {len(valves)} ValveCommands, {superseded} samples superseded, "
          f"{len(served)} position frames while it served")
    assert len(valves) + superseded >= 0.97 * len(served) and len(served) > 500
    # one sender: every ValveCommand advances the alive counter by exactly 1 (a second
    # sender would repeat counters, in phase, or break the +1 steps, out of phase)
    counters = [valve.decode(bytes(m.data))["AliveCounter"] for m in valves]
    steps = [(b - a) % 16 for a, b in itertools.pairwise(counters)]
    assert steps and all(step == 1 for step in steps), sorted(set(steps))
    # the log of its would-be frames reads back
    logged = list(can.LogReader(str(tmp_path / "listen.log")))
    assert len(logged) == summary["listen"]["would_be_frames"] - summary["listen"]["not_logged"]
    print(out.strip().splitlines()[1])  # the agreement line, for the record


def test_the_rig_api_tests_pass_against_the_processes_on_the_hub() -> None:
    """``tests/test_rig_api.py``'s clutch_bus tests, run by pytest with --clutch-bus against a
    hub, a plant and an ECU started here."""
    with hub_plant_and_ecu() as (port, _, _):
        test_file = Path(__file__).resolve().parent / "test_rig_api.py"
        out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                              str(test_file), "-m", "clutch_bus",
                              f"--clutch-bus=socketcand:clutch@127.0.0.1:{port}"],
                             capture_output=True, text=True, timeout=180)
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
        assert "1 passed" in out.stdout and "deselected" in out.stdout, out.stdout[-1000:]


def test_the_wait_for_the_nodes_ends_at_once_when_a_node_has_gone() -> None:
    """The demo waits long for the first frames (a first start compiles the kernels), but
    not for a node whose process has exited: the error names it at the first poll, and
    with the plant there it names only the ECU as missing."""
    from sim_bus.realtime_run import RealTimeRunError, wait_for_nodes

    contract = load_contract()
    position = contract["ClutchPosition"]
    sender = can.Bus(interface="virtual", channel="wait-test")
    bus = can.Bus(interface="virtual", channel="wait-test")
    try:
        sender.send(can.Message(arbitration_id=position.frame_id, is_extended_id=True,
                                data=position.encode({"SensorStatus": 0, "PistonPosition": 1.0},
                                                     0)))
        polls: list[float] = []

        def gone() -> str | None:
            polls.append(time.monotonic())
            return "ecu exited with code 1" if len(polls) >= 3 else None

        with pytest.raises(RealTimeRunError) as error:
            wait_for_nodes(bus, contract, 600.0, gone)
        assert str(error.value) == ("no frames from the ECU (ClutchECUStatus): ecu exited "
                                    "with code 1")
        assert len(polls) == 3
        with pytest.raises(RealTimeRunError, match=r"within 0.3 s"):
            wait_for_nodes(bus, contract, 0.3, lambda: None)
    finally:
        sender.shutdown()
        bus.shutdown()


def test_a_real_time_demo_log_replays_to_the_ecus_valve_commands(tmp_path: Path) -> None:
    """``demo --log`` of the Fig. 3 scenario, then ``shadow`` with the same parameters: the
    ECU's decisions depend only on the frames and their receive stamps while it keeps up,
    so every sample agrees when its summary reports no late answer and no watchdog trip.
    On a loaded machine that stalled it, the decisions around a stall depend on when the
    ECU got to the frames, which no log carries, and the replayed ECU's observer hears its
    own decisions (``ecu.listen``): one different command can part the two estimates for
    a while and flip decisions long after the stall. Never more than 10 % disagree (noisy
    runs of 2026-12-14: 97-98 % agreement with 22-140 stalls, as few as 1144 of the 1900
    samples paired; 2026-12-22, under two CPU-bound processes: 98.6 %, 27 samples from 2
    late answers at 12 ms, the first disagreement at 328 ms). Without a counted stall at
    least 99.5 %: on a fresh VM on 2026-12-22, 3 of 19 runs with no late answer, no
    watchdog trip and no missed deadline disagreed on 2-4 of ~1920 samples, the two
    examined an exhaust pulse of HOLD's tracking at 12 mm one sample earlier in the
    replay; the same on the morning's code (b3f7627: 1 of 12). Cause not found; the
    suspect is the order of a frame and a tick that lie within the hub's transit time
    of each other, which the log does not carry."""
    scenario = Path(__file__).resolve().parent.parent / "scenarios" / "fig3-perturbed.yaml"
    log = tmp_path / "demo.log"
    run = subprocess.run([sys.executable, "-m", "sim_bus", "demo", str(scenario), "--out",
                          str(tmp_path), "--log", str(log)], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode in (0, 1), run.stdout[-2000:] + run.stderr[-2000:]
    out = subprocess.run([sys.executable, "-m", "sim_bus", "shadow", str(log), "--scenario",
                          str(scenario), "--report", str(tmp_path / "shadow.json")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads((tmp_path / "shadow.json").read_text())
    ecu = json.loads((tmp_path / "demo-ecu.json").read_text())["node"]
    # the replay compared the run's 1 ms samples: nearly all of them while the ECU kept up;
    # a stalled ECU answers some samples late, after the next one, and those are not paired
    samples = load_scenario(scenario).duration_s / 1e-3
    stalls = ecu["late_answers"] + ecu["watchdog_trips"]
    floor = 0.9 if stalls == 0 else 0.25
    assert report["compared"] > floor * samples, (report["compared"], stalls, ecu)
    if stalls == 0:
        assert report["agreement_pct"] >= 99.5, (report["compared"], report["agreed"],
                                                 report["first_disagreement"])
    else:
        assert report["agreement_pct"] >= 90.0, (report["compared"], report["agreed"], stalls,
                                                 report["first_disagreement"])
    print(out.stdout.strip(), f"(late answers {ecu['late_answers']}, watchdog trips "
          f"{ecu['watchdog_trips']})")

"""The ECU node on the wall-clock runner over python-can's in-process virtual bus: the
frames a truck would see.

The test plays the actuator and the transmission controller with scripted frames and
reads what the ECU sends back (no mocks). Nothing here asserts a wall-clock time.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator

import can
import pytest

from ecu.contract import AliveCounter, BusContract
from ecu.core import EcuCore, warm_up
from ecu.node import EcuNode, Fault
from ecu.params import ParameterSet
from ecu.realtime import WallClock
from ecu.runner import RunnerSummary, WallClockRunner


class Running:
    def __init__(self, runner: WallClockRunner, node: EcuNode, tester: can.BusABC) -> None:
        self.runner = runner
        self.node = node
        self.tester = tester
        self.summary: RunnerSummary | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        self.summary = self.runner.run(duration_s=20.0)

    def stop(self) -> RunnerSummary:
        self.runner.stop_requested = True
        self.thread.join(10)
        assert self.summary is not None
        return self.summary


@pytest.fixture
def ecu(params: ParameterSet, contract: BusContract) -> Iterator[Running]:
    channel = f"test-{uuid.uuid4()}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    tester = can.Bus(interface="virtual", channel=channel)
    warm_up(params)  # as the service does: no JIT compilation inside the timed exchange
    node = EcuNode(EcuCore(params), contract)
    running = Running(WallClockRunner(ecu_bus, node), node, tester)
    running.thread.start()
    wait_for_ticks(running.runner)  # frames sent before a node's start are not for it
    yield running
    running.runner.stop_requested = True
    running.thread.join(10)
    ecu_bus.shutdown()
    tester.shutdown()


def arm(bus: can.BusABC, contract: BusContract, target_mm: float) -> None:
    """Enable 0, then 1: the rising edge that arms the ECU."""
    send(bus, contract, "PositionRequest", {"Enable": 0, "TargetPosition": target_mm}, 0)
    send(bus, contract, "PositionRequest", {"Enable": 1, "TargetPosition": target_mm}, 1)


def send(bus: can.BusABC, contract: BusContract, name: str, values: dict[str, float],
         counter: int | None = None, corrupt: bool = False) -> None:
    data = bytearray(contract.encode(name, values, counter))
    if corrupt:
        data[-1] ^= 0x01
    bus.send(can.Message(arbitration_id=contract[name].frame_id, data=bytes(data),
                         is_extended_id=True))


def receive(bus: can.BusABC, contract: BusContract, name: str,
            timeout: float = 2.0) -> dict[str, float] | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=0.05)
        if msg is not None and msg.arbitration_id == contract[name].frame_id:
            return contract.decode(name, bytes(msg.data))
    return None


def test_each_position_frame_is_answered_with_valves(ecu: Running, contract: BusContract) -> None:
    """Five samples, each answered (the ECU's valve frames: one per sample, and the
    watchdog's closed frames whenever no sample came for 3 ms, which on a loaded machine
    interleave; a sample already superseded by the next when read is not): the supply
    opens towards 5 mm, one alive-counter sequence throughout."""
    counter = AliveCounter()
    arm(ecu.tester, contract, 5.0)
    for _ in range(5):
        send(ecu.tester, contract, "ClutchPosition", {"SensorStatus": 0, "PistonPosition": 0.0},
             counter.next())
        time.sleep(0.001)
    frames = []
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:
        msg = ecu.tester.recv(timeout=0.05)
        if msg is not None and msg.arbitration_id == contract["ValveCommand"].frame_id:
            frames.append(contract.decode("ValveCommand", bytes(msg.data)))
    summary = ecu.stop()
    # each answered, but for a sample superseded by the next while the runner thread was
    # held up longer than a period (a loaded machine): the newest is answered, not both
    assert ecu.node.counters.accepted_samples + summary.frames_superseded == 5
    assert len(frames) >= ecu.node.counters.accepted_samples >= 1
    # 5 mm requested from 0 mm: the supply valve opens, the exhaust stays shut
    assert any(f["SupplyValve"] == 1 for f in frames)
    assert not any(f["ExhaustValve"] for f in frames)
    counters = [int(f["AliveCounter"]) for f in frames]
    assert all((b - a) % 16 == 1 for a, b in itertools.pairwise(counters))


def test_bad_crc_is_not_acted_on_and_is_counted(ecu: Running, contract: BusContract) -> None:
    arm(ecu.tester, contract, 5.0)
    send(ecu.tester, contract, "ClutchPosition", {"SensorStatus": 0, "PistonPosition": 1.0}, 0,
         corrupt=True)
    valves, status = [], []
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:
        msg = ecu.tester.recv(timeout=0.05)
        if msg is None:
            continue
        if msg.arbitration_id == contract["ValveCommand"].frame_id:
            valves.append(contract.decode("ValveCommand", bytes(msg.data)))
        elif msg.arbitration_id == contract["ClutchECUStatus"].frame_id:
            status.append(contract.decode("ClutchECUStatus", bytes(msg.data)))
    # the watchdog's frames only: never an open valve
    assert valves and all((v["SupplyValve"], v["ExhaustValve"]) == (0, 0) for v in valves)
    assert any(int(s["FaultFlags"]) & Fault.POSITION_E2E for s in status)
    ecu.stop()
    assert ecu.node.counters.bad_frames == {"ClutchPosition": 1}
    assert ecu.node.counters.positions == 0


def test_silence_trips_the_watchdog_and_status_shows_it(ecu: Running,
                                                        contract: BusContract) -> None:
    counter = AliveCounter()
    arm(ecu.tester, contract, 5.0)
    while ecu.tester.recv(timeout=0.0) is not None:
        pass  # the closed frames of the wait for the first sample (a loaded machine: many)
    send(ecu.tester, contract, "ClutchPosition", {"SensorStatus": 0, "PistonPosition": 0.0},
         counter.next())
    deadline = time.monotonic() + 2.0
    first = None
    while time.monotonic() < deadline and not (first and first["SupplyValve"]):
        first = receive(ecu.tester, contract, "ValveCommand")  # the answer to the sample
    assert first is not None and first["SupplyValve"] == 1
    # no more position frames: within a few ms the ECU closes the valves by itself
    closed = receive(ecu.tester, contract, "ValveCommand", timeout=1.0)
    assert closed is not None and closed["SupplyValve"] == 0 and closed["ExhaustValve"] == 0
    status = receive(ecu.tester, contract, "ClutchECUStatus", timeout=1.0)
    assert status is not None and int(status["FaultFlags"]) & Fault.POSITION_TIMEOUT
    assert int(status["Mode"]) == 4  # Fault: the ECU holds the valves closed
    ecu.stop()
    assert ecu.node.counters.watchdog_trips == 1


def test_stop_sends_a_final_valves_closed_frame(ecu: Running, contract: BusContract) -> None:
    arm(ecu.tester, contract, 5.0)
    send(ecu.tester, contract, "ClutchPosition", {"SensorStatus": 0, "PistonPosition": 0.0}, 0)
    assert receive(ecu.tester, contract, "ValveCommand") is not None
    while ecu.tester.recv(timeout=0.0) is not None:
        pass
    ecu.stop()
    frames = []
    while (msg := ecu.tester.recv(timeout=0.1)) is not None:
        if msg.arbitration_id == contract["ValveCommand"].frame_id:
            frames.append(contract.decode("ValveCommand", bytes(msg.data)))
    assert frames and frames[-1]["SupplyValve"] == 0 and frames[-1]["ExhaustValve"] == 0


def test_a_faulty_sensor_sample_is_not_used(ecu: Running, contract: BusContract) -> None:
    arm(ecu.tester, contract, 5.0)
    send(ecu.tester, contract, "ClutchPosition", {"SensorStatus": 2, "PistonPosition": 0.0}, 0)
    answer = receive(ecu.tester, contract, "ValveCommand")
    assert answer is not None and answer["SupplyValve"] == 0 and answer["ExhaustValve"] == 0
    status = receive(ecu.tester, contract, "ClutchECUStatus", timeout=1.0)
    assert status is not None and int(status["FaultFlags"]) & Fault.SENSOR_STATUS
    assert int(status["Mode"]) == 4


class FailingBus(can.BusABC):
    """A bus whose sends fail ``send_failures`` times (the first ones), and whose receives
    fail for ever once ``lost``: a TX queue full for a moment, a hub gone."""

    def __init__(self, send_failures: int = 0, lost: bool = False,
                 quiet_when_lost: bool = False) -> None:
        super().__init__(channel="failing")
        self.send_failures = send_failures
        self.lost = lost
        self.quiet_when_lost = quiet_when_lost  # receives just time out (python-can socketcand)
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.lost:
            raise BrokenPipeError(32, "Broken pipe")
        if self.send_failures > 0:
            self.send_failures -= 1
            raise can.CanOperationError("Transmit buffer full")
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.lost and not self.quiet_when_lost:
            raise can.CanOperationError("the socketcand server closed the connection")
        time.sleep(timeout or 0.0)
        return None, False


def test_a_lost_bus_ends_the_run_after_trying_the_safe_frame(params: ParameterSet,
                                                             contract: BusContract) -> None:
    """The hub drops the ECU (a socket reset): after failing for bus_lost_s the run ends
    with the error named, and the valves-closed frame was tried."""
    node = EcuNode(EcuCore(params), contract)
    bus = FailingBus(lost=True)
    summary = WallClockRunner(bus, node, bus_lost_s=0.05).run(duration_s=5.0)
    bus.shutdown()
    assert summary.bus_error is not None and "failing for" in summary.bus_error
    assert summary.rx_errors > 0 and summary.tx_dropped >= 1
    assert node.counters.positions == 0


def test_a_lost_bus_whose_receives_only_time_out_still_ends_the_run(
        params: ParameterSet, contract: BusContract, caplog: pytest.LogCaptureFixture) -> None:
    """With the hub gone python-can's socketcand interface fails every send (a broken
    pipe) while its receives just time out. A receive that brings nothing is no sign of a
    working bus: the run must end after bus_lost_s, with one warning, not one a millisecond
    (it once ran to its --duration writing 1,000 warnings a second, and exited 0)."""
    node = EcuNode(EcuCore(params), contract)
    bus = FailingBus(lost=True, quiet_when_lost=True)
    with caplog.at_level(logging.WARNING, logger="ecu.runner"):
        summary = WallClockRunner(bus, node, bus_lost_s=0.1).run(duration_s=5.0)
    bus.shutdown()
    assert summary.bus_error is not None and "failing for" in summary.bus_error
    assert "Broken pipe" in summary.bus_error and summary.rx_errors == 0
    assert summary.ticks < 1000  # ended after ~0.1 s of a 5 s run, not at its end
    assert sum("bus error" in r.getMessage() for r in caplog.records) == 1


def test_alone_on_the_bus_a_full_transmit_queue_is_not_a_lost_bus(
        params: ParameterSet, contract: BusContract) -> None:
    """An ECU alone on a CAN bus (the actuator not powered yet) gets no acknowledgement:
    every send fails with a full transmit queue while the receives time out. The interface
    is there and the node waits for its partner, valves closed; it does not end the run
    (and get restarted by systemd every second) as it does when the connection is gone."""
    node = EcuNode(EcuCore(params), contract)
    bus = FailingBus(send_failures=10**9)
    summary = WallClockRunner(bus, node, bus_lost_s=0.1).run(duration_s=0.5)
    bus.shutdown()
    assert summary.bus_error is None and summary.tx_dropped > 100


def test_a_transient_transmit_failure_is_retried_not_a_lost_bus(params: ParameterSet,
                                                                contract: BusContract) -> None:
    bus = FailingBus(send_failures=2)
    node = EcuNode(EcuCore(params), contract)
    summary = WallClockRunner(bus, node, bus_lost_s=0.05).run(duration_s=0.2)
    bus.shutdown()
    assert summary.bus_error is None
    assert summary.tx_failures == 2 and summary.tx_dropped == 0
    status_id = contract["ClutchECUStatus"].frame_id
    assert any(m.arbitration_id == status_id for m in bus.sent)  # the first status got through


def test_a_frame_dropped_after_the_retries_is_flagged(params: ParameterSet,
                                                      contract: BusContract) -> None:
    bus = FailingBus(send_failures=3)  # the first frame fails all three attempts
    node = EcuNode(EcuCore(params), contract)
    summary = WallClockRunner(bus, node, bus_lost_s=10.0).run(duration_s=0.1)
    bus.shutdown()
    assert summary.bus_error is None and summary.tx_dropped == 1
    assert node.counters.transmit_failures == 1
    status = [contract.decode("ClutchECUStatus", bytes(m.data)) for m in bus.sent
              if m.arbitration_id == contract["ClutchECUStatus"].frame_id]
    assert any(int(s["FaultFlags"]) & Fault.TRANSMIT for s in status)


def wait_until(condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.001)


def wait_for_ticks(runner: WallClockRunner) -> None:
    """Until the runner's loop has ticked (it has started: a frame sent now is after its
    start, however late a loaded machine ran its thread)."""
    wait_until(lambda: runner.ticks > 0)
    assert runner.ticks > 0, "the runner did not start"


def test_frames_queued_before_the_start_are_dropped_not_answered(
        params: ParameterSet, contract: BusContract) -> None:
    """Frames that queued while the process set itself up are stale when the loop starts:
    answering each would put a burst of ValveCommands for old samples on the bus (93 in one
    millisecond were seen on the hub after a slow start). They are dropped and counted; the
    first frame after the start is answered as usual."""
    channel = f"test-{uuid.uuid4()}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    tester = can.Bus(interface="virtual", channel=channel)
    counter = AliveCounter()
    for _ in range(50):
        send(tester, contract, "ClutchPosition", {"SensorStatus": 0, "PistonPosition": 1.0},
             counter.next())
    node = EcuNode(EcuCore(params), contract)
    runner = WallClockRunner(ecu_bus, node)
    thread = threading.Thread(target=lambda: runner.run(duration_s=20.0), daemon=True)
    thread.start()
    wait_for_ticks(runner)
    send(tester, contract, "ClutchPosition", {"SensorStatus": 0, "PistonPosition": 1.0},
         counter.next())
    wait_until(lambda: node.counters.positions >= 1)
    runner.stop_requested = True
    thread.join(10)
    summary = runner.summary()
    ecu_bus.shutdown()
    tester.shutdown()
    assert summary.frames_before_start == 50 and node.counters.positions == 1


def test_a_remote_frame_is_ignored_not_a_bad_position_frame(
        params: ParameterSet, contract: BusContract) -> None:
    """A remote (RTR) frame carries no data: with the ClutchPosition identifier it is not
    a position frame of the wrong length, and must not raise POSITION_E2E (a DTC against
    the actuator, which did nothing wrong)."""
    channel = f"test-{uuid.uuid4()}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    tester = can.Bus(interface="virtual", channel=channel)
    node = EcuNode(EcuCore(params), contract)
    runner = WallClockRunner(ecu_bus, node)
    thread = threading.Thread(target=lambda: runner.run(duration_s=20.0), daemon=True)
    thread.start()
    wait_for_ticks(runner)
    tester.send(can.Message(arbitration_id=contract["ClutchPosition"].frame_id,
                            is_remote_frame=True, dlc=4, is_extended_id=True))
    wait_until(lambda: runner.remote_frames >= 1)
    runner.stop_requested = True
    thread.join(10)
    summary = runner.summary()
    ecu_bus.shutdown()
    tester.shutdown()
    assert summary.remote_frames == 1
    assert sum(node.counters.bad_frames.values()) == 0
    assert not node.fault_flags() & Fault.POSITION_E2E


class SetClock(WallClock):
    """A clock that reads what the test set."""

    def __init__(self, t_s: float) -> None:
        super().__init__()
        self.t_s = t_s
        self.now = lambda: self.t_s


def test_after_a_stall_of_over_a_second_only_the_newest_samples_are_answered(
        params: ParameterSet, contract: BusContract) -> None:
    """The process stalled for 1.5 s (a paused VM, a debugger): 1500 position frames wait.
    Answering each old sample would put a burst of valve commands for stale positions on the
    bus; the newest samples are answered, the others superseded, also those stamped more
    than 1 s ago (whose stamps the runner does not use as receive times: 500 of them used
    to count as received now, and were each answered)."""
    clock = SetClock(100.0)
    node = EcuNode(EcuCore(params), contract)
    runner = WallClockRunner(FailingBus(), node, clock=clock)
    counter = AliveCounter()
    codec = contract["ClutchPosition"]
    waiting = []
    for k in range(1500):
        t = 100.5 + k * 0.001
        data = codec.encode({"SensorStatus": 0, "PistonPosition": 1.0}, counter.next())
        waiting.append(can.Message(arbitration_id=codec.frame_id, data=data,
                                   is_extended_id=True, timestamp=t + runner._epoch_offset))
    clock.t_s = 100.5 + 1499 * 0.001
    runner._handle_batch(waiting)
    assert runner.frames_superseded >= 1497
    assert 1 <= node.counters.positions <= 3

"""The ECU service on python-can's in-process virtual bus: the frames a truck would see.

The test plays the actuator and the transmission controller with scripted frames and
reads what the ECU sends back (no mocks).
"""

from __future__ import annotations

import itertools
import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest

from ecu.contract import AliveCounter, BusContract
from ecu.core import EcuCore
from ecu.node import EcuNode, Fault
from ecu.params import ParameterSet
from ecu.service import EcuService, ServiceSummary


class Running:
    def __init__(self, service: EcuService, tester: can.BusABC) -> None:
        self.service = service
        self.tester = tester
        self.summary: ServiceSummary | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        self.summary = self.service.run(duration_s=20.0)

    def stop(self) -> ServiceSummary:
        self.service.stop_requested = True
        self.thread.join(10)
        assert self.summary is not None
        return self.summary


@pytest.fixture
def ecu(params: ParameterSet, contract: BusContract) -> Iterator[Running]:
    channel = f"test-{uuid.uuid4()}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    tester = can.Bus(interface="virtual", channel=channel)
    node = EcuNode(EcuCore(params), contract)
    running = Running(EcuService(ecu_bus, node, contract), tester)
    running.thread.start()
    yield running
    running.service.stop_requested = True
    running.thread.join(10)
    ecu_bus.shutdown()
    tester.shutdown()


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
    counter = AliveCounter()
    send(ecu.tester, contract, "PositionRequest", {"Enable": 1, "TargetPosition": 5.0}, 0)
    answers = []
    for _ in range(5):
        send(ecu.tester, contract, "ClutchPosition", {"SensorStatus": 0, "PistonPosition": 0.0},
             counter.next())
        answers.append(receive(ecu.tester, contract, "ValveCommand"))
        time.sleep(0.001)
    assert all(a is not None for a in answers)
    # 5 mm requested from 0 mm: the supply valve opens, the exhaust stays shut
    assert answers[-1] is not None and answers[-1]["SupplyValve"] == 1
    assert answers[-1]["ExhaustValve"] == 0
    counters = [int(a["AliveCounter"]) for a in answers if a is not None]
    assert [(b - a) % 16 for a, b in itertools.pairwise(counters)] == [1] * 4


def test_bad_crc_is_not_answered_and_is_counted(ecu: Running, contract: BusContract) -> None:
    send(ecu.tester, contract, "ClutchPosition", {"SensorStatus": 0, "PistonPosition": 1.0}, 0,
         corrupt=True)
    assert receive(ecu.tester, contract, "ValveCommand", timeout=0.3) is None
    summary = ecu.stop()
    assert summary.bad_frames == 1 and summary.position_frames == 0


def test_silence_trips_the_watchdog_and_status_shows_it(ecu: Running,
                                                        contract: BusContract) -> None:
    counter = AliveCounter()
    send(ecu.tester, contract, "PositionRequest", {"Enable": 1, "TargetPosition": 5.0}, 0)
    send(ecu.tester, contract, "ClutchPosition", {"SensorStatus": 0, "PistonPosition": 0.0},
         counter.next())
    first = receive(ecu.tester, contract, "ValveCommand")
    assert first is not None and first["SupplyValve"] == 1
    # no more position frames: within a few ms the ECU closes the valves by itself
    closed = receive(ecu.tester, contract, "ValveCommand", timeout=1.0)
    assert closed is not None and closed["SupplyValve"] == 0 and closed["ExhaustValve"] == 0
    status = receive(ecu.tester, contract, "ClutchECUStatus", timeout=1.0)
    assert status is not None and int(status["FaultFlags"]) & Fault.POSITION_TIMEOUT
    summary = ecu.stop()
    assert summary.watchdog_trips == 1 and summary.late_cycles >= 3


def test_stop_sends_a_final_valves_closed_frame(ecu: Running, contract: BusContract) -> None:
    send(ecu.tester, contract, "PositionRequest", {"Enable": 1, "TargetPosition": 5.0}, 0)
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
    send(ecu.tester, contract, "PositionRequest", {"Enable": 1, "TargetPosition": 5.0}, 0)
    send(ecu.tester, contract, "ClutchPosition", {"SensorStatus": 2, "PistonPosition": 0.0}, 0)
    answer = receive(ecu.tester, contract, "ValveCommand")
    assert answer is not None and answer["SupplyValve"] == 0 and answer["ExhaustValve"] == 0
    status = receive(ecu.tester, contract, "ClutchECUStatus", timeout=1.0)
    assert status is not None and int(status["FaultFlags"]) & Fault.SENSOR_STATUS


def test_a_lost_bus_ends_the_service_cleanly(params: ParameterSet, contract: BusContract) -> None:
    """The hub drops the ECU (a socket reset): an error is logged, a summary returned."""

    class LostBus(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="lost")

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            raise ConnectionResetError(104, "Connection reset by peer")

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            raise can.CanOperationError("the socketcand server closed the connection")

    service = EcuService(LostBus(), EcuNode(EcuCore(params), contract), contract)
    summary = service.run(duration_s=1.0)
    assert service.bus_error is not None and "closed the connection" in service.bus_error
    assert summary.position_frames == 0


def test_lost_position_frames_keep_the_sample_clock_aligned(params: ParameterSet,
                                                            contract: BusContract) -> None:
    """Alive counter 0, 1, then 5: three samples lost; the core's clock jumps by three."""
    node = EcuNode(EcuCore(params), contract)
    pos = contract["ClutchPosition"]
    for counter in (0, 1, 5):
        node.on_frame(pos.frame_id, pos.encode({"SensorStatus": 0, "PistonPosition": 0.0},
                                               counter))
    assert node.counters.lost_frames == {"ClutchPosition": 3}
    assert node.core.sample_index == 3 + 3

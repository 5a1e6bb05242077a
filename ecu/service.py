"""The ECU service loop: the only ECU code that touches the bus and the clock.

Per received frame: ``EcuNode`` answers each ClutchPosition with a ValveCommand, sent at
once (rx -> tx latency is recorded). Around that, on absolute deadlines t0 + k·1 ms:

* cycle lateness (wake-up time - deadline) is recorded;
* a cycle without a position frame (none for 1.5 sample periods) counts as late;
* the watchdog (armed by the first position frame): when no position frame has arrived
  for ``watchdog_s`` (3 ms by default), a
  valves-closed frame is sent every cycle (no air moves while the ECU is blind) and the
  POSITION_TIMEOUT fault flag is set; control resumes with the next frame;
* no PositionRequest for ``request_timeout_s``: REQUEST_TIMEOUT is flagged, the last
  target is kept;
* every 10 ms the ClutchECUStatus and ObserverEstimates frames.

On stop (SIGINT / SIGTERM) a last valves-closed frame is sent and a summary returned.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass

import can

from ecu.contract import BusContract
from ecu.node import EcuNode, Fault
from ecu.realtime import LatencyRecorder, WallClock

log = logging.getLogger("ecu.service")


@dataclass(frozen=True)
class ServiceSummary:
    cycles: int
    position_frames: int
    late_cycles: int
    watchdog_trips: int
    bad_frames: int
    lost_frames: int
    latency_p50_us: float
    latency_p99_us: float
    latency_max_us: float
    lateness_p99_us: float
    lateness_p999_us: float
    lateness_max_us: float
    realtime: bool

    def as_dict(self) -> dict[str, object]:
        return asdict(self)

    def format(self) -> str:
        return (
            f"ECU summary: {self.cycles} cycles, {self.position_frames} position frames, "
            f"{self.late_cycles} late cycles ({self.watchdog_trips} watchdog trips), "
            f"{self.bad_frames} bad and {self.lost_frames} lost frames\n"
            f"  rx -> tx latency: p50 {self.latency_p50_us:.0f} us, p99 "
            f"{self.latency_p99_us:.0f} us, max {self.latency_max_us:.0f} us\n"
            f"  cycle lateness:   p99 {self.lateness_p99_us:.0f} us, p99.9 "
            f"{self.lateness_p999_us:.0f} us, max {self.lateness_max_us:.0f} us "
            f"({'real-time priority' if self.realtime else 'ordinary scheduling'})")


class EcuService:
    """Runs an ``EcuNode`` on a python-can bus on the wall clock."""

    def __init__(self, bus: can.BusABC, node: EcuNode, contract: BusContract,
                 clock: WallClock | None = None, realtime: bool = False,
                 watchdog_s: float = 0.003, request_timeout_s: float = 0.1) -> None:
        self.bus = bus
        self.node = node
        self.contract = contract
        self.clock = clock or WallClock()
        self.realtime = realtime
        self.period_s = contract["ClutchPosition"].cycle_s
        self.status_every = round(contract["ClutchECUStatus"].cycle_s / self.period_s)
        self.late_s = 1.5 * self.period_s
        self.watchdog_s = watchdog_s
        self.request_timeout_s = request_timeout_s
        self.position_id = contract["ClutchPosition"].frame_id
        self.request_id = contract["PositionRequest"].frame_id
        self.latency = LatencyRecorder()
        self.lateness = LatencyRecorder()
        self.cycles = 0
        self.late_cycles = 0
        self.watchdog_trips = 0
        self.stop_requested = False
        self.bus_error: str | None = None

    def send(self, frame_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=True))

    def run(self, duration_s: float | None = None) -> ServiceSummary:
        """Serve until stopped (or ``duration_s``); a lost bus ends the run with an error
        logged and ``bus_error`` set, never with a traceback."""
        try:
            self._loop(duration_s)
        except (can.CanError, OSError) as exc:
            self.bus_error = f"{type(exc).__name__}: {exc}"
            log.error("the bus failed: %s; stopping", self.bus_error)
        try:
            self.send(*self.node.safe_state_frame())
        except (can.CanError, OSError) as exc:
            log.error("could not send the final valves-closed frame: %s", exc)
        return self.summary()

    def _loop(self, duration_s: float | None) -> None:
        now = self.clock.now
        t0 = now()
        k = 1
        deadline = t0 + self.period_s
        last_position: float | None = None  # the watchdog is armed by the first position frame
        last_request = t0
        blind = False
        end = math.inf if duration_s is None else t0 + duration_s
        while not self.stop_requested and now() < end:
            t = now()
            if t >= deadline:
                self.lateness.add(t - deadline)
                self.cycles += 1
                silent = 0.0 if last_position is None else t - last_position
                if silent > self.late_s:
                    self.late_cycles += 1
                if silent > self.watchdog_s:
                    self.node.faults |= Fault.POSITION_TIMEOUT
                    if not blind:
                        self.watchdog_trips += 1
                        blind = True
                        log.warning("no position frame for %.1f ms: valves closed",
                                    silent * 1e3)
                    self.send(*self.node.safe_state_frame())
                if t - last_request > self.request_timeout_s:
                    self.node.faults |= Fault.REQUEST_TIMEOUT
                if k % self.status_every == 0:
                    for frame in self.node.status_frames():
                        self.send(*frame)
                k += 1
                deadline = t0 + k * self.period_s
                if deadline < t:  # more than a period behind: skip, do not burst
                    k = int((t - t0) / self.period_s) + 1
                    deadline = t0 + k * self.period_s
                continue
            msg = self.bus.recv(timeout=max(deadline - t - self.clock.spin_s, 0.0))
            if msg is None or msg.is_error_frame:
                if self.clock.spin_s and msg is None:
                    self.clock.sleep_until(min(deadline, now() + 50e-6))
                continue
            t_rx = now()
            answers = self.node.on_frame(msg.arbitration_id, bytes(msg.data))
            for frame in answers:
                self.send(*frame)
            if msg.arbitration_id == self.position_id and answers:  # an accepted sample
                self.latency.add(now() - t_rx)
                last_position = t_rx
                blind = False
            elif msg.arbitration_id == self.request_id:
                last_request = t_rx

    def summary(self) -> ServiceSummary:
        p50, p99 = self.latency.percentiles_us(50, 99)
        l99, l999 = self.lateness.percentiles_us(99, 99.9)
        c = self.node.counters
        return ServiceSummary(
            cycles=self.cycles, position_frames=c.positions, late_cycles=self.late_cycles,
            watchdog_trips=self.watchdog_trips, bad_frames=sum(c.bad_frames.values()),
            lost_frames=sum(c.lost_frames.values()), latency_p50_us=p50, latency_p99_us=p99,
            latency_max_us=self.latency.maximum * 1e6, lateness_p99_us=l99,
            lateness_p999_us=l999, lateness_max_us=self.lateness.maximum * 1e6,
            realtime=self.realtime)

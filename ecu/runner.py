"""The wall-clock runner: the one place that touches the bus and the clock.

It serves any clock-free node (the ECU, the plant emulator, the scenario driver) the same
way: wait for a frame or the node's next deadline, hand the frame (with its receive time)
or the tick (with the time) to the node, send what comes back.

* Deadlines are absolute, t0 + k·period. When a deadline is due, the frames already
  received are handed over first (a stalled process finds them waiting, and their receive
  times say when they came), then the tick, with its deadline's time (a sample source keeps
  its grid however late the process wakes); its lateness is recorded.
* One stall policy: on waking, the deadlines more than two periods old are skipped and
  counted (``missed_deadlines``), the (at most two) others served at once: a wake-up a
  little over a period late loses no tick, a stall is never made up by a burst.
* Receive time: the interface's timestamp (SocketCAN's kernel stamp, the hub's send stamp),
  mapped onto this clock (``epoch_offset``); the runner's own clock where the interface
  gives none.
* Transmit: a failed send is retried (``tx_attempts``), counted, and reported to the node
  (``transmit_failed``); a bus whose sends or receives fail without a pause for
  ``bus_lost_s`` is lost: the node's last frames (the ECU's valves-closed) are tried and
  the run ends with ``bus_error`` set. Error frames are counted, never handed to the node.
* rx -> tx latency: from a frame's receive time to the end of sending the node's answer
  (so the time a frame waited in the socket counts).
"""

from __future__ import annotations

import errno
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Protocol

import can

from ecu.contract import Frame
from ecu.realtime import LatencyRecorder, WallClock

log = logging.getLogger("ecu.runner")


class Node(Protocol):
    """A clock-free node: time comes in with every call.

    ``on_frame`` gets the frame's receive time ``t_s`` (when it reached the interface) and
    ``now_s``, when the node handles it and its answer goes out (later than ``t_s`` when the
    frame waited, for example in a stalled process; None: the same).
    """

    period_s: float

    def on_frame(self, frame_id: int, data: bytes, t_s: float,
                 now_s: float | None = None) -> list[Frame]: ...

    def on_tick(self, t_s: float) -> list[Frame]: ...  # t_s: the tick's deadline

    def on_stop(self, t_s: float) -> list[Frame]: ...


class NodeHalt(Exception):
    """A failure of a node's own model that no layer may survive for it: the emulated plant
    left its physical domain (``sim_bus.plant.PlantDivergedError``). The J1939 layer, which
    otherwise loses the frame and serves on, lets it through, so that it ends the run in
    virtual time and the process on the wall clock, with its message; the ECU node never
    raises it (nothing ends the ECU)."""


SAMPLE_ID_MASK = 0x03FFFFFF  # a 29-bit identifier without its 3 priority bits


def superseded(received: Sequence[tuple[float, int]], now: float, period: float,
               samples: frozenset[int]) -> list[bool]:
    """Which of the frames a node could not read in time are superseded: ``received`` holds
    each frame's (receive time, identifier) in bus order, ``now`` and ``period`` are in the
    same unit, ``samples`` the identifiers without their priority bits (``& SAMPLE_ID_MASK``)
    of the periodic samples the node reads, each of which a newer one replaces (the ECU's
    ClutchPosition and PressureSensor, the actuator's ValveCommand; a recording node: none).

    A sample is superseded when it waited longer than two periods (a real backlog, not a
    frame a busy machine handed over a period late) and a later one of its identifier waits
    too, as in a CAN controller's receive mailbox: after a stall the node reads the newest
    sample, not every stale one (answering each put ~150 valve commands for old samples on
    the bus after a 150 ms stall, moving the piston 1.3 mm). Nothing else is ever superseded:
    not a request, a claim, a transport packet, a PositionRequest (its Enable edge arms the
    ECU), nor anything a recording node sees."""
    if not samples:
        return [False] * len(received)
    last_of: dict[int, int] = {}  # the newest of each identifier without its priority
    for i, (_, frame_id) in enumerate(received):
        last_of[frame_id & SAMPLE_ID_MASK] = i
    return [now - t > 2 * period and (key := frame_id & SAMPLE_ID_MASK) in samples
            and last_of[key] != i for i, (t, frame_id) in enumerate(received)]


def connection_gone(exc: BaseException) -> bool:
    """A failure that says the bus itself is gone (the hub's socket closed, the interface
    down), not a moment's trouble (a full transmit queue: alone on a CAN bus nobody
    acknowledges, and the node waits for its partner)."""
    return isinstance(exc, ConnectionError) or getattr(exc, "errno", None) in (
        errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF)


def epoch_offset(now_s: float, grid_s: float = 1e-4) -> float:
    """Unix time minus this clock, rounded up to a whole ``grid_s`` (0.1 ms, the nodes'
    integration step): receive stamps mapped with it keep their phase within the step, so a
    node's ticks of a frame are those a replay of the bus log computes (at most 0.1 ms
    earlier than the exact mapping, never later than now)."""
    return math.ceil((time.time() - now_s) / grid_s) * grid_s


class BusLostError(RuntimeError):
    """The bus failed without a pause for longer than the runner tolerates."""


@dataclass(frozen=True)
class RunnerSummary:
    """What the runner measured, in microseconds where it is a time."""

    ticks: int
    missed_deadlines: int
    frames_in: int
    frames_out: int
    error_frames: int
    rx_errors: int
    tx_failures: int
    tx_dropped: int
    bus_state: str
    latency_p50_us: float
    latency_p99_us: float
    latency_max_us: float
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_p999_us: float
    lateness_max_us: float
    realtime: bool
    bus_error: str | None
    #: frames that had queued before the runner started (while the process set itself up),
    #: dropped unanswered: a node joins the bus when it starts
    frames_before_start: int = 0
    #: remote (RTR) frames: they carry no data, no node here answers one; ignored
    remote_frames: int = 0
    #: samples that waited longer than two periods and had a newer one of their identifier
    #: waiting too (after a stall): not handled (``superseded``)
    frames_superseded: int = 0
    #: the node's own failure that ended the run (a ``NodeHalt``: the emulated plant
    #: diverged), "Type: message"; None when it ran until stopped
    node_halted: str | None = None

    def as_dict(self) -> dict[str, object]:
        """JSON-ready: a figure the run could not measure (no latency of a node that
        answers nothing) is None, not NaN, which strict JSON readers refuse."""
        return {k: None if isinstance(v, float) and math.isnan(v) else v
                for k, v in asdict(self).items()}

    def format_timing(self) -> str:
        latency = ("  rx -> tx latency: none (this node answers no frame)\n"
                   if math.isnan(self.latency_p50_us) else
                   f"  rx -> tx latency: p50 {self.latency_p50_us:.0f} us, p99 "
                   f"{self.latency_p99_us:.0f} us, max {self.latency_max_us:.0f} us\n")
        return (f"{latency}"
                f"  tick lateness:    p50 {self.lateness_p50_us:.0f} us, p99 "
                f"{self.lateness_p99_us:.0f} us, p99.9 {self.lateness_p999_us:.0f} us, max "
                f"{self.lateness_max_us:.0f} us; {self.missed_deadlines} missed deadlines of "
                f"{self.ticks + self.missed_deadlines} "
                f"({'real-time priority' if self.realtime else 'ordinary scheduling'})\n"
                f"  bus: {self.frames_in} frames in, {self.frames_out} out, {self.error_frames} "
                f"error frames, {self.remote_frames} remote frames, {self.frames_before_start} "
                f"dropped as queued before the start, {self.frames_superseded} superseded, "
                f"{self.rx_errors} receive errors, "
                f"{self.tx_failures} failed sends ({self.tx_dropped} frames dropped), state "
                f"{self.bus_state}")


class WallClockRunner:
    """Runs one ``Node`` on a python-can bus on the wall clock."""

    def __init__(self, bus: can.BusABC, node: Node, clock: WallClock | None = None,
                 realtime: bool = False, bus_lost_s: float = 1.0, tx_attempts: int = 3,
                 drain_max: int = 256) -> None:
        self.bus = bus
        self.node = node
        self.clock = clock or WallClock()
        self.realtime = realtime
        self.period_s = node.period_s
        self.bus_lost_s = bus_lost_s
        self.tx_attempts = tx_attempts
        self.drain_max = drain_max
        self.latency = LatencyRecorder()
        self.lateness = LatencyRecorder()
        self.ticks = 0
        self.missed_deadlines = 0
        self.frames_in = 0
        self.frames_out = 0
        self.error_frames = 0
        self.remote_frames = 0
        self.frames_before_start = 0
        self.frames_superseded = 0
        self.rx_errors = 0
        self.tx_failures = 0
        self.tx_dropped = 0
        self.stop_requested = False
        self.bus_error: str | None = None
        self.node_halted: str | None = None
        self._failing_since: float | None = None
        self._connection_gone = False  # the last failure said the bus itself is gone
        self._epoch_offset = epoch_offset(self.clock.now())
        self._t0 = self.clock.now()
        self._transmit_failed: Callable[[int], None] | None = getattr(node, "transmit_failed", None)
        #: the periodic samples the node reads, a newer one replacing an unread older one
        self._samples: frozenset[int] = getattr(node, "sample_ids", frozenset())
        #: called after every tick (the service's sd_notify heartbeat); must be quick
        self.after_tick: Callable[[], None] | None = None

    # ----------------------------------------------------------------- the loop
    def run(self, duration_s: float | None = None, start_at: float | None = None) -> RunnerSummary:
        """Serve until stopped (or ``duration_s``); a lost bus ends the run with an error
        logged and ``bus_error`` set, never with a traceback. ``start_at`` (this runner's
        clock): the time of the first deadline, t0, when it is agreed with other processes."""
        try:
            self._loop(duration_s, start_at)
        except BusLostError as exc:
            self.bus_error = str(exc)
            log.error("the bus failed: %s; stopping", self.bus_error)
        except NodeHalt as exc:  # the node's model failed: no stop frame from it either
            self.node_halted = f"{type(exc).__name__}: {exc}"
            log.error("the node stopped: %s", self.node_halted)
            return self.summary()
        for frame in self.node.on_stop(self.clock.now()):
            if not self._send(frame, raise_when_lost=False):
                log.error("could not send the last frame 0x%08X", frame[0])
        return self.summary()

    def _loop(self, duration_s: float | None, start_at: float | None = None) -> None:
        now = self.clock.now
        period = self.period_s
        t0 = now() if start_at is None else start_at
        self._t0 = t0
        self._epoch_offset = epoch_offset(now())
        self._drop_waiting()
        k = 0
        deadline = t0
        end = math.inf if duration_s is None else t0 + duration_s
        while not self.stop_requested:
            t = now()
            if t >= end:
                break
            if t >= deadline:
                behind = math.floor((t - deadline) / period) - 1
                if behind > 0:  # deadlines more than two periods old: skipped, never a burst
                    self.missed_deadlines += behind
                    k += behind
                    deadline = t0 + k * period
                self._drain()
                self.lateness.add(now() - deadline)
                self.ticks += 1
                self._send_all(self.node.on_tick(deadline))
                if self.after_tick is not None:
                    self.after_tick()
                k += 1
                deadline = t0 + k * period
                continue
            msg = self._recv(max(deadline - t - self.clock.spin_s, 0.0))
            if msg is not None:
                t = now()
                t_rx = self._receive_time(msg, t)
                if t - t_rx <= period:
                    self._handle(msg, t_rx)  # the usual case: a fresh frame, answered at once
                else:  # a stale frame: others came with it (the process was held up)
                    self._handle_batch([msg])
            elif self.clock.spin_s:
                self.clock.sleep_until(min(deadline, now() + 50e-6))

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            msg = self.bus.recv(timeout=timeout)
        except (can.CanError, OSError) as exc:
            self.rx_errors += 1
            self._trouble(exc)
            time.sleep(min(self.period_s, 0.001))  # no busy loop on a failing bus
            return None
        # a frame came: the bus works; a receive that times out also shows the interface
        # alive, unless the last failure said the connection is gone (with the hub gone
        # socketcand's receives just time out while every send breaks its pipe)
        if msg is not None or not self._connection_gone:
            self._failing_since = None
            self._connection_gone = False
        return msg

    def _drop_waiting(self, limit: int = 100_000) -> None:
        """Drop the frames that queued before the loop started (opening the bus, setting up
        the process): answering them would put a burst of commands for stale samples on the
        bus (93 ValveCommands in one millisecond were seen after a slow start), and a
        claim among them would be heard only after it. A node joins the bus when it starts;
        what it missed before, it never saw."""
        for _ in range(limit):
            msg = self._recv(0.0)
            if msg is None:
                return
            self.frames_before_start += 1

    def _drain(self) -> None:
        """Hand over the frames that are already waiting (bounded)."""
        self._handle_batch([])

    def _handle_batch(self, waiting: list[can.Message]) -> None:
        """``waiting`` and the frames already queued behind them (bounded), less the
        samples superseded by a newer one after a stall (``superseded``)."""
        for _ in range(self.drain_max):
            msg = self._recv(0.0)
            if msg is None:
                break
            waiting.append(msg)
        if not waiting:
            return
        now = self.clock.now()
        # a frame stamped more than 1 s ago is handed over as received now (its stamp is
        # not trusted for the node's clock), but it is old all the same: after a stall of
        # over 1 s a newer sample supersedes it, as after a shorter one (mapped to now, the
        # ~1000 samples of the stall's first part were each answered, in a burst)
        ages = [self._sent_at(m, now) for m in waiting]
        stamps = [self._trusted(t, now) for t in ages]
        skip = superseded([(t, m.arbitration_id) for t, m in zip(ages, waiting, strict=True)],
                          now, self.period_s, self._samples)
        for msg, t_rx, stale in zip(waiting, stamps, skip, strict=True):
            if stale:
                self.frames_superseded += 1
            else:
                self._handle(msg, t_rx)

    def _handle(self, msg: can.Message, t_rx: float | None = None) -> None:
        if msg.is_error_frame:
            self.error_frames += 1
            return
        if msg.is_remote_frame:  # no data: not a frame of the contract with a bad length
            self.remote_frames += 1
            return
        now = self.clock.now()
        t_rx = self._receive_time(msg, now) if t_rx is None else t_rx
        if t_rx < self._t0:  # sent before this node joined the bus (a hub delivers a new
            self.frames_before_start += 1  # client's first frames late, with their stamps)
            return
        self.frames_in += 1
        answers = self.node.on_frame(msg.arbitration_id, bytes(msg.data), t_rx, now)
        if answers:
            self._send_all(answers)
            self.latency.add(self.clock.now() - t_rx)

    def _receive_time(self, msg: can.Message, now: float) -> float:
        """The interface's timestamp on this clock, or now when it has none we can trust."""
        return self._trusted(self._sent_at(msg, now), now)

    def _sent_at(self, msg: can.Message, now: float) -> float:
        """When the frame was stamped on this clock, however long ago, for judging what
        superseded it; now when it has no stamp (0) or one in the future."""
        t = msg.timestamp - self._epoch_offset
        return t if msg.timestamp > 0.0 and t <= now else now

    @staticmethod
    def _trusted(sent_s: float, now: float) -> float:
        """A stamp (``_sent_at``) as a receive time: now when it is more than 1 s old."""
        return sent_s if sent_s >= now - 1.0 else now

    # ----------------------------------------------------------------- sending
    def _send_all(self, frames: list[Frame]) -> None:
        for frame in frames:
            self._send(frame)

    def _send(self, frame: Frame, raise_when_lost: bool = True) -> bool:
        frame_id, data = frame
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=True)
        error: Exception | None = None
        for _ in range(self.tx_attempts):
            try:
                self.bus.send(msg, timeout=0.0005)
            except (can.CanError, OSError) as exc:
                error = exc
                self.tx_failures += 1
                continue
            self.frames_out += 1
            self._failing_since = None
            return True
        self.tx_dropped += 1
        if self._transmit_failed is not None:
            self._transmit_failed(frame_id)
        assert error is not None
        if raise_when_lost:
            self._trouble(error)
        return False

    def _trouble(self, exc: Exception) -> None:
        """A failed send or receive: the bus is lost once failures last ``bus_lost_s``."""
        now = self.clock.now()
        self._connection_gone = connection_gone(exc)
        if self._failing_since is None:
            self._failing_since = now
            log.warning("bus error: %s: %s", type(exc).__name__, exc)
        elif now - self._failing_since > self.bus_lost_s:
            raise BusLostError(f"{type(exc).__name__}: {exc} (failing for "
                               f"{now - self._failing_since:.1f} s)")

    # ----------------------------------------------------------------- figures
    def summary(self) -> RunnerSummary:
        p50, p99 = self.latency.percentiles_us(50, 99)
        l50, l99, l999 = self.lateness.percentiles_us(50, 99, 99.9)
        try:
            state = str(self.bus.state.name).lower()
        except (AttributeError, NotImplementedError, can.CanError, OSError):
            state = "unknown"
        return RunnerSummary(
            ticks=self.ticks, missed_deadlines=self.missed_deadlines, frames_in=self.frames_in,
            frames_out=self.frames_out, error_frames=self.error_frames, rx_errors=self.rx_errors,
            tx_failures=self.tx_failures, tx_dropped=self.tx_dropped, bus_state=state,
            latency_p50_us=p50, latency_p99_us=p99, latency_max_us=self.latency.maximum * 1e6,
            lateness_p50_us=l50, lateness_p99_us=l99, lateness_p999_us=l999,
            lateness_max_us=self.lateness.maximum * 1e6, realtime=self.realtime,
            bus_error=self.bus_error, frames_before_start=self.frames_before_start,
            remote_frames=self.remote_frames, frames_superseded=self.frames_superseded,
            node_halted=self.node_halted)

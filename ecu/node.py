"""The ECU node: frames in with their receive time, a periodic tick, frames out.

Clock-free. The caller (``ecu.runner``'s wall-clock runner, or the virtual-time
co-simulation) hands in each received frame with the time it was received and calls
``on_tick`` every sample period with the time; the node answers with the frames to send.
Time, safety and every fault reaction live here, so virtual time runs exactly the code that
real time runs. Every frame goes through the bus contract; nothing here packs bytes.

Frames in (rules and flags in ``ecu.safety``):

* unknown identifier, or a frame of the contract the ECU does not read: ignored, counted;
* wrong length, bad CRC, a signal outside its DBC range, a repeated alive counter (judged
  with the receive times, so a gap of 16 frames or more is not a repeat): dropped, counted,
  flagged; such a frame is never acted on and never refreshes a timeout;
* ClutchPosition: the sensor status, the stroke range and the rate limit are checked; an
  accepted sample goes to the observer at its receive time and is answered with the
  controller's ValveCommand (closed unless armed and enabled); a rejected sample is
  answered with valves closed, counted and flagged, and still advances the ECU's clock;
* PositionRequest: target and enable; an accepted one refreshes the request timeout and
  drives arming (Enable 0, then 1: armed);
* PressureSensor: range and status checked; a reading is used for
  ``pressure_expiry_samples`` sample periods.

Every tick: the watchdog (no accepted sample for ``watchdog_s``: valves closed every tick
until the samples return), the request timeout, and on their own cycles
(GenMsgCycleTime) ClutchECUStatus and ObserverEstimates; DM1 (``ecu.diagnostics``) every
1 s and at once when the active DTCs change, and on a J1939 Request for it.

On a J1939 network (``ecu.j1939.J1939Node``) the node decides "valves closed" while it may
not transmit (its address claim still waiting to stand), and latches ADDRESS_LOST when the
address is lost: from then on nothing it decides reaches the bus.

Time: integration ticks are whole 0.1 ms of the node's clock, from the receive times
quantised to whole microseconds (half a tick rounds up), counted from the node's first
event. A frame's answer is timed at the frame's receive time when it is handled within one
sample period of it (the usual case: the observer's transport delay covers the fixed
latency), else at the time it is handled (a stalled process). So while the ECU keeps up,
its decisions depend only on the frames and their receive times: a replay of a bus log
reproduces them exactly (``sim_bus shadow``).

Anything that goes wrong inside (an exception, an estimate that diverged) puts the node in
FAULT: valves closed at once, the observer reset at the next good sample, disarmed; the
node keeps serving. Every valve state the node puts on the bus goes into the observer's
valve delay line.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field, fields

from ecu.contract import AliveCounter, AliveCounterMonitor, BusContract, Frame, FrameError, RangeError
from ecu.controller import Mode
from ecu.core import EcuCore
from ecu.diagnostics import Dm1Reporter
from ecu.j1939 import PGN_DM1
from ecu.params import SafetyParams, check_sample_period
from ecu.runner import SAMPLE_ID_MASK
from ecu.safety import (
    AirLeakMonitor,
    Fault,
    NotFollowingMonitor,
    PositionPlausibility,
    ResponseMonitor,
    Verdict,
    fault_names,
)

log = logging.getLogger("ecu.node")
LOG_BURST = 5        # log lines of one kind ...
LOG_PERIOD_S = 10.0  # ... per this much of the node's time
NO_FAULT = Fault(0)  # built once: constructing an IntFlag costs a microsecond

__all__ = ["EcuNode", "Fault", "Frame", "NodeCounters"]


@dataclass
class NodeCounters:
    """What the node has seen and done, for the service summary and for tests."""

    positions: int = 0            # ClutchPosition frames that passed E2E
    accepted_samples: int = 0
    requests: int = 0             # accepted PositionRequest frames
    unknown_frames: int = 0       # identifiers the DBC does not know
    ignored_frames: int = 0       # frames of the contract that are not for the ECU
    bad_frames: Counter[str] = field(default_factory=Counter)    # CRC, length, range
    lost_frames: Counter[str] = field(default_factory=Counter)   # alive-counter gaps
    stale_frames: Counter[str] = field(default_factory=Counter)  # repeated counters
    rejected_samples: Counter[str] = field(default_factory=Counter)  # by fault name
    watchdog_trips: int = 0
    request_timeouts: int = 0
    internal_errors: int = 0
    divergences: int = 0
    not_following: int = 0
    air_leaks: int = 0            # times AIR_LEAK was raised (once a hold: it has hysteresis)
    no_response: int = 0          # times NO_RESPONSE was latched
    refused_armings: int = 0      # arming edges refused: the reading had not moved since
    armings: int = 0
    latched_faults: int = 0
    transmit_failures: int = 0
    dm1_sent: int = 0
    address_lost: int = 0
    late_answers: int = 0         # frames handled more than a sample period after receipt

    def as_dict(self) -> dict[str, object]:
        """Plain JSON-ready values (``dataclasses.asdict`` would mangle the Counters)."""
        return {f.name: dict(v) if isinstance(v := getattr(self, f.name), Counter) else v
                for f in fields(self)}

    def format(self) -> str:
        rejected = sum(self.rejected_samples.values())
        return (f"{self.positions} position frames, {self.accepted_samples} samples accepted, "
                f"{rejected} rejected, {sum(self.bad_frames.values())} bad, "
                f"{sum(self.lost_frames.values())} lost and "
                f"{sum(self.stale_frames.values())} stale frames; {self.requests} requests, "
                f"{self.armings} armings; {self.watchdog_trips} watchdog trips, "
                f"{self.request_timeouts} request timeouts, {self.latched_faults} latched faults "
                f"({self.divergences} diverged, {self.internal_errors} internal, "
                f"{self.not_following} not following, {self.no_response} no response; "
                f"{self.refused_armings} armings refused); {self.air_leaks} air leaks")


class EcuNode:
    """One ECU on a bus: position samples in, valve commands (and status) out."""

    def __init__(self, core: EcuCore, contract: BusContract,
                 safety: SafetyParams | None = None) -> None:
        self.core = core
        self.contract = contract
        params = core.params
        self.safety = safety or params.safety
        core.set_limits(self.safety)  # the bounds of the estimates' check in every step
        self.valve_codec = contract["ValveCommand"]
        self.status_codec = contract["ClutchECUStatus"]
        self.estimates_codec = contract["ObserverEstimates"]
        self.position_codec = contract["ClutchPosition"]
        self.request_codec = contract["PositionRequest"]
        self.pressure_codec = contract["PressureSensor"]
        self.period_s = self.position_codec.cycle_s
        check_sample_period(params, self.period_s, "the DBC's ClutchPosition cycle time")
        self._handlers = {
            self.position_codec.name: self._on_position,
            self.request_codec.name: self._on_request,
            self.pressure_codec.name: self._on_pressure,
        }
        self._monitors = {name: AliveCounterMonitor() for name in self._handlers}
        #: the periodic samples a newer one replaces unread after a stall
        #: (``ecu.runner.superseded``); never a PositionRequest, whose Enable edge arms
        self.sample_ids = frozenset(c.frame_id & SAMPLE_ID_MASK
                                    for c in (self.position_codec, self.pressure_codec))
        self._valve_counter = AliveCounter()
        self._status_counter = AliveCounter()
        self.stroke_m = params.actuator.stroke_m
        self.h = params.simulation.integration_step_s
        self._h_us = round(self.h * 1e6)
        self._origin_tick = 0
        self._ticks_of: tuple[float, int] = (math.nan, 0)  # the last (time, tick) of _ticks
        a = params.actuator
        self.plausibility = PositionPlausibility(self.safety, self.stroke_m, self.period_s)
        self.not_following = NotFollowingMonitor(
            self.safety, max(a.supply_delay_s, a.exhaust_delay_s) + params.observer.transport_delay_s,
            self.core.observer.physics)
        self.air_leak = AirLeakMonitor(self.safety, self.period_s,
                                       params.actuator.ambient_pressure_pa)
        self.air_leak_now = False
        self.response = ResponseMonitor(self.safety, self.stroke_m)
        self.injection_gain_kg_m2 = params.observer.l_m_kg_m2  # eq. (8d)'s l_m
        self.actuator_timeout_s = a.command_timeout_s
        self.counters = NodeCounters()
        # time
        self.t_origin: float | None = None
        self._sample_tick = 0
        self._command_tick = 0
        self._last_valve_t: float | None = None
        self.not_following_now = False
        self._next_status = 0
        self._next_estimates = 0
        self.status_period_s = self.status_codec.cycle_s
        self.estimates_period_s = self.estimates_codec.cycle_s
        # safety state
        self.armed = False
        self.arm_ready = False          # an accepted Enable = 0 since the last disarm
        self.latched = NO_FAULT         # latched faults, until the next arming edge
        self.events = NO_FAULT          # flags raised since the last status frame
        self.blind = False              # the watchdog holds the valves closed
        self.request_timed_out = False
        self.sample_rejected: Fault = NO_FAULT  # why the last sample was rejected
        self.reset_pending = False      # the observer starts afresh at the next good sample
        self.last_position_t: float | None = None
        self.last_request_t: float | None = None
        self.target_m = 0.0
        self.request_enable = False
        self.p_a_reading: tuple[float, float] | None = None  # (Pa, receive time)
        self._pending_slots = 0         # sample periods since the last accepted sample
        self.supply = self.exhaust = False  # the valve state last put on the bus
        self.last_valve_t: float | None = None  # when the last ValveCommand went out
        self._log_state: dict[str, tuple[float, int, int]] = {}
        self._last_status_events = NO_FAULT
        self.dm1 = Dm1Reporter(contract)
        self.address_ok = True          # J1939: the node's claim stands (see on_address)

    # ----------------------------------------------------------------- time
    def _start(self, t_s: float) -> None:
        if self.t_origin is None:
            self.t_origin = t_s
            self._origin_tick = self._absolute_tick(t_s)
            self._ticks_of = (math.nan, 0)

    def _absolute_tick(self, t_s: float) -> int:
        """The integration tick of ``t_s`` on the node's clock: whole microseconds, then
        whole ticks, half a tick rounding up (the same on every machine and in a replay)."""
        return (round(t_s * 1e6) + self._h_us // 2) // self._h_us

    def _ticks(self, t_s: float) -> int:
        if t_s != self._ticks_of[0]:  # a sample and its answer usually share the time
            self._ticks_of = (t_s, self._absolute_tick(t_s) - self._origin_tick)
        return self._ticks_of[1]

    def sample_tick(self, t_s: float) -> int:
        """The integration tick (whole 0.1 ms since the node's first event) of a sample
        received at ``t_s``, never before the previous sample's."""
        self._sample_tick = max(self._sample_tick, self._ticks(t_s))
        return self._sample_tick

    def command_tick(self, t_s: float) -> int:
        """The integration tick of a valve state put on the bus at ``t_s``, never before the
        previous one's: the observer's valve delay line only moves forward."""
        self._command_tick = max(self._command_tick, self._ticks(t_s))
        return self._command_tick

    def _before_valves(self, now_s: float) -> None:
        """Before a valve state goes out at ``now_s``: if the last one went out longer ago
        than the actuator's command timeout (this node was stalled), the actuator has closed
        its valves at that timeout; the observer's delay line hears that too."""
        last = self._last_valve_t
        if (last is not None and now_s - last > self.actuator_timeout_s
                and (self.supply or self.exhaust)):
            t_close = last + self.actuator_timeout_s
            self.core.observer.command(self.command_tick(t_close), False, False)
            self.not_following.commanded(t_close, False, False)
            self.supply = self.exhaust = False
        self._last_valve_t = now_s

    # ----------------------------------------------------------------- frames in
    def on_frame(self, frame_id: int, data: bytes, t_s: float,
                 now_s: float | None = None) -> list[Frame]:
        """Handle one frame received at ``t_s`` [s] and handled at ``now_s`` (when the answer
        goes out; default ``t_s``); return the frames to send in answer."""
        self._start(t_s)
        # the answer's time: the receive time while the node keeps up (see the module doc)
        now = t_s if now_s is None or now_s - t_s <= self.period_s else now_s
        if now != t_s:
            self.counters.late_answers += 1
        try:
            return self._on_frame(frame_id, data, t_s, now)
        except Exception as exc:  # nothing inside ends the ECU: FAULT, valves closed, serve on
            return self._internal_error(exc, now)

    def _on_frame(self, frame_id: int, data: bytes, t_s: float, now: float) -> list[Frame]:
        codec = self.contract.by_frame_id(frame_id)
        if codec is None:
            self.counters.unknown_frames += 1
            return []
        handler = self._handlers.get(codec.name)
        if handler is None:
            self.counters.ignored_frames += 1
            return []
        try:
            values = codec.decode(data, check_range=True)
        except FrameError as exc:
            self.counters.bad_frames[codec.name] += 1
            if codec is self.position_codec:
                self.events |= Fault.POSITION_E2E
            elif codec is self.request_codec:
                self.events |= (Fault.REQUEST_INVALID if isinstance(exc, RangeError)
                                else Fault.REQUEST_E2E)
            else:
                self.events |= Fault.PRESSURE_SENSOR
            return []
        step = self._monitors[codec.name].update(int(values["AliveCounter"]), t_s, codec.cycle_s)
        if step < 0:
            self.counters.stale_frames[codec.name] += 1
            if codec is self.position_codec:
                self.events |= Fault.POSITION_E2E
            elif codec is self.request_codec:
                self.events |= Fault.REQUEST_E2E
            return []
        if step > 0:
            self.counters.lost_frames[codec.name] += step
        return handler(values, t_s, step + 1, now)

    def _on_request(self, values: dict[str, int | float], t_s: float, _slots: int,
                    _now: float) -> list[Frame]:
        target_m = values["TargetPosition"] * 1e-3
        if not 0.0 <= target_m <= self.stroke_m:
            self.counters.bad_frames[self.request_codec.name] += 1
            self.events |= Fault.REQUEST_INVALID
            return []
        self.counters.requests += 1
        self.last_request_t = t_s
        self.request_timed_out = False
        enable = bool(values["Enable"])
        self.target_m = target_m
        self.request_enable = enable
        if not enable:
            self.armed = False
            self.arm_ready = True
        elif not self.armed and self.arm_ready and self.response.stuck_at_m is not None:
            self.arm_ready = False  # a new edge is needed, and the reading must move first
            self.counters.refused_armings += 1
            self._log(t_s, "refused", logging.ERROR,
                      "not armed: NO_RESPONSE (or ESTIMATE_DIVERGED, the estimate off a reading "
                      "that stood) was raised at a reading of %.3f mm and every reading since "
                      "has stayed within %.3f mm of it (a reading out of that band, or an ECU "
                      "restart, clears it)",
                      self.response.stuck_at_m * 1e3, self.safety.no_response_band_m * 1e3)
        elif not self.armed and self.arm_ready:
            self.armed = True
            self.arm_ready = False
            self.latched = NO_FAULT
            self.counters.armings += 1
            if self.sample_rejected & Fault.IMPLAUSIBLE_POSITION:
                self.plausibility.resync()  # an operator's explicit edge re-synchronises
            self._log(t_s, "armed", logging.INFO, "armed (Enable 0 -> 1)")
        return []

    def _on_pressure(self, values: dict[str, int | float], t_s: float, _slots: int,
                     _now: float) -> list[Frame]:
        p_pa = values["PressureA"] * 1e3
        lim = self.safety
        if values["SensorStatus"] != 0 or not lim.pressure_min_pa <= p_pa <= lim.pressure_max_pa:
            self.events |= Fault.PRESSURE_SENSOR
            self.p_a_reading = None
        else:
            self.p_a_reading = (p_pa, t_s)
        return []

    def _stop_load_n(self, y_m: float) -> float:
        """The load the lower end stop may carry, φ(0)ᵀθ̂ [N], near it
        (``ResponseMonitor.at_lower_stop``); 0 elsewhere, where the monitor does not use it
        (the load call costs ~1 µs)."""
        if not self.response.at_lower_stop(y_m):
            return 0.0
        observer = self.core.observer
        return observer.physics.load.force(0.0, observer.state.theta)

    def _injected_force_n(self, y_m: float, step_s: float) -> float:
        """What the observer's output injection added to m̂_A over its last step of
        ``step_s`` [s], as force at the reading y [N] (``ResponseMonitor``):
        Δm = Δt·l_m/V_A(y)·(ẏ - v̂), eq. (8d) as ``kernels.observer_steps`` integrates it,
        with v̂ after the step (a review summed the kernel's own term every 0.1 ms: within
        13 N over a trip, with or without frame loss)."""
        observer = self.core.observer
        physics = observer.physics
        dm_kg = (step_s * self.injection_gain_kg_m2 / physics.volume_a(y_m)
                 * (observer.ydot_m_s - observer.state.v_m_s))
        return physics.mass_force_n(y_m, dm_kg)

    def _pressure_now(self, t_s: float) -> float | None:
        """The pressure reading, while it is younger than ``pressure_expiry_samples`` periods."""
        if self.p_a_reading is None:
            return None
        p_pa, t_read = self.p_a_reading
        if t_s - t_read > self.safety.pressure_expiry_samples * self.period_s + 1e-9:
            self.p_a_reading = None
            self.events |= Fault.PRESSURE_SENSOR
            return None
        return p_pa

    def _on_position(self, values: dict[str, int | float], t_s: float, slots: int,
                     now: float) -> list[Frame]:
        self.counters.positions += 1
        tick = self.sample_tick(t_s)
        y_m = values["PistonPosition"] * 1e-3
        self._pending_slots += slots
        reason = NO_FAULT
        if values["SensorStatus"] != 0:
            reason = Fault.SENSOR_STATUS
        else:
            verdict = self.plausibility.check(y_m, slots)
            if verdict is Verdict.REJECT:
                reason = Fault.IMPLAUSIBLE_POSITION
            elif verdict is Verdict.RESYNC:  # a steady new track: take it, but disarm
                self._log(t_s, "resync", logging.ERROR, "position re-synchronised after "
                          "%.0f ms of implausible samples (%s): observer reset, disarmed",
                          self.safety.position_resync_s * 1e3, self.plausibility.why)
                self._latch(Fault.IMPLAUSIBLE_POSITION)
        if reason:
            self.sample_rejected = reason
            self.events |= reason
            self.counters.rejected_samples[reason.name or "?"] += 1
            return [self._closed(now, Mode.FAULT)]
        self.sample_rejected = NO_FAULT
        self.counters.accepted_samples += 1
        self.last_position_t = t_s
        if self.blind:
            self.not_following.gap()
        elif self._pending_slots > 1:
            self.not_following.gap(self._pending_slots - 1)
        self.blind = False
        if self.reset_pending:
            self.core.reset()
            self.reset_pending = False
            self.response.restart()
        self.response.moved(y_m)
        p_a = self._pressure_now(t_s)
        control = self.armed and self.request_enable and self.address_ok
        if not control:
            self.response.restart()
        self.core.set_request(self.target_m, control)
        self._before_valves(now)
        step_s = self._pending_slots * self.period_s  # the time this observer step covers
        out = self.core.step(y_m, tick, p_a, self._pending_slots, self.command_tick(now))
        self._pending_slots = 0
        why = self.core.step_divergence()  # core.diverged(self.safety), from the step
        if why is not None:
            self.counters.divergences += 1
            # ŷ walked off a reading that stood while the ECU controlled: as after
            # NO_RESPONSE, no re-arming until the reading moves
            standing = (self.core.step_left_the_reading()
                        and self.response.mark_stuck_if_standing(y_m))
            self._log(t_s, "diverged", logging.ERROR,
                      "estimate diverged (%s): valves closed, observer reset, disarmed%s", why,
                      "; the reading had not moved: no re-arming until it does" if standing
                      else "")
            self._latch(Fault.ESTIMATE_DIVERGED)
            return [self._closed(now, Mode.FAULT)]
        observer = self.core.observer
        p_b_pa = self.core.sample_p_b_pa  # observer.p_b_pa, from the sample step
        self.not_following_now = self.not_following.check(
            t_s, observer.ydot_m_s, y_m, observer.state.m_a_kg, p_b_pa, observer.state.theta,
            self.target_m if control else None)
        if self.not_following_now:
            if not self.latched & Fault.NOT_FOLLOWING:
                self.counters.not_following += 1
                self._log(t_s, "not_following", logging.ERROR,
                          "the piston moves at %.3f m/s where no commanded air can push it: "
                          "not following, valves closed, disarmed", self.core.observer.ydot_m_s)
            self._latch(Fault.NOT_FOLLOWING, reset=False)
            return [self._closed(now, Mode.FAULT)]
        if control and self.response.check(
                y_m, observer.state.y_m,
                observer.physics.air_force_n(y_m, observer.state.m_a_kg, p_b_pa),
                self._stop_load_n(y_m), self._injected_force_n(y_m, step_s)):
            self.counters.no_response += 1
            self._log(t_s, "no_response", logging.ERROR,
                      "the reading stayed within %.3f mm of %.3f mm while the air force on the "
                      "piston changed by %.0f N and the observer's estimate left it by %.2f mm "
                      "more: no response (sensor stuck, piston jammed or a valve that does not "
                      "open), valves closed, disarmed", self.safety.no_response_band_m * 1e3,
                      y_m * 1e3, self.response.force_change_n, self.response.growth_m * 1e3)
            self._latch(Fault.NO_RESPONSE)
            return [self._closed(now, Mode.FAULT)]
        leaking = self.air_leak.update(t_s, self.target_m, control, y_m, p_b_pa, out.supply,
                                       out.exhaust)
        if leaking:
            if not self.air_leak_now:
                self.counters.air_leaks += 1
                lim = self.safety
                self._log(t_s, "air_leak", logging.WARNING,
                          "the supply was open in %d of the %d samples of the last %.0f ms to "
                          "hold %.2f mm, the exhaust closed: air is leaving chamber A (exhaust "
                          "valve stuck open or a leak); control goes on",
                          self.air_leak.supply_samples, len(self.air_leak.window),
                          lim.air_leak_window_s * 1e3, self.target_m * 1e3)
            self.events |= Fault.AIR_LEAK
        self.air_leak_now = leaking
        return [self._valve_frame(out.supply, out.exhaust, now)]

    # ----------------------------------------------------------------- ticks
    def on_tick(self, t_s: float) -> list[Frame]:
        """The periodic tick at ``t_s`` [s] (every sample period): timeouts and status."""
        self._start(t_s)
        try:
            return self._on_tick(t_s)
        except Exception as exc:
            return self._internal_error(exc, t_s)

    def _on_tick(self, t_s: float) -> list[Frame]:
        assert self.t_origin is not None
        out: list[Frame] = []
        lim = self.safety
        since = self.last_position_t if self.last_position_t is not None else self.t_origin
        if t_s - since > lim.watchdog_s:
            self.events |= Fault.POSITION_TIMEOUT
            if not self.blind:
                self.blind = True
                if self.last_position_t is not None:  # not the wait for the first sample
                    self.counters.watchdog_trips += 1
                    self._log(t_s, "watchdog", logging.WARNING,
                              "no accepted position sample for %.1f ms: valves closed",
                              (t_s - since) * 1e3)
            # the valves-closed frame of the period, unless a rejected sample's answer
            # (closed) went out in it: samples that keep coming but are rejected would
            # else double the ValveCommand rate on the bus
            answered = (self.last_valve_t is not None and not (self.supply or self.exhaust)
                        and t_s - self.last_valve_t < self.period_s - 1e-6)
            if not answered:
                out.append(self._closed(t_s, Mode.FAULT))
        since = self.last_request_t if self.last_request_t is not None else self.t_origin
        if t_s - since > lim.request_timeout_s and not self.request_timed_out:
            self.request_timed_out = True
            self.counters.request_timeouts += 1
            self.events |= Fault.REQUEST_TIMEOUT
            if lim.request_timeout_action == "close" and (self.armed or self.request_enable):
                self._log(t_s, "request_timeout", logging.WARNING,
                          "no accepted PositionRequest for %.0f ms: valves closed, disarmed",
                          (t_s - since) * 1e3)
                self._latch(Fault.REQUEST_TIMEOUT, reset=False)
                self.request_enable = False
                if not out:
                    out.append(self._closed(t_s, Mode.FAULT))
        self.dm1.observe(t_s, self.fault_flags(), self.latched)  # before the status clears events
        if self.dm1.due(t_s) and self.address_ok:  # not while the claim is pending: the
            out.append(self.dm1_frame(t_s))          # layer would swallow it, due in 1 s
        elapsed = t_s - self.t_origin + 1e-9
        if elapsed >= self._next_status * self.status_period_s:
            out.append(self.status_frame())
            self._next_status = math.floor(elapsed / self.status_period_s) + 1
        if elapsed >= self._next_estimates * self.estimates_period_s:
            out.append(self.estimates_frame())
            self._next_estimates = math.floor(elapsed / self.estimates_period_s) + 1
        return out

    def on_request(self, pgn: int, t_s: float) -> list[Frame] | None:
        """A J1939 Request for ``pgn``: DM1 is answered at once; None for any other PGN."""
        if pgn == PGN_DM1:
            self.dm1.observe(t_s, self.fault_flags(), self.latched)
            return [self.dm1_frame(t_s)]
        return None

    def on_address(self, allowed: bool, t_s: float, why: str) -> None:
        """From ``J1939Node``: whether the node's frames reach the bus. Not allowed: valves
        closed in every decision (the actuator closes them at its command timeout). A lost
        address (given up, or moved to another) latches ADDRESS_LOST: disarmed."""
        self._start(t_s)
        self.address_ok = allowed
        if why.startswith("address lost"):  # given up, or moving: disarmed either way
            self.counters.address_lost += 1
            then = ("transmitting nothing more; the actuator closes the valves at its command "
                    "timeout" if why.endswith("Cannot Claim") else
                    "disarmed until an Enable 0 -> 1 edge reaches the new address")
            self._log(t_s, "address", logging.ERROR, "J1939 %s: %s", why, then)
            self._latch(Fault.ADDRESS_LOST, reset=False)

    def transmit_failed(self, frame_id: int) -> None:
        """The runner could not send a frame (after its retries): flag and count it; the
        events a lost status frame carried go into the next one."""
        self.events |= Fault.TRANSMIT
        if frame_id == self.status_codec.frame_id:
            self.events |= self._last_status_events
        self.counters.transmit_failures += 1

    def on_stop(self, t_s: float) -> list[Frame]:
        """The last word: both valves closed (encoded directly should the observer fail)."""
        self._start(t_s)
        try:
            return [self._closed(t_s, Mode.OFF)]
        except Exception as exc:
            self._log(t_s, "internal", logging.ERROR, "internal error at stop", exc_info=exc)
            return [self._encode_valves(False, False)]

    # ----------------------------------------------------------------- faults
    def _log(self, t_s: float, kind: str, level: int, msg: str, *args: object,
             exc_info: BaseException | None = None) -> None:
        """Log, at most ``LOG_BURST`` lines of a kind per ``LOG_PERIOD_S`` of the node's time
        (a fault storm must not flood the log, nor block on it); the next line says how
        many were left out."""
        window_start, count, suppressed = self._log_state.get(kind, (t_s, 0, 0))
        if t_s - window_start >= LOG_PERIOD_S:
            window_start, count = t_s, 0
        if count >= LOG_BURST:
            self._log_state[kind] = (window_start, count, suppressed + 1)
            return
        if suppressed:
            msg += f" ({suppressed} more like this not logged)"
        log.log(level, msg, *args, exc_info=exc_info)
        self._log_state[kind] = (window_start, count + 1, 0)

    def _latch(self, fault: Fault, reset: bool = True) -> None:
        """A latched fault: disarm (re-arming needs an Enable 0 -> 1 edge), flag it until then."""
        if not self.latched & fault:
            self.counters.latched_faults += 1
        self.latched |= fault
        self.events |= fault
        self.armed = False
        self.arm_ready = False
        if reset:
            self.reset_pending = True

    def _internal_error(self, exc: Exception, t_s: float) -> list[Frame]:
        self.counters.internal_errors += 1
        self._log(t_s, "internal", logging.ERROR,
                  "internal error #%d: valves closed, observer reset, disarmed",
                  self.counters.internal_errors, exc_info=exc)
        self._latch(Fault.INTERNAL)
        try:
            return [self._closed(t_s, Mode.FAULT)]
        except Exception:  # the delay line itself failed: still send the safe frame
            return [self._encode_valves(False, False)]

    @property
    def forcing(self) -> bool:
        """The valves are held closed by a fault condition that is present now."""
        return bool(self.blind or self.sample_rejected or self.reset_pending
                    or self.not_following_now or not self.address_ok
                    or (self.request_timed_out and self.latched & Fault.REQUEST_TIMEOUT))

    def mode(self) -> Mode:
        """What the status frame reports: Fault while a fault holds the valves closed,
        Disarmed until an arming edge, Off while not enabled, else the controller's mode."""
        if self.forcing:
            return Mode.FAULT
        if not self.armed:
            return Mode.OFF if self.arm_ready else Mode.DISARMED
        if not self.request_enable:
            return Mode.OFF
        return self.core.last.mode

    def fault_flags(self) -> Fault:
        """Active conditions, latched faults and the flags raised since the last status."""
        active = int(self.latched) | int(self.events) | int(self.sample_rejected)
        if self.blind:
            active |= Fault.POSITION_TIMEOUT.value
        if self.request_timed_out:
            active |= Fault.REQUEST_TIMEOUT.value
        return Fault(active) if active else NO_FAULT

    # ----------------------------------------------------------------- frames out
    def _encode_valves(self, supply: bool, exhaust: bool) -> Frame:
        data = self.valve_codec.encode({"SupplyValve": int(supply), "ExhaustValve": int(exhaust)},
                                       self._valve_counter.next())
        return self.valve_codec.frame_id, data

    def _valve_frame(self, supply: bool, exhaust: bool, now_s: float) -> Frame:
        """A ValveCommand going out at ``now_s`` (already in the observer's delay line)."""
        self.supply, self.exhaust = supply, exhaust
        self.last_valve_t = now_s
        self.not_following.commanded(now_s, supply, exhaust)
        return self._encode_valves(supply, exhaust)

    def _closed(self, now_s: float, mode: Mode) -> Frame:
        """Both valves closed, going out at ``now_s``, put into the observer's delay line."""
        self._before_valves(now_s)
        self.core.command_closed(self.command_tick(now_s), mode)
        return self._valve_frame(False, False, now_s)

    def status_frame(self) -> Frame:
        """ClutchECUStatus: mode, fault flags (then cleared of the raised events), estimates."""
        state = self.core.observer.state  # ŷ and v̂ only: not all of core.estimates()
        flags = self.fault_flags()
        data = self.status_codec.encode({
            "Mode": int(self.mode()), "FaultFlags": int(flags),
            "EstimatedPosition": _finite(state.y_m * 1e3),
            "EstimatedVelocity": _finite(state.v_m_s),
        }, self._status_counter.next(), saturate=True)
        self._last_status_events, self.events = self.events, NO_FAULT
        return self.status_codec.frame_id, data

    def dm1_frame(self, t_s: float) -> Frame:
        """DM1 of the DTCs active now (longer than 8 bytes with two or more: a BAM)."""
        self.dm1.sent_at(t_s)
        self.counters.dm1_sent += 1
        return self.dm1.codec.frame_id, self.dm1.payload()

    def estimates_frame(self) -> Frame:
        est = self.core.estimates()
        theta = (*est.theta, 0.0, 0.0)
        data = self.estimates_codec.encode({
            "EstPressureA": _finite(est.p_a_pa * 1e-3), "EstPressureB": _finite(est.p_b_pa * 1e-3),
            "EstTheta1": _finite(theta[0]), "EstTheta2": _finite(theta[1]),
            "EstDamping": _finite(est.d_n_s_per_m),
        }, saturate=True)
        return self.estimates_codec.frame_id, data

    def describe_faults(self) -> str:
        return ", ".join(fault_names(self.fault_flags())) or "none"


def _finite(value: float) -> float:
    """A diagnostic value as the frame can carry it (0 for a non-finite estimate, which the
    divergence check has already flagged)."""
    return value if math.isfinite(value) else 0.0

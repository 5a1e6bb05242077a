"""The ECU's protocol layer: CAN frames in, CAN frames out, over ``EcuCore``.

Clock-free: the caller (the real-time service or the virtual-time co-simulation) hands in
each received frame and sends what comes back (a ValveCommand for each ClutchPosition), and
asks for ``status_frames`` on their 10 ms cycle. Every frame goes through the bus contract
(CRC and alive counter checked, values scaled); nothing here packs bytes.

Reaction to bad input, frame by frame (the ECU never stops on a bad frame):

* unknown identifier: ignored, counted;
* wrong length or bad CRC: the frame is dropped, counted, and the matching fault flag set;
* an alive counter that skips or repeats: counted (a repeat is dropped as stale); lost
  position samples advance the core's sample clock, so the observer's valve delays stay
  aligned with the actuator's;
* a sensor status other than OK, or a position outside the stroke: that sample is not fed
  to the observer; the ECU answers with both valves closed and sets the fault flag.

Fault flags (ClutchECUStatus.FaultFlags) latch from one status frame to the next.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from enum import IntFlag

from ecu.contract import AliveCounter, AliveCounterMonitor, BusContract, FrameError
from ecu.controller import Mode
from ecu.core import EcuCore

Frame = tuple[int, bytes]


class Fault(IntFlag):
    POSITION_TIMEOUT = 1 << 0
    POSITION_E2E = 1 << 1
    REQUEST_TIMEOUT = 1 << 2
    REQUEST_E2E = 1 << 3
    IMPLAUSIBLE_POSITION = 1 << 4
    SENSOR_STATUS = 1 << 5
    ESTIMATE_DIVERGED = 1 << 6


@dataclass
class NodeCounters:
    """What the node has seen, for the service summary and for tests."""

    positions: int = 0
    requests: int = 0
    unknown_frames: int = 0   # identifiers the DBC does not know
    ignored_frames: int = 0   # frames of the contract that are not for the ECU
    bad_frames: Counter[str] = field(default_factory=Counter)
    lost_frames: Counter[str] = field(default_factory=Counter)
    stale_frames: Counter[str] = field(default_factory=Counter)
    rejected_samples: int = 0


class EcuNode:
    """One ECU on a bus: position samples in, valve commands (and status) out."""

    def __init__(self, core: EcuCore, contract: BusContract) -> None:
        self.core = core
        self.contract = contract
        self.valve_codec = contract["ValveCommand"]
        self.status_codec = contract["ClutchECUStatus"]
        self.estimates_codec = contract["ObserverEstimates"]
        self._handlers = {
            contract["ClutchPosition"].frame_id: self._on_position,
            contract["PositionRequest"].frame_id: self._on_request,
            contract["PressureSensor"].frame_id: self._on_pressure,
        }
        self._monitors = {name: AliveCounterMonitor()
                          for name in ("ClutchPosition", "PositionRequest", "PressureSensor")}
        self._valve_counter = AliveCounter()
        self._status_counter = AliveCounter()
        self.stroke_m = core.params.actuator.stroke_m
        self.faults = Fault(0)
        self.counters = NodeCounters()
        self.p_a_measured_pa: float | None = None
        self.samples = 0
        self.last_sample_rejected = False

    # ----------------------------------------------------------------- frames in
    def on_frame(self, frame_id: int, data: bytes) -> list[Frame]:
        """Handle one received frame; return the frames to send in answer."""
        codec = self.contract.by_frame_id(frame_id)
        handler = self._handlers.get(codec.frame_id) if codec is not None else None
        if codec is None:
            self.counters.unknown_frames += 1
            return []
        if handler is None:
            self.counters.ignored_frames += 1
            return []
        try:
            values = codec.decode(data)
        except FrameError:
            self.counters.bad_frames[codec.name] += 1
            if codec.name == "ClutchPosition":
                self.faults |= Fault.POSITION_E2E
            elif codec.name == "PositionRequest":
                self.faults |= Fault.REQUEST_E2E
            return []
        monitor = self._monitors[codec.name]
        step = monitor.update(int(values["AliveCounter"]))
        if step < 0:
            self.counters.stale_frames[codec.name] += 1
            return []
        if step > 0:
            self.counters.lost_frames[codec.name] += step
            if codec.name == "ClutchPosition":
                self.core.skip_samples(step)
        return handler(values)

    def _on_request(self, values: dict[str, float]) -> list[Frame]:
        self.counters.requests += 1
        self.core.set_request(values["TargetPosition"] * 1e-3, bool(values["Enable"]))
        return []

    def _on_pressure(self, values: dict[str, float]) -> list[Frame]:
        self.p_a_measured_pa = values["PressureA"] * 1e3 if values["SensorStatus"] == 0 else None
        return []

    def _on_position(self, values: dict[str, float]) -> list[Frame]:
        self.counters.positions += 1
        y_m = values["PistonPosition"] * 1e-3
        supply = exhaust = False
        self.last_sample_rejected = True
        if values["SensorStatus"] != 0:
            self.faults |= Fault.SENSOR_STATUS
            self.counters.rejected_samples += 1
        elif not -0.5e-3 <= y_m <= self.stroke_m + 0.5e-3:
            self.faults |= Fault.IMPLAUSIBLE_POSITION
            self.counters.rejected_samples += 1
        else:
            out = self.core.step(y_m, self.p_a_measured_pa)
            supply, exhaust = out.supply, out.exhaust
            self.last_sample_rejected = False
        self.samples += 1
        return [self.valve_frame(supply, exhaust)]

    # ----------------------------------------------------------------- frames out
    def valve_frame(self, supply: bool, exhaust: bool) -> Frame:
        data = self.valve_codec.encode({"SupplyValve": int(supply), "ExhaustValve": int(exhaust)},
                                       self._valve_counter.next())
        return self.valve_codec.frame_id, data

    def safe_state_frame(self) -> Frame:
        """Both valves closed: sent on shutdown and when samples stop arriving."""
        return self.valve_frame(False, False)

    def status_frames(self) -> list[Frame]:
        """ClutchECUStatus and ObserverEstimates, sent by the caller on their 10 ms cycle."""
        est = self.core.estimates()
        mode = Mode.FAULT if self.last_sample_rejected else est.mode
        status = self.status_codec.encode({
            "Mode": int(mode), "FaultFlags": int(self.faults),
            "EstimatedPosition": est.y_m * 1e3, "EstimatedVelocity": est.v_m_s,
        }, self._status_counter.next(), saturate=True)
        theta = (*est.theta, 0.0, 0.0)
        estimates = self.estimates_codec.encode({
            "EstPressureA": est.p_a_pa * 1e-3, "EstPressureB": est.p_b_pa * 1e-3,
            "EstTheta1": theta[0], "EstTheta2": theta[1], "EstDamping": est.d_n_s_per_m,
        }, saturate=True)
        self.faults = Fault(0)
        return [(self.status_codec.frame_id, status), (self.estimates_codec.frame_id, estimates)]

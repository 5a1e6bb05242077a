"""The scenario driver: the transmission controller of a scenario, as a clock-free node.

Every 10 ms (PositionRequest's GenMsgCycleTime) it sends the scenario's request; arming as
the scenario's ``arm`` says (``sim_bus.scenario``: auto, manual, rearm). It records what it
sees on the bus, so that the expectations are judged from the bus: every ValveCommand and
ClutchECUStatus frame with its time, and in real time (``record_trace``) a trace row at each PlantTruth frame,
judged on the true position it carries.

Times in the records are seconds from the driver's first tick (the scenario's t = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ecu.contract import AliveCounter, BusContract, Frame, FrameError
from ecu.controller import Mode
from sim_bus.faults import FaultInjector
from sim_bus.scenario import Scenario
from sim_bus.trace import TraceBuilder


@dataclass
class BusRecord:
    """What the driver saw: (t_s, supply, exhaust) and (t_s, mode, fault flags)."""

    valves: list[tuple[float, bool, bool]] = field(default_factory=list)
    status: list[tuple[float, int, int]] = field(default_factory=list)
    requests_sent: int = 0


class ScenarioDriver:
    """PositionRequest frames from a scenario; a record of the bus."""

    def __init__(self, scenario: Scenario, contract: BusContract, record_trace: bool = False,
                 injector: FaultInjector | None = None) -> None:
        self.scenario = scenario
        self.request_codec = contract["PositionRequest"]
        self.period_s = self.request_codec.cycle_s
        self.injector = injector
        self.record_trace = record_trace
        self._counter = AliveCounter()
        self._codecs = {contract[n].frame_id: contract[n] for n in (
            "ValveCommand", "ClutchECUStatus", "ClutchPosition", "PlantTruth", "ObserverEstimates")}
        self._trace_only = {contract[n].frame_id for n in
                            ("ClutchPosition", "PlantTruth", "ObserverEstimates")}
        self.t_start: float | None = None
        self.record = BusRecord()
        self.trace = TraceBuilder()
        self._seen: dict[str, float] = {}
        self._enabled_since: float | None = None  # first Enable = 1 sent after an Enable = 0
        self._rearm = False

    def _t(self, t_s: float) -> float:
        """Seconds since the first tick (the scenario's t = 0)."""
        if self.t_start is None:
            self.t_start = t_s
        return t_s - self.t_start

    def on_tick(self, t_s: float) -> list[Frame]:
        t = self._t(t_s)
        if t >= self.scenario.duration_s - 1e-9:
            return []
        target_mm, enable = self.scenario.request_at(t)
        first = self.record.requests_sent == 0
        if self.scenario.arm != "manual" and (first or (self._rearm and enable)):
            enable = False
            self._rearm = False
        if not enable:
            self._enabled_since = None
        elif self._enabled_since is None:
            self._enabled_since = t
        self.record.requests_sent += 1
        data = self.request_codec.encode({"Enable": int(enable), "TargetPosition": target_mm},
                                         self._counter.next())
        if self.injector is not None:  # real time: the faults this driver can produce itself
            out = self.injector.outgoing("driver", self.request_codec.frame_id, data, t)
            if out is None:
                return []
            data = out[1]
        return [(self.request_codec.frame_id, data)]

    def on_frame(self, frame_id: int, data: bytes, t_s: float,
                 now_s: float | None = None) -> list[Frame]:
        codec = self._codecs.get(frame_id)
        if (codec is None or (frame_id in self._trace_only and not self.record_trace)
                or self.t_start is None):  # before the first tick: not the scenario's yet
            return []
        try:
            v = codec.decode(data)
        except FrameError:
            return []
        t = self._t(t_s)
        name = codec.name
        if name == "ValveCommand":
            supply, exhaust = bool(v["SupplyValve"]), bool(v["ExhaustValve"])
            self.record.valves.append((t, supply, exhaust))
            self._seen.update(supply=float(supply), exhaust=float(exhaust))
        elif name == "ClutchECUStatus":
            mode = int(v["Mode"])
            self.record.status.append((t, mode, int(v["FaultFlags"])))
            self._seen.update(mode=float(mode), y_hat_m=v["EstimatedPosition"] * 1e-3,
                              v_hat_m_s=v["EstimatedVelocity"])
            if (self.scenario.arm == "rearm" and mode == Mode.DISARMED
                    and self._enabled_since is not None
                    and t > self._enabled_since + 2 * self.period_s):
                self._rearm = True
        elif name == "ClutchPosition":
            self._seen["y_measured_m"] = v["PistonPosition"] * 1e-3
        elif name == "ObserverEstimates":
            self._seen.update(p_a_hat_pa=v["EstPressureA"] * 1e3, p_b_hat_pa=v["EstPressureB"] * 1e3,
                              theta1_hat=v["EstTheta1"], theta2_hat=v["EstTheta2"],
                              d_hat=v["EstDamping"])
        else:  # PlantTruth: a trace row, judged on the true position
            self.trace.add({
                **self._seen, "t_s": t, "target_m": self.scenario.target_at(t) * 1e-3,
                "y_m": v["TruePosition"] * 1e-3, "v_m_s": v["TrueVelocity"],
                "p_a_pa": v["TruePressureA"] * 1e3, "p_b_pa": v["TruePressureB"] * 1e3})
        return []

    def on_stop(self, t_s: float) -> list[Frame]:
        return []



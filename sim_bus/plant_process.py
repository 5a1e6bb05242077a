"""The plant emulator on the wall clock: the one place the plant side touches bus and clock.

The plant integrates at 0.1 ms, kept up with real time: at each absolute deadline
t0 + k·1 ms it is advanced to that instant and the sensor frames of the sample are sent
(ClutchPosition; PlantTruth every 10 ms; PressureSensor when fitted). A ValveCommand frame
is applied as it arrives: the plant is first advanced to the integration tick at or after
the arrival, so the valve delays run from the moment the command reached the actuator.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import can

from ecu.realtime import LatencyRecorder, WallClock
from sim_bus.plant import ClutchPlant
from sim_bus.plant_node import PlantNode

log = logging.getLogger("sim_bus.plant")


@dataclass(frozen=True)
class PlantSummary:
    samples: int
    valve_frames: int
    bad_frames: int
    late_samples: int
    lateness_p99_us: float
    lateness_max_us: float

    def format(self) -> str:
        return (f"plant summary: {self.samples} samples sent, {self.valve_frames} valve "
                f"frames applied, {self.bad_frames} bad frames, {self.late_samples} samples "
                f"sent > 0.5 ms late; lateness p99 {self.lateness_p99_us:.0f} us, max "
                f"{self.lateness_max_us:.0f} us")


class PlantProcess:
    def __init__(self, bus: can.BusABC, node: PlantNode, clock: WallClock | None = None) -> None:
        self.bus = bus
        self.node = node
        self.plant: ClutchPlant = node.plant
        self.clock = clock or WallClock()
        self.period_s = node.plant.params.sensor.sample_period_s
        self.h = node.plant.dt
        self.lateness = LatencyRecorder()
        self.late_samples = 0
        self.stop_requested = False
        self.bus_error: str | None = None

    def _advance_to(self, t_rel: float) -> None:
        tick = math.ceil(t_rel / self.h - 1e-9)
        if tick > self.plant.tick:
            self.plant.do_step(self.plant.t, (tick - self.plant.tick) * self.h)

    def run(self, duration_s: float | None = None) -> PlantSummary:
        """Serve until stopped (or ``duration_s``); a lost bus ends the run with an error
        logged, never with a traceback."""
        try:
            self._loop(duration_s)
        except (can.CanError, OSError) as exc:
            self.bus_error = f"{type(exc).__name__}: {exc}"
            log.error("the bus failed: %s; stopping", self.bus_error)
        p99 = self.lateness.percentiles_us(99)[0]
        return PlantSummary(samples=self.node.samples, valve_frames=self.node.valve_frames,
                            bad_frames=self.node.bad_frames, late_samples=self.late_samples,
                            lateness_p99_us=p99, lateness_max_us=self.lateness.maximum * 1e6)

    def _loop(self, duration_s: float | None) -> None:
        now = self.clock.now
        t0 = now()
        k = 0
        end = math.inf if duration_s is None else duration_s
        while not self.stop_requested:
            deadline = t0 + k * self.period_s
            t = now()
            if t >= deadline:
                if k * self.period_s >= end:
                    break
                if t - deadline > 2 * self.period_s:  # stalled: skip, do not burst
                    missed = int((t - deadline) / self.period_s)
                    self.late_samples += missed
                    k += missed
                    continue
                self._advance_to(k * self.period_s)
                for frame_id, data in self.node.sample_frames():
                    self.bus.send(can.Message(arbitration_id=frame_id, data=data,
                                              is_extended_id=True))
                late = now() - deadline
                self.lateness.add(late)
                if late > 0.5 * self.period_s:
                    self.late_samples += 1
                k += 1
                continue
            msg = self.bus.recv(timeout=max(deadline - t - self.clock.spin_s, 0.0))
            if msg is None or msg.is_error_frame:
                continue
            if msg.arbitration_id == self.node.valve_codec.frame_id:
                self._advance_to(now() - t0)
                self.node.on_frame(msg.arbitration_id, bytes(msg.data))

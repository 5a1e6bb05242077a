"""The plant emulator's protocol layer: valve frames in, sensor (and truth) frames out."""

from __future__ import annotations

from ecu.contract import AliveCounter, AliveCounterMonitor, BusContract, FrameError
from sim_bus.plant import ClutchPlant

Frame = tuple[int, bytes]


class PlantNode:
    """The actuator on a bus: ClutchPosition every sample, PlantTruth every ``truth_every``
    samples, PressureSensor every sample when fitted; ValveCommand frames drive the valves."""

    def __init__(self, plant: ClutchPlant, contract: BusContract, truth_every: int = 10,
                 pressure_sensor: bool = False) -> None:
        self.plant = plant
        self.contract = contract
        self.truth_every = truth_every
        self.pressure_sensor = pressure_sensor
        self.position_codec = contract["ClutchPosition"]
        self.truth_codec = contract["PlantTruth"]
        self.pressure_codec = contract["PressureSensor"]
        self.valve_codec = contract["ValveCommand"]
        self._position_counter = AliveCounter()
        self._pressure_counter = AliveCounter()
        self._valve_monitor = AliveCounterMonitor()
        self.samples = 0
        self.valve_frames = 0
        self.bad_frames = 0

    def sample_frames(self) -> list[Frame]:
        """The frames of one sample instant (the plant's sample-and-hold outputs)."""
        p = self.plant
        frames = [(self.position_codec.frame_id, self.position_codec.encode(
            {"SensorStatus": 0, "PistonPosition": p.y_measured * 1e3},
            self._position_counter.next(), saturate=True))]
        if self.pressure_sensor:
            frames.append((self.pressure_codec.frame_id, self.pressure_codec.encode(
                {"SensorStatus": 0, "PressureA": p.p_a_measured * 1e-3},
                self._pressure_counter.next(), saturate=True)))
        if self.samples % self.truth_every == 0:
            frames.append((self.truth_codec.frame_id, self.truth_codec.encode(
                {"TruePressureA": p.p_a * 1e-3, "TruePressureB": p.p_b * 1e-3,
                 "TrueVelocity": p.v, "TruePosition": p.y * 1e3}, saturate=True)))
        self.samples += 1
        return frames

    def on_frame(self, frame_id: int, data: bytes) -> bool:
        """Apply a valve command frame now; other frames are not the actuator's business.

        A frame with a bad CRC or length is dropped (the valves keep their last command);
        a repeated alive counter is dropped as stale. Returns True when the valves were set.
        """
        if frame_id != self.valve_codec.frame_id:
            return False
        try:
            values = self.valve_codec.decode(data)
        except FrameError:
            self.bad_frames += 1
            return False
        if self._valve_monitor.update(int(values["AliveCounter"])) < 0:
            return False
        self.plant.set_inputs(bool(values["SupplyValve"]), bool(values["ExhaustValve"]))
        self.valve_frames += 1
        return True

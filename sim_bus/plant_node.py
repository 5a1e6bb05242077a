"""The plant emulator's node: valve frames in, sensor (and truth) frames out, clock-free.

The caller hands in each received frame with its receive time and calls ``on_tick`` every
sample period (1 ms); the plant is advanced to the integration tick at or after each of
those times, so a valve command acts from the moment it reached the actuator.

* ``on_tick(t)``: the sensor frames of the sample at t: ClutchPosition, PressureSensor when
  fitted, PlantTruth every ``truth_every`` samples. The alive counter counts sample slots
  (t / T), so a sample the emulator skipped (a stalled process) shows as a counter gap.
* The actuator's own command timeout: when no valid ValveCommand arrived for
  ``actuator.command_timeout_s`` both valves close (counted), so a frozen or crashed ECU
  cannot leave a valve open.
* ``on_frame``: a ValveCommand with a good CRC, length and a fresh alive counter sets the
  valves (each acts after its delay); anything else is not the actuator's business. The
  ValveCommand is taken, at any priority, from one source: the DBC's ECU address, and once
  a node has claimed that address (J1939 Address Claimed, ``on_claim``), from wherever
  that NAME claims next. Another NAME that takes the address does not get the valves: an
  ECU that moved to a new address keeps them, two controllers never share them, and when
  the ECU gives its address up (Cannot Claim) the actuator takes commands from nobody.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from ecu.contract import AliveCounterMonitor, BusContract, Frame, FrameError
from ecu.j1939 import NULL_ADDRESS, J1939Name, pgn_of
from ecu.params import check_sample_period
from ecu.runner import SAMPLE_ID_MASK
from sim_bus.plant import ClutchPlant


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
        self.valve_pgn = pgn_of(self.valve_codec.frame_id)
        #: the periodic sample a newer one replaces unread after a stall (ecu.runner.superseded)
        self.sample_ids = frozenset({self.valve_codec.frame_id & SAMPLE_ID_MASK})
        self.valve_source: int | None = contract.node_address("ClutchECU")
        self.controller_name: int | None = None  # the NAME the valves follow, once claimed
        self.foreign_valve_frames = 0  # ValveCommand from another source: not applied
        self.period_s = self.position_codec.cycle_s
        check_sample_period(plant.params, self.period_s, "the DBC's ClutchPosition cycle time")
        self.command_timeout_s = plant.params.actuator.command_timeout_s
        self._valve_monitor = AliveCounterMonitor()
        self.t_origin: float | None = None
        self.samples = 0
        self.skipped_samples = 0
        self.valve_frames = 0
        self.bad_frames = 0
        self.stale_frames = 0
        self.command_timeouts = 0
        self.faulted_frames = 0  # dropped or changed by fault injection
        self.last_command_t: float | None = None
        self._timed_out = False
        self._last_slot = -1
        self._slot_origin: float | None = None
        #: fault injection: t_s -> the valves stuck at t_s (``ClutchPlant.stuck``), or None
        self.stuck_schedule: Callable[[float], dict[str, bool | None]] | None = None
        #: fault injection: (frame, t_s) -> the frame as it goes out, or None (lost)
        self.outgoing_faults: Callable[[Frame, float], Frame | None] | None = None

    def tick_of(self, t_s: float) -> int:
        """The plant's integration tick at or after ``t_s`` (counted from the first event)."""
        if self.t_origin is None:
            self.t_origin = t_s
        return math.ceil((t_s - self.t_origin) / self.plant.dt - 1e-6)

    def advance_to(self, t_s: float) -> None:
        """Integrate the plant to the integration tick at or after ``t_s``."""
        tick = self.tick_of(t_s)
        if tick > self.plant.tick:
            self.plant.do_step(self.plant.t, (tick - self.plant.tick) * self.plant.dt)

    def on_tick(self, t_s: float) -> list[Frame]:
        """The sample at ``t_s``: command timeout first, then the sensor frames."""
        self.advance_to(t_s)
        if self.stuck_schedule is not None:
            self.plant.stuck = self.stuck_schedule(t_s)
        assert self.t_origin is not None
        since = self.last_command_t if self.last_command_t is not None else self.t_origin
        if not self._timed_out and t_s - since > self.command_timeout_s:
            self._timed_out = True
            if self.last_command_t is not None:
                self.command_timeouts += 1
            self.plant.set_inputs(False, False)
        # the sample slot this tick falls in, counted from the first tick (a tick up to a
        # period late is still its slot's)
        if self._slot_origin is None:
            self._slot_origin = t_s
        slot = math.floor((t_s - self._slot_origin) / self.period_s + 1e-6)
        if slot <= self._last_slot:
            return []  # two ticks in one sample slot: one sample
        if self._last_slot >= 0:
            self.skipped_samples += slot - self._last_slot - 1
        self._last_slot = slot
        frames = self.sample_frames(slot)
        if self.outgoing_faults is not None:
            out = [self.outgoing_faults(frame, t_s) for frame in frames]
            self.faulted_frames += sum(1 for a, b in zip(frames, out, strict=True) if a != b)
            frames = [frame for frame in out if frame is not None]
        return frames

    def sample_frames(self, slot: int) -> list[Frame]:
        """The frames of sample slot ``slot`` (the plant's sample-and-hold outputs)."""
        p = self.plant
        frames = [(self.position_codec.frame_id, self.position_codec.encode(
            {"SensorStatus": 0, "PistonPosition": p.y_measured * 1e3}, slot, saturate=True))]
        if self.pressure_sensor:
            frames.append((self.pressure_codec.frame_id, self.pressure_codec.encode(
                {"SensorStatus": 0, "PressureA": p.p_a_measured * 1e-3}, slot, saturate=True)))
        if slot % self.truth_every == 0:
            frames.append((self.truth_codec.frame_id, self.truth_codec.encode(
                {"TruePressureA": p.p_a * 1e-3, "TruePressureB": p.p_b * 1e-3,
                 "TrueVelocity": p.v, "TruePosition": p.y * 1e3}, saturate=True)))
        self.samples += 1
        return frames

    def on_frame(self, frame_id: int, data: bytes, t_s: float,
                 now_s: float | None = None) -> list[Frame]:
        """Apply a valve command frame received at ``t_s`` (handled at ``now_s``: the valves
        move from then); nothing is sent in answer.

        A frame with a bad CRC or length is dropped (the valves keep their last command
        until the command timeout); a repeated alive counter is dropped as stale.
        """
        if pgn_of(frame_id) != self.valve_pgn:  # any J1939 priority
            return []
        if frame_id & 0xFF != self.valve_source:
            self.foreign_valve_frames += 1
            return []
        try:
            values = self.valve_codec.decode(data, check_range=True)
        except FrameError:
            self.bad_frames += 1
            return []
        if self._valve_monitor.update(int(values["AliveCounter"]), t_s, self.period_s) < 0:
            self.stale_frames += 1
            return []
        now = t_s if now_s is None else now_s
        if now != t_s:
            # handled late (this node was stalled): the plant has run on to now, and the
            # samples of the deadlines it missed, sent now, read it as it is now
            self.advance_to(now)
        # the command from the tick it is handled at; the plant integrates up to it (and on,
        # with the valves as the delay line makes them) at its next tick or event
        tick = max(self.tick_of(now), self.plant.tick)
        self.plant.set_inputs(bool(values["SupplyValve"]), bool(values["ExhaustValve"]), tick)
        self.valve_frames += 1
        self.last_command_t = t_s
        self._timed_out = False
        return []

    def on_claim(self, source: int, name: J1939Name, t_s: float) -> None:
        """A J1939 Address Claimed (or Cannot Claim, source 254) seen on the bus: which
        source the valve commands are taken from (see the module doc)."""
        if self.controller_name is None:
            if source == self.valve_source:
                self.controller_name = name.value
            return
        if name.value == self.controller_name:
            self.valve_source = None if source == NULL_ADDRESS else source
        elif source == self.valve_source:  # another NAME has taken the controller's address
            self.valve_source = None

    def on_stop(self, t_s: float) -> list[Frame]:
        return []

"""Fault injection: the scenario's ``faults``, applied to the frames a node sends and to the
nodes themselves, deterministically (every random draw comes from the scenario's seed).

``FaultInjector.outgoing`` takes one frame as its sender put it on the bus and returns what
the bus carries instead: nothing (dropped, silenced), the frame changed (corrupt CRC,
repeated counter, a signal set or frozen, re-encoded through the DBC codec with a valid
CRC), or the frame later (delayed). ``stall_end`` says until when a node is stalled, and
``stuck_valves`` what the actuator's valves are forced to. The kinds are documented in
``sim_bus.scenario``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ecu.contract import BusContract, MessageCodec
from sim_bus.scenario import MESSAGE_KINDS, FaultSpec

#: The fault scenarios' node names of the DBC's senders.
SENDER_NODES = {"ClutchECU": "ecu", "ClutchActuator": "actuator", "TransmissionCtrl": "driver"}


def sender_of(contract: BusContract, frame_id: int) -> str | None:
    """The scenario node name (ecu, actuator, driver) of the DBC sender of ``frame_id``."""
    codec = contract.by_frame_id(frame_id)
    if codec is None or not codec.message.senders:
        return None
    return SENDER_NODES.get(codec.message.senders[0])


def injected_at_the_actuator(contract: BusContract, f: FaultSpec) -> bool:
    """On the processes, the plant injects the faults of its own frames (at its sample
    times, which the hub cannot know) except delays, and the stuck valves; the hub the rest."""
    if f.kind == "stuck_valve":
        return True
    if f.kind == "silence":
        return f.node == "actuator"
    if f.kind in MESSAGE_KINDS and f.kind != "delay" and f.message in contract.codecs:
        senders = contract[f.message].message.senders
        return bool(senders) and SENDER_NODES.get(senders[0]) == "actuator"
    return False


def read_epoch(path: str) -> float | None:
    """The wall-clock time (time.time()) of a real-time scenario's t = 0, once the demo has
    written it to ``path``; None before that."""
    try:
        with open(path) as f:
            return float(f.read().strip())
    except (OSError, ValueError):
        return None


@dataclass
class _Active:
    spec: FaultSpec
    start_s: float
    end_s: float
    rng: np.random.Generator
    frozen: dict[str, int | float] = field(default_factory=dict)  # last values before the fault
    injected: int = 0

    def covers(self, t_s: float) -> bool:
        return self.start_s - 1e-12 <= t_s < self.end_s - 1e-12

    def draw(self) -> bool:
        p = self.spec.probability
        return p is None or p >= 1.0 or bool(self.rng.random() < p)


class FaultInjector:
    """The scenario's faults over one run (times in seconds from the run's start)."""

    def __init__(self, faults: Sequence[FaultSpec], contract: BusContract, duration_s: float,
                 seed: int) -> None:
        self.contract = contract
        self.seed = seed
        self.faults: list[_Active] = []
        self._by_message: dict[str, list[_Active]] = {}
        # the release time of the last frame of each identifier that a message fault saw:
        # a frame never overtakes an earlier one of its identifier (a delay holds the
        # frames behind it too, as a CAN controller's transmit queue does)
        self._last_release: dict[int, float] = {}
        for f in faults:
            self.add(f, duration_s)

    def add(self, spec: FaultSpec, duration_s: float) -> None:
        """One more fault; its random draws come from child k of the seed (k: its index),
        the same stream as ``SeedSequence(seed).spawn(n)[k]``."""
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(len(self.faults),)))
        a = _Active(spec, spec.t_s, spec.end_s(duration_s), rng)
        self.faults.append(a)
        if spec.kind in MESSAGE_KINDS and spec.message is not None:
            self._by_message.setdefault(spec.message, []).append(a)

    def outgoing(self, sender: str, frame_id: int, data: bytes, t_s: float
                 ) -> tuple[float, bytes] | None:
        """What the bus carries for a frame ``sender`` sends at ``t_s``: (release time, data)
        or None when the frame is lost."""
        for a in self.faults:
            if a.spec.kind == "silence" and a.spec.node == sender and a.covers(t_s):
                a.injected += 1
                return None
        if not self._by_message:
            return t_s, data
        codec = self.contract.by_frame_id(frame_id)
        faults = self._by_message.get(codec.name) if codec is not None else None
        if not faults or codec is None:
            return t_s, data
        release = t_s
        for a in faults:
            kind = a.spec.kind
            if not a.covers(t_s):
                if kind in ("freeze", "repeat_counter") and t_s < a.start_s:
                    a.frozen = codec.decode(data, check_crc=False)  # the last values before
                continue
            if kind in ("freeze", "repeat_counter") and not a.frozen:
                a.frozen = codec.decode(data, check_crc=False)  # nothing before: the first
            if not a.draw():
                continue
            a.injected += 1
            if kind == "drop":
                return None
            if kind == "delay":
                release += a.spec.delay_s or 0.0
            elif kind == "corrupt":
                data = _corrupt(codec, data)
            else:
                data = self._rewrite(codec, data, a)
        release = max(release, self._last_release.get(frame_id, release))
        self._last_release[frame_id] = release
        return release, data

    @staticmethod
    def _rewrite(codec: MessageCodec, data: bytes, a: _Active) -> bytes:
        """A valid frame (CRC recomputed) with a signal or the counter replaced."""
        values = codec.decode(data, check_crc=False)
        counter = int(values["AliveCounter"]) if codec.protected else None
        spec = a.spec
        if spec.kind == "set":
            assert spec.signal is not None and spec.value is not None
            values[spec.signal] = spec.value
        elif spec.kind == "freeze" and a.frozen:
            assert spec.signal is not None
            values[spec.signal] = a.frozen[spec.signal]
        elif spec.kind == "repeat_counter" and a.frozen:
            counter = int(a.frozen["AliveCounter"])
        return codec.encode(values, counter, check_range=False)

    def stall_end(self, node: str, t_s: float) -> float | None:
        """The end of the stall of ``node`` that covers ``t_s``, or None."""
        for a in self.faults:
            if a.spec.kind == "stall" and a.spec.node == node and a.covers(t_s):
                a.injected += 1  # a frame held or a tick put off
                return a.end_s
        return None

    def stuck_valves(self, t_s: float) -> dict[str, bool | None]:
        """The actuator's valves forced open (True) or closed (False) at ``t_s``."""
        stuck: dict[str, bool | None] = {"supply": None, "exhaust": None}
        for a in self.faults:
            if a.spec.kind == "stuck_valve" and a.covers(t_s) and a.spec.valve is not None:
                stuck[a.spec.valve] = a.spec.state == "open"
                a.injected = 1  # it acted
        return stuck

    def change_times(self) -> list[float]:
        """Times at which a stuck valve starts or ends (the plant must be told then)."""
        return sorted({t for a in self.faults if a.spec.kind == "stuck_valve"
                       for t in (a.start_s, a.end_s)})

    def counts(self) -> list[dict[str, object]]:
        """Per fault: its kind, window and how many frames it changed (dropped, delayed,
        corrupted, rewritten, silenced); for a stall the frames held and ticks put off, for
        a stuck valve 1 once it acted."""
        return [{"kind": a.spec.kind, "t_s": a.start_s, "end_s": round(a.end_s, 9),
                 "injected": a.injected} for a in self.faults]


def _corrupt(codec: MessageCodec, data: bytes) -> bytes:
    """A wrong CRC (a flipped data bit where the message has none)."""
    out = bytearray(data)
    if codec.protected:
        out[0] ^= 0x5A
    else:
        out[-1] ^= 0x01
    return bytes(out)

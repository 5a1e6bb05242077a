"""Fuzzing the ECU node: random frames in, and the safety rules checked on every answer.

``fuzz_ecu`` feeds one ``EcuNode`` on its J1939 layer (``ecu.j1939.J1939Node``) N frames,
with ticks every 1 ms of their (virtual) time, drawn from a seeded generator:

* random frames: a random 29-bit identifier (or, one time in four, an identifier of the
  contract) and a random length 0..8 with random bytes;
* valid frames of every message the ECU reads (ClutchPosition, PositionRequest,
  PressureSensor) with a correct CRC and alive counter (mostly +1, sometimes a jump or a
  repeat) and random raw signal values, in and out of the DBC ranges: positions jump
  within the stroke, requests arm and disarm; and J1939 Requests (global and to the ECU)
  for random PGNs.

No frame carries J1939's Address Claimed (PGN 60928): a claim of the ECU's address by a
lower NAME takes the address from it, by the standard (``tests/test_j1939.py``).

For each frame it checks that nothing escaped the node (an exception is a crash of the
service), and that no answer opens a valve while the ECU is disarmed or in answer to a
frame it rejected (bad CRC or length, out of range, stale counter, implausible or faulty
sample). Memory (the process's resident set and the count of live Python objects) is
taken before and after, after a warm-up.
"""

from __future__ import annotations

import gc
import os
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ecu.contract import BusContract, MessageCodec, load_contract
from ecu.core import EcuCore
from ecu.j1939 import PGN_ADDRESS_CLAIMED, J1939Node, default_config, pgn_of
from ecu.node import EcuNode
from ecu.params import ParameterSet

READ_BY_ECU = ("ClutchPosition", "PositionRequest", "PressureSensor", "RequestToECU",
               "RequestGlobal")


@dataclass
class FuzzResult:
    frames: int
    seed: int
    wall_s: float
    exceptions: list[str] = field(default_factory=list)
    unsafe_answers: list[str] = field(default_factory=list)
    open_answers: int = 0
    armings: int = 0
    rss_before_kib: int = 0
    rss_after_kib: int = 0
    objects_before: int = 0
    objects_after: int = 0
    counters: dict[str, Any] = field(default_factory=dict)

    def format(self) -> str:
        lines = [
            f"fuzz: {self.frames} frames (seed {self.seed}) in {self.wall_s:.1f} s "
            f"({self.frames / max(self.wall_s, 1e-9):.0f} frames/s)",
            f"  exceptions: {len(self.exceptions)}; internal errors caught by the node: "
            f"{self.counters.get('internal_errors', 0)}",
            f"  valve openings on bad input or while disarmed: {len(self.unsafe_answers)} "
            f"(of {self.open_answers} answers that opened a valve; {self.armings} armings)",
            f"  memory: resident {self.rss_before_kib} KiB -> {self.rss_after_kib} KiB, "
            f"live objects {self.objects_before} -> {self.objects_after}",
            f"  node: {self.counters.get('summary', '')}",
        ]
        for text in (self.exceptions + self.unsafe_answers)[:10]:
            lines.append(f"  {text}")
        return "\n".join(lines)

    @property
    def passed(self) -> bool:
        return (not self.exceptions and not self.unsafe_answers
                and not self.counters.get("internal_errors"))


def rss_kib() -> int:
    """The resident set size of this process [KiB] (0 where /proc is not there)."""
    try:
        with open(f"/proc/{os.getpid()}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024
    except (OSError, ValueError, IndexError):
        return 0


class FrameSource:
    """Seeded random frames, as described in the module docstring."""

    def __init__(self, contract: BusContract, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.codecs = [contract[name] for name in READ_BY_ECU]
        self.ids = [c.frame_id for c in contract.codecs.values()
                    if pgn_of(c.frame_id) != PGN_ADDRESS_CLAIMED]
        self.counters = {c.name: 0 for c in self.codecs}
        self.position_mm = 4.0

    def random_frame(self) -> tuple[int, bytes]:
        r = self.rng
        frame_id = PGN_ADDRESS_CLAIMED << 8
        while pgn_of(frame_id) == PGN_ADDRESS_CLAIMED:
            frame_id = (int(r.choice(self.ids)) if r.random() < 0.25
                        else int(r.integers(0, 1 << 29)))
        return frame_id, bytes(r.integers(0, 256, int(r.integers(0, 9)), dtype=np.uint8))

    def valid_frame(self) -> tuple[int, bytes]:
        r = self.rng
        codec = self.codecs[int(r.integers(0, len(self.codecs)))]
        roll = r.random()
        step = 1 if roll < 0.9 else (0 if roll < 0.95 else int(r.integers(2, 40)))
        self.counters[codec.name] += step
        values = self._values(codec)
        counter = self.counters[codec.name] if codec.protected else None
        return codec.frame_id, codec.encode(values, counter, check_range=False)

    def _values(self, codec: MessageCodec) -> dict[str, float]:
        r = self.rng
        values: dict[str, float] = {}
        for sig in codec.signals:
            if sig.name in ("CRC", "AliveCounter"):
                continue
            raw = int(r.integers(sig.raw_min, sig.raw_max + 1))
            values[sig.name] = raw * sig.scale + sig.offset
        if codec.name == "ClutchPosition":
            roll = r.random()
            if roll < 0.6:  # a walk within the stroke, now and then a jump
                self.position_mm = float(np.clip(self.position_mm + r.normal(0, 0.05), 0, 25))
                values["PistonPosition"] = round(self.position_mm, 3)
                values["SensorStatus"] = 0 if r.random() < 0.95 else values["SensorStatus"]
            elif roll < 0.8:
                self.position_mm = float(r.uniform(0, 25))
                values["PistonPosition"] = round(self.position_mm, 3)
        elif codec.name == "PositionRequest" and r.random() < 0.7:
            values["TargetPosition"] = round(float(r.uniform(0, 25)), 3)
        elif codec.name == "PressureSensor" and r.random() < 0.5:
            values["PressureA"] = round(float(r.uniform(100, 900)), 2)
            values["SensorStatus"] = 0
        return values


def fuzz_ecu(frames: int, seed: int, params: ParameterSet | None = None,
             contract: BusContract | None = None, valid_fraction: float = 0.7) -> FuzzResult:
    """Feed ``frames`` random frames to a fresh ECU node; see the module docstring."""
    from ecu.params import load_parameters

    contract = contract or load_contract()
    params = params or load_parameters()
    node = EcuNode(EcuCore(params), contract)
    network = J1939Node(node, contract, default_config(contract, "ecu"))
    source = FrameSource(contract, seed)
    valve_id = contract["ValveCommand"].frame_id
    valve_codec = contract["ValveCommand"]
    result = FuzzResult(frames=frames, seed=seed, wall_s=0.0)
    c = node.counters
    rng = source.rng

    def rejected_count() -> int:
        return (sum(c.bad_frames.values()) + sum(c.stale_frames.values())
                + sum(c.rejected_samples.values()) + c.unknown_frames + c.ignored_frames)

    t = 0.0
    next_tick = 0.0
    warm_up = min(frames // 10, 10_000)
    t0 = time.perf_counter()
    for i in range(frames):
        if i == warm_up:
            gc.collect()
            result.rss_before_kib, result.objects_before = rss_kib(), len(gc.get_objects())
        t += float(rng.exponential(0.0004))
        frame_id, data = (source.valid_frame() if rng.random() < valid_fraction
                          else source.random_frame())
        try:
            while next_tick <= t:
                network.on_tick(next_tick)
                next_tick += 0.001
            before = rejected_count()
            answers = network.on_frame(frame_id, data, t)
        except Exception as exc:  # a crash of the service: exactly what must never happen
            result.exceptions.append(f"frame {i} 0x{frame_id:08X} {data.hex()}: "
                                     f"{''.join(traceback.format_exception_only(exc)).strip()}")
            continue
        rejected = rejected_count() > before
        for answer_id, answer in answers:
            if answer_id != valve_id:
                continue
            v = valve_codec.decode(answer)
            if not (v["SupplyValve"] or v["ExhaustValve"]):
                continue
            result.open_answers += 1
            if rejected or not node.armed:
                result.unsafe_answers.append(
                    f"frame {i} 0x{frame_id:08X} {data.hex()}: answered with a valve open "
                    f"({'rejected frame' if rejected else 'disarmed'})")
    result.wall_s = time.perf_counter() - t0
    gc.collect()
    result.rss_after_kib, result.objects_after = rss_kib(), len(gc.get_objects())
    result.armings = c.armings
    result.counters = {"internal_errors": c.internal_errors + network.counters.internal_errors,
                       "summary": c.format()}
    return result

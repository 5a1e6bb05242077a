"""The valve delay line on arrays: the same answers as a plain FIFO of timed commands, also
when more commands wait than its slots hold (it drops the repeats, which change nothing)."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from ecu.valves import CAPACITY, ValveDelayLine


class FifoModel:
    """The delay line as a list of (due tick, value) per valve, unbounded: the reference."""

    def __init__(self, delays: tuple[int, int]) -> None:
        self.delays = delays
        self.open = [False, False]
        self.queues: list[deque[tuple[int, bool]]] = [deque(), deque()]

    def command(self, tick: int, values: tuple[bool, bool], jitters: tuple[int, int]) -> None:
        for v in range(2):
            due = tick + max(0, self.delays[v] + jitters[v])
            q = self.queues[v]
            if q and q[-1][0] > due:
                due = q[-1][0]
            q.append((due, values[v]))

    def advance(self, tick: int) -> tuple[bool, bool]:
        for v in range(2):
            q = self.queues[v]
            while q and q[0][0] <= tick:
                self.open[v] = q.popleft()[1]
        return self.open[0], self.open[1]

    def next_change(self, tick: int) -> int:
        later = [when for q in self.queues for when, _ in q if when > tick]
        return min(later) if later else 1 << 62

    def next_state_change(self, tick: int) -> int:
        """The first tick after ``tick`` at which a valve's state really changes."""
        first = 1 << 62
        for v in range(2):
            state = self.open[v]
            for when, value in self.queues[v]:
                if value != state and when > tick:
                    first = min(first, when)
                    break
                state = value
        return first

    def open_ticks(self, start: int, stop: int) -> tuple[int, int]:
        counts = []
        for v in range(2):
            n = 0
            for t in range(start, stop):
                state = self.open[v]
                for when, value in self.queues[v]:
                    if when <= t:
                        state = value
                n += state
            counts.append(n)
        return counts[0], counts[1]


def check_every_tick(line: ValveDelayLine, model: FifoModel, start: int, stop: int) -> None:
    """Before any advance: the open ticks of [start, stop) agree; then the valve state of
    every tick of it, advancing one tick at a time."""
    assert line.open_ticks(start, stop) == model.open_ticks(start, stop)
    for t in range(start, stop):
        assert line.advance(t) == model.advance(t), t


@pytest.mark.parametrize("seed", range(4))
def test_the_array_line_answers_as_a_fifo_of_timed_commands(seed: int) -> None:
    """Random commands (repeats and edges, jitter that would overtake) every tick, advanced
    only every few ticks, and stretches of up to twice the slots with no advance at all, so
    the slots fill and the line must drop repeats: after each stretch the valve state of
    every tick it covered, and every advance, next_change and open_ticks answer after it,
    agree with an unbounded FIFO, and next_change never passes a real change."""
    rng = np.random.default_rng(seed)
    line, model = ValveDelayLine(20, 35), FifoModel((20, 35))
    tick = 0
    for _ in range(6):
        stall_start = tick
        stall = int(rng.integers(CAPACITY // 2, 2 * CAPACITY))  # no advance meanwhile
        supply = False
        for _ in range(stall):
            supply ^= bool(rng.random() < 0.1)  # mostly repeats, some edges, short pulses
            values = (supply, False)
            jitter = (int(rng.integers(-8, 9)), int(rng.integers(-8, 9)))
            line.command(tick, *values, *jitter)
            model.command(tick, values, jitter)
            tick += 1
        check_every_tick(line, model, stall_start, tick)
        for _ in range(300):
            values = (bool(rng.random() < 0.3), bool(rng.random() < 0.3))
            line.command(tick, *values)
            model.command(tick, values, (0, 0))
            if tick % 3 == 0:
                assert line.advance(tick) == model.advance(tick)
                # a repeat the line dropped is no change point; a real change always is
                assert (model.next_change(tick) <= line.next_change(tick)
                        <= model.next_state_change(tick))
                assert line.open_ticks(tick, tick + 40) == model.open_ticks(tick, tick + 40)
            tick += 1


def test_closed_commands_without_samples_stay_within_the_slots() -> None:
    """The watchdog sends valves closed every 1 ms while no sample advances the observer:
    20 s of that (20,000 commands, 78 times the slots) raise nothing, the one supply
    pulse before them is still there to the tick (open 20-30), and the valves are closed
    when the samples return."""
    line = ValveDelayLine(20, 35)
    line.command(0, True, False)
    for k in range(1, 20_000):
        line.command(10 * k, False, False)
    assert line.open_ticks(0, 200_100) == (10, 0)
    assert line.advance(25) == (True, False)
    assert line.advance(200_000 + 35) == (False, False)
    assert line.supply_queue == [] and line.exhaust_queue == []


def test_a_snapshot_restores_the_line_exactly() -> None:
    """snapshot / restore (the plant's get_state / set_state) give back the same answers,
    also after the line dropped repeats."""
    line = ValveDelayLine(20, 35)
    for k in range(3 * CAPACITY):
        line.command(k, k % 97 < 3, False, 5 if k % 7 == 0 else 0)
    snap = line.snapshot()
    expected = [line.open_ticks(t, t + 50) for t in range(0, 3 * CAPACITY, 13)]
    line.command(3 * CAPACITY, True, True)
    line.advance(3 * CAPACITY + 100)
    line.restore(snap)
    assert [line.open_ticks(t, t + 50) for t in range(0, 3 * CAPACITY, 13)] == expected

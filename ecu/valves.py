"""The valve set's response delay, on the integration tick grid: one model, used by the plant
emulator (the real delay) and by the observer (the delay it assumes)."""

from __future__ import annotations

from collections import deque


class ValveDelayLine:
    """Supply and exhaust solenoids that act ``supply_delay_ticks`` / ``exhaust_delay_ticks``
    integration ticks after they are commanded.

    ``command(tick, supply, exhaust)`` records a command given at ``tick``; ``advance(tick)``
    makes every command due by ``tick`` effective and returns the valve state for the tick;
    ``next_change`` and ``open_ticks`` look ahead (for ticks no further ahead than the
    shortest delay the answer is final: every command that can act by then has been given).
    """

    def __init__(self, supply_delay_ticks: int, exhaust_delay_ticks: int) -> None:
        if supply_delay_ticks < 0 or exhaust_delay_ticks < 0:
            raise ValueError("valve delays must not be negative")
        self.supply_delay_ticks = supply_delay_ticks
        self.exhaust_delay_ticks = exhaust_delay_ticks
        self.supply_open = False
        self.exhaust_open = False
        self.supply_queue: deque[tuple[int, bool]] = deque()
        self.exhaust_queue: deque[tuple[int, bool]] = deque()

    def command(self, tick: int, supply: bool, exhaust: bool,
                supply_jitter_ticks: int = 0, exhaust_jitter_ticks: int = 0) -> None:
        """Record a command given at ``tick``; a jitter (plant emulator only) lengthens or
        shortens this command's delay, never below zero and never overtaking an earlier
        command of the same valve."""
        for queue, delay, jitter, value in (
                (self.supply_queue, self.supply_delay_ticks, supply_jitter_ticks, supply),
                (self.exhaust_queue, self.exhaust_delay_ticks, exhaust_jitter_ticks, exhaust)):
            due = tick + max(0, delay + jitter)
            if queue and queue[-1][0] > due:
                due = queue[-1][0]
            queue.append((due, bool(value)))

    def advance(self, tick: int) -> tuple[bool, bool]:
        sq, eq = self.supply_queue, self.exhaust_queue
        while sq and sq[0][0] <= tick:
            self.supply_open = sq.popleft()[1]
        while eq and eq[0][0] <= tick:
            self.exhaust_open = eq.popleft()[1]
        return self.supply_open, self.exhaust_open

    def next_change(self, tick: int) -> int:
        """The first tick after ``tick`` at which a command given so far becomes due
        (a large number when none is pending)."""
        due = 1 << 62
        for queue in (self.supply_queue, self.exhaust_queue):
            for when, _ in queue:
                if when > tick:
                    due = min(due, when)
                    break
        return due

    def open_ticks(self, start: int, stop: int) -> tuple[int, int]:
        """How many ticks of [start, stop) each valve is open, by the commands given so far."""
        counts = []
        for queue, state in ((self.supply_queue, self.supply_open),
                             (self.exhaust_queue, self.exhaust_open)):
            open_ticks, t, is_open = 0, start, state
            for when, value in queue:
                if when > t:
                    edge = min(when, stop)
                    if is_open:
                        open_ticks += edge - t
                    t = edge
                    if t >= stop:
                        break
                is_open = value
            if t < stop and is_open:
                open_ticks += stop - t
            counts.append(open_ticks)
        return counts[0], counts[1]

    def snapshot(self) -> tuple[bool, bool, tuple[tuple[int, bool], ...], tuple[tuple[int, bool], ...]]:
        return (self.supply_open, self.exhaust_open, tuple(self.supply_queue),
                tuple(self.exhaust_queue))

    def restore(self, snap: tuple[bool, bool, tuple[tuple[int, bool], ...],
                                  tuple[tuple[int, bool], ...]]) -> None:
        self.supply_open, self.exhaust_open = snap[0], snap[1]
        self.supply_queue = deque(snap[2])
        self.exhaust_queue = deque(snap[3])

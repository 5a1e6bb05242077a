"""The valve set's response delay, on the integration tick grid: one model, used by the plant
emulator (the real delay) and by the observer (the delay it assumes).

The queue of commands lives in arrays (``ValveQueue``), worked on by the compiled functions
below, so that the observer's compiled update (``ecu.kernels``) reads the same queue the
Python methods read. Layout: ``due[v·CAPACITY + i]`` and ``value[v·CAPACITY + i]`` for valve
v (0 supply, 1 exhaust), the pending commands in slots [head, tail) of ``state``:

    state = [head_supply, tail_supply, head_exhaust, tail_exhaust,
             open_supply, open_exhaust, delay_supply, delay_exhaust,
             last_due_supply, last_due_exhaust]
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ecu.jit import njit

#: pending commands per valve; a full queue first drops its repeats (see _compact)
CAPACITY = 256
HEAD, TAIL, OPEN, DELAY, LAST_DUE = 0, 1, 4, 6, 8  # state[HEAD + 2v], state[OPEN + v], ...
N_STATE = 10
NO_CHANGE = 1 << 62


class ValveQueue(NamedTuple):
    due: np.ndarray    # int64[2·CAPACITY]: tick at which the command acts
    value: np.ndarray  # int64[2·CAPACITY]: 1 open, 0 closed
    state: np.ndarray  # int64[N_STATE]


@njit
def _compact(due: np.ndarray, value: np.ndarray, state: np.ndarray, v: int) -> None:
    """Move valve v's pending commands to the front of its slots, dropping those that repeat
    the state before them (they change no valve state at any tick; ``queue_next_change``
    no longer stops at them)."""
    head, tail = state[HEAD + 2 * v], state[TAIL + 2 * v]
    n = 0
    last = state[OPEN + v]
    for i in range(head, tail):
        if value[v * CAPACITY + i] != last or tail - head <= CAPACITY // 2:
            due[v * CAPACITY + n] = due[v * CAPACITY + i]
            value[v * CAPACITY + n] = value[v * CAPACITY + i]
            last = value[v * CAPACITY + i]
            n += 1
    state[HEAD + 2 * v] = 0
    state[TAIL + 2 * v] = n


@njit
def queue_command(due: np.ndarray, value: np.ndarray, state: np.ndarray, tick: int,
                  supply: bool, exhaust: bool, supply_jitter: int, exhaust_jitter: int) -> None:
    """Record a command given at ``tick``: each valve acts delay (+ jitter, never below
    zero) ticks later, never before an earlier command of the same valve."""
    for v in range(2):
        jitter = supply_jitter if v == 0 else exhaust_jitter
        command = supply if v == 0 else exhaust
        when = tick + max(0, state[DELAY + v] + jitter)
        if state[TAIL + 2 * v] > state[HEAD + 2 * v] and state[LAST_DUE + v] > when:
            when = state[LAST_DUE + v]
        if state[TAIL + 2 * v] == CAPACITY:
            _compact(due, value, state, v)
            if state[TAIL + 2 * v] == CAPACITY:
                raise OverflowError("valve delay line: more pending switching edges than fit")
        i = state[TAIL + 2 * v]
        due[v * CAPACITY + i] = when
        value[v * CAPACITY + i] = 1 if command else 0
        state[TAIL + 2 * v] = i + 1
        state[LAST_DUE + v] = when


@njit
def queue_advance(due: np.ndarray, value: np.ndarray, state: np.ndarray, tick: int) -> None:
    """Make every command due by ``tick`` effective (state[OPEN + v])."""
    for v in range(2):
        head, tail = state[HEAD + 2 * v], state[TAIL + 2 * v]
        while head < tail and due[v * CAPACITY + head] <= tick:
            state[OPEN + v] = value[v * CAPACITY + head]
            head += 1
        if head == tail:
            head = tail = 0
        state[HEAD + 2 * v], state[TAIL + 2 * v] = head, tail


@njit
def queue_next_change(due: np.ndarray, state: np.ndarray, tick: int) -> int:
    """The first tick after ``tick`` at which a command given so far becomes due
    (NO_CHANGE when none is pending); a repeat dropped from a full queue is not one, a
    change of a valve's state always is."""
    first = NO_CHANGE
    for v in range(2):
        for i in range(state[HEAD + 2 * v], state[TAIL + 2 * v]):
            if due[v * CAPACITY + i] > tick:
                first = min(first, due[v * CAPACITY + i])
                break
    return first


@njit
def queue_open_ticks(due: np.ndarray, value: np.ndarray, state: np.ndarray, v: int,
                     start: int, stop: int) -> int:
    """How many ticks of [start, stop) valve v is open, by the commands given so far."""
    open_ticks, t, is_open = 0, start, state[OPEN + v]
    for i in range(state[HEAD + 2 * v], state[TAIL + 2 * v]):
        when = due[v * CAPACITY + i]
        if when > t:
            edge = min(when, stop)
            if is_open:
                open_ticks += edge - t
            t = edge
            if t >= stop:
                break
        is_open = value[v * CAPACITY + i]
    if t < stop and is_open:
        open_ticks += stop - t
    return open_ticks


class Snapshot(NamedTuple):
    """A delay line's whole state, as plain tuples (``ValveDelayLine.snapshot``)."""

    state: tuple[int, ...]
    due: tuple[int, ...]
    value: tuple[int, ...]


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
        state = np.zeros(N_STATE, dtype=np.int64)
        state[DELAY], state[DELAY + 1] = supply_delay_ticks, exhaust_delay_ticks
        self.queue = ValveQueue(np.zeros(2 * CAPACITY, dtype=np.int64),
                                np.zeros(2 * CAPACITY, dtype=np.int64), state)

    @property
    def supply_delay_ticks(self) -> int:
        return int(self.queue.state[DELAY])

    @property
    def exhaust_delay_ticks(self) -> int:
        return int(self.queue.state[DELAY + 1])

    @property
    def supply_open(self) -> bool:
        return bool(self.queue.state[OPEN])

    @property
    def exhaust_open(self) -> bool:
        return bool(self.queue.state[OPEN + 1])

    def _pending(self, v: int) -> list[tuple[int, bool]]:
        q = self.queue
        return [(int(q.due[v * CAPACITY + i]), bool(q.value[v * CAPACITY + i]))
                for i in range(q.state[HEAD + 2 * v], q.state[TAIL + 2 * v])]

    @property
    def supply_queue(self) -> list[tuple[int, bool]]:
        """The supply commands not yet due, (due tick, open), oldest first."""
        return self._pending(0)

    @property
    def exhaust_queue(self) -> list[tuple[int, bool]]:
        return self._pending(1)

    def command(self, tick: int, supply: bool, exhaust: bool,
                supply_jitter_ticks: int = 0, exhaust_jitter_ticks: int = 0) -> None:
        """Record a command given at ``tick``; a jitter (plant emulator only) lengthens or
        shortens this command's delay, never below zero and never overtaking an earlier
        command of the same valve."""
        q = self.queue
        queue_command(q.due, q.value, q.state, tick, bool(supply), bool(exhaust),
                      supply_jitter_ticks, exhaust_jitter_ticks)

    def advance(self, tick: int) -> tuple[bool, bool]:
        q = self.queue
        queue_advance(q.due, q.value, q.state, tick)
        return bool(q.state[OPEN]), bool(q.state[OPEN + 1])

    def next_change(self, tick: int) -> int:
        """The first tick after ``tick`` at which a command given so far becomes due
        (a large number when none is pending; see ``queue_next_change``)."""
        return int(queue_next_change(self.queue.due, self.queue.state, tick))

    def open_ticks(self, start: int, stop: int) -> tuple[int, int]:
        """How many ticks of [start, stop) each valve is open, by the commands given so far."""
        q = self.queue
        return (int(queue_open_ticks(q.due, q.value, q.state, 0, start, stop)),
                int(queue_open_ticks(q.due, q.value, q.state, 1, start, stop)))

    def snapshot(self) -> Snapshot:
        q = self.queue
        return Snapshot(tuple(int(v) for v in q.state), tuple(int(v) for v in q.due),
                        tuple(int(v) for v in q.value))

    def restore(self, snap: Snapshot) -> None:
        q = self.queue
        if len(snap.state) != q.state.size or len(snap.due) != q.due.size:
            raise ValueError("valve delay line: a snapshot of another layout")
        q.state[:], q.due[:], q.value[:] = snap.state, snap.due, snap.value

"""Real-time process set-up and the wall clock, for the services (ECU and plant emulator).

``enter_realtime`` asks for SCHED_FIFO, locks memory (mlockall) and pins to a CPU where
permitted, and returns a warning for each thing it could not do: the service then runs on
ordinary scheduling and says so. ``WallClock`` is the one place services read time from;
``LatencyRecorder`` keeps figures without allocating in the loop.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time

import numpy as np

MCL_CURRENT, MCL_FUTURE = 1, 2


def enter_realtime(priority: int = 50, lock_memory: bool = True,
                   cpu: int | None = None) -> list[str]:
    """Real-time priority, locked memory, CPU affinity; a warning for each refusal."""
    warnings: list[str] = []
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (PermissionError, OSError, AttributeError) as exc:
            warnings.append(f"SCHED_FIFO priority {priority} not permitted ({exc}); "
                            f"running with ordinary scheduling")
    if lock_memory:
        libc_name = ctypes.util.find_library("c")
        try:
            libc = ctypes.CDLL(libc_name, use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                warnings.append(f"mlockall not permitted ({os.strerror(err)}); memory may page")
        except (OSError, AttributeError) as exc:
            warnings.append(f"mlockall unavailable ({exc})")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as exc:
            warnings.append(f"cannot pin to CPU {cpu} ({exc})")
    return warnings


def freeze_garbage_collector() -> None:
    """Move everything allocated at start-up out of the collector's sight (gc.freeze), so a
    collection in the loop has little to walk."""
    gc.collect()
    gc.freeze()


class WallClock:
    """Monotonic time [s] and waiting until absolute deadlines t0 + k·period.

    ``sleep_until`` sleeps to ``deadline - spin_s`` and then spins: spinning only for a
    bounded moment (``spin_s``, 0 by default), as a busy loop can starve a 2-core machine.
    """

    def __init__(self, spin_s: float = 0.0) -> None:
        self.spin_s = spin_s
        self.now = time.perf_counter

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - self.now() - self.spin_s
        if remaining > 0:
            time.sleep(remaining)
        while self.now() < deadline:
            pass


def measure_timer_jitter(duration_s: float = 1.0, period_s: float = 0.001,
                         priority: int = 30) -> dict[str, float]:
    """Lateness of a plain sleep loop on absolute deadlines t0 + k·period for
    ``duration_s``, in a child thread of this process at SCHED_FIFO ``priority`` where
    permitted: what this machine's scheduler and timers give a real-time loop [µs]."""
    import threading

    rec = LatencyRecorder(int(duration_s / period_s) + 1)
    result: dict[str, float] = {}

    def loop() -> None:
        warnings = enter_realtime(priority, lock_memory=False)
        clock = WallClock()
        t0 = clock.now()
        for k in range(1, int(duration_s / period_s) + 1):
            deadline = t0 + k * period_s
            clock.sleep_until(deadline)
            rec.add(clock.now() - deadline)
        result["realtime"] = float(not any("SCHED_FIFO" in w for w in warnings))

    thread = threading.Thread(target=loop)
    thread.start()
    thread.join()
    p50, p99, p999 = rec.percentiles_us(50, 99, 99.9)
    return {"p50_us": p50, "p99_us": p99, "p999_us": p999, "max_us": rec.maximum * 1e6,
            "samples": float(rec.count), **result}


class LatencyRecorder:
    """A preallocated ring of samples [s]; percentiles over the last ``capacity``."""

    def __init__(self, capacity: int = 1_000_000) -> None:
        self.values = np.zeros(capacity)
        self.count = 0
        self.maximum = 0.0

    def add(self, value: float) -> None:
        self.values[self.count % len(self.values)] = value
        self.count += 1
        if value > self.maximum:
            self.maximum = value

    def percentiles_us(self, *qs: float) -> list[float]:
        n = min(self.count, len(self.values))
        if n == 0:
            return [float("nan")] * len(qs)
        return [float(v) * 1e6 for v in np.percentile(self.values[:n], qs)]

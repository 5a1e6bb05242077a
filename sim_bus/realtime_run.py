"""A scenario in real time, over a bus: the scenario driver on the wall-clock runner.

It waits until the plant and the ECU are on the bus (a ClutchPosition and a ClutchECUStatus
frame seen), then runs ``ScenarioDriver`` (a PositionRequest every 10 ms on absolute
deadlines) for ``duration_s`` and records what it sees. The trace has a row per PlantTruth
frame (10 ms), judged on the true position it carries; the true load and friction force
are not on the bus (those columns are NaN and the report says null).

Faults: the driver produces those of its own frames (PositionRequest dropped, delayed not,
corrupted, counter repeated, a signal set or frozen, the driver silenced); the others need
the processes or the bus and are listed in ``unreachable_faults``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np

from ecu.contract import BusContract
from ecu.runner import RunnerSummary, WallClockRunner
from sim_bus.driver import BusRecord, ScenarioDriver
from sim_bus.faults import FaultInjector
from sim_bus.scenario import FaultSpec, Scenario


class RealTimeRunError(RuntimeError):
    """The processes the scenario needs are not on the bus."""


@dataclass
class RealTimeResult:
    trace: dict[str, np.ndarray]
    wall_s: float
    record: BusRecord
    runner: RunnerSummary
    unreachable_faults: list[str]


def driver_can_inject(f: FaultSpec) -> bool:
    """True for a fault the scenario driver produces on its own frames."""
    if f.kind == "silence":
        return f.node == "driver"
    return f.message == "PositionRequest" and f.kind in (
        "drop", "corrupt", "repeat_counter", "set", "freeze")


def wait_for_nodes(bus: can.BusABC, contract: BusContract, timeout_s: float,
                   gone: Callable[[], str | None] | None = None) -> None:
    """Wait up to ``timeout_s`` for a frame of the plant and one of the ECU; ``gone``
    (polled every 0.1 s) says why a node can no longer come (a process that exited), which
    ends the wait at once."""
    wanted = {contract["ClutchPosition"].frame_id: "the plant (ClutchPosition)",
              contract["ClutchECUStatus"].frame_id: "the ECU (ClutchECUStatus)"}
    seen: set[int] = set()
    all_ids = set(wanted)

    def missing() -> str:
        return ", ".join(v for k, v in wanted.items() if k not in seen)

    deadline = time.monotonic() + timeout_s
    while seen != all_ids and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.1)
        if msg is not None and msg.arbitration_id in wanted:
            seen.add(msg.arbitration_id)
        why = None if gone is None or seen == all_ids else gone()
        if why is not None:
            raise RealTimeRunError(f"no frames from {missing()}: {why}")
    if seen != all_ids:
        raise RealTimeRunError(f"no frames from {missing()} within {timeout_s} s")


def run_realtime(scenario: Scenario, bus: can.BusABC, contract: BusContract,
                 wait_s: float = 15.0, realtime: bool = False,
                 start: Callable[[], float] | None = None,
                 gone: Callable[[], str | None] | None = None) -> RealTimeResult:
    """Play the scenario on ``bus``; return the trace, the bus record and the figures.

    Without ``start`` the driver injects the faults it can produce itself. With it (the
    demo, whose hub, plant and signals inject every fault), ``start()`` is called once the
    nodes are up and returns the wall-clock time (time.time()) of the scenario's t = 0,
    which the driver waits for; it injects nothing itself.
    """
    wait_for_nodes(bus, contract, wait_s, gone)
    start_at = None
    injector: FaultInjector | None = None
    if start is None:
        injector = FaultInjector([f for f in scenario.faults if driver_can_inject(f)],
                                 contract, scenario.duration_s, scenario.seed)
        unreachable = [f"{f.kind} {f.message or f.node or f.valve} at {f.t_s} s"
                       for f in scenario.faults if not driver_can_inject(f)]
    else:
        unreachable = []
        epoch = start()
        while (rest := epoch - time.time()) > 0.002:
            time.sleep(min(rest - 0.002, 0.05))
            while bus.recv(timeout=0.0) is not None:
                pass  # what came before t = 0 is not the scenario's
        # t = 0 is the agreed epoch, however late this process wakes for it
        start_at = epoch - (time.time() - time.perf_counter())
    driver = ScenarioDriver(scenario, contract, record_trace=True, injector=injector)
    runner = WallClockRunner(bus, driver, realtime=realtime)
    t0 = time.perf_counter()
    summary = runner.run(scenario.duration_s, start_at)
    wall = time.perf_counter() - t0
    if summary.bus_error:
        raise RealTimeRunError(f"the bus failed: {summary.bus_error}")
    if not len(driver.trace):
        raise RealTimeRunError("no PlantTruth frame was seen during the run")
    return RealTimeResult(driver.trace.array(), wall, driver.record, summary, unreachable)

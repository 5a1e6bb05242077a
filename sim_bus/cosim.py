"""Lock-step co-simulation in virtual time: plant, ECU and a simulated CAN bus in one process.

Every frame goes through the DBC codec (alive counters and CRCs included). The simulated bus
costs what a real one costs: a frame occupies the wire for its worst-case-stuffed bit time
at the configured bitrate, one frame at a time, and when the bus goes idle the waiting frame
with the lowest identifier wins arbitration. Time is integer nanoseconds, counted from the
sample index (t_k = k·T), never accumulated; the plant is advanced to the integration tick
at or after each event that concerns it (a valve frame acts from the next 0.1 ms tick).

One sample period, at 500 kbit/s: at t_k the plant sends ClutchPosition (240 µs on the
wire), the ECU answers at once with ValveCommand (200 µs), which the plant applies from
t_k + 0.5 ms, i.e. the observer's ``transport_delay_s``. Every 10 ms the test driver's
PositionRequest, the ECU's status and estimate frames and the plant's truth frame share
the bus too, and the J1939 network management (``ecu.j1939``: the ECU and the actuator
claim their addresses at t = 0) and the ECU's DM1 every second. The scenario's faults
(``sim_bus.faults``) act between each sender and the bus, and on the nodes (stalls) and
the actuator's valves.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass

import numpy as np

from ecu.contract import BusContract, Frame, frame_time_s, load_contract
from ecu.core import EcuCore, Feedback
from ecu.j1939 import J1939Config, J1939Node, default_config
from ecu.node import EcuNode
from ecu.params import ParameterSet
from ecu.runner import Node, superseded
from sim_bus.cosim_kernels import record_row
from sim_bus.driver import ScenarioDriver
from sim_bus.faults import FaultInjector
from sim_bus.plant import ClutchPlant
from sim_bus.plant_node import PlantNode
from sim_bus.scenario import FaultSpec, Scenario
from sim_bus.trace import TraceTable

NS = 1_000_000_000

ACTUATOR, ECU, DRIVER = "actuator", "ecu", "driver"


class SimulatedBus:
    """One CAN channel: priority arbitration and bit-time occupancy, in virtual time."""

    def __init__(self, bitrate: float) -> None:
        self.bitrate = bitrate
        self._pending: list[tuple[int, int, str, bytes]] = []  # heap of (id, seq, sender, data)
        self._seq = 0
        self.in_flight: tuple[int, str, int, bytes] | None = None  # (end_ns, sender, id, data)
        self._durations: dict[tuple[int, int], int] = {}
        self.frames = 0
        self.busy_ns = 0

    def queue(self, sender: str, frame_id: int, data: bytes) -> None:
        heapq.heappush(self._pending, (frame_id, self._seq, sender, data))
        self._seq += 1

    def start_next(self, now_ns: int) -> None:
        """If the wire is idle, the lowest waiting identifier starts transmitting now."""
        if self.in_flight is None and self._pending:
            frame_id, _, sender, data = heapq.heappop(self._pending)
            key = (len(data), frame_id > 0x7FF)
            duration = self._durations.get(key)
            if duration is None:
                duration = round(frame_time_s(len(data), self.bitrate, key[1]) * NS)
                self._durations[key] = duration
            self.in_flight = (now_ns + duration, sender, frame_id, data)
            self.busy_ns += duration

    def finish(self) -> tuple[int, str, int, bytes]:
        assert self.in_flight is not None
        done, self.in_flight = self.in_flight, None
        self.frames += 1
        return done


@dataclass
class SimResult:
    scenario: Scenario
    trace: dict[str, np.ndarray]
    wall_s: float
    bus_frames: int
    bus_load: float
    ecu_node: EcuNode
    plant_node: PlantNode
    driver: ScenarioDriver
    injected: list[dict[str, object]]
    ecu_j1939: J1939Node
    plant_j1939: J1939Node
    #: every frame the bus carried: (end of its time on the wire [s], sender, id, data),
    #: when ``record_frames``
    frames: list[tuple[float, str, int, bytes]]


NODE_ORDER = (ACTUATOR, DRIVER, ECU)  # who ticks first when ticks coincide


def run_cosimulation(scenario: Scenario, plant_params: ParameterSet, ecu_params: ParameterSet,
                     contract: BusContract | None = None,
                     j1939: dict[str, J1939Config] | None = None,
                     extra_nodes: dict[str, Node] | None = None,
                     record_frames: bool = False) -> SimResult:
    """Run ``scenario`` in virtual time to its end; return the trace and what the bus
    carried (``CoSimulation``, run in one go)."""
    sim = CoSimulation(scenario, plant_params, ecu_params, contract, j1939, extra_nodes,
                       record_frames)
    sim.run_until(scenario.duration_s)
    return sim.result()


class CoSimulation:
    """The lock-step co-simulation, resumable: ``run_until(t)`` advances virtual time.

    The nodes are the ones the wall-clock runner serves (``EcuNode``, ``PlantNode``,
    ``ScenarioDriver``): each ticks on its own period at t = k·period (integer ns), and
    gets every frame of the others at the end of its time on the wire. A stalled node
    processes nothing: frames to it wait (and keep their receive times), and at the end of
    the stall it gets them, less those superseded by a newer frame of their identifier
    (``ecu.runner.superseded``: the newest sample, not every stale one), and the ticks of
    the deadlines then at most two periods old (the older ones skipped, never a burst), as
    from the wall-clock runner.

    ``j1939``: the J1939 identity of "ecu" and "actuator" (default: the DBC's addresses and
    ``ecu.j1939.DEFAULT_NAMES``). ``extra_nodes``: more nodes on the bus by name (a second
    claimant of an address, a listen-only ECU), ticking after the others. Between two
    ``run_until`` calls the scenario may grow (``set_scenario``: more reference points) and
    faults may be added (``inject``); ``sim_bus.rig.ClutchRig`` does both.
    """

    def __init__(self, scenario: Scenario, plant_params: ParameterSet, ecu_params: ParameterSet,
                 contract: BusContract | None = None,
                 j1939: dict[str, J1939Config] | None = None,
                 extra_nodes: dict[str, Node] | None = None,
                 record_frames: bool = False) -> None:
        contract = contract or load_contract()
        self.contract = contract
        self.scenario = scenario
        pressure_sensor = scenario.feedback == Feedback.PRESSURE_SENSOR
        self.plant = ClutchPlant(plant_params, seed=scenario.seed, noise=scenario.noise,
                                 y0_m=scenario.initial_position_mm * 1e-3)
        self.plant_node = PlantNode(self.plant, contract, pressure_sensor=pressure_sensor)
        init = scenario.observer_initial
        self.core = EcuCore(ecu_params, init.theta if init else None, init.D if init else None,
                            Feedback(scenario.feedback))
        self.ecu_node = EcuNode(self.core, contract)
        identities = j1939 or {}
        self.ecu_j1939 = J1939Node(self.ecu_node, contract,
                                   identities.get("ecu") or default_config(contract, "ecu"))
        self.plant_j1939 = J1939Node(self.plant_node, contract, identities.get("actuator")
                                     or default_config(contract, "actuator"))
        self.driver = ScenarioDriver(scenario, contract)
        self.injector = FaultInjector(scenario.faults, contract, scenario.duration_s,
                                      scenario.seed)
        self.bus = SimulatedBus(scenario.bitrate)
        self.nodes: dict[str, Node] = {ACTUATOR: self.plant_j1939, DRIVER: self.driver,
                                       ECU: self.ecu_j1939}
        self.nodes.update(extra_nodes or {})
        self.order = (*NODE_ORDER, *(extra_nodes or {}))
        self.record_frames = record_frames
        self.frames: list[tuple[float, str, int, bytes]] = []
        self.period_ns = {name: round(node.period_s * NS) for name, node in self.nodes.items()}
        self.next_tick = dict.fromkeys(self.nodes, 0)
        self.held: dict[str, list[tuple[int, int, bytes]]] = {name: [] for name in self.nodes}
        self.late_deadlines: dict[str, list[int]] = {}  # a stalled node's deadlines at wake-up
        self.delayed: list[tuple[int, int, str, int, bytes]] = []
        self.stuck_changes = [round(t * NS) for t in self.injector.change_times()]
        self.now_ns = 0       # every event before this time has been processed
        self.wall_s = 0.0
        self._seq = 0
        # a row per 1 ms, at most ~8 s ahead (an open-ended ClutchRig's scenario lasts 1e5 s)
        self.trace = TraceTable(min(round(scenario.duration_s * 1e3) + 2, 8192))
        self.coulomb_n = ecu_params.actuator.coulomb_friction_n  # the ECU's F (its φᵀθ̂ + F·ẑ)

    @property
    def now_s(self) -> float:
        return self.now_ns / NS

    def set_scenario(self, scenario: Scenario) -> None:
        """The scenario from now on (its reference and duration; the rest as at the start)."""
        self.scenario = scenario
        self.driver.scenario = scenario

    def inject(self, spec: FaultSpec) -> None:
        """Add a fault (its ``t_s`` not before now)."""
        self.injector.add(spec, self.scenario.duration_s)
        self.stuck_changes = sorted({*self.stuck_changes, *(
            round(t * NS) for t in self.injector.change_times() if round(t * NS) >= self.now_ns)})

    def _send(self, sender: str, frames: list[Frame], t_ns: int) -> None:
        injector, bus = self.injector, self.bus
        for frame_id, data in frames:
            out = injector.outgoing(sender, frame_id, data, t_ns / NS)
            if out is None:
                continue
            release_ns = max(round(out[0] * NS), t_ns)
            if release_ns > t_ns:
                heapq.heappush(self.delayed, (release_ns, self._seq, sender, frame_id, out[1]))
                self._seq += 1
            else:
                bus.queue(sender, frame_id, out[1])

    def _record(self, t_ns: int) -> None:
        """The trace row at ``t_ns``, in one compiled call (``cosim_kernels.record_row``:
        every column as the plant's and the observer's properties give it)."""
        plant, core, node, trace = self.plant, self.core, self.ecu_node, self.trace
        t_s = t_ns / NS
        row = trace.next_row()
        record_row(trace.buffer, row, plant.packed_floats, plant.packed_ints, core.packed_floats,
                   core.packed_ints, t_s, self.scenario.target_at(t_s) * 1e-3, plant.y_measured,
                   float(node.supply), float(node.exhaust), float(node.mode()),
                   self.coulomb_n)

    def run_until(self, t_end_s: float) -> None:
        """Process every event before ``t_end_s`` [s of virtual time]."""
        end_ns = round(t_end_s * NS)
        bus, nodes, next_tick, held = self.bus, self.nodes, self.next_tick, self.held
        delayed, injector, order = self.delayed, self.injector, self.order
        wall0 = time.perf_counter()
        inf = 1 << 62
        while True:
            stuck_changes = self.stuck_changes
            t_flight = bus.in_flight[0] if bus.in_flight is not None else inf
            t_delayed = delayed[0][0] if delayed else inf
            t_stuck = stuck_changes[0] if stuck_changes else inf
            name, t_tick = order[0], next_tick[order[0]]
            for other in order[1:]:  # the first in NODE_ORDER among those due first
                if next_tick[other] < t_tick:
                    name, t_tick = other, next_tick[other]
            t = t_tick
            if t_flight < t:
                t = t_flight
            if t_delayed < t:
                t = t_delayed
            if t_stuck < t:
                t = t_stuck
            if t >= end_ns:
                break
            if t == t_flight:
                t_ns, sender, frame_id, data = bus.finish()
                if self.record_frames:
                    self.frames.append((t_ns / NS, sender, frame_id, data))
                for receiver, node in nodes.items():
                    if receiver == sender:
                        continue
                    if injector.stall_end(receiver, t_ns / NS) is not None:
                        held[receiver].append((t_ns, frame_id, data))
                    else:
                        self._send(receiver, node.on_frame(frame_id, data, t_ns / NS),
                                   t_ns)
            elif t == t_delayed:
                _, _, sender, frame_id, data = heapq.heappop(delayed)
                bus.queue(sender, frame_id, data)
            elif t == t_stuck:
                stuck_changes.pop(0)
                self.plant_node.advance_to(t / NS)
                self.plant.stuck = injector.stuck_valves(t / NS)
            else:
                node = nodes[name]
                period = self.period_ns[name]
                stall_end = injector.stall_end(name, t / NS)
                if stall_end is not None:  # wakes at the stall's end
                    wake = max(round(stall_end * NS), t + 1)
                    next_tick[name] = wake
                    # as the wall-clock runner: the deadlines more than two periods old skipped
                    latest = wake // period * period
                    self.late_deadlines[name] = [d for d in (latest - period, latest) if d >= t]
                    continue
                waiting = held[name]  # what a stall kept from the node (usually nothing)
                if waiting:
                    skip = superseded([(t_rx, i) for t_rx, i, _ in waiting], t, period,
                                      getattr(node, "sample_ids", frozenset()))
                    for (t_rx, frame_id, data), stale in zip(waiting, skip, strict=True):
                        if not stale:  # else a newer sample of its identifier waits too
                            self._send(name, node.on_frame(frame_id, data, t_rx / NS, t / NS),
                                       t)
                    waiting.clear()
                deadlines = self.late_deadlines.pop(name, None) or [t]
                for deadline in deadlines:  # each tick with its deadline's time
                    self._send(name, node.on_tick(deadline / NS), t)
                if name == ACTUATOR:
                    self._record(t)
                next_tick[name] = (deadlines[-1] // period + 1) * period
            bus.start_next(t)
        self.now_ns = max(self.now_ns, end_ns)
        self.wall_s += time.perf_counter() - wall0

    def result(self) -> SimResult:
        return SimResult(
            scenario=self.scenario, trace=self.trace.array(), wall_s=self.wall_s,
            bus_frames=self.bus.frames, bus_load=self.bus.busy_ns / max(self.now_ns, 1),
            ecu_node=self.ecu_node, plant_node=self.plant_node, driver=self.driver,
            injected=self.injector.counts(), ecu_j1939=self.ecu_j1939,
            plant_j1939=self.plant_j1939, frames=self.frames,
        )

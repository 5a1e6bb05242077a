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
the bus too.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ecu.contract import BusContract, frame_time_s, load_contract
from ecu.core import EcuCore, Feedback
from ecu.node import EcuNode
from ecu.params import ParameterSet
from sim_bus.plant import ClutchPlant
from sim_bus.plant_node import PlantNode
from sim_bus.scenario import Scenario

NS = 1_000_000_000

PLANT, ECU, DRIVER = "plant", "ecu", "driver"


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
class Trace:
    """One row per 1 ms sample, taken at the sample instant (SI units)."""

    columns: tuple[str, ...] = (
        "t_s", "target_m", "y_m", "v_m_s", "p_a_pa", "p_b_pa", "z",
        "y_hat_m", "v_hat_m_s", "p_a_hat_pa", "p_b_hat_pa", "d_hat", "theta1_hat", "theta2_hat",
        "supply", "exhaust", "mode", "load_force_n", "load_force_hat_n")
    rows: list[tuple[float, ...]] = field(default_factory=list)

    def array(self) -> dict[str, np.ndarray]:
        data = np.array(self.rows, dtype=float)
        return {name: data[:, i] for i, name in enumerate(self.columns)}


@dataclass
class SimResult:
    scenario: Scenario
    trace: dict[str, np.ndarray]
    wall_s: float
    bus_frames: int
    bus_load: float
    ecu_node: EcuNode
    plant_node: PlantNode


def run_cosimulation(scenario: Scenario, plant_params: ParameterSet, ecu_params: ParameterSet,
                     contract: BusContract | None = None) -> SimResult:
    """Run ``scenario`` in virtual time; return the trace and what the bus carried."""
    contract = contract or load_contract()
    pressure_sensor = scenario.feedback == Feedback.PRESSURE_SENSOR
    plant = ClutchPlant(plant_params, seed=scenario.seed, noise=scenario.noise,
                        y0_m=scenario.initial_position_mm * 1e-3)
    plant_node = PlantNode(plant, contract, pressure_sensor=pressure_sensor)
    init = scenario.observer_initial
    core = EcuCore(ecu_params, init.theta if init else None, init.D if init else None,
                   Feedback(scenario.feedback))
    ecu_node = EcuNode(core, contract)
    request_codec = contract["PositionRequest"]
    request_counter = 0
    bus = SimulatedBus(scenario.bitrate)

    sample_ns = round(plant_params.sensor.sample_period_s * NS)
    tick_ns = round(plant_params.simulation.integration_step_s * NS)
    request_every = round(request_codec.cycle_s * NS / sample_ns)
    status_every = round(contract["ClutchECUStatus"].cycle_s * NS / sample_ns)
    n_samples = round(scenario.duration_s * NS / sample_ns)
    h = plant_params.simulation.integration_step_s
    friction = plant_params.actuator.coulomb_friction_n
    trace = Trace()
    rows = trace.rows

    def advance_plant(t_ns: int) -> None:
        tick = -(-t_ns // tick_ns)  # the tick at or after t
        if tick > plant.tick:
            plant.do_step(plant.t, (tick - plant.tick) * h)

    wall0 = time.perf_counter()
    k = 0
    end_ns = n_samples * sample_ns
    while True:
        t_sample = k * sample_ns if k < n_samples else end_ns
        flight = bus.in_flight
        if flight is not None and flight[0] <= t_sample:
            t_ns, sender, frame_id, data = bus.finish()
            if sender != PLANT:
                advance_plant(t_ns)
                plant_node.on_frame(frame_id, data)
            if sender != ECU:
                for out_id, out_data in ecu_node.on_frame(frame_id, data):
                    bus.queue(ECU, out_id, out_data)
            bus.start_next(t_ns)
            continue
        if k == n_samples:
            break
        # the sample instant t_k
        advance_plant(t_sample)
        t_s = t_sample / NS
        target_mm = scenario.target_at(t_s)
        est = core.observer.state
        y = plant.y
        rows.append((
            t_s, target_mm * 1e-3, y, plant.v, plant.p_a, plant.p_b, plant.z,
            est.y_m, est.v_m_s, core.observer.p_a_pa, core.observer.p_b_pa, est.d_n_s_per_m,
            est.theta[0], est.theta[1] if len(est.theta) > 1 else math.nan,
            float(core.last.supply), float(core.last.exhaust), float(core.last.mode),
            plant.physics.load.force(y) + plant_params.actuator.damping_n_s_per_m * plant.v
            + friction * plant.z,
            core.observer.load_and_friction_force_n(y),
        ))
        for frame_id, data in plant_node.sample_frames():
            bus.queue(PLANT, frame_id, data)
        if k % request_every == 0:
            bus.queue(DRIVER, request_codec.frame_id, request_codec.encode(
                {"Enable": 1, "TargetPosition": target_mm}, request_counter))
            request_counter += 1
        if k % status_every == status_every - 1:
            for frame_id, data in ecu_node.status_frames():
                bus.queue(ECU, frame_id, data)
        bus.start_next(t_sample)
        k += 1
    wall_s = time.perf_counter() - wall0
    return SimResult(
        scenario=scenario, trace=trace.array(), wall_s=wall_s, bus_frames=bus.frames,
        bus_load=bus.busy_ns / max(n_samples * sample_ns, 1), ecu_node=ecu_node,
        plant_node=plant_node,
    )

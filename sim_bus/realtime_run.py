"""A scenario in real time, over a bus: the test driver and the judge in one process.

It waits until the plant and the ECU are on the bus (a ClutchPosition and a ClutchECUStatus
frame seen), then sends the scenario's PositionRequest every 10 ms on absolute deadlines for
``duration_s``, and records what it sees: ClutchPosition (the measured position, judged at
1 ms; the sensor noise is ~1 µm), PlantTruth (true pressures and velocity, 10 ms),
ValveCommand, ClutchECUStatus and ObserverEstimates. The trace has the columns of the
virtual-time one (held between frames) and goes to the same report. The true load and
friction force are not on the bus: those columns are NaN and the report says null.
"""

from __future__ import annotations

import math
import time

import can
import numpy as np

from ecu.contract import AliveCounter, BusContract, FrameError
from sim_bus.cosim import Trace
from sim_bus.scenario import Scenario


class RealTimeRunError(RuntimeError):
    """The processes the scenario needs are not on the bus."""


def wait_for_nodes(bus: can.BusABC, contract: BusContract, timeout_s: float) -> None:
    wanted = {contract["ClutchPosition"].frame_id: "the plant (ClutchPosition)",
              contract["ClutchECUStatus"].frame_id: "the ECU (ClutchECUStatus)"}
    seen: set[int] = set()
    deadline = time.monotonic() + timeout_s
    while seen != set(wanted) and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.1)
        if msg is not None and msg.arbitration_id in wanted:
            seen.add(msg.arbitration_id)
    if seen != set(wanted):
        missing = ", ".join(v for k, v in wanted.items() if k not in seen)
        raise RealTimeRunError(f"no frames from {missing} within {timeout_s} s")


def run_realtime(scenario: Scenario, bus: can.BusABC, contract: BusContract,
                 wait_s: float = 15.0) -> tuple[dict[str, np.ndarray], float]:
    """Play the scenario on ``bus``; return the trace and the wall time."""
    wait_for_nodes(bus, contract, wait_s)
    req = contract["PositionRequest"]
    ids = {contract[n].frame_id: contract[n] for n in
           ("ClutchPosition", "PlantTruth", "ValveCommand", "ClutchECUStatus",
            "ObserverEstimates")}
    position_id = contract["ClutchPosition"].frame_id
    counter = AliveCounter()
    state = {"p_a_pa": math.nan, "p_b_pa": math.nan, "v_m_s": math.nan,
             "y_hat_m": math.nan, "v_hat_m_s": math.nan, "p_a_hat_pa": math.nan,
             "p_b_hat_pa": math.nan, "d_hat": math.nan, "theta1_hat": math.nan,
             "theta2_hat": math.nan, "supply": 0.0, "exhaust": 0.0, "mode": 0.0}
    trace = Trace()
    period = req.cycle_s
    t0 = time.perf_counter()
    k = 0
    while True:
        deadline = t0 + k * period
        now = time.perf_counter()
        if now >= deadline:
            t_rel = k * period
            if t_rel >= scenario.duration_s:
                break
            target = scenario.target_at(t_rel)
            bus.send(can.Message(arbitration_id=req.frame_id, is_extended_id=True,
                                 data=req.encode({"Enable": 1, "TargetPosition": target},
                                                 counter.next())))
            k += 1
            continue
        msg = bus.recv(timeout=deadline - now)
        if msg is None or msg.arbitration_id not in ids:
            continue
        codec = ids[msg.arbitration_id]
        try:
            v = codec.decode(bytes(msg.data))
        except FrameError:
            continue
        t = time.perf_counter() - t0
        if msg.arbitration_id == position_id:
            trace.rows.append((
                t, scenario.target_at(t) * 1e-3, v["PistonPosition"] * 1e-3, state["v_m_s"],
                state["p_a_pa"], state["p_b_pa"], math.nan, state["y_hat_m"],
                state["v_hat_m_s"], state["p_a_hat_pa"], state["p_b_hat_pa"], state["d_hat"],
                state["theta1_hat"], state["theta2_hat"], state["supply"], state["exhaust"],
                state["mode"], math.nan, math.nan))
        elif codec.name == "PlantTruth":
            state.update(p_a_pa=v["TruePressureA"] * 1e3, p_b_pa=v["TruePressureB"] * 1e3,
                         v_m_s=v["TrueVelocity"])
        elif codec.name == "ValveCommand":
            state.update(supply=float(v["SupplyValve"]), exhaust=float(v["ExhaustValve"]))
        elif codec.name == "ClutchECUStatus":
            state.update(mode=float(v["Mode"]), y_hat_m=v["EstimatedPosition"] * 1e-3,
                         v_hat_m_s=v["EstimatedVelocity"])
        else:
            state.update(p_a_hat_pa=v["EstPressureA"] * 1e3, p_b_hat_pa=v["EstPressureB"] * 1e3,
                         theta1_hat=v["EstTheta1"], theta2_hat=v["EstTheta2"],
                         d_hat=v["EstDamping"])
    wall = time.perf_counter() - t0
    if not trace.rows:
        raise RealTimeRunError("no ClutchPosition frame was seen during the run")
    return trace.array(), wall

"""Virtual-time speed of the lock-step co-simulation, and where the time goes.

Prints, for the Fig. 3 scenario (ECU + plant + simulated bus, one core): simulated seconds
per wall second (median and best of N runs), then the cost of each piece per 1 ms sample
(median over many calls) so the bound is visible.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

from ecu.contract import load_contract
from ecu.controller import ControllerInput, SwitchedController
from ecu.core import EcuCore
from ecu.jit import JIT_ENABLED
from ecu.native import NATIVE, WHY
from ecu.observer import AdaptiveObserver
from ecu.params import ParameterSet
from sim_bus.cosim import CoSimulation, run_cosimulation
from sim_bus.plant import ClutchPlant
from sim_bus.scenario import Scenario, load_scenario, scenario_parameters

SCENARIO = "fig3-perturbed"  # the shipped scenario


def per_call_us(fn: Callable[[], object], n: int = 2000, repeats: int = 7) -> float:
    """Median over ``repeats`` batches of the mean time of one call [µs]."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        samples.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(samples)


def main(runs: int = 5) -> dict[str, float]:
    scenario = load_scenario(SCENARIO)
    plant_params, ecu_params = scenario_parameters(scenario)
    run_cosimulation(scenario, plant_params, ecu_params)  # warm-up: JIT cache, imports
    walls = [run_cosimulation(scenario, plant_params, ecu_params).wall_s for _ in range(runs)]
    speed_median = scenario.duration_s / statistics.median(walls)
    speed_best = scenario.duration_s / min(walls)
    print(f"virtual time, {scenario.name} ({scenario.duration_s} s simulated, {runs} runs, one core; "
          f"per-frame code {'compiled' if NATIVE else 'Python'}: {WHY}; numba "
          f"{'on' if JIT_ENABLED else 'off'}):")
    print(f"  speed: median {speed_median:.1f}x real time, best {speed_best:.1f}x "
          f"(wall median {statistics.median(walls) * 1e3:.1f} ms); target >= 100x")
    per_sample_us = statistics.median(walls) / (scenario.duration_s * 1000) * 1e6

    contract = load_contract()
    plant = ClutchPlant(plant_params, seed=1, y0_m=0.004)
    k = [0]

    def plant_step() -> None:
        plant.do_step(k[0] * 1e-3, 1e-3)
        k[0] += 1

    obs = AdaptiveObserver(ecu_params, 0.004)
    j = [0]

    def observer_update() -> None:
        obs.update(0.004, 10 * j[0])
        j[0] += 1

    ctrl = SwitchedController(ecu_params)
    u = ControllerInput(target_m=0.0045, enabled=True, x1_m=0.004, x2_m_s=0.0, ydot_m_s=0.0,
                        x3_j=74.0,
                        p_a_pa=3.76e5, p_b_pa=1.013e5, theta=(4.0, 5.0), d_n_s_per_m=2000.0,
                        committed_supply_j=0.0, committed_exhaust_j=0.0,
                        supply_horizon_s=0.0025, exhaust_horizon_s=0.004)
    core = EcuCore(ecu_params)
    core.set_request(0.004, True)
    n = [0]

    def core_step() -> None:
        core.step(0.004, 10 * n[0])
        n[0] += 1

    codec = contract["ClutchPosition"]
    valves = contract["ValveCommand"]
    frame = codec.encode({"SensorStatus": 0, "PistonPosition": 4.0}, 1)
    pieces = {
        "plant do_step(1 ms)": per_call_us(plant_step),
        "observer update (1 ms)": per_call_us(observer_update),
        "controller call": per_call_us(lambda: ctrl(u)),
        "ECU core step (observer + controller)": per_call_us(core_step),
        "encode ClutchPosition": per_call_us(
            lambda: codec.encode({"SensorStatus": 0, "PistonPosition": 4.0}, 1)),
        "decode ClutchPosition": per_call_us(lambda: codec.decode(frame)),
        "encode ValveCommand": per_call_us(
            lambda: valves.encode({"SupplyValve": 1, "ExhaustValve": 0}, 1)),
    }
    print(f"  per 1 ms sample in the co-simulation: {per_sample_us:.1f} us; pieces alone "
          f"(median per call):")
    for name, us in pieces.items():
        print(f"    {name:<40} {us:7.2f} us")
    split = node_split(scenario, plant_params, ecu_params)
    print("  where a simulated millisecond goes (one more run, each node's calls timed, the ECU "
          "and the actuator\n  with their J1939 layer; the timing adds ~0.5 us a call):")
    for name, (us_per_ms, calls_per_ms) in split.items():
        print(f"    {name:<40} {us_per_ms:7.1f} us/ms  ({calls_per_ms:.1f} calls/ms)")
    print("  bound: the nodes' Python per frame and per tick (J1939 layer, safety checks, "
          "DBC codec, event loop, trace) around compiled kernels of a few us")
    return {"speed_median_x": speed_median, "speed_best_x": speed_best,
            "per_sample_us": per_sample_us, **pieces}


class TimedNode:
    """A node of the co-simulation with its on_frame / on_tick timed (a wrapper: compiled
    classes take no patched methods); every other attribute is the node's."""

    def __init__(self, node: Any, name: str, spent: dict[str, float], calls: dict[str, int]
                 ) -> None:
        self.node, self.name, self.spent, self.calls = node, name, spent, calls

    def __getattr__(self, attr: str) -> Any:
        return getattr(self.node, attr)

    def _timed(self, label: str, fn: Callable[..., Any], *args: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self.spent[label] = self.spent.get(label, 0.0) + time.perf_counter() - t0
            self.calls[label] = self.calls.get(label, 0) + 1

    def on_frame(self, *args: Any) -> Any:
        return self._timed(f"{self.name} on_frame", self.node.on_frame, *args)

    def on_tick(self, *args: Any) -> Any:
        return self._timed(f"{self.name} on_tick", self.node.on_tick, *args)


def node_split(scenario: Scenario, plant_params: ParameterSet, ecu_params: ParameterSet
               ) -> dict[str, tuple[float, float]]:
    """One co-simulation with every node's on_frame / on_tick timed, the rest (event loop,
    bus, fault injector, trace row) as the remainder of the run's wall time:
    {what: (us per simulated ms, calls per simulated ms)}, largest first."""
    sim = CoSimulation(scenario, plant_params, ecu_params)
    spent: dict[str, float] = {}
    calls: dict[str, int] = {}
    for name, node in list(sim.nodes.items()):
        sim.nodes[name] = TimedNode(node, name, spent, calls)
    sim.run_until(scenario.duration_s)
    spent["the rest: event loop, bus, faults, trace"] = sim.wall_s - sum(spent.values())
    calls["the rest: event loop, bus, faults, trace"] = 0
    ms = scenario.duration_s * 1e3
    return {label: (spent[label] / ms * 1e6, calls[label] / ms)
            for label in sorted(spent, key=lambda k: -spent[k])}


if __name__ == "__main__":
    main()

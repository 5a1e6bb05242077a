"""The ECU's frame-to-answer work, and the virtual-time speed, compiled and plain side by side.

frame to answer: ``EcuNode.on_frame`` for one ClutchPosition frame, from the bytes in to the
ValveCommand bytes out: DBC decode with CRC and alive counter, plausibility, observer
(1 ms at 0.1 ms), controller, DBC encode. The ECU is armed and follows a Fig. 3-like
trajectory of a plant emulator in the loop (the plant's time is not counted), so every
branch the real loop takes is taken. Percentiles over ``frames`` frames.

Each variant runs in its own process (the switches are read at import): "compiled" with
the per-frame modules compiled by mypyc (``ecu.native``) and the kernels by numba
(``ecu.jit``), "numba only" with ``CLUTCH_NO_NATIVE=1``, "plain" Python with both off.

    python bench/frame_to_answer.py [--frames N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
#: (name, CLUTCH_NO_NATIVE, CLUTCH_NO_JIT)
VARIANTS = (("compiled", "0", "0"), ("numba only", "1", "0"), ("plain", "1", "1"))


def measure(frames: int) -> dict[str, Any]:
    """In this process: frame-to-answer percentiles [µs] and the virtual-time speed."""
    sys.path.insert(0, str(ROOT))
    import gc

    from ecu.contract import AliveCounter, load_contract
    from ecu.core import EcuCore, warm_up
    from ecu.jit import JIT_ENABLED
    from ecu.native import NATIVE, WHY
    from ecu.node import EcuNode
    from ecu.params import load_parameters
    from sim_bus.cosim import run_cosimulation
    from sim_bus.plant import ClutchPlant
    from sim_bus.plant_node import PlantNode
    from sim_bus.scenario import load_scenario, scenario_parameters

    params = load_parameters()
    warm_up(params)
    contract = load_contract()
    node = EcuNode(EcuCore(params), contract)
    # the chain alone (decode, observer, controller, encode), on a second core fed
    # the same frames: what the node adds (E2E, plausibility, timeouts, monitors) is the
    # difference
    chain_core = EcuCore(params)
    position = contract["ClutchPosition"]
    chain_counter = AliveCounter()
    chain_us: list[float] = []
    same = 0  # frames where the second core decides what the node sent
    plant_node = PlantNode(ClutchPlant(params, seed=1), contract)
    request = contract["PositionRequest"]
    valve = contract["ValveCommand"]
    targets = (12.0, 6.0, 4.5, 3.0, 0.5)
    times_us: list[float] = []
    opened = 0
    counter = 0
    gc.disable()
    for k in range(frames + 20):
        t = k * 1e-3
        if k % 10 == 0:  # the driver's 10 ms requests: Enable 0 first, then targets
            target = targets[(k // 300) % len(targets)]
            frame = request.encode({"Enable": int(k > 0), "TargetPosition": target}, counter)
            counter += 1
            node.on_frame(request.frame_id, frame, t)
        for frame_id, data in plant_node.on_tick(t):
            if frame_id != contract["ClutchPosition"].frame_id:
                continue
            t0 = time.perf_counter_ns()
            answer = node.on_frame(frame_id, data, t)
            dt = time.perf_counter_ns() - t0
            chain_core.set_request(node.target_m, node.armed and node.request_enable)
            t1 = time.perf_counter_ns()
            y_m = position.decode(data, check_range=True)["PistonPosition"] * 1e-3
            out = chain_core.step(y_m, 10 * k)
            valve.encode({"SupplyValve": int(out.supply), "ExhaustValve": int(out.exhaust)},
                         chain_counter.next())
            dt_chain = time.perf_counter_ns() - t1
            if k >= 20:  # the first samples start the observer
                times_us.append(dt / 1e3)
                chain_us.append(dt_chain / 1e3)
                node_valves = valve.decode(answer[-1][1])
                same += (bool(node_valves["SupplyValve"]), bool(node_valves["ExhaustValve"])) \
                    == (out.supply, out.exhaust)
            for out_id, out_data in answer:
                if out_id == valve.frame_id:
                    v = valve.decode(out_data)
                    opened += bool(v["SupplyValve"] or v["ExhaustValve"])
                plant_node.on_frame(out_id, out_data, t)
        for out_id, out_data in node.on_tick(t):
            plant_node.on_frame(out_id, out_data, t)
    gc.enable()
    times_us.sort()
    chain_us.sort()

    def pct(p: float, values: list[float] = times_us) -> float:
        return values[min(len(values) - 1, int(p / 100 * len(values)))]

    scenario = load_scenario("fig3-perturbed")
    plant_params, ecu_params = scenario_parameters(scenario)
    run_cosimulation(scenario, plant_params, ecu_params)
    walls = [run_cosimulation(scenario, plant_params, ecu_params).wall_s for _ in range(5)]
    return {"jit": JIT_ENABLED, "native": NATIVE, "native_why": WHY, "frames": len(times_us),
            "opened_pct": 100.0 * opened / frames,
            "p50_us": pct(50), "p99_us": pct(99), "p999_us": pct(99.9), "max_us": times_us[-1],
            "chain_p50_us": pct(50, chain_us), "chain_p99_us": pct(99, chain_us),
            "chain_p999_us": pct(99.9, chain_us), "chain_max_us": chain_us[-1],
            "chain_same_pct": 100.0 * same / len(chain_us),
            "speed_x": scenario.duration_s / statistics.median(walls),
            "speed_best_x": scenario.duration_s / min(walls)}


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000)
    args = parser.parse_args(argv)
    results = {}
    for name, no_native, no_jit in VARIANTS:
        env = {**os.environ, "CLUTCH_NO_NATIVE": no_native, "CLUTCH_NO_JIT": no_jit}
        out = subprocess.run([sys.executable, __file__, "--child", str(args.frames)], env=env,
                             capture_output=True, text=True, check=True, cwd=ROOT)
        results[name] = json.loads(out.stdout.strip().splitlines()[-1])
    c = results["compiled"]
    if not c["native"]:
        print(f"(the per-frame modules are not compiled here: {c['native_why']})")
    print(f"ECU frame to answer (ClutchPosition in -> ValveCommand out, {c['frames']} frames, "
          f"armed, Fig. 3-like trajectory, {c['opened_pct']:.0f} % of the answers open a "
          "valve), one core:")
    print(f"  {'':34} {'p50':>9} {'p99':>9} {'p99.9':>9} {'max':>9}")
    for name, r in results.items():
        print(f"  {name + ', EcuNode.on_frame':34} {r['p50_us']:7.1f}us {r['p99_us']:7.1f}us "
              f"{r['p999_us']:7.1f}us {r['max_us']:7.0f}us")
        print(f"  {name + ', decode+core+encode':34} {r['chain_p50_us']:7.1f}us "
              f"{r['chain_p99_us']:7.1f}us {r['chain_p999_us']:7.1f}us "
              f"{r['chain_max_us']:7.0f}us")
    print("  (EcuNode.on_frame: everything the ECU does with the frame; decode+core+encode: the "
          "DBC decode, observer,\n   controller and DBC encode alone, on a second core fed the "
          f"same frames, which sent the node's valves on {c['chain_same_pct']:.1f} % of them)")
    print("virtual time, fig3-perturbed (1.9 s simulated), 5 runs each, one core:")
    for name, r in results.items():
        print(f"  {name:12} median {r['speed_x']:.1f}x real time (best {r['speed_best_x']:.1f}x)")
    print("  (compiled: per-frame modules by mypyc, kernels by numba; numba only: "
          "CLUTCH_NO_NATIVE=1; plain: both off)")
    print("  targets (issue): frame to answer p50 <= 20 us, p99 <= 50 us; virtual time >= 100x")
    return results


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        print(json.dumps(measure(int(sys.argv[2]))))
    else:
        main()

"""Robustness campaign: many random clutch sequences over many random actuators, on all cores.

Each run ``i`` is drawn from ``random.Random(seed + i)`` and is reproducible on its own
(``--seed S+i --runs 1``). Its actuator differs from the parameter file by, each with
probability 1/2 (1/3 for the last three): Coulomb friction 50-180 N, damping
1000-4000 N·s/m, clutch load θ ±30 % / ±50 %, supply pressure 8-10 bar, moving mass
5-20 kg, valve areas ±20 %. Only the plant gets that actuator; the ECU keeps the nominal
parameter file (``calibrated=True``: the ECU is given the drawn actuator too, for
comparison); the observer starts from the file's θ0, D0 or from the perturbed θ0 = [5, 9],
D0 = 4500. The sequence has 8 requests on the driver's 10 ms request grid, held 0.4-0.6 s
each (longer than the relaxed settle time): half inside the 3-6 mm area, some anywhere in
0-15 mm, some engaged; the resting start (t = 0, 0 -> 0 mm) is not counted. Every run goes
through the same virtual-time co-simulation, bus and codec as ``run``.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import random
import time
from pathlib import Path
from typing import Any

from ecu.params import ParameterError
from sim_bus.cosim import run_cosimulation
from sim_bus.report import judge_steps
from sim_bus.scenario import ObserverInitial, ReferencePoint, Scenario, scenario_parameters

PERTURBED = ObserverInitial(theta=(5.0, 9.0), D=4500.0)


def draw_run(seed: int, params_file: str | None, calibrated: bool = False) -> Scenario:
    """The scenario of one campaign run: ``plant`` carries the drawn actuator, ``ecu`` the
    same only when ``calibrated`` (else the ECU runs on the nominal file)."""
    r = random.Random(seed)
    actuator: dict[str, Any] = {}
    load: dict[str, Any] = {}
    if r.random() < 0.5:
        actuator["coulomb_friction_n"] = round(r.uniform(50.0, 180.0), 1)
    if r.random() < 0.5:
        actuator["damping_n_s_per_m"] = round(r.uniform(1000.0, 4000.0))
    if r.random() < 0.5:
        load["theta"] = [round(4.0 * r.uniform(0.7, 1.3), 2), round(5.0 * r.uniform(0.5, 1.5), 2)]
    if r.random() < 1 / 3:
        actuator["supply_pressure_pa"] = round(r.uniform(8e5, 10e5))
    if r.random() < 1 / 3:
        actuator["mass_kg"] = round(r.uniform(5.0, 20.0), 1)
    if r.random() < 1 / 3:
        scale = r.uniform(0.8, 1.2)
        actuator["supply_valve_cda_m2"] = 5.6e-6 * scale
        actuator["exhaust_valve_cda_m2"] = 5.6e-6 * scale
    overrides: dict[str, Any] = {}
    if actuator:
        overrides["actuator"] = actuator
    if load:
        overrides["load"] = load
    reference = [ReferencePoint(0.0, 0.0)]
    t, position = 0.1, 0.0
    for _ in range(8):
        kind = r.random()
        target = (round(r.uniform(3.0, 6.0), 1) if kind < 0.5 else
                  round(r.uniform(0.0, 15.0), 1) if kind < 0.8 else 0.0)
        if abs(target - position) < 0.3:
            target = round(min(6.0, position + 0.5), 1)
        reference.append(ReferencePoint(round(t, 2), target))  # the 10 ms request grid
        position = target
        t += r.uniform(0.4, 0.6)
    return Scenario(name=f"campaign-{seed}", duration_s=round(t, 2), reference=tuple(reference),
                    seed=seed, plant=overrides, ecu=overrides if calibrated else {},
                    observer_initial=PERTURBED if r.random() < 0.5 else None,
                    source=params_file or "<campaign>")


def run_one(args: tuple[int, str | None, bool]) -> dict[str, Any]:
    seed, params_file, calibrated = args
    scenario = draw_run(seed, params_file, calibrated)
    try:
        plant, ecu = scenario_parameters(scenario, params_file)
    except ParameterError as exc:
        return {"seed": seed, "error": str(exc)}
    result = run_cosimulation(scenario, plant, ecu)
    # the resting start (0 -> 0 mm at t = 0) asks nothing of the ECU: not counted
    steps = judge_steps(scenario, result.trace["t_s"], result.trace["y_m"])[1:]
    c = result.ecu_node.counters
    return {"seed": seed, "overrides": scenario.plant,
            "perturbed_start": scenario.observer_initial is not None,
            "steps": [dataclasses.asdict(s) for s in steps], "wall_s": result.wall_s,
            "ecu_faults": {"latched": c.latched_faults, "not_following": c.not_following,
                           "diverged": c.divergences, "watchdog_trips": c.watchdog_trips,
                           "rejected_samples": sum(c.rejected_samples.values())}}


def run_campaign(runs: int, seed: int, jobs: int | None,
                 params_file: str | None, calibrated: bool = False) -> dict[str, Any]:
    jobs = jobs or os.cpu_count() or 1
    work = [(seed + i, params_file, calibrated) for i in range(runs)]
    t0 = time.perf_counter()
    if jobs > 1:
        with mp.get_context("spawn").Pool(jobs) as pool:
            results = pool.map(run_one, work)
    else:
        results = [run_one(w) for w in work]
    wall = time.perf_counter() - t0
    steps = [(r, s) for r in results for s in r.get("steps", [])]
    failed = [(r, s) for r, s in steps if not s["passed"]]
    strict = [s for _, s in steps if s["in_area"]]
    settles = sorted(s["settle_s"] for s in strict if s["settle_s"] is not None)
    return {
        "runs": runs, "seed": seed, "jobs": jobs, "wall_s": round(wall, 2),
        "ecu_knows": "the drawn actuator" if calibrated else "the nominal parameter file",
        "steps": len(steps), "failed": len(failed),
        "strict_steps": len(strict), "strict_failed": sum(not s["passed"] for s in strict),
        "strict_settle_median_s": settles[len(settles) // 2] if settles else None,
        "strict_settle_max_s": settles[-1] if settles else None,
        "errors": [r for r in results if "error" in r],
        "runs_with_ecu_faults": [{"seed": r["seed"], **r["ecu_faults"]} for r in results
                                 if any(r.get("ecu_faults", {}).values())],
        "failures": [{"seed": r["seed"], "overrides": r["overrides"],
                      "perturbed_start": r["perturbed_start"], **s} for r, s in failed],
    }


def format_campaign(c: dict[str, Any]) -> str:
    lines = [f"campaign: {c['runs']} runs (seeds {c['seed']}..{c['seed'] + c['runs'] - 1}), "
             f"{c['steps']} steps, {c['wall_s']} s on {c['jobs']} processes; the ECU knows "
             f"{c['ecu_knows']}",
             f"  failed: {c['failed']} steps; inside the area {c['strict_failed']} of "
             f"{c['strict_steps']} (settle median {c['strict_settle_median_s']} s, max "
             f"{c['strict_settle_max_s']} s)"]
    for f in c["failures"]:
        settle = "never" if f["settle_s"] is None else f"{f['settle_s'] * 1e3:.0f} ms"
        lines.append(f"  seed {f['seed']}: {f['from_mm']} -> {f['target_mm']} mm at {f['t_s']} s "
                     f"({'strict' if f['in_area'] else 'relaxed'}): settle {settle}, ss error "
                     f"{f['ss_error_mm']} mm; {f['overrides'] or 'file parameters'}"
                     f"{', perturbed start' if f['perturbed_start'] else ''}")
    for e in c["errors"]:
        lines.append(f"  seed {e['seed']}: {e['error']}")
    for f in c["runs_with_ecu_faults"]:
        lines.append(f"  seed {f['seed']}: ECU faults in a fault-free run: {f}")
    return "\n".join(lines)


def write_campaign(c: dict[str, Any], path: Path | str) -> None:
    import json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(c, indent=2) + "\n")

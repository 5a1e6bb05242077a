"""Robustness campaign: random clutch sequences over a fleet of random trucks.

What is drawn, per run ``i`` of a campaign with seed S, from its own random stream
``numpy.random.SeedSequence(S, spawn_key=(i,))`` (the same as ``SeedSequence(S).spawn(n)[i]``
for any n, so a run does not depend on the campaign's size, the executor or the workers):

* the truck: a class of the spread file and its parameters and structural effects
  (``--spread FILE``, default ``sim_bus/data/fleet.yaml``; format in ``sim_bus.spread``);
* the sequence: 8 requests on the driver's 10 ms request grid, each held 0.4-0.6 s (longer
  than the relaxed settle time): half inside the 3-6 mm area, some anywhere in 0-15 mm (or
  to 1 mm short of a shorter stroke, the truck's or the ECU's), some engaged; the resting
  start (t = 0, 0 -> 0 mm) is not counted;
* the observer's start: the file's θ0, D0 or (half the runs) the perturbed θ0 = [5, 9],
  D0 = 4500 of the paper's Fig. 5-6;
* the seed of the plant's sensor noise and valve jitter.

What the ECU knows: the nominal parameter file and nothing of the truck; with
``calibrated=True`` also the drawn parameters (never the structural effects, which its
design model does not have), for comparison. Every run goes through the same virtual-time
co-simulation, bus and codec as ``run``.

Executors: ``local`` (the standard library's ``multiprocessing.Pool``) or ``dask`` (Dask
distributed: an existing scheduler, or a LocalCluster on 127.0.0.1 with the dashboard off).
A progress bar (tqdm) is drawn on a terminal; Ctrl-C stops the campaign at once (the
workers are terminated, the runs in progress dropped) and leaves a partial report
(``interrupted``: true) with the runs that finished. A run that raises is reported with
its ``error``; the campaign goes on.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Generator, Iterable
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from ecu.params import ParameterError, ParameterSet, load_parameters
from sim_bus.cosim import run_cosimulation
from sim_bus.report import judge_steps
from sim_bus.scenario import (
    ObserverInitial,
    ReferencePoint,
    Requirement,
    Scenario,
    scenario_parameters,
)
from sim_bus.spread import Spread, design_model_overrides, load_spread

PERTURBED = ObserverInitial(theta=(5.0, 9.0), D=4500.0)
STEP_KEYS = ("t_s", "from_mm", "target_mm", "in_area", "settle_s", "ss_error_mm", "passed")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """What a worker needs to draw and run run ``index`` of the campaign ``seed``."""

    seed: int
    index: int
    spread: Spread
    params_file: str | None
    calibrated: bool


#: the area of the strict requirement (the scenarios' default), where half the targets lie
AREA_MM = Requirement().area_mm
#: the farthest target of a run's sequence [mm], on a stroke long enough
FARTHEST_TARGET_MM = 15.0
#: how far short of the end of the stroke a target stays [mm]
STROKE_MARGIN_MM = 1.0


def farthest_target_mm(stroke_m: float) -> float:
    """The farthest target a run asks for [mm]: 15 mm, or 1 mm short of ``stroke_m`` [m]
    (the shorter of the truck's and the ECU's strokes) where that is less."""
    return min(FARTHEST_TARGET_MM, round(stroke_m * 1e3 - STROKE_MARGIN_MM, 1))


def shorter_stroke_m(nominal: ParameterSet, drawn: dict[str, Any]) -> float:
    """The shorter of the ECU's stroke (its parameter file's) and the drawn truck's [m]."""
    return min(nominal.actuator.stroke_m,
               float(drawn.get("actuator.stroke_m", nominal.actuator.stroke_m)))


def _no_room_for_the_area(stroke_m: float) -> str | None:
    """Why a stroke is too short for the campaign's sequences, or None."""
    if farthest_target_mm(stroke_m) >= AREA_MM[1]:
        return None
    return (f"{stroke_m * 1e3:g} mm: the campaign's sequences need the {AREA_MM[0]:g}-"
            f"{AREA_MM[1]:g} mm area and {STROKE_MARGIN_MM:g} mm beyond it")


def draw_run(spec: RunSpec) -> tuple[Scenario, str, dict[str, Any]]:
    """(scenario, truck class, drawn parameters) of one run; the scenario's ``plant`` carries
    the truck, its ``ecu`` the same parameters only when calibrated."""
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(spec.index,)))
    plant_seed = int(rng.integers(2**31))
    nominal = load_parameters(spec.params_file)
    truck, drawn = spec.spread.draw(rng, nominal)
    far = farthest_target_mm(shorter_stroke_m(nominal, drawn))
    reference = [ReferencePoint(0.0, 0.0)]
    t, position = 0.1, 0.0
    for _ in range(8):
        kind = rng.random()
        target = (round(float(rng.uniform(AREA_MM[0], AREA_MM[1])), 1) if kind < 0.5 else
                  round(float(rng.uniform(0.0, far)), 1) if kind < 0.8 else 0.0)
        if abs(target - position) < 0.3:  # not a step: 0.5 mm on, inside 0 .. far
            target = round(position + 0.5 if position <= far - 0.5 else position - 0.5, 1)
        reference.append(ReferencePoint(round(t, 2), target))  # the 10 ms request grid
        position = target
        t += float(rng.uniform(0.4, 0.6))
    perturbed = rng.random() < 0.5
    scenario = Scenario(
        name=f"campaign-{spec.seed}-{spec.index}", duration_s=round(t, 2),
        reference=tuple(reference), seed=plant_seed, plant=drawn,
        ecu=design_model_overrides(drawn) if spec.calibrated else {},
        observer_initial=PERTURBED if perturbed else None,
        source=spec.spread.source)
    return scenario, truck, drawn


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Draw and run one campaign run; its record for the report's ``runs``: plain data
    only (it crosses processes, and instances of the mypyc-compiled classes of
    ``ecu.native`` do not pickle)."""
    scenario, truck, drawn = draw_run(spec)
    record: dict[str, Any] = {"index": spec.index, "seed": scenario.seed, "class": truck,
                              "drawn": drawn, "perturbed_start": scenario.observer_initial
                              is not None}
    short = _no_room_for_the_area(shorter_stroke_m(load_parameters(spec.params_file), drawn))
    if short is not None:  # a drawn stroke (the file's is checked before the campaign)
        return {**record, "effects": [], "steps": [],
                "error": f"{spec.spread.source}: actuator.stroke_m: drawn {short}"}
    try:
        plant, ecu = scenario_parameters(scenario, spec.params_file)
    except ParameterError as exc:
        return {**record, "effects": [], "steps": [], "error": str(exc)}
    record["effects"] = plant.effects.structural
    try:
        result = run_cosimulation(scenario, plant, ecu)
    except Exception as exc:  # one run's failure is that run's record, not the campaign's end
        return {**record, "steps": [], "error": f"{type(exc).__name__}: {exc}"}
    # the resting start (0 -> 0 mm at t = 0) asks nothing of the ECU: not counted
    tr = result.trace
    steps = judge_steps(scenario, tr["t_s"], tr["y_m"])
    ends = [p.t_s for p in scenario.reference[1:]] + [scenario.duration_s]
    c = result.ecu_node.counters
    return {**record,
            "steps": [{**{k: getattr(s, k) for k in STEP_KEYS},
                       "toward_valve_open_pct": toward_valve_open_pct(tr, s, end)}
                      for s, end in zip(steps, ends, strict=True)][1:],
            "wall_s": round(result.wall_s, 3),
            "ecu_faults": {"latched": c.latched_faults, "not_following": c.not_following,
                           "no_response": c.no_response, "air_leaks": c.air_leaks,
                           "diverged": c.divergences, "watchdog_trips": c.watchdog_trips,
                           "rejected_samples": sum(c.rejected_samples.values())}}


def toward_valve_open_pct(trace: dict[str, np.ndarray], step: Any, end_s: float) -> float:
    """How much of the step, from its request to its settling (or to the next request), the
    valve that moves the piston towards the target was commanded open [%]. Near 100 % the
    ECU asked all the actuator had: a failed step is then the actuator's limit."""
    t = trace["t_s"]
    until = step.t_s + step.settle_s if step.settle_s is not None else end_s
    window = (t >= step.t_s) & (t < until)
    if not window.any():
        return 0.0
    valve = trace["supply"] if step.target_mm > step.from_mm else trace["exhaust"]
    return round(100.0 * float(np.mean(valve[window] > 0)), 1)


# ----------------------------------------------------------------------------- executors
def _ignore_sigint() -> None:
    """Workers leave Ctrl-C to the parent, which stops the campaign in order."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _local_results(specs: list[RunSpec], workers: int | None) -> Generator[dict[str, Any], None, None]:
    workers = workers or os.cpu_count() or 1
    if workers == 1:
        yield from (run_one(s) for s in specs)
        return
    pool = get_context("spawn").Pool(workers, initializer=_ignore_sigint)
    try:
        yield from pool.imap_unordered(run_one, specs)
    finally:  # normal end or Ctrl-C: the workers go at once (a run cut short is not reported)
        pool.terminate()
        pool.join()


def _dask_results(specs: list[RunSpec], scheduler: str | None, workers: int | None,
                  dashboard: bool) -> Generator[dict[str, Any], None, None]:
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed
    except ImportError:  # the optional extra
        raise SystemExit("--executor dask needs Dask distributed: pip install -e '.[cluster]'"
                         ) from None
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                               processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:8787" if dashboard else None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = client.map(run_one, specs, pure=False)
        try:
            for future in dask_completed(futures):
                yield future.result()
        finally:
            client.cancel(futures)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _progress(results: Iterable[dict[str, Any]], total: int,
              show: bool | None) -> Generator[dict[str, Any], None, None]:
    """A tqdm bar on a terminal (``show`` None: when stderr is one), silent otherwise."""
    if show is None:
        show = sys.stderr.isatty()
    if not show:
        yield from results
        return
    try:
        from tqdm import tqdm
    except ImportError:
        yield from results
        return
    with tqdm(total=total, unit="run", file=sys.stderr) as bar:
        for r in results:
            bar.update(1)
            yield r


# ----------------------------------------------------------------------------- the campaign
def run_campaign(runs: int, seed: int, spread_file: str | Path | None = None,
                 params_file: str | None = None, calibrated: bool = False,
                 executor: str = "local", workers: int | None = None,
                 scheduler: str | None = None, dashboard: bool = False,
                 progress: bool | None = None,
                 on_result: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run the campaign; the report (see ``summarise``). Ctrl-C gives a partial one."""
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if scheduler is not None and (executor != "dask" or workers is not None):
        raise ValueError("--scheduler is for --executor dask, whose workers are the "
                         "scheduler's (leave out --workers)")
    spread = load_spread(spread_file, params_file)
    short = _no_room_for_the_area(load_parameters(params_file).actuator.stroke_m)
    if short is not None:
        raise ParameterError(params_file or "<the packaged parameter file>", "actuator.stroke_m",
                             short)
    specs = [RunSpec(seed, i, spread, params_file, calibrated) for i in range(runs)]
    if executor == "local":
        source = _local_results(specs, workers)
    elif executor == "dask":
        source = _dask_results(specs, scheduler, workers, dashboard)
    else:
        raise ValueError(f"unknown executor {executor!r} (local or dask)")
    results: list[dict[str, Any]] = []
    interrupted = False
    t0 = time.perf_counter()
    shown = _progress(source, runs, progress)
    try:
        for r in shown:
            results.append(r)
            if on_result is not None:
                on_result(r)
    except KeyboardInterrupt:
        interrupted = True
    finally:  # stop the workers now: queued and running runs are dropped
        shown.close()
        source.close()
    wall = time.perf_counter() - t0
    results.sort(key=lambda r: r["index"])
    return summarise(results, runs=runs, seed=seed, spread=spread, calibrated=calibrated,
                     executor=executor, workers=workers, wall_s=wall, interrupted=interrupted)


def _tally(runs: list[dict[str, Any]]) -> dict[str, int]:
    """Runs, steps and failed steps of a group of runs, all and inside the area."""
    steps = [s for r in runs for s in r["steps"]]
    strict = [s for s in steps if s["in_area"]]
    return {"runs": len(runs), "steps": len(steps), "failed": sum(not s["passed"] for s in steps),
            "strict_steps": len(strict), "strict_failed": sum(not s["passed"] for s in strict)}


def causes(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Where the failed steps come from: per truck class, per structural effect (runs with it
    against runs without), and per drawn number (runs in its lower half against its upper
    half, split at the median)."""
    ok = [r for r in results if "error" not in r]
    by_class: dict[str, list[dict[str, Any]]] = {}
    for r in ok:
        by_class.setdefault(r["class"], []).append(r)
    effects = sorted({e for r in ok for e in r["effects"]})
    by_effect = {e: {"with": _tally([r for r in ok if e in r["effects"]]),
                     "without": _tally([r for r in ok if e not in r["effects"]])}
                 for e in effects}
    numbers: dict[str, Any] = {}
    keys = sorted({k for r in ok for k, v in r["drawn"].items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)})
    for key in keys:
        rs = [r for r in ok if key in r["drawn"]]
        if len(rs) < 4:
            continue
        median = float(np.median([r["drawn"][key] for r in rs]))
        low = _tally([r for r in rs if r["drawn"][key] <= median])
        high = _tally([r for r in rs if r["drawn"][key] > median])
        numbers[key] = {"median": median, "steps_low": low["steps"], "failed_low": low["failed"],
                        "steps_high": high["steps"], "failed_high": high["failed"]}
    return {"by_class": {name: _tally(rs) for name, rs in sorted(by_class.items())},
            "by_effect": by_effect, "by_parameter": numbers}


def summarise(results: list[dict[str, Any]], *, runs: int, seed: int, spread: Spread,
              calibrated: bool, executor: str, workers: int | None, wall_s: float,
              interrupted: bool) -> dict[str, Any]:
    steps = [s for r in results for s in r["steps"]]
    strict = [s for s in steps if s["in_area"]]
    relaxed = [s for s in steps if not s["in_area"]]
    settles = sorted(s["settle_s"] for s in strict if s["settle_s"] is not None)
    return {
        "seed": seed, "runs_requested": runs, "runs_completed": len(results),
        "interrupted": interrupted, "executor": executor, "workers": workers,
        "wall_s": round(wall_s, 2), "spread": spread.source,
        "ecu_knows": ("the nominal parameter file and the drawn parameters (not the effects)"
                      if calibrated else "the nominal parameter file"),
        "steps": len(steps), "failed": sum(not s["passed"] for s in steps),
        "strict_steps": len(strict), "strict_failed": sum(not s["passed"] for s in strict),
        "relaxed_steps": len(relaxed), "relaxed_failed": sum(not s["passed"] for s in relaxed),
        # failed although the valve towards the target was open 95 % of the time or more:
        # what the actuator could not do, whatever the controller
        "failed_at_the_actuators_limit": sum(
            not s["passed"] and s.get("toward_valve_open_pct", 0.0) >= 95.0 for s in steps),
        "strict_settle_median_s": settles[len(settles) // 2] if settles else None,
        "strict_settle_p99_s": settles[min(len(settles) - 1, math.ceil(0.99 * len(settles)) - 1)]
        if settles else None,
        "errors": [{"index": r["index"], "error": r["error"]} for r in results if "error" in r],
        "runs_with_ecu_faults": [{"index": r["index"], **r["ecu_faults"]} for r in results
                                 if any(r.get("ecu_faults", {}).values())],
        "causes": causes(results),
        "runs": results,
    }


def _pct(failed: int, total: int) -> str:
    return f"{failed}/{total} ({100.0 * failed / total:.1f} %)" if total else "0/0"


def verdict(c: dict[str, Any], max_strict_failed_pct: float = 1.0,
            max_relaxed_failed_pct: float = 2.0) -> tuple[bool, str]:
    """(passed, the line that says so) of a campaign report: at most these percentages of
    the strict and the relaxed steps failed, no run raised an error, and the ECU latched no
    fault, tripped its watchdog nor reported an air leak in any run (no fault is injected in
    a campaign)."""
    strict = 100.0 * c["strict_failed"] / max(c["strict_steps"], 1)
    relaxed = 100.0 * c["relaxed_failed"] / max(c["relaxed_steps"], 1)
    errors, faulted = len(c["errors"]), len(c["runs_with_ecu_faults"])
    passed = (strict <= max_strict_failed_pct and relaxed <= max_relaxed_failed_pct
              and not errors and not faulted)
    return passed, (f"campaign: {'PASSED' if passed else 'FAILED'} (failed strict steps "
                    f"{strict:.2f} % against at most {max_strict_failed_pct:g} %, relaxed "
                    f"{relaxed:.2f} % against {max_relaxed_failed_pct:g} %, {errors} runs with "
                    f"an error, {faulted} with ECU faults)")


def format_campaign(c: dict[str, Any]) -> str:
    lines = [f"campaign: {c['runs_completed']} of {c['runs_requested']} runs (seed {c['seed']}"
             f"{', INTERRUPTED' if c['interrupted'] else ''}), {c['steps']} steps, "
             f"{c['wall_s']} s on the {c['executor']} executor; spread {c['spread']}; the ECU "
             f"knows {c['ecu_knows']}",
             f"  failed strict steps (3-6 mm area, 0.1 s, 0.2 mm): "
             f"{_pct(c['strict_failed'], c['strict_steps'])}; settle median "
             f"{c['strict_settle_median_s']} s, p99 {c['strict_settle_p99_s']} s",
             f"  failed relaxed steps (0.3 s, 0.5 mm): "
             f"{_pct(c['relaxed_failed'], c['relaxed_steps'])}",
             f"  of the failed steps, {c['failed_at_the_actuators_limit']} had the valve towards "
             "the target open >= 95 % of the time until settled (the actuator's limit)"]
    causes_ = c["causes"]
    lines.append("  failed steps by truck class:")
    for name, t in causes_["by_class"].items():
        lines.append(f"    {name:12s} {t['runs']:5d} runs: strict "
                     f"{_pct(t['strict_failed'], t['strict_steps'])}, all "
                     f"{_pct(t['failed'], t['steps'])}")
    lines.append("  failed steps with / without each effect:")
    for name, t in causes_["by_effect"].items():
        w, wo = t["with"], t["without"]
        lines.append(f"    {name:12s} with {_pct(w['failed'], w['steps'])}, "
                     f"without {_pct(wo['failed'], wo['steps'])}")
    lines.append("  failed steps in the lower / upper half of each drawn number:")
    for key, t in causes_["by_parameter"].items():
        lines.append(f"    {key:40s} <= {t['median']:.4g}: {_pct(t['failed_low'], t['steps_low'])}"
                     f", above: {_pct(t['failed_high'], t['steps_high'])}")
    for r in c["runs"]:
        for s in r["steps"]:
            if not s["passed"]:
                settle = "never" if s["settle_s"] is None else f"{s['settle_s'] * 1e3:.0f} ms"
                lines.append(f"  run {r['index']} ({r['class']}, {', '.join(r['effects']) or 'no effects'}"
                             f"{', perturbed start' if r['perturbed_start'] else ''}): "
                             f"{s['from_mm']} -> {s['target_mm']} mm at {s['t_s']} s "
                             f"({'strict' if s['in_area'] else 'relaxed'}): settle {settle}, "
                             f"ss error {s['ss_error_mm']} mm, valve towards the target open "
                             f"{s['toward_valve_open_pct']} %")
    for e in c["errors"]:
        lines.append(f"  run {e['index']}: {e['error']}")
    for f in c["runs_with_ecu_faults"]:
        lines.append(f"  run {f['index']}: ECU faults in a fault-free run: {f}")
    return "\n".join(lines)


def write_campaign(c: dict[str, Any], path: Path | str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(c, indent=1) + "\n")


def write_campaign_plot(c: dict[str, Any], path: Path | str) -> None:
    """Settle times against the requirement (strict and relaxed histograms), and each failed
    step against the drawn numbers that differ most between failing and passing runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim_bus.report import style_axes

    steps = [(r, s) for r in c["runs"] for s in r["steps"]]
    keys = sorted(c["causes"]["by_parameter"],
                  key=lambda k: -abs(_half_rate(c, k, "high") - _half_rate(c, k, "low")))[:3]
    fig, axes = plt.subplots(2, 3, figsize=(14, 8), constrained_layout=True)
    for ax, strict, limit in ((axes[0, 0], True, 0.1), (axes[0, 1], False, 0.3)):
        settles = [s["settle_s"] for _, s in steps if s["in_area"] is strict and s["settle_s"] is not None]
        never = sum(1 for _, s in steps if s["in_area"] is strict and s["settle_s"] is None)
        ax.hist(np.array(settles) * 1e3, bins=40, color="tab:blue")
        ax.axvline(limit * 1e3, color="tab:red", label=f"requirement {limit * 1e3:.0f} ms")
        ax.set_title(f"{'strict (3-6 mm area)' if strict else 'relaxed'} steps: "
                     f"{len(settles) + never}, never settled {never}")
        ax.set_xlabel("settle time [ms]")
        ax.set_ylabel("steps")
        ax.legend()
    ax = axes[0, 2]
    names = list(c["causes"]["by_class"])
    rates = [100.0 * t["failed"] / t["steps"] if t["steps"] else 0.0
             for t in c["causes"]["by_class"].values()]
    ax.bar(names, rates, color="tab:orange")
    ax.set_title("failed steps by truck class")
    ax.set_ylabel("failed [%]")
    for ax, key in zip(axes[1], keys, strict=False):
        xs = [r["drawn"][key] for r, s in steps if key in r["drawn"]]
        ys = [(s["settle_s"] if s["settle_s"] is not None else 0.5) * 1e3
              for r, s in steps if key in r["drawn"]]
        bad = [not s["passed"] for r, s in steps if key in r["drawn"]]
        ax.scatter(xs, ys, s=6, c=["tab:red" if b else "tab:blue" for b in bad])
        ax.set_xlabel(key)
        ax.set_ylabel("settle time [ms] (never: 500)")
        ax.set_title("failed (red) against the drawn value")
    style_axes(fig, axes)
    fig.suptitle(f"campaign seed {c['seed']}: {c['runs_completed']} runs, {c['steps']} steps; "
                 f"the ECU knows {c['ecu_knows']}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _half_rate(c: dict[str, Any], key: str, half: str) -> float:
    t = c["causes"]["by_parameter"][key]
    return t[f"failed_{half}"] / t[f"steps_{half}"] if t[f"steps_{half}"] else 0.0

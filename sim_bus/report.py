"""Judging a run against the paper's requirement, and the report (table, JSON, plot).

Per step (one position request, held until the next):

* ``in_area``: the previous target and this one both lie in ``area_mm``: the strict
  requirement (``settle_s``, ``band_mm``) applies; otherwise the relaxed one.
* ``settle_s``: time from the request until the true position enters the step's band and
  stays in it until the next request; null if it never does.
* ``ss_error_mm``: the largest |true position - target| over the last 20 ms before the next
  request (or the end of the run).
* ``passed``: settle_s not null, settle_s ≤ the limit and ss_error_mm ≤ the band.
* ``judged``: false for a step requested with ``enable: false``, for a step whose window
  overlaps a fault, with ``arm: manual`` for a step before the first arming edge (a point
  with ``enable: false`` followed by one with ``enable: true``), and for a step that moves
  the target but is held for less than its settle limit (a request every 10 ms, a step
  just before the end of the run: it cannot show that it settles within the limit, and
  its 20 ms "steady state" would be its transient); such a step is reported, with
  ``not_judged`` saying why, but only the expectations judge it.

Expectations (``sim_bus.scenario``) are judged from the bus record of the scenario driver
(ValveCommand and ClutchECUStatus frames with their times) and the true position of the
trace; each gets ``passed`` and what was seen.

ECU faults (``ecu_faults``): the fault flags the ClutchECUStatus frames carried, each with
the time it was first seen. In a scenario that injects no fault, a flag of a kind the ECU
latches (``ecu.safety.LATCHING_FAULTS``: a diverged estimate, not following, an internal
error, a lost address, a request timeout, an implausible position, no response), or AIR_LEAK (not
latched, but a healthy actuator never earns it), is ``unexpected``: the
run fails, whatever the steps did (a fault that disarmed the ECU after the last step was
judged would pass otherwise). Until the ECU is armed in this run, a flag its first status
frame already carried (a latch an earlier run left in an ECU process) and REQUEST_TIMEOUT
(the wait for the first request) are reported, not failed; so are a watchdog trip or a bad
frame alone (on a loaded machine a late sample trips the 3 ms watchdog). Where faults are
injected, the expectations judge what the ECU reports.

The run passes when every judged step and every expectation passes, no fault is
unexpected, and something was judged (``judged``: the judged steps that move the target,
and the expectations; a run that judged nothing, such as a rig's report before any step's
limit has come, fails saying so).

Observer figures: ``pA_rms_error_kPa``, the RMS of p̂_A - p_A from the second step that
moves the piston (the first has excited the observer) to the last request;
``load_force_rms_error_in_area_N``, the RMS error of the estimated load + damping + friction
force φ(y)ᵀθ̂ + D̂·v̂ + F·ẑ over the samples inside the area in that window (where θ̂
matters); ``load_force_error_N``, that error at the end.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ecu.safety import LATCHING_FAULTS, Fault, fault_names, parse_fault
from sim_bus.driver import BusRecord
from sim_bus.scenario import MODE_NAMES, ReferencePoint, Scenario

SS_WINDOW_S = 0.020
ARMED_MODES = tuple(MODE_NAMES.index(m) for m in ("Hold", "W1", "W2"))  # status Mode values
#: the flags a fault-free run must not raise: the latching ones and AIR_LEAK (a warning,
#: but one a healthy actuator never earns)
UNEXPECTED_WITHOUT_FAULTS = LATCHING_FAULTS | Fault.AIR_LEAK


@dataclass(frozen=True)
class StepResult:
    t_s: float
    from_mm: float
    target_mm: float
    in_area: bool
    limit_s: float
    band_mm: float
    settle_s: float | None
    ss_error_mm: float
    passed: bool
    judged: bool = True
    not_judged: str | None = None  # why, when not judged


def judge_steps(scenario: Scenario, t: np.ndarray, y_m: np.ndarray) -> list[StepResult]:
    """The per-step verdicts from the true position ``y_m`` sampled at times ``t``."""
    req = scenario.requirement
    lo, hi = req.area_mm
    out = []
    previous = scenario.initial_position_mm
    points = scenario.reference
    faults = scenario.fault_windows()
    followed = True  # the ECU was asked to control to the previous point
    for i, point in enumerate(points):
        t_end = points[i + 1].t_s if i + 1 < len(points) else scenario.duration_s
        # auto / rearm: the driver's first request is the Enable = 0 of the edge
        armed = scenario.arm != "manual" or _edge_before(points, i)
        if not followed and len(t):  # nothing moved the piston there: it starts where it is
            at = min(int(np.searchsorted(t, point.t_s - 1e-9)), len(t) - 1)
            previous = round(float(y_m[at]) * 1e3, 2)
        followed = point.enable and armed
        in_area = lo <= previous <= hi and lo <= point.position_mm <= hi
        limit, band = ((req.settle_s, req.band_mm) if in_area
                       else (req.relaxed_settle_s, req.relaxed_band_mm))
        held_s = t_end - point.t_s
        why = ("requested with enable false" if not point.enable else
               "before the first arming edge (arm: manual)" if not armed else
               "a fault overlaps it" if any(a < t_end and point.t_s < b for a, b in faults)
               else f"held {held_s * 1e3:.0f} ms, less than its {limit * 1e3:.0f} ms settle limit"
               if point.position_mm != previous and held_s < limit - 1e-9 else None)
        window = (t >= point.t_s - 1e-9) & (t < t_end - 1e-9)
        tw, err = t[window], np.abs(y_m[window] * 1e3 - point.position_mm)
        settle: float | None = None
        if len(err):
            outside = np.nonzero(err > band)[0]
            if len(outside) == 0:
                settle = 0.0
            elif outside[-1] + 1 < len(err):
                settle = float(tw[outside[-1] + 1] - point.t_s)
        tail = err[tw >= t_end - SS_WINDOW_S - 1e-9]
        ss_error = float(tail.max()) if len(tail) else float("nan")
        passed = settle is not None and settle <= limit + 1e-9 and ss_error <= band
        out.append(StepResult(
            t_s=round(point.t_s, 9), from_mm=previous, target_mm=point.position_mm,
            in_area=in_area, limit_s=limit, band_mm=band,
            settle_s=None if settle is None else round(settle, 6),
            ss_error_mm=round(ss_error, 4), passed=passed, judged=why is None,
            not_judged=why))
        previous = point.position_mm
    return out


def _edge_before(points: tuple[ReferencePoint, ...], i: int) -> bool:
    """An Enable 0 -> 1 edge at or before point i (arm: manual)."""
    return any(not points[j - 1].enable and points[j].enable for j in range(1, i + 1))


def judge_expectations(scenario: Scenario, record: BusRecord,
                       trace: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """Each expectation with ``passed`` and what was seen in its window."""
    out = []
    for e in scenario.expect:
        lo, hi = e.window
        seen: list[Any]
        if e.valves is not None:
            obs = [(t, s or x) for t, s, x in record.valves if lo - 1e-9 <= t <= hi + 1e-9]
            want_open = e.valves == "open"
            ok = [is_open == want_open for _, is_open in obs]
            seen = [{"t_s": round(t, 6), "valves": "open" if o else "closed"} for t, o in obs]
        elif e.position_mm is not None:
            window = (trace["t_s"] >= lo - 1e-9) & (trace["t_s"] <= hi + 1e-9)
            y = trace["y_m"][window] * 1e3
            ok = [bool(e.position_mm[0] <= v <= e.position_mm[1]) for v in y]
            seen = [round(float(y.min()), 4), round(float(y.max()), 4)] if len(y) else []
        else:
            obs_s = [(t, m, f) for t, m, f in record.status if lo - 1e-9 <= t <= hi + 1e-9]
            if e.fault is not None:
                flag = int(parse_fault(e.fault))
                ok = [bool(f & flag) for _, _, f in obs_s]
            elif e.no_fault is not None:
                flag = int(parse_fault(e.no_fault))
                ok = [not f & flag for _, _, f in obs_s]
            else:
                ok = [MODE_LABELS.get(m, "").lower() == str(e.mode).lower() for _, m, _ in obs_s]
            seen = [{"t_s": round(t, 6), "mode": MODE_LABELS.get(m, str(m)),
                     "faults": fault_names(f)} for t, m, f in obs_s]
        every = e.every or e.no_fault is not None  # an absence holds on every observation
        if not ok and e.every and e.valves == "closed":
            # "no ValveCommand opens a valve here": true where none was sent at all
            passed, seen = True, ["no ValveCommand in the window"]
        else:
            passed = bool(ok) and (all(ok) if every else any(ok))
            if not ok:  # nothing observed: nothing shows it (say so, not just seen: [])
                seen = ["no " + ("ValveCommand" if e.valves is not None else
                                 "true position (PlantTruth)" if e.position_mm is not None
                                 else "ClutchECUStatus") + " in the window"]
        if every and not passed and len(seen) == len(ok):  # show what broke it
            seen = [x for x, good in zip(seen, ok, strict=True) if not good]
        first_match = None if every or not passed else seen[ok.index(True)]
        out.append({"expect": e.describe(), "passed": passed, "observations": len(ok),
                    "seen": first_match if first_match is not None else _summary(seen)})
    return out


MODE_LABELS = dict(enumerate(MODE_NAMES))  # the DBC's Mode value table


def _summary(seen: list[Any]) -> Any:
    """What was seen, short: a position range as it is, else the first and last few."""
    if len(seen) <= 6 or not isinstance(seen[0], dict):
        return seen
    return [*seen[:3], "...", *seen[-3:]]


def observer_figures(scenario: Scenario, trace: dict[str, np.ndarray]) -> dict[str, Any]:
    """p̂_A error from the second step that moves the piston (the first has excited the
    observer) to the last request (the final rest is left out); the load + friction force
    error over the samples inside the area in that window, and at the end."""
    t = trace["t_s"]
    moving = [p.t_s for i, p in enumerate(scenario.reference)
              if p.position_mm != (scenario.reference[i - 1].position_mm if i
                                   else scenario.initial_position_mm)]
    t_from = moving[1] if len(moving) > 1 else (moving[0] if moving else 0.0)
    t_to = scenario.reference[-1].t_s if scenario.reference[-1].t_s > t_from else t[-1] + 1
    window = (t >= t_from) & (t < t_to)
    err = (trace["p_a_hat_pa"][window] - trace["p_a_pa"][window]) * 1e-3
    err = err[np.isfinite(err)]
    lo, hi = scenario.requirement.area_mm
    y_mm = trace["y_m"] * 1e3
    in_area = window & (y_mm >= lo) & (y_mm <= hi)
    force_err = trace["load_force_hat_n"][in_area] - trace["load_force_n"][in_area]
    return {
        "pA_rms_error_kPa": round(float(np.sqrt(np.mean(err**2))), 3) if len(err) else None,
        "pA_max_error_kPa": round(float(np.max(np.abs(err))), 3) if len(err) else None,
        "load_force_rms_error_in_area_N": _finite_or_none(
            float(np.sqrt(np.mean(force_err**2))) if len(force_err) else float("nan"), 2),
        "load_force_error_N": _finite_or_none(
            float(trace["load_force_hat_n"][-1] - trace["load_force_n"][-1]), 2),
        "theta_final": [round(float(trace["theta1_hat"][-1]), 4),
                        round(float(trace["theta2_hat"][-1]), 4)],
        "D_final": round(float(trace["d_hat"][-1]), 1),
    }


def _finite_or_none(value: float, digits: int) -> float | None:
    """None for a figure the run could not measure (the true load is not on a real bus)."""
    return round(value, digits) if np.isfinite(value) else None


def ecu_faults(scenario: Scenario, record: BusRecord) -> dict[str, Any]:
    """The fault flags the ECU's status frames carried: ``seen`` {name: first time [s]},
    ``armed``: whether a status frame showed the ECU armed (Mode Hold, W1 or W2), and
    ``unexpected``: in a scenario that injects no fault, those of
    ``UNEXPECTED_WITHOUT_FAULTS``, except, until the ECU is armed in this run (a status with
    Mode Hold, W1 or W2), those its first status frame already carried (a latch an earlier run
    left in an ECU process, cleared by this run's arming edge) and REQUEST_TIMEOUT (flagged,
    not latched, while the first request is awaited)."""
    seen: dict[str, float] = {}
    unexpected: list[str] = []
    never = set(fault_names(UNEXPECTED_WITHOUT_FAULTS))
    carried = set(fault_names(record.status[0][2])) | {"REQUEST_TIMEOUT"} if record.status \
        else set()
    armed = False
    for t_s, mode, flags in record.status:
        armed = armed or mode in ARMED_MODES
        for name in fault_names(flags):
            seen.setdefault(name, round(t_s, 4))
            if (name in never and name not in unexpected and not scenario.faults
                    and (armed or name not in carried)):
                unexpected.append(name)
    return {"seen": seen, "unexpected": unexpected, "armed": armed}


def build_report(scenario: Scenario, trace: dict[str, np.ndarray], wall_s: float,
                 record: BusRecord, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    steps = judge_steps(scenario, trace["t_s"], trace["y_m"])
    expectations = judge_expectations(scenario, record, trace)
    simulated = float(scenario.duration_s)
    failed_steps = sum(1 for s in steps if s.judged and not s.passed)
    failed_expectations = sum(1 for e in expectations if not e["passed"])
    faults = ecu_faults(scenario, record)
    # a run that judged nothing did not pass (a rig asked for its report 0.2 s into a 12 mm
    # step, whose 0.3 s limit had not come: not judged, and "passed" would say nothing); a
    # rest that moves no target is met by standing still and does not count
    judged = sum(1 for s in steps if s.judged and s.target_mm != s.from_mm) + len(expectations)
    return {
        "scenario": scenario.name,
        "source": scenario.source,
        "seed": scenario.seed,
        "feedback": scenario.feedback,
        "passed": (failed_steps == 0 and failed_expectations == 0 and not faults["unexpected"]
                   and judged > 0),
        "judged": judged,
        "failed_steps": failed_steps,
        "failed_expectations": failed_expectations,
        "steps": [asdict(s) for s in steps],
        "expectations": expectations,
        "ecu_faults": faults,
        "observer": observer_figures(scenario, trace),
        "timing": {"simulated_s": simulated, "wall_s": round(wall_s, 4),
                   "speed_x_real_time": round(simulated / wall_s, 1) if wall_s > 0 else None},
        **(extra or {}),
    }


def format_table(report: dict[str, Any]) -> str:
    lines = [f"scenario {report['scenario']} (feedback: {report['feedback']}, "
             f"seed {report['seed']})",
             f"{'t_s':>6} {'from':>6} {'to':>6} {'area':>5} {'limit':>7} {'band':>5} "
             f"{'settle':>8} {'ss_err':>7}  verdict"]
    for s in report["steps"]:
        settle = "never" if s["settle_s"] is None else f"{s['settle_s'] * 1e3:.0f} ms"
        lines.append(
            f"{s['t_s']:6.2f} {s['from_mm']:6.2f} {s['target_mm']:6.2f} "
            f"{'yes' if s['in_area'] else 'no':>5} {s['limit_s'] * 1e3:5.0f}ms {s['band_mm']:5.2f} "
            f"{settle:>8} {s['ss_error_mm']:7.3f}  "
            f"{('pass' if s['passed'] else 'FAIL') if s['judged'] else 'not judged'}"
            + ("" if s["judged"] or not s.get("not_judged") else f" ({s['not_judged']})"))
    for e in report["expectations"]:
        lines.append(f"expect {e['expect']}: {'pass' if e['passed'] else 'FAIL'} "
                     f"(seen: {e['seen']})")
    faults = report["ecu_faults"]
    if not faults.get("armed", True) and any(s["judged"] for s in report["steps"][1:]):
        # every judged step then fails with "never": say why (a lost first request under
        # arm: auto takes the Enable 0 -> 1 edge away)
        lines.append("the ECU was never armed: no status frame showed Hold, W1 or W2 (it arms "
                     "on a PositionRequest Enable 0 -> 1 edge; with arm: auto the driver's "
                     "first request carries the 0, and a fault on it takes the edge away)")
    if faults["seen"]:
        lines.append("ECU faults seen: " + ", ".join(
            f"{name} from {t:.3f} s" for name, t in faults["seen"].items())
            + (f" (unexpected, no fault injected: {', '.join(faults['unexpected'])})"
               if faults["unexpected"] else ""))
    o = report["observer"]
    if o["load_force_rms_error_in_area_N"] is not None:
        force = f"{o['load_force_rms_error_in_area_N']} N RMS in the area"
    elif o["load_force_error_N"] is None:
        force = "n/a (the true force is not on the bus)"
    else:  # the true force is in the trace, but no sample of the window is in the area
        force = (f"n/a in the area (no sample there after the first step), "
                 f"{o['load_force_error_N']} N at the end")
    lines.append(f"observer: p_A RMS error {o['pA_rms_error_kPa']} kPa (max "
                 f"{o['pA_max_error_kPa']} kPa) after the first step; load+friction force "
                 f"error {force}; theta {o['theta_final']}, D {o['D_final']}")
    tm = report["timing"]
    lines.append(f"timing: {tm['simulated_s']} s simulated in {tm['wall_s']} s wall "
                 f"({tm['speed_x_real_time']}x real time)")
    unexpected = report["ecu_faults"]["unexpected"]
    why = ([] if report["judged"] else ["nothing was judged (no judged step, no expectation)"])
    if report["failed_steps"] or report["failed_expectations"]:
        why.append(f"{report['failed_steps']} steps and {report['failed_expectations']} "
                   f"expectations not met")
    if unexpected:
        why.append(f"the ECU raised {', '.join(unexpected)} in a run without faults")
    lines.append("PASSED" if report["passed"] else "FAILED: " + "; ".join(why))
    return "\n".join(lines)


def write_report(report: dict[str, Any], path: Path | str) -> None:
    """Write the JSON report, creating its folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")


def _has(trace: dict[str, np.ndarray], *keys: str) -> bool:
    """Every column there and some of it finite (a real-time run lacks what the bus does not
    carry)."""
    return all(k in trace and np.isfinite(trace[k]).any() for k in keys)


def style_axes(fig: Any, axes: Any) -> None:
    """The look of every plot of the project: light grid, small legends, tight layout."""
    for ax in np.ravel(axes):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize=8)


def check_plot_path(path: Path | str) -> None:
    """Before a command runs: a plot file whose extension matplotlib cannot write is an
    error now (ValueError naming the types it writes), not after the run (a path without
    an extension is written as PNG, with ``.png`` added, as matplotlib does). Without
    matplotlib nothing is said here: the plot's own ImportError says what to install."""
    try:
        from matplotlib.backend_bases import FigureCanvasBase
    except ImportError:
        return
    types = FigureCanvasBase.get_supported_filetypes()
    suffix = Path(path).suffix.lstrip(".").lower()
    if suffix and suffix not in types:  # without one matplotlib writes PATH.png
        raise ValueError(f"--plot {path}: matplotlib writes {', '.join(sorted(types))}, not "
                         f"{suffix!r}")


def write_plot(scenario: Scenario, trace: dict[str, np.ndarray], path: Path | str) -> list[str]:
    """The paper's Fig. 3/5/6 layout, one panel each: position against the reference with
    the requirement's band (strict in the 3-6 mm area, relaxed outside); p_A true and
    estimated (p_B estimated); the valve commands and the mode; θ̂ and D̂; the load +
    friction force, true and estimated. A panel whose data the run does not have (a
    real-time run: the force is not on the bus) is left out. Returns the panels drawn."""
    try:
        import matplotlib
    except ImportError as exc:
        raise ImportError("plots need matplotlib: pip install 'clutch-ecu[plot]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = trace["t_s"]
    req = scenario.requirement
    panels = ["position"]
    if _has(trace, "p_a_pa") or _has(trace, "p_a_hat_pa"):
        panels.append("pressure")
    if _has(trace, "supply") or _has(trace, "mode"):
        panels.append("valves")
    if _has(trace, "theta1_hat") or _has(trace, "d_hat"):
        panels.append("adaptation")
    if _has(trace, "load_force_n") or _has(trace, "load_force_hat_n"):
        panels.append("force")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 2.4 * len(panels) + 0.8),
                             sharex=True, squeeze=False)
    ax_of = dict(zip(panels, axes[:, 0], strict=True))
    ax = ax_of["position"]
    target_mm = trace["target_m"] * 1e3
    lo, hi = req.area_mm
    band = np.where((target_mm >= lo) & (target_mm <= hi), req.band_mm, req.relaxed_band_mm)
    ax.fill_between(t, target_mm - band, target_mm + band, step="post", color="C2", alpha=0.25,
                    lw=0, label=f"band (±{req.band_mm} mm in the area, ±{req.relaxed_band_mm} "
                    f"mm outside)")
    ax.step(t, target_mm, "k-", lw=0.8, where="post", label="reference")
    ax.plot(t, trace["y_m"] * 1e3, "C0-", lw=1, label="position (true)")
    if _has(trace, "y_hat_m"):
        ax.plot(t, trace["y_hat_m"] * 1e3, "C1--", lw=0.8, label="position (estimate)")
    ax.axhspan(lo, hi, color="C2", alpha=0.06)
    ax.set_ylabel("position [mm]")
    if "pressure" in ax_of:
        ax = ax_of["pressure"]
        if _has(trace, "p_a_pa"):
            ax.plot(t, trace["p_a_pa"] * 1e-5, "k-", lw=1, label="p_A (true)")
        if _has(trace, "p_a_hat_pa"):
            ax.plot(t, trace["p_a_hat_pa"] * 1e-5, "C1--", lw=1, label="p_A (estimate)")
        if _has(trace, "p_b_hat_pa"):
            ax.plot(t, trace["p_b_hat_pa"] * 1e-5, "C4:", lw=1, label="p_B (estimate)")
        ax.set_ylabel("pressure [bar abs]")
    if "valves" in ax_of:
        ax = ax_of["valves"]
        if _has(trace, "supply"):
            ax.step(t, trace["supply"], "C3-", lw=0.8, where="post", label="supply")
            ax.step(t, -trace["exhaust"], "C0-", lw=0.8, where="post", label="exhaust (down)")
        if _has(trace, "mode"):
            ax.step(t, trace["mode"] / 5.0, "C7-", lw=0.8, where="post", alpha=0.6,
                    label="mode / 5 (0 off, 1 hold, 2 W1, 3 W2, 4 fault, 5 disarmed)")
        ax.set_ylabel("valves / mode")
        ax.set_ylim(-1.2, 1.2)
    if "adaptation" in ax_of:
        ax = ax_of["adaptation"]
        for key, label in (("theta1_hat", "θ̂1"), ("theta2_hat", "θ̂2")):
            if _has(trace, key):
                ax.plot(t, trace[key], lw=1, label=label)
        ax.set_ylabel("θ̂")
        if _has(trace, "d_hat"):
            twin = ax.twinx()
            twin.plot(t, trace["d_hat"], "C5:", lw=1, label="D̂")
            twin.set_ylabel("D̂ [N·s/m]")
            twin.legend(loc="lower right", fontsize=8)
    if "force" in ax_of:
        ax = ax_of["force"]
        if _has(trace, "load_force_n"):
            ax.plot(t, trace["load_force_n"], "k-", lw=1, label="load + friction (true)")
        if _has(trace, "load_force_hat_n"):
            ax.plot(t, trace["load_force_hat_n"], "C1--", lw=1, label="load + friction (estimate)")
        ax.set_ylabel("force [N]")
    axes[-1, 0].set_xlabel("time [s]")
    style_axes(fig, axes)
    fig.suptitle(f"{scenario.name} ({scenario.feedback})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return panels

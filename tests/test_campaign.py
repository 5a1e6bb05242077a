"""The robustness campaign: reproducible draws from a documented fleet, what the ECU is told,
every step judged and listed per run, the same results on every executor, a partial report
on Ctrl-C."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ecu.params import ParameterError, load_parameters
from sim_bus import campaign as campaign_module
from sim_bus.campaign import RunSpec, draw_run, run_campaign
from sim_bus.spread import load_spread


def spec(index: int, seed: int = 7, calibrated: bool = False) -> RunSpec:
    return RunSpec(seed, index, load_spread(), None, calibrated)


def test_a_run_is_drawn_from_its_own_seed_whatever_the_campaign_size() -> None:
    a, b = draw_run(spec(3)), draw_run(spec(3))
    assert a == b and a != draw_run(spec(4)) and a != draw_run(spec(3, seed=8))
    # SeedSequence(seed, spawn_key=(i,)) is child i of SeedSequence(seed).spawn(n), any n
    child = np.random.SeedSequence(7).spawn(10)[3]
    assert np.random.default_rng(child).integers(2**31) == a[0].seed
    scenario = a[0]
    times = [p.t_s for p in scenario.reference]
    holds = [t1 - t0 for t0, t1 in itertools.pairwise(times[1:])]
    assert min(holds) >= 0.4 and scenario.duration_s - times[-1] >= 0.4
    assert all(abs(t * 100 - round(t * 100)) < 1e-9 for t in times)  # the 10 ms request grid


def test_the_targets_stay_on_a_shorter_stroke_than_15_mm(tmp_path: Path) -> None:
    """On a 10 mm stroke the targets outside the area reach 9 mm at most (they were drawn
    in 0-15 mm whatever the stroke, and a run failed naming the spread file); the default
    25 mm stroke keeps 0-15 mm; a stroke with no room for the area is refused up front."""
    from ecu.params import DEFAULT_PARAMETER_FILE

    text = DEFAULT_PARAMETER_FILE.read_text()
    assert "stroke_m: 0.025" in text
    short = tmp_path / "short.yaml"
    short.write_text(text.replace("stroke_m: 0.025", "stroke_m: 0.010"))
    targets = [p.position_mm for i in range(30) for p in
               draw_run(RunSpec(7, i, load_spread(), str(short), False))[0].reference]
    assert max(targets) <= 9.0 and max(targets) > 7.0
    default = [p.position_mm for i in range(30) for p in draw_run(spec(i))[0].reference]
    assert max(default) > 12.0
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text(text.replace("stroke_m: 0.025", "stroke_m: 0.006"))
    with pytest.raises(ParameterError, match=r"actuator.stroke_m: 6 mm: the campaign's "
                                             r"sequences need the 3-6 mm area"):
        run_campaign(2, 1, params_file=str(tiny), workers=1)
    # a spread drawing strokes that short: each run's error names the key, not a target
    spread = tmp_path / "short-trucks.yaml"
    spread.write_text("classes: {a: {draw: {actuator.stroke_m: {uniform: [0.0055, 0.0065]}}}}\n")
    runs = run_campaign(3, 1, spread_file=spread, workers=1)["runs"]
    assert all("actuator.stroke_m: drawn " in r["error"] and "need the 3-6 mm area" in r["error"]
               for r in runs), [r.get("error") for r in runs]


def test_the_ecu_is_told_nothing_of_the_truck_unless_calibrated_and_never_its_effects() -> None:
    scenario, truck, drawn = draw_run(spec(0))
    assert drawn and scenario.plant == drawn and scenario.ecu == {}
    assert truck in {c.name for c in load_spread().classes}
    assert any(k.startswith("effects.") for k in drawn)  # the fleet has structural effects
    calibrated, _, _ = draw_run(spec(0, calibrated=True))
    assert calibrated.plant == drawn
    assert calibrated.ecu == {k: v for k, v in drawn.items() if not k.startswith("effects.")}


def test_the_default_fleet_draws_every_class_and_every_effect() -> None:
    nominal = load_parameters()
    spread = load_spread()
    rng = np.random.default_rng(5)
    classes, effects = set(), set()
    for _ in range(300):
        name, drawn = spread.draw(rng, nominal)
        classes.add(name)
        effects.update(load_parameters(overrides=drawn).effects.structural)
    assert classes == {"new", "worn", "cold", "hot", "low_supply"}
    assert effects == {"friction", "air", "valves", "supply", "load", "sensor"}


@pytest.mark.parametrize(("text", "key"), [
    ("classes: {a: {draw: {actuator.coulomb_friction: 100}}}", "actuator.coulomb_friction"),
    ("classes: {a: {draw: {actuator.mass_kg: {uniform: [20, 10]}}}}",
     "classes.a.draw.actuator.mass_kg.uniform"),
    ("classes: {a: {draw: {actuator.mass_kg: {normal: [10, 1]}}}}",
     "classes.a.draw.actuator.mass_kg"),
    ("classes: {a: {weight: 0, draw: {}}}", "classes.a.weight"),
    ("classes: {a: {weigth: 2, draw: {}}}", "classes.a.weigth"),
    ("classes: {a: {draw: {actuator.mass_kg: -3}}}", "actuator.mass_kg"),
    ("clases: {}", "clases"),
    # the ECU's settings are not the truck's: a campaign listed them among the causes
    ("classes: {a: {draw: {observer.theta0: [5, 9]}}}", "classes.a.draw.observer.theta0"),
    ("common: {safety.watchdog_s: {uniform: [0.003, 0.5]}}\nclasses: {a: {draw: {}}}",
     "common.safety.watchdog_s"),
])
def test_a_bad_spread_file_names_the_file_and_the_key(tmp_path: Path, text: str, key: str) -> None:
    path = tmp_path / "fleet.yaml"
    path.write_text(text + "\n")
    with pytest.raises(ParameterError) as err:
        load_spread(path)
    assert str(path) in str(err.value) and key in str(err.value)


def comparable(report: dict[str, Any]) -> list[Any]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in report["runs"]]


def test_a_small_campaign_lists_every_run_and_step_and_the_causes() -> None:
    c = run_campaign(runs=2, seed=11, workers=1, progress=False)
    assert c["runs_completed"] == 2 and not c["interrupted"] and not c["errors"]
    assert [r["index"] for r in c["runs"]] == [0, 1]
    for r in c["runs"]:
        assert {"seed", "class", "drawn", "effects", "steps"} <= set(r)
        assert len(r["steps"]) == 8  # the resting start is not counted
        assert all({"t_s", "settle_s", "passed"} <= set(s) for s in r["steps"])
    assert c["steps"] == 16 and c["failed"] == sum(not s["passed"] for r in c["runs"]
                                                   for s in r["steps"])
    by_class = c["causes"]["by_class"]
    assert sum(t["steps"] for t in by_class.values()) == c["steps"]
    json.dumps(c)  # the report is plain JSON
    # run 1 again, on its own: the same record
    alone = campaign_module.run_one(RunSpec(11, 1, load_spread(), None, False))
    assert {k: v for k, v in alone.items() if k != "wall_s"} == comparable(c)[1]


def test_dask_local_cluster_and_process_pool_give_identical_results() -> None:
    pytest.importorskip("distributed")
    local = run_campaign(runs=4, seed=3, workers=2, progress=False)
    dask = run_campaign(runs=4, seed=3, executor="dask", workers=2, progress=False)
    assert dask["executor"] == "dask" and dask["runs_completed"] == 4
    assert comparable(dask) == comparable(local)
    single = run_campaign(runs=4, seed=3, workers=1, progress=False)
    assert comparable(single) == comparable(local)


def test_a_run_that_raises_is_reported_and_the_campaign_goes_on(
        monkeypatch: pytest.MonkeyPatch) -> None:
    real = campaign_module.run_cosimulation
    calls = {"n": 0}

    def diverge_once(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("plant state v = nan at t = 0.1 s")
        return real(*args, **kwargs)

    monkeypatch.setattr(campaign_module, "run_cosimulation", diverge_once)
    c = run_campaign(runs=2, seed=4, workers=1, progress=False)
    assert c["runs_completed"] == 2
    assert c["errors"] == [{"index": 0, "error": "RuntimeError: plant state v = nan at t = 0.1 s"}]
    assert c["runs"][1]["steps"] and not c["runs"][0]["steps"]


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_ctrl_c_on_the_command_line_stops_the_workers_and_writes_a_partial_report(
        tmp_path: Path, signame: str) -> None:
    """SIGINT (Ctrl-C) or SIGTERM (a CI job's timeout, ``kill``) to ``python -m sim_bus
    campaign`` with 2 worker processes: exit 130 within seconds, the report says interrupted
    and lists only whole runs, no worker is left (SIGTERM once killed the campaign with the
    pool's tracebacks and no report)."""
    import signal
    import subprocess
    import sys
    import time

    report = tmp_path / "partial.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bus", "campaign", "--runs", "200", "--seed", "9",
         "--workers", "2", "--report", str(report)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    import psutil  # a dependency of Dask distributed, in the test extra

    deadline = time.monotonic() + 60.0
    workers: list[psutil.Process] = []
    while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)  # wait for the pool (on a loaded machine the start takes a while)
        workers = psutil.Process(proc.pid).children(recursive=True)
    assert len(workers) >= 2  # the pool's two processes (and its resource tracker)
    time.sleep(2.0)  # runs under way (none finished is fine too: the report then says 0)
    proc.send_signal(getattr(signal, signame))
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out
    c = json.loads(report.read_text())
    assert c["interrupted"] and c["runs_completed"] < 200
    assert all(len(r["steps"]) == 8 for r in c["runs"])
    assert "INTERRUPTED" in out
    _, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive, alive


def test_ctrl_c_leaves_a_partial_report_of_the_runs_that_finished(
        monkeypatch: pytest.MonkeyPatch) -> None:
    real = campaign_module.run_one
    calls = {"n": 0}

    def interrupt_on_third(s: RunSpec) -> dict[str, Any]:
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(s)

    monkeypatch.setattr(campaign_module, "run_one", interrupt_on_third)
    c = run_campaign(runs=5, seed=2, workers=1, progress=False)
    assert c["interrupted"] and c["runs_completed"] == 2 and c["runs_requested"] == 5
    assert [r["index"] for r in c["runs"]] == [0, 1]
    assert "INTERRUPTED" in campaign_module.format_campaign(c)


def test_the_valve_towards_the_target_is_measured_until_the_step_settles() -> None:
    """A step 0 -> 10 mm at 0.1 s that settles 0.2 s later: the supply was open for 150 of
    those 200 samples (the exhaust's samples do not count for an upward step)."""
    from sim_bus.report import StepResult

    t = np.arange(0.0, 0.5, 0.001)
    supply = ((t >= 0.1) & (t < 0.25)).astype(float)
    exhaust = ((t >= 0.25) & (t < 0.3)).astype(float)
    step = StepResult(t_s=0.1, from_mm=0.0, target_mm=10.0, in_area=False, limit_s=0.3,
                      band_mm=0.5, settle_s=0.2, ss_error_mm=0.1, passed=True, judged=True)
    trace = {"t_s": t, "supply": supply, "exhaust": exhaust}
    # (to one sample: the window's float edges)
    assert campaign_module.toward_valve_open_pct(trace, step, 0.5) == pytest.approx(75.0, abs=0.5)
    down = dataclasses.replace(step, from_mm=10.0, target_mm=0.0)
    assert campaign_module.toward_valve_open_pct(trace, down, 0.5) == pytest.approx(25.0, abs=0.5)
    never = dataclasses.replace(step, settle_s=None)  # until the next request at 0.5 s
    assert campaign_module.toward_valve_open_pct(trace, never, 0.5) == pytest.approx(37.5, abs=0.5)

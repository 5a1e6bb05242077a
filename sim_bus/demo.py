"""``make demo``: the hub, the plant emulator and the ECU as separate processes, a clutch
sequence played on the wall clock, the per-step table, the ECU's latency summary, a plot.

It first measures this machine's timer jitter (a 1 kHz sleep loop at real-time priority
for about a second) and prints it, so the figures after it can be read against the
machine. The control verdict (each step judged on the true position the plant emulator
reports in PlantTruth) and the timing figures (what the ECU and the plant measured) are
separate lines; the exit code is the control verdict's.

Every process is stopped when the demo ends, also when it is interrupted or fails.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from ecu.busconfig import free_port, open_bus, wait_for_port
from ecu.contract import load_contract
from ecu.params import ParameterError, flatten_overrides
from ecu.realtime import enter_realtime, measure_timer_jitter
from sim_bus.buslog import BusRecorder
from sim_bus.realtime_run import RealTimeRunError, run_realtime
from sim_bus.report import build_report, format_table, write_plot, write_report
from sim_bus.scenario import Scenario, load_scenario, scenario_parameters, scenario_path

CHANNEL = "clutch"
#: how long the demo waits for the first frames of the plant and the ECU [s]
START_WAIT_S = 120.0


def set_args(overrides: dict[str, Any]) -> list[str]:
    """A scenario's override mapping as ``--set key=value`` arguments."""
    out = []
    for key, value in flatten_overrides(overrides):
        out += ["--set", f"{key}={json.dumps(value)}"]
    return out


def ecu_args(scenario: Scenario) -> list[str]:
    args = set_args(scenario.ecu)
    if scenario.observer_initial is not None:
        args += ["--set", f"observer.theta0={json.dumps(list(scenario.observer_initial.theta))}",
                 "--set", f"observer.d0_n_s_per_m={scenario.observer_initial.D}"]
    return [*args, "--feedback", scenario.feedback]


class Processes:
    """Child processes, stopped in reverse order on exit."""

    def __init__(self) -> None:
        self.children: list[tuple[str, subprocess.Popen[str]]] = []

    def start(self, name: str, args: list[str], capture: bool = False) -> subprocess.Popen[str]:
        proc = subprocess.Popen([sys.executable, *args], text=True,
                                stdout=subprocess.PIPE if capture else None,
                                stdin=subprocess.DEVNULL)
        self.children.append((name, proc))
        return proc

    def get(self, name: str) -> subprocess.Popen[str]:
        return next(proc for n, proc in self.children if n == name)

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 10.0) -> str:
        for n, proc in self.children:
            if n == name:
                if proc.poll() is None:
                    proc.send_signal(sig)
                try:
                    out, _ = proc.communicate(timeout=timeout)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    out, _ = proc.communicate()
                return out or ""
        return ""

    def stop_all(self) -> None:
        for _, proc in reversed(self.children):
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)  # a process stalled by a fault scenario
                proc.terminate()
        for _, proc in reversed(self.children):
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()


def format_jitter(j: dict[str, float]) -> str:
    return (f"machine: a 1 kHz sleep loop for {j['samples'] / 1000:.1f} s "
            f"({'SCHED_FIFO' if j.get('realtime') else 'ordinary scheduling'}) wakes late by "
            f"p50 {j['p50_us']:.0f} us, p99 {j['p99_us']:.0f} us, p99.9 {j['p999_us']:.0f} us, "
            f"max {j['max_us']:.0f} us")


def _us(value: float | None) -> str:
    """A figure of the summary JSON in whole µs; n/a where the run could not measure it."""
    return "n/a" if value is None else f"{value:.0f}"


def format_timing(ecu: dict[str, Any], plant: dict[str, Any]) -> str:
    er, en, pr, pn = ecu["runner"], ecu["node"], plant["runner"], plant["node"]
    return (f"timing: ECU rx -> tx p50 {_us(er['latency_p50_us'])} us, p99 "
            f"{_us(er['latency_p99_us'])} us; ECU ticks late p99.9 {_us(er['lateness_p999_us'])} us, "
            f"{er['missed_deadlines']} missed deadlines, {en['watchdog_trips']} watchdog trips, "
            f"{sum(en['lost_frames'].values())} position frames lost; plant ticks late p99.9 "
            f"{_us(pr['lateness_p999_us'])} us, {pn['skipped_samples']} sample slots skipped, "
            f"{pn['command_timeouts']} command timeouts")


def run_demo(scenario_path: Path, out_dir: Path, realtime_priority: bool = True,
             log_path: Path | None = None) -> int:
    scenario = load_scenario(scenario_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    jitter = measure_timer_jitter(1.0, priority=30 if realtime_priority else 0)
    print(format_jitter(jitter), flush=True)
    port = free_port()
    bus_args = ["-i", "socketcand", "-c", CHANNEL, "--bus-arg", f"port={port}"]
    rt = [] if realtime_priority else ["--no-realtime"]
    ecu_json, plant_json = out_dir / "demo-ecu.json", out_dir / "demo-plant.json"
    epoch_file = out_dir / "demo-epoch"
    epoch_file.unlink(missing_ok=True)
    faults = (["--faults", str(scenario_path), "--faults-epoch-file", str(epoch_file)]
              if scenario.faults else [])
    procs = Processes()
    recorder: BusRecorder | None = None
    try:
        print(f"demo: hub on 127.0.0.1:{port}, plant and ECU as separate processes, "
              f"scenario {scenario.name}", flush=True)
        procs.start("hub", ["-m", "sim_bus", "hub", "--port", str(port), *rt, *faults],
                    capture=True)
        wait_for_port("127.0.0.1", port, 10.0)
        ns = argparse.Namespace(interface="socketcand", channel=CHANNEL, bitrate=None,
                                context=None, bus_arg=[f"port={port}"], connect_timeout=10.0)
        if log_path is not None:  # from before the nodes start: their address claims too
            recorder = BusRecorder(open_bus(ns), log_path)
        procs.start("plant", ["-m", "sim_bus", "plant", *bus_args, "--seed", str(scenario.seed),
                              "--summary-json", str(plant_json), *faults,
                              "--from-mm", str(scenario.initial_position_mm), *rt,
                              *(["--pressure-sensor"] if scenario.feedback == "pressure_sensor"
                                else []), *set_args(scenario.plant)], capture=True)
        procs.start("ecu", ["-m", "ecu", *bus_args, *rt, *ecu_args(scenario),
                            "--summary-json", str(ecu_json)], capture=True)
        if realtime_priority:
            for warning in enter_realtime(30, True, None):
                print(f"demo: {warning}", file=sys.stderr)
        bus = open_bus(ns)
        stalls: list[threading.Timer] = []

        def start() -> float:
            """t = 0 of the scenario: written for the hub and the plant (which inject the
            message faults and the stuck valves); stalls are SIGSTOP / SIGCONT."""
            epoch = time.time() + 0.3
            epoch_file.write_text(f"{epoch!r}\n")
            for f in scenario.faults:
                if f.kind == "stall" and f.node in ("ecu", "actuator"):
                    proc = procs.get("ecu" if f.node == "ecu" else "plant")
                    at = epoch + f.t_s - time.time()
                    assert f.duration_s is not None
                    stalls.append(threading.Timer(at, proc.send_signal, (signal.SIGSTOP,)))
                    stalls.append(threading.Timer(at + f.duration_s, proc.send_signal,
                                                  (signal.SIGCONT,)))
            for timer in stalls:
                timer.start()
            return epoch

        def gone() -> str | None:
            ended = [f"{name} exited with code {proc.returncode}"
                     for name, proc in procs.children if proc.poll() is not None]
            return "; ".join(ended) or None

        # a first start (a fresh clone, an edited kernel) compiles the numerical kernels
        # before the nodes send anything: ~15 s for the ECU on a quiet machine of this kind,
        # more on a loaded one; a node that exits ends the wait at once
        print(f"demo: waiting for the plant and the ECU (at most {START_WAIT_S:.0f} s)",
              flush=True)
        try:
            result = run_realtime(scenario, bus, load_contract(), wait_s=START_WAIT_S,
                                  start=start if scenario.faults else None, gone=gone)
        except RealTimeRunError as exc:
            why = gone()
            text = str(exc) if why is None or why in str(exc) else f"{exc} ({why})"
            print(f"error: {text}" + (" (its error is above)" if why else ""), file=sys.stderr)
            return 2
        finally:
            bus.shutdown()
            for timer in stalls:
                timer.cancel()
        ended = gone()  # a node that exited during the run (the plant diverged: code 3)
        ecu_out = procs.stop("ecu")
        plant_out = procs.stop("plant")
        if recorder is not None:
            recorder.stop()
            recorder = None
            print(f"log: {log_path}")
        hub_out = procs.stop("hub", signal.SIGINT)
        for text in (ecu_out, plant_out, hub_out):
            if text.strip():
                print(text.strip())
        if ended is not None:
            print(f"error: {ended} during the run (its error is above)", file=sys.stderr)
            return 3
        timing = {"machine_jitter": jitter, "ecu": json.loads(ecu_json.read_text()),
                  "plant": json.loads(plant_json.read_text())}
        report = build_report(scenario, result.trace, result.wall_s, result.record,
                              {"mode": "realtime", "driver": result.runner.as_dict(),
                               "processes": timing})
        print(format_table(report))
        # the steps report["judged"] counts: judged, and moving the target (not the rest)
        judged = [s for s in report["steps"] if s["judged"] and s["target_mm"] != s["from_mm"]]
        expectations = report["expectations"]
        met = (f"; {sum(e['passed'] for e in expectations)} of {len(expectations)} "
               f"expectations met" if expectations else "")
        print(f"control: {'PASSED' if report['passed'] else 'FAILED'} "
              f"({sum(s['passed'] for s in judged)} of {len(judged)} judged steps met the "
              f"requirement, judged on the true position{met})")
        print(format_timing(timing["ecu"], timing["plant"]))
        print(format_jitter(jitter))
        write_report(report, out_dir / "demo.json")
        try:
            write_plot(scenario, result.trace, out_dir / "demo.png")
            plot = str(out_dir / "demo.png")
        except ImportError:  # matplotlib is the optional extra [plot]
            plot = "none (matplotlib is not installed: pip install 'clutch-ecu[plot]')"
        print(f"report: {out_dir / 'demo.json'}, plot: {plot}")
        return 0 if report["passed"] else 1
    except KeyboardInterrupt:
        print("demo: interrupted, stopping the processes", file=sys.stderr)
        return 130
    finally:
        if recorder is not None:
            recorder.stop()
        procs.stop_all()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_bus demo", description=__doc__)
    p.add_argument("scenario", nargs="?", default="fig3-perturbed",
                   help="a scenario file, or the name of a shipped one (default fig3-perturbed)")
    p.add_argument("--out", type=Path, default=Path("out"))
    p.add_argument("--no-realtime", action="store_true",
                   help="run the plant and the ECU without real-time priority")
    p.add_argument("--log", type=Path, metavar="OUT.log",
                   help="write every frame of the bus to a log (candump -L for .log; .asc, "
                   ".blf by extension)")
    args = p.parse_args(argv)
    try:
        path = scenario_path(args.scenario)
        # the scenario and its plant: and ecu: overrides, checked before any process starts
        scenario_parameters(load_scenario(path))
    except (FileNotFoundError, ParameterError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return run_demo(path, args.out, not args.no_realtime, args.log)

"""``python -m sim_bus``: the plant emulator's command-line tools."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

import can

from ecu.busconfig import add_bus_arguments, add_j1939_arguments
from ecu.cliconfig import number
from ecu.contract import ContractError, load_contract
from ecu.params import ParameterError, flatten_overrides, load_parameters, parse_override


def _add_param_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", metavar="FILE", help="actuator parameter file (YAML); "
                   "default: the packaged ecu/data/actuator.yaml")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override one parameter, e.g. actuator.coulomb_friction_n=150 (repeatable)")


def _load_params(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    overrides = dict(parse_override(s) for s in args.set)
    return load_parameters(args.params, overrides, override_source="--set")


def cmd_busload(args: argparse.Namespace) -> int:
    contract = load_contract(args.dbc)
    bitrate = args.bitrate or contract.default_bitrate
    rows = contract.bus_load(bitrate)
    print(f"bus load of {contract.path.name} at {bitrate} bit/s "
          f"(worst-case bit stuffing, 29-bit frames)")
    print(f"{'message':<20} {'id':>10} {'dlc':>3} {'cycle':>7} {'bits':>5} {'use':<11} {'load':>7}")
    for r in rows:
        print(f"{r.name:<20} 0x{r.frame_id:08X} {r.dlc:>3} {r.cycle_time_ms:>5}ms "
              f"{r.bits_per_frame:>5} {r.use:<11} {100 * r.load:6.2f}%")
    for label, uses in (("production", {"production"}),
                        ("production + optional", {"production", "optional"}),
                        ("all (incl. simulation)", None)):
        total = sum(r.load for r in rows if uses is None or r.use in uses)
        print(f"total, {label:<30} {100 * total:6.2f}%")
    return 0


def cmd_openloop(args: argparse.Namespace) -> int:
    from sim_bus.openloop import run_open_loop

    params = _load_params(args)
    stroke_mm = params.actuator.stroke_m * 1e3
    if not 0.0 <= args.from_mm <= stroke_mm:
        raise ValueError(f"--from-mm {args.from_mm:g}: the stroke is 0..{stroke_mm:g} mm")
    for mark in args.mark:
        if not 0.0 <= mark <= stroke_mm:  # it would print "reached ... at never"
            raise ValueError(f"--mark {mark:g}: the stroke is 0..{stroke_mm:g} mm")
    result = run_open_loop(params, args.valve, args.duration, args.from_mm, noise=args.noise,
                           seed=args.seed, marks_mm=tuple(args.mark), approach=args.approach)
    d = result.as_dict()
    if args.json:
        print(json.dumps(d))
        return 0
    print(f"open loop: {args.valve} held for {args.duration} s from rest at {args.from_mm} mm")
    print(f"{'t_s':>8} {'y_mm':>8} {'v_m_s':>8} {'pA_bar':>7} {'pB_bar':>7}")
    print(f"{d['t_s']:8.4f} {d['y_mm']:8.3f} {d['v_m_s']:8.4f} {d['pA_bar']:7.3f} {d['pB_bar']:7.3f}")
    for mark, t in result.crossings_s.items():
        print(f"  reached {mark} mm at " + (f"{t * 1e3:.1f} ms" if t is not None else "never"))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from sim_bus.report import build_report, format_table, write_plot, write_report
    from sim_bus.scenario import load_scenario, scenario_parameters

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="%(name)s %(levelname)s: %(message)s")

    scenario = load_scenario(args.scenario)
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    plant_params, ecu_params = scenario_parameters(scenario, args.params)
    if args.realtime:
        from ecu.busconfig import open_bus
        from sim_bus.realtime_run import run_realtime

        ignored = [key for key, value in (("plant", scenario.plant), ("ecu", scenario.ecu),
                                          ("observer_initial", scenario.observer_initial))
                   if value]
        if scenario.feedback != "observer":
            ignored.append("feedback")
        if ignored:
            print(f"warning: {scenario.source}: {', '.join(ignored)} cannot reach the plant and "
                  f"ECU processes already on the bus; start them with the matching --set / "
                  f"--feedback / --pressure-sensor options (python -m sim_bus demo does)",
                  file=sys.stderr)

        rt = _enter_realtime(args, "sim_bus.run")
        recorder = None
        if args.log:
            from sim_bus.buslog import BusRecorder

            recorder = BusRecorder(open_bus(args), args.log)
        bus = open_bus(args)
        try:
            result = run_realtime(scenario, bus, load_contract(), args.wait, rt)
        finally:
            bus.shutdown()
            if recorder is not None:
                recorder.stop()
                print(f"log: {args.log}")
        trace = result.trace
        report = build_report(scenario, trace, result.wall_s, result.record, {
            "mode": "realtime", "bus": {"channel_info": bus.channel_info},
            "driver": result.runner.as_dict(), "unreachable_faults": result.unreachable_faults})
        if result.unreachable_faults:
            print(f"warning: faults the driver cannot produce on a live bus, not injected: "
                  f"{'; '.join(result.unreachable_faults)}", file=sys.stderr)
    else:
        from sim_bus.rig import ClutchRig

        if args.bitrate is not None:  # the simulated bus's bit rate, instead of the scenario's
            scenario = dataclasses.replace(scenario, bitrate=args.bitrate)
        rig = ClutchRig.from_scenario(scenario, plant_params, ecu_params,
                                      record_frames=bool(args.log))
        rig.run_for(scenario.duration_s)
        if args.log:
            from sim_bus.buslog import write_log

            n = write_log(args.log, ((t, i, d) for t, _, i, d in rig.sim.frames))
            print(f"log: {args.log} ({n} frames, virtual time)")
        trace = rig.trace
        report = rig.report()
    print(format_table(report))
    if args.report:
        write_report(report, args.report)
        print(f"report: {args.report}")
    if args.plot:
        write_plot(scenario, trace, args.plot)
        print(f"plot: {args.plot}")
    return 0 if report["passed"] else 1


def cmd_plant(args: argparse.Namespace) -> int:
    import signal

    from ecu.buscheck import bitrate_to_set
    from ecu.busconfig import j1939_config, node_filters, open_bus, resolved_config
    from ecu.j1939 import J1939Node
    from ecu.realtime import freeze_garbage_collector
    from ecu.runner import WallClockRunner
    from sim_bus.plant import ClutchPlant
    from sim_bus.plant_node import PlantNode

    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s plant %(levelname)s %(message)s")
    params = _load_params(args)
    contract = load_contract()
    identity = j1939_config(args, contract, "actuator")
    interface = resolved_config(args).get("interface")
    bus = open_bus(args, can_filters=node_filters(contract, "actuator"),
                   default_bitrate=bitrate_to_set(interface, args.bitrate, contract))
    plant = ClutchPlant(params, seed=args.seed, noise=args.noise, y0_m=args.from_mm * 1e-3)
    node = PlantNode(plant, contract, pressure_sensor=args.pressure_sensor)
    plant.do_step(0.0, 1e-3)  # warm up (JIT-compiled kernels load now)
    plant.set_state(ClutchPlant(params, seed=args.seed, noise=args.noise,
                                y0_m=args.from_mm * 1e-3).get_state())
    if args.faults:
        _plant_faults(node, args.faults, args.faults_epoch_file)
    network = J1939Node(node, contract, identity)
    runner = WallClockRunner(bus, network)
    runner.realtime = _enter_realtime(args, "sim_bus.plant")
    freeze_garbage_collector()

    def stop(signum: int, _frame: object) -> None:
        runner.stop_requested = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    logging.getLogger("sim_bus.plant").info("plant running on %s", bus.channel_info)
    try:
        summary = runner.run(args.duration)
    finally:
        bus.shutdown()
    print(f"plant summary: {node.samples} samples sent ({node.skipped_samples} sample slots "
          f"skipped), {node.valve_frames} valve frames applied, {node.bad_frames} bad and "
          f"{node.stale_frames} stale frames, {node.command_timeouts} command timeouts "
          f"(valves closed by the actuator)\n  {network.status().format()}\n"
          f"{summary.format_timing()}", flush=True)
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps({"runner": summary.as_dict(), "node": {
            "samples": node.samples, "skipped_samples": node.skipped_samples,
            "valve_frames": node.valve_frames, "bad_frames": node.bad_frames,
            "stale_frames": node.stale_frames, "command_timeouts": node.command_timeouts,
            "faulted_frames": node.faulted_frames}},
            indent=2) + "\n")
    if summary.node_halted:  # the summary is out first: what ran until the divergence
        print(f"error: the plant emulator diverged: {summary.node_halted}", file=sys.stderr)
        return 3
    return 1 if summary.bus_error else 0


def _plant_faults(node, scenario_file: str, epoch_file: str | None) -> None:  # type: ignore[no-untyped-def]
    """The faults of a fault scenario that the plant injects itself (``sim_bus.faults``),
    on the wall clock from the t = 0 the demo writes to epoch_file."""
    import time

    from sim_bus.faults import FaultInjector, injected_at_the_actuator, read_epoch
    from sim_bus.scenario import load_scenario

    if epoch_file is None:
        raise ParameterError("--faults", scenario_file, "needs --faults-epoch-file")
    scenario = load_scenario(scenario_file)
    contract = load_contract()
    injector = FaultInjector([f for f in scenario.faults if injected_at_the_actuator(contract, f)],
                             contract, scenario.duration_s, scenario.seed)
    offset = time.time() - time.perf_counter()  # the runner's clock is perf_counter
    epoch: list[float | None] = [None]

    def t_rel(t_s: float) -> float | None:
        if epoch[0] is None:
            epoch[0] = read_epoch(epoch_file)
        return None if epoch[0] is None else t_s + offset - epoch[0]

    def stuck(t_s: float) -> dict[str, bool | None]:
        t = t_rel(t_s)
        return {"supply": None, "exhaust": None} if t is None else injector.stuck_valves(t)

    def outgoing(frame: tuple[int, bytes], t_s: float) -> tuple[int, bytes] | None:
        t = t_rel(t_s)
        if t is None:
            return frame
        out = injector.outgoing("actuator", frame[0], frame[1], t)
        return None if out is None else (frame[0], out[1])

    node.stuck_schedule = stuck
    node.outgoing_faults = outgoing


def cmd_shadow(args: argparse.Namespace) -> int:
    from ecu.core import Feedback
    from sim_bus.scenario import load_scenario, scenario_parameters
    from sim_bus.shadow import format_shadow, read_log, shadow, write_shadow_plot

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="%(name)s %(levelname)s: %(message)s")
    theta0 = d0 = None
    feedback = Feedback(args.feedback) if args.feedback else Feedback.OBSERVER
    if args.scenario:  # the ECU of a scenario: its ecu overrides, observer start, feedback
        scenario = load_scenario(args.scenario)
        _, params = scenario_parameters(scenario, args.params)
        if scenario.observer_initial is not None:
            theta0, d0 = scenario.observer_initial.theta, scenario.observer_initial.D
        if not args.feedback:
            feedback = Feedback(scenario.feedback)
        if args.set:  # on top of the scenario's ecu overrides
            overrides = {**dict(flatten_overrides(scenario.ecu)),
                         **dict(parse_override(x) for x in args.set)}
            params = load_parameters(args.params, overrides, override_source="--set")
    else:
        params = _load_params(args)
    messages = read_log(args.log)
    report = shadow(messages, params, theta0, d0, feedback)
    report["log"] = str(args.log)
    print(format_shadow(report))
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=1) + "\n")
        print(f"report: {args.report}")
    if args.plot:
        write_shadow_plot(report, messages, args.plot)
        print(f"plot: {args.plot}")
    pct = report["agreement_pct"]
    if args.min_agreement is not None and (pct is None or pct < args.min_agreement):
        if pct is None:  # nothing to agree on: no gate passed, not even --min-agreement 0
            print("shadow: no recorded ValveCommand followed a replayed ClutchPosition: "
                  "nothing was compared, --min-agreement fails", file=sys.stderr)
        return 1
    return 0


def cmd_campaign(args: argparse.Namespace) -> int:
    from sim_bus.campaign import (
        format_campaign,
        run_campaign,
        verdict,
        write_campaign,
        write_campaign_plot,
    )

    def stop(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt  # SIGTERM (a CI job's timeout) stops it as Ctrl-C does

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        result = run_campaign(args.runs, args.seed, args.spread, args.params, args.calibrated,
                              executor=args.executor, workers=args.workers,
                              scheduler=args.scheduler, dashboard=args.dashboard)
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(format_campaign(result))
    if args.report:
        write_campaign(result, args.report)
        print(f"report: {args.report}")
    if args.plot:
        write_campaign_plot(result, args.plot)
        print(f"plot: {args.plot}")
    if result["interrupted"]:
        return 130
    passed, line = verdict(result, args.max_strict_failed, args.max_relaxed_failed)
    print(line)
    return 0 if passed else 1


def cmd_fuzz(args: argparse.Namespace) -> int:
    from sim_bus.fuzz import fuzz_ecu

    logging.basicConfig(level=logging.CRITICAL)  # the node logs every fault it sees
    params = _load_params(args)
    result = fuzz_ecu(args.frames, args.seed, params, valid_fraction=args.valid_fraction)
    print(result.format())
    return 0 if result.passed else 1


def cmd_hub(args: argparse.Namespace) -> int:
    from sim_bus.hub import run_hub

    logging.basicConfig(level=logging.INFO, format="%(asctime)s hub %(levelname)s %(message)s")
    faults = None
    if args.faults:
        from sim_bus.faults import FaultInjector
        from sim_bus.hub import HubFaults
        from sim_bus.scenario import load_scenario

        if args.faults_epoch_file is None:
            raise ParameterError("--faults", args.faults, "needs --faults-epoch-file")
        from sim_bus.faults import injected_at_the_actuator

        scenario = load_scenario(args.faults)
        message_faults = [f for f in scenario.faults if f.kind != "stall"
                          and not injected_at_the_actuator(load_contract(), f)]
        faults = HubFaults(FaultInjector(message_faults, load_contract(), scenario.duration_s,
                                         scenario.seed), load_contract(), args.faults_epoch_file)
    _enter_realtime(args, "sim_bus.hub")
    return run_hub(args.host, args.port, args.bitrate, args.stats_interval, args.max_clients,
                   faults)


def _add_fault_options(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--faults", metavar="SCENARIO.yaml",
                   help=f"inject this fault scenario's {what} (as make demo does)")
    p.add_argument("--faults-epoch-file", metavar="FILE", help="where the scenario's t = 0 "
                   "(time.time()) appears once every process is up; written by the demo")


def _add_realtime_options(p: argparse.ArgumentParser, priority: int) -> None:
    # its own dest: ``run --realtime`` (play on a bus) is another option of the same parser
    p.add_argument("--no-realtime", dest="rt_scheduling", action="store_false",
                   help="do not ask for SCHED_FIFO / mlockall (default: ask, warn if refused)")
    p.add_argument("--rt-priority", type=int, default=priority,
                   help=f"SCHED_FIFO priority (default {priority}; the ECU takes 50)")
    p.add_argument("--cpu", type=int, help="pin the process to this CPU")


def _enter_realtime(args: argparse.Namespace, logger: str) -> bool:
    """Real-time priority for a bus process, where permitted (a warning where not); True
    when the process runs with SCHED_FIFO."""
    from ecu.realtime import enter_realtime

    if not args.rt_scheduling:
        return False
    warnings = enter_realtime(args.rt_priority, True, args.cpu)
    for warning in warnings:
        logging.getLogger(logger).warning("%s", warning)
    return not any("SCHED_FIFO" in w for w in warnings)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sim_bus", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("busload", help="bus load of the DBC's periodic frames")
    p.add_argument("--bitrate", type=number(int, 0, lo_open=True),
                   help="bit/s (default: the DBC's Baudrate, 500000)")
    p.add_argument("--dbc", help="DBC file (default: the packaged dbc/clutch.dbc)")
    p.set_defaults(func=cmd_busload)

    p = sub.add_parser("openloop", help="run the plant alone with one valve command held")
    p.add_argument("--valve", choices=("supply", "exhaust", "hold"), required=True)
    p.add_argument("--duration", type=number(float, 0.0, lo_open=True), required=True, metavar="S")
    p.add_argument("--from-mm", type=float, default=0.0,
                   help="start at rest, held in static equilibrium at this position")
    p.add_argument("--approach", choices=("rising", "falling", "none"), default="rising",
                   help="how the held position was reached (sets the friction state z = +1 / "
                   "-1 / 0 and the holding pressure); default rising")
    p.add_argument("--noise", action="store_true", help="sensor noise on (off by default)")
    p.add_argument("--seed", type=number(int, 0), default=0)
    p.add_argument("--mark", type=float, action="append", default=[], metavar="MM",
                   help="report when the position first crosses MM (repeatable)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    _add_param_options(p)
    p.set_defaults(func=cmd_openloop)

    p = sub.add_parser("run", help="run a clutch-sequence scenario and judge it")
    p.add_argument("scenario", metavar="SCENARIO", help="a scenario file, or the name of a "
                   "shipped one: fig3-perturbed, area-sequence, faults/stall-ecu, ...")
    p.add_argument("--report", metavar="OUT.json", help="write the JSON report")
    p.add_argument("--plot", metavar="OUT.png", help="write the plot")
    p.add_argument("--log", metavar="OUT.log", help="write every frame of the bus to a log "
                   "(candump -L for .log; .asc, .blf, .csv by extension; python-can's writers)")
    p.add_argument("--seed", type=number(int, 0), help="override the scenario's seed")
    p.add_argument("--params", metavar="FILE", help="parameter file for plant and ECU "
                   "(default: the packaged ecu/data/actuator.yaml)")
    p.add_argument("--realtime", action="store_true", help="play the scenario on a bus, on the "
                   "wall clock, against a running plant and ECU (bus options below)")
    p.add_argument("--wait", type=float, default=15.0, metavar="S",
                   help="real time: wait this long for the plant and the ECU to appear")
    add_bus_arguments(p)
    _add_realtime_options(p, 30)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("shadow", help="replay a bus log into the ECU (transmitting nothing) "
                       "and compare its valve commands with the recorded ones")
    p.add_argument("log", metavar="LOG", help="any log python-can reads (.log candump -L, "
                   ".asc, .blf, .trc, .csv, ...)")
    p.add_argument("--scenario", metavar="FILE", help="give the ECU this scenario's ecu "
                   "overrides, observer start and feedback (as it had when the log was made)")
    _add_param_options(p)
    p.add_argument("--feedback", choices=("observer", "pressure_sensor"))
    p.add_argument("--report", metavar="OUT.json")
    p.add_argument("--plot", metavar="OUT.png")
    p.add_argument("--min-agreement", type=number(float, 0.0, 100.0), metavar="PCT",
                   help="exit 1 when the agreement is below PCT %%")
    p.set_defaults(func=cmd_shadow)

    p = sub.add_parser("plant", help="the plant emulator on a bus, on the wall clock")
    add_bus_arguments(p)
    add_j1939_arguments(p, "actuator")
    _add_param_options(p)
    p.add_argument("--seed", type=number(int, 0), default=0, help="sensor noise seed")
    p.add_argument("--no-noise", dest="noise", action="store_false")
    p.add_argument("--pressure-sensor", action="store_true",
                   help="also send the optional PressureSensor frame")
    p.add_argument("--from-mm", type=float, default=0.0, help="start at rest here")
    p.add_argument("--duration", type=number(float, 0.0, lo_open=True), metavar="S",
                   help="stop after S seconds")
    p.add_argument("--summary-json", metavar="FILE", help="also write the summary as JSON")
    _add_fault_options(p, "faults of its own frames and stuck valves")
    _add_realtime_options(p, 48)
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("campaign", help="random clutch sequences over a fleet of random trucks, "
                       "in virtual time, on local processes or a Dask cluster")
    p.add_argument("--runs", type=number(int, 1), default=40)
    p.add_argument("--seed", type=number(int, 0), default=0, help="the campaign's seed: run i draws from "
                   "numpy SeedSequence(seed, spawn_key=(i,))")
    p.add_argument("--spread", metavar="FILE", help="the fleet the trucks are drawn from "
                   "(YAML; default: the shipped sim_bus/data/fleet.yaml)")
    p.add_argument("--params", metavar="FILE", help="the ECU's nominal parameter file (the "
                   "draws vary it for the plant)")
    p.add_argument("--calibrated", action="store_true", help="give the ECU each drawn truck's "
                   "parameters too (not its effects), for comparison; by default it keeps the "
                   "nominal file")
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local: a process pool; dask: Dask distributed (pip install -e "
                   "'.[cluster]')")
    p.add_argument("--workers", type=number(int, 1), help="processes (local) or LocalCluster workers "
                   "(dask, without --scheduler); default: one per core")
    p.add_argument("--scheduler", metavar="ADDRESS", help="dask: an existing scheduler, e.g. "
                   "tcp://10.0.0.5:8786 (default: a LocalCluster on 127.0.0.1)")
    p.add_argument("--dashboard", action="store_true", help="dask LocalCluster: serve the "
                   "dashboard on 127.0.0.1:8787 (off by default)")
    p.add_argument("--report", metavar="OUT.json")
    p.add_argument("--plot", metavar="OUT.png", help="settle-time histograms against the "
                   "requirement and the failed steps against the drawn parameters")
    p.add_argument("--max-strict-failed", type=number(float, 0.0, 100.0), default=1.0,
                   metavar="PCT", help="exit 1 when more than PCT %% of the strict steps fail "
                   "(default 1)")
    p.add_argument("--max-relaxed-failed", type=number(float, 0.0, 100.0), default=2.0,
                   metavar="PCT", help="exit 1 when more than PCT %% of the relaxed steps fail "
                   "(default 2)")
    p.set_defaults(func=cmd_campaign)

    p = sub.add_parser("fuzz", help="feed the ECU node random and random-valued valid frames; "
                       "report exceptions, unsafe valve openings and memory")
    p.add_argument("--frames", type=number(int, 1), default=100_000)
    p.add_argument("--seed", type=number(int, 0), default=0)
    p.add_argument("--valid-fraction", type=number(float, 0.0, 1.0), default=0.7,
                   help="share of frames that are valid E2E frames with random values")
    _add_param_options(p)
    p.set_defaults(func=cmd_fuzz)

    sub.add_parser("demo", help="hub, plant and ECU as processes, a scenario in real time "
                   "(python -m sim_bus demo --help)", add_help=False)

    p = sub.add_parser("hub", help="serve the software CAN bus (socketcand raw mode) on loopback")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=29536)
    p.add_argument("--bitrate", type=float, help="pace each channel like a CAN bus of this "
                   "bit rate (ID-priority arbitration); default: no pacing")
    p.add_argument("--stats-interval", type=float, default=0.0, metavar="S",
                   help="log per-channel statistics every S seconds")
    p.add_argument("--max-clients", type=int, default=64)
    _add_fault_options(p, "message faults (drop, delay, corrupt, repeat_counter, set, "
                       "freeze, silence) but those the plant injects")
    _add_realtime_options(p, 45)
    p.set_defaults(func=cmd_hub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["demo"]:
        from sim_bus.demo import main as demo_main

        return demo_main(argv[1:])
    args = build_parser().parse_args(argv)
    from sim_bus.plant import PlantDivergedError

    try:
        if getattr(args, "plot", None):
            from sim_bus.report import check_plot_path

            check_plot_path(args.plot)
        return int(args.func(args))
    except PlantDivergedError as exc:  # the run failed, not the input
        print(f"error: the plant emulator diverged: {exc}", file=sys.stderr)
        return 3
    except (ParameterError, ContractError, ValueError, ConnectionError, RuntimeError,
            OSError, ImportError) as exc:  # ImportError: an optional extra (plots) missing
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except can.CanError as exc:
        print(f"error: the bus: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

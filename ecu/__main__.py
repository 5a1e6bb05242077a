"""``python -m ecu``: the clutch ECU service on any python-can bus.

Examples::

    python -m ecu --interface socketcand --channel clutch          # on the project's hub
    python -m ecu --interface socketcan --channel vcan0            # on SocketCAN
    CAN_INTERFACE=socketcan CAN_CHANNEL=can0 python -m ecu         # python-can's own config
    python -m ecu --config /etc/clutch/ecu.yaml                    # options from a file

Options also come from ``--config FILE`` (YAML: ``channel: can0``, ``address: 0x20``, ...)
and ``CLUTCH_ECU_<OPTION>`` variables; the command line wins (``ecu.cliconfig``). Under
systemd (``contrib/clutch-ecu.service``) it speaks sd_notify (``ecu.systemd``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from ecu.buscheck import bitrate_to_set, check_bus, ecu_uses
from ecu.busconfig import (
    add_bus_arguments,
    add_j1939_arguments,
    j1939_config,
    node_filters,
    open_bus,
    resolved_config,
)
from ecu.cliconfig import config_argv, number, option_source
from ecu.contract import ContractError, load_contract
from ecu.core import EcuCore, Feedback, warm_up
from ecu.j1939 import J1939Node
from ecu.listen import ListenOnlyNode
from ecu.node import EcuNode
from ecu.params import ParameterError, ParameterSet, check_sample_period, load_parameters, parse_override
from ecu.realtime import WallClock, enter_realtime, freeze_garbage_collector
from ecu.runner import WallClockRunner
from ecu.systemd import SdNotifier, ServiceHeartbeat, configure_logging

log = logging.getLogger("ecu")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ecu", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="options from a YAML file (keys: the long "
                   "options without dashes); default $CLUTCH_ECU_CONFIG")
    add_bus_arguments(p)
    add_j1939_arguments(p, "ecu")
    g = p.add_argument_group("ECU")
    g.add_argument("--params", metavar="FILE", help="parameter file (default: the packaged "
                   "ecu/data/actuator.yaml)")
    g.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override one parameter, e.g. observer.theta0=[5,9] (repeatable)")
    g.add_argument("--feedback", choices=[f.value for f in Feedback], default="observer",
                   help="feed the controller the observer (default) or a pressure sensor")
    g.add_argument("--duration", type=number(float, 0.0, lo_open=True), metavar="S",
                   help="stop after S seconds")
    g.add_argument("--watchdog-ms", type=float,
                   help="close the valves when no accepted position sample came for this long "
                   "(default: safety.watchdog_s of the parameter file, 3 ms)")
    g.add_argument("--request-timeout-ms", type=float,
                   help="REQUEST_TIMEOUT when no accepted PositionRequest came for this long "
                   "(default: safety.request_timeout_s, 100 ms)")
    g.add_argument("--on-request-timeout", choices=("close", "keep"),
                   help="close the valves and disarm (default), or keep the last target")
    g.add_argument("--summary-json", metavar="FILE", help="also write the summary as JSON")
    g.add_argument("--force", action=argparse.BooleanOptionalAction, default=False,
                   help="start even when the bus check refuses (wrong bit rate, bus down, "
                   "bus load above 80 %%): the problems are logged as warnings")
    g = p.add_argument_group("listen-only (beside a live controller)")
    g.add_argument("--listen-only", action=argparse.BooleanOptionalAction, default=False,
                   help="decide every sample, transmit nothing (no address claim either); "
                   "the would-be frames go to --listen-log, the summary says how often the "
                   "valve commands agreed with the ValveCommand frames on the bus")
    g.add_argument("--listen-log", metavar="FILE", default="ecu-listen.log",
                   help="log of the would-be frames (candump -L; .asc, .blf by extension; "
                   "default ecu-listen.log)")
    g = p.add_argument_group("real time")
    g.add_argument("--no-realtime", dest="realtime", action="store_false",
                   help="do not ask for SCHED_FIFO / mlockall (default: ask, warn if refused)")
    g.add_argument("--rt-priority", type=int, default=50)
    g.add_argument("--cpu", type=int, help="pin the process to this CPU")
    g.add_argument("--spin-us", type=number(float, 0.0, 1000.0), default=0.0,
                   help="spin this long before each deadline instead of sleeping (default 0: "
                   "spinning helps on an idle machine and hurts a loaded one)")
    g.add_argument("--log-level", default="INFO")
    return p


#: The options that set a parameter: (option, its dest, the parameter's key, the factor to
#: the parameter's unit). They are validated as the parameter file's keys are.
PARAMETER_OPTIONS = (("--watchdog-ms", "watchdog_ms", "safety.watchdog_s", 1e-3),
                     ("--request-timeout-ms", "request_timeout_ms", "safety.request_timeout_s", 1e-3),
                     ("--on-request-timeout", "on_request_timeout", "safety.request_timeout_action",
                      None))


def load_with_options(args: argparse.Namespace, argv: Sequence[str] = ()) -> ParameterSet:
    """The parameter file with the ``--set`` overrides, then the options of
    ``PARAMETER_OPTIONS``; a value out of its key's range is an error naming where the option
    came from (``argv``: the command line; else its variable or the config file), and so is
    a sample period that is not the DBC's."""
    overrides = dict(parse_override(s) for s in args.set)
    options: dict[str, tuple[str, object]] = {}
    for option, dest, key, factor in PARAMETER_OPTIONS:
        value = getattr(args, dest)
        if value is not None:
            overrides[key] = value * factor if factor is not None else value
            options[key] = (option, value)
    try:
        params = load_parameters(args.params, overrides, override_source="--set")
        # the nodes tick on the DBC's cycle: refused here, before the bus is opened
        check_sample_period(params, load_contract()["ClutchPosition"].cycle_s,
                            "the DBC's ClutchPosition cycle time",
                            "--set" if "sensor.sample_period_s" in overrides else None)
        return params
    except ParameterError as exc:
        if exc.key in options:
            option, given = options[exc.key]
            # the key's message is in the key's unit (s): say what was given too
            given_as = f" (given: {given} ms)" if isinstance(given, float) else ""
            raise ParameterError(option_source(option[2:], argv), exc.key,
                                 exc.problem + given_as) from None
        raise


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = parser.parse_args(config_argv(parser, argv))
    except ParameterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    configure_logging(args.log_level, "ecu")
    notifier = SdNotifier()
    try:
        params = load_with_options(args, argv)
        contract = load_contract()
        identity = j1939_config(args, contract, "ecu")
        config = resolved_config(args)
        check = check_bus(config.get("interface"), config.get("channel"), args.bitrate,
                          contract, ecu_uses(args.feedback))
        for warning in check.warnings:
            log.warning("bus: %s", warning)
        if check.problems:
            for problem in check.problems:
                if args.force:
                    log.warning("bus (--force): %s", problem)
                else:
                    print(f"error: {problem} (or --force)", file=sys.stderr)
            if not args.force:
                return 2
        if args.summary_json:
            check_writable(args.summary_json, "--summary-json")
    except (ParameterError, ContractError, ConnectionError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # warm up before the bus is open: the JIT-compiled kernels compile or load here, not in
    # the first cycles, and no frames queue unread meanwhile
    warm_up(params, Feedback(args.feedback))
    try:
        bus = open_bus(args, can_filters=node_filters(contract, "ecu", args.listen_only),
                       default_bitrate=bitrate_to_set(config.get("interface"), args.bitrate,
                                                      contract))
    except (ParameterError, ContractError, ConnectionError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # python-can's CanError and friends: name them, no traceback
        print(f"error: cannot open the bus: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    node = EcuNode(EcuCore(params, feedback=Feedback(args.feedback)), contract, params.safety)
    clock = WallClock(args.spin_us * 1e-6)
    network: J1939Node | None = None
    listener: ListenOnlyNode | None = None
    if args.listen_only:
        listener = ListenOnlyNode(node, contract, args.listen_log,
                                  time_offset_s=time.time() - clock.now())
        runner = WallClockRunner(bus, listener, clock)
    else:
        network = J1939Node(node, contract, identity)
        runner = WallClockRunner(bus, network, clock)
    if args.realtime:
        warnings = enter_realtime(args.rt_priority, True, args.cpu)
        for w in warnings:
            log.warning("%s", w)
        runner.realtime = not any("SCHED_FIFO" in w for w in warnings)
    freeze_garbage_collector()
    heartbeat = ServiceHeartbeat(
        notifier, clock.now,
        # READY once the claim stands, or finally failed (the service is up, in its last
        # state: answering a request for claims with Cannot Claim, STATUS saying why)
        ready=lambda: network is None or network.status().state in ("claimed", "lost"),
        status=lambda: service_status(node, network),
        counts=lambda: (runner.ticks, runner.missed_deadlines), period_s=node.period_s)
    runner.after_tick = heartbeat

    def stop(signum: int, _frame: object) -> None:
        runner.stop_requested = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    log.info("ECU running on %s%s (disarmed until a PositionRequest Enable 0 -> 1)",
             bus.channel_info, ", listen-only: transmitting nothing" if listener else "")
    try:
        summary = runner.run(args.duration)
    finally:
        heartbeat.stopping()
        notifier.close()
        bus.shutdown()
    role = (listener.summary().format() if listener is not None
            else network.status().format() if network is not None else "")
    print(f"ECU summary: {node.counters.format()}; faults now: {node.describe_faults()}\n"
          f"  {role}\n{summary.format_timing()}", flush=True)
    if args.summary_json:
        doc: dict[str, object] = {"runner": summary.as_dict(), "node": node.counters.as_dict()}
        if network is not None:
            doc["j1939"] = {**dataclasses.asdict(network.status()), **network.counts()}
        if listener is not None:
            doc["listen"] = listener.summary().as_dict()
        try:
            Path(args.summary_json).write_text(json.dumps(doc, indent=2) + "\n")
        except OSError as exc:  # checked at start; the folder may have gone since
            print(f"error: --summary-json: cannot write {args.summary_json}: {exc}",
                  file=sys.stderr)
            return 1
    if summary.bus_error:
        print(f"error: the bus failed: {summary.bus_error}", file=sys.stderr)
        return 1
    return 0


def check_writable(path: str, option: str) -> None:
    """A file the run will write at its end: its folder must exist and be writable now,
    not after the run (an error then is an exit 1, which systemd restarts)."""
    folder = Path(path).resolve().parent
    if not folder.is_dir():
        raise ParameterError(option, path, f"the folder {folder} does not exist")
    if Path(path).is_dir():
        raise ParameterError(option, path, "is a folder, not a file")
    if not os.access(folder, os.W_OK):
        raise ParameterError(option, path, f"the folder {folder} is not writable")


def service_status(node: EcuNode, network: J1939Node | None) -> str:
    """STATUS= for systemd: mode, faults, address."""
    address = "listen-only" if network is None else network.status().format()
    return f"mode {node.mode().name}, faults {node.describe_faults()}; {address}"


if __name__ == "__main__":
    sys.exit(main())

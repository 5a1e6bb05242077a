"""Opening a python-can bus the way python-can users expect, for every service of the project.

Options given on the command line win; whatever is not given comes from python-can's own
configuration: the ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG``
environment variables, then ``~/can.conf`` / ``~/.canrc`` (``--context`` picks a section).
So ``socketcand`` on the project's hub, ``socketcan`` on ``vcan0`` or a truck's ``can0``, or
any vendor interface work unchanged. For ``socketcand`` the project's defaults are filled
in (host 127.0.0.1, port 29536, ``tcp_tune``), and the port is waited for, because the
stock client otherwise busy-retries for 10 s with a warning per try.
"""

from __future__ import annotations

import argparse
import errno
import logging
import socket
import time
from typing import Any

import can

from ecu.cliconfig import number
from ecu.contract import BusContract
from ecu.j1939 import NAME_LAYOUT, J1939Config, J1939Name, default_config
from ecu.params import ParameterError, yaml_load

HUB_HOST = "127.0.0.1"
HUB_PORT = 29536


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("CAN bus (python-can configuration)")
    g.add_argument("--interface", "-i", help="python-can interface: socketcand (the hub), "
                   "socketcan (vcan0, can0), virtual, pcan, kvaser, ... "
                   "(default: CAN_INTERFACE or ~/.canrc)")
    g.add_argument("--channel", "-c", help="channel: the hub's channel name, vcan0, can0, ... "
                   "(default: CAN_CHANNEL or ~/.canrc)")
    g.add_argument("--bitrate", "-b", type=number(int, 0, lo_open=True),
                   help="bit rate, where the interface sets it")
    g.add_argument("--bus-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="extra argument to can.Bus (repeatable), e.g. host=127.0.0.1, port=29536")
    g.add_argument("--context", help="section of ~/.canrc to read")
    g.add_argument("--connect-timeout", type=number(float, 0.0), default=10.0, metavar="S",
                   help="wait this long for a socketcand server to accept (default 10 s)")


def add_j1939_arguments(parser: argparse.ArgumentParser, role: str) -> None:
    """The node's J1939 identity: address and NAME fields (defaults: the DBC's address and
    ``ecu.j1939.DEFAULT_NAMES``)."""
    g = parser.add_argument_group("J1939 address and NAME (J1939-81)")
    g.add_argument("--address", type=lambda v: int(v, 0), metavar="SA",
                   help="preferred source address, e.g. 0x20 (default: the DBC's "
                   "NmStationAddress of the node)")
    for name, _, bits in NAME_LAYOUT:
        if name == "arbitrary_address_capable":
            continue
        g.add_argument(f"--name-{name.replace('_', '-')}", dest=f"name_{name}",
                       type=lambda v: int(v, 0), metavar="N",
                       help=f"NAME field {name} ({bits} bits)")
    g.add_argument("--arbitrary-address", action=argparse.BooleanOptionalAction, default=None,
                   help="arbitrary-address capable: on losing the address, claim the next "
                   "free one of --address-range (default: not capable, Cannot Claim)")
    g.add_argument("--address-range", metavar="LO-HI", default=None,
                   help="addresses an arbitrary-address-capable node may take (default 128-247)")


def j1939_config(args: argparse.Namespace, contract: BusContract, role: str) -> J1939Config:
    """The J1939 identity from the options; ParameterError naming the option when invalid."""
    base = default_config(contract, role)
    fields = {name: getattr(base.name, name) for name, _, _ in NAME_LAYOUT}
    for name in fields:
        value = getattr(args, f"name_{name}", None)
        if value is not None:
            fields[name] = value
    if getattr(args, "arbitrary_address", None):
        fields["arbitrary_address_capable"] = True
    address = base.preferred_address if args.address is None else args.address
    address_range = base.address_range
    if getattr(args, "address_range", None):
        lo, sep, hi = str(args.address_range).partition("-")
        try:
            address_range = (int(lo, 0), int(hi, 0))
        except ValueError:
            raise ParameterError("--address-range", args.address_range,
                                 "must look like LO-HI, e.g. 128-247") from None
        if not sep:
            raise ParameterError("--address-range", args.address_range, "must look like LO-HI")
    try:
        return J1939Config(J1939Name(**fields), address, address_range)  # type: ignore[arg-type]
    except ValueError as exc:
        raise ValueError(f"J1939 options: {exc}") from None


def bus_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    for key in ("interface", "channel", "bitrate", "context"):
        value = getattr(args, key, None)
        if value is not None:
            kwargs[key] = value
    for item in args.bus_arg:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ParameterError("--bus-arg", item, "must look like key=value")
        kwargs[key.strip()] = yaml_load(raw)
    return kwargs


def free_port(host: str = HUB_HOST) -> int:
    """A TCP port on ``host`` that nothing listens on now (for a hub of one's own)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_for_port(host: str, port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError as exc:
            if time.monotonic() > deadline:
                raise ConnectionError(
                    f"no socketcand server at {host}:{port} after {timeout_s} s ({exc})") from exc
            time.sleep(0.05)


def resolved_config(args: argparse.Namespace) -> dict[str, Any]:
    """The bus configuration python-can will use: the options, then its environment
    variables and config files."""
    kwargs = bus_kwargs(args)
    return dict(can.util.load_config(config=dict(kwargs), context=kwargs.get("context")))


#: The frames each role reads (``can_filters``): the rest never reaches Python.
#: by PDU format (any priority, destination, source): what the J1939 layer handles itself.
#: TP.CM carries the CTS and End of Message Acknowledgment of a node's own RTS/CTS session
#: (a DM1 of 2+ DTCs to a requester) and another node's RTS, which the layer refuses
#: (Abort, reason 2); without it a session could never complete nor an RTS be refused
J1939_NM_FILTERS = ({"can_id": 0xEA << 16, "can_mask": 0xFF << 16, "extended": True},   # Request
                    {"can_id": 0xEE << 16, "can_mask": 0xFF << 16, "extended": True},   # Claims
                    {"can_id": 0xEC << 16, "can_mask": 0xFF << 16, "extended": True})   # TP.CM


def node_filters(contract: BusContract, role: str, listen_only: bool = False
                 ) -> list[dict[str, Any]]:
    """python-can ``can_filters`` of a role: the ECU's inputs by PGN and source address (any
    priority), the actuator's ValveCommand by PGN from any source, J1939 Request, Address
    Claimed and TP.CM for both; a listen-only ECU also reads the bus's ValveCommand."""
    def exact(name: str) -> dict[str, Any]:
        return {"can_id": contract[name].frame_id & 0x03FFFFFF, "can_mask": 0x03FFFFFF,
                "extended": True}

    def by_pgn(name: str) -> dict[str, Any]:
        return {"can_id": contract[name].frame_id & 0x03FFFF00, "can_mask": 0x03FFFF00,
                "extended": True}

    if role == "ecu":
        filters = [exact("ClutchPosition"), exact("PositionRequest"), exact("PressureSensor")]
        if listen_only:
            filters.append(by_pgn("ValveCommand"))
    elif role == "actuator":
        filters = [by_pgn("ValveCommand")]
    else:
        raise ValueError(f"no filters for role {role!r}")
    return [*filters, *J1939_NM_FILTERS]


def open_bus(args: argparse.Namespace, receive_own_messages: bool = False,
             can_filters: list[dict[str, Any]] | None = None,
             default_bitrate: int | None = None) -> can.BusABC:
    """can.Bus from the command line and python-can's configuration (see the module doc).

    ``can_filters``: passed to python-can (kernel filters on SocketCAN, in python-can
    elsewhere). ``default_bitrate``: set where the interface takes one and none was given.
    """
    kwargs = bus_kwargs(args)
    config = can.util.load_config(config=dict(kwargs), context=kwargs.get("context"))
    if can_filters is not None:
        kwargs["can_filters"] = can_filters
    if default_bitrate is not None and "bitrate" not in kwargs and not config.get("bitrate"):
        kwargs["bitrate"] = default_bitrate
    if config.get("interface") == "socketcand":
        kwargs.setdefault("tcp_tune", True)
        kwargs.setdefault("channel", config.get("channel") or "can0")
    if receive_own_messages:
        kwargs["receive_own_messages"] = True
    return can_bus(kwargs, args.connect_timeout)


def can_bus(kwargs: dict[str, Any], connect_timeout_s: float) -> can.BusABC:
    """``can.Bus(**kwargs)``: a hub (socketcand) is waited for up to ``connect_timeout_s``
    first, at the host and port python-can resolves (its environment and config files; the
    hub's defaults); an OSError of the operating system becomes a ConnectionError that
    names the interface and channel and says what is missing and how to get it."""
    config = can.util.load_config(config=dict(kwargs), context=kwargs.get("context"))
    interface, channel = config.get("interface"), config.get("channel")
    if interface == "socketcand":
        logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
        kwargs = {**kwargs, "host": kwargs.get("host", config.get("host", HUB_HOST)),
                  "port": int(kwargs.get("port", config.get("port", HUB_PORT)))}
        wait_for_port(kwargs["host"], kwargs["port"], connect_timeout_s)
    try:
        return can.Bus(**kwargs)
    except OSError as exc:
        if interface == "socketcan" and exc.errno == errno.EAFNOSUPPORT:
            why = (f"this kernel has no SocketCAN (AF_CAN: {exc.strerror}): load it (sudo "
                   f"modprobe can_raw vcan), or use the hub instead: python -m sim_bus hub, "
                   f"then -i socketcand -c clutch")
        elif interface == "socketcan" and exc.errno == errno.ENODEV:
            why = (f"no network interface {channel} ({exc.strerror}): give the CAN channel with "
                   f"-c, or create a virtual one: sudo ip link add dev {channel} type vcan; "
                   f"sudo ip link set {channel} up")
        else:
            why = f"{type(exc).__name__}: {exc}"
        raise ConnectionError(f"cannot open {interface} channel {channel}: {why}") from exc

"""Checks of the bus a node was handed, before it transmits anything.

* **SocketCAN**: the interface's real state and bit rate are read from the kernel
  (``ip -details -json link show CHANNEL``: ``flags`` holds "UP" when it is up,
  ``linkinfo.info_kind`` is "can" or "vcan", ``linkinfo.info_data.state`` the controller
  state, ``linkinfo.info_data.bittiming.bitrate`` the bit rate). Refused: not a CAN
  interface, down, BUS-OFF / STOPPED, or a bit rate other than the DBC's ``Baudrate``; a
  vcan has no bit rate (the DBC's is assumed); ERROR-PASSIVE is a warning.
* **Load**: the contract's periodic frames (production, plus the optional ones the node
  uses) at that bit rate, worst-case bit stuffing, must stay at or below ``max_load``
  (80 %): at 250 kbit/s (a J1939-11 backbone) the 1 ms loop needs 106 %.
* Where python-can sets the bit rate itself (vendor interfaces: pcan, kvaser, vector, ...)
  the DBC's is passed unless ``--bitrate`` says otherwise (``bitrate_to_set``).

Every refusal is one line that says what is wrong and how to fix it; ``--force`` starts
anyway (with the problems logged as warnings).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from ecu.contract import BusContract

MAX_LOAD = 0.80
#: python-can interfaces whose bit rate is the kernel's or nobody's: never passed.
NO_BITRATE_INTERFACES = frozenset({"socketcan", "socketcand", "virtual"})


@dataclass(frozen=True)
class LinkInfo:
    """What the kernel says of a network interface."""

    name: str
    kind: str | None        # "can", "vcan", None (not a CAN interface)
    up: bool
    state: str | None       # ERROR-ACTIVE, ERROR-WARNING, ERROR-PASSIVE, BUS-OFF, STOPPED
    bitrate: int | None


def parse_ip_link(text: str, channel: str) -> LinkInfo:
    """``ip -details -json link show CHANNEL`` output -> LinkInfo (ValueError if unreadable)."""
    try:
        entries = json.loads(text)
        entry = entries[0]
    except (json.JSONDecodeError, IndexError, TypeError, KeyError) as exc:
        raise ValueError(f"cannot read `ip -details -json link show {channel}`: {exc}") from exc
    info = entry.get("linkinfo") or {}
    data = info.get("info_data") or {}
    bitrate = (data.get("bittiming") or {}).get("bitrate")
    return LinkInfo(name=str(entry.get("ifname", channel)), kind=info.get("info_kind"),
                    up="UP" in (entry.get("flags") or []), state=data.get("state"),
                    bitrate=int(bitrate) if bitrate else None)


def read_link(channel: str, run: Callable[..., subprocess.CompletedProcess[str]] = subprocess.run
              ) -> LinkInfo | str:
    """The kernel's view of ``channel``, or why it cannot be had (a one-line reason)."""
    if shutil.which("ip") is None and run is subprocess.run:
        return "the `ip` command (iproute2) is not installed"
    try:
        out = run(["ip", "-details", "-json", "link", "show", channel], capture_output=True,
                  text=True, timeout=5)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"`ip link show {channel}` failed: {exc}"
    if out.returncode != 0:
        return (out.stderr.strip().splitlines() or [f"ip exited with {out.returncode}"])[0]
    try:
        return parse_ip_link(out.stdout, channel)
    except ValueError as exc:
        return str(exc)


def ecu_uses(feedback: str) -> set[str]:
    """The uses of the periodic frames an ECU of this feedback puts on the bus with the
    others: production, and the optional PressureSensor with the pressure-sensor variant."""
    return {"production"} | ({"optional"} if feedback == "pressure_sensor" else set())


def bus_load(contract: BusContract, bitrate: float, uses: Iterable[str]) -> float:
    return sum(r.load for r in contract.bus_load(bitrate, uses))


@dataclass(frozen=True)
class BusCheck:
    problems: list[str]   # each refuses the start (unless --force)
    warnings: list[str]
    bitrate: float        # the bit rate the load was judged at
    load: float


def check_socketcan(link: LinkInfo, contract: BusContract) -> tuple[list[str], list[str]]:
    """Problems and warnings of a SocketCAN interface against the contract."""
    ch, want = link.name, contract.default_bitrate
    problems: list[str] = []
    warnings: list[str] = []
    setup = (f"sudo ip link set {ch} down; sudo ip link set {ch} type can bitrate {want} "
             f"restart-ms 100; sudo ip link set {ch} up")
    if link.kind not in ("can", "vcan"):
        problems.append(f"{ch} is not a CAN interface (kind {link.kind or 'none'}): give the "
                        f"CAN channel with -c, e.g. can0 or vcan0")
        return problems, warnings
    if not link.up:
        fix = f"sudo ip link set {ch} up" if link.kind == "vcan" else setup
        problems.append(f"{ch} is down: {fix}")
    if link.kind == "can":
        if link.bitrate is not None and link.bitrate != want:
            problems.append(f"{ch} runs at {link.bitrate} bit/s, the DBC's Baudrate is {want}: "
                            f"{setup}")
        if link.state in ("BUS-OFF", "STOPPED"):
            problems.append(f"{ch} is {link.state}: check wiring and termination (120 ohm at "
                            f"each end), then {setup}")
        elif link.state in ("ERROR-PASSIVE", "ERROR-WARNING"):
            warnings.append(f"{ch} is {link.state}: frames are being lost or not acknowledged "
                            f"(wiring, termination, a node at another bit rate)")
    return problems, warnings


def check_bus(interface: str | None, channel: str | None, bitrate_arg: int | None,
              contract: BusContract, uses: Iterable[str],
              link_reader: Callable[[str], LinkInfo | str] = read_link,
              max_load: float = MAX_LOAD) -> BusCheck:
    """Everything checked before the bus is opened (see the module doc)."""
    problems: list[str] = []
    warnings: list[str] = []
    bitrate = float(bitrate_arg or contract.default_bitrate)
    if interface == "socketcan" and channel:
        link = link_reader(channel)
        if isinstance(link, str):
            warnings.append(f"cannot check {channel}: {link}")
        else:
            p, w = check_socketcan(link, contract)
            problems += p
            warnings += w
            if link.bitrate:
                bitrate = float(link.bitrate)
            if bitrate_arg and link.bitrate and bitrate_arg != link.bitrate:
                warnings.append(f"--bitrate {bitrate_arg} does nothing on SocketCAN: the "
                                f"kernel sets {channel}'s bit rate ({link.bitrate})")
    load = bus_load(contract, bitrate, uses)
    if load > max_load:
        problems.append(f"the contract needs {100 * load:.1f} % of a {bitrate:.0f} bit/s bus "
                        f"(limit {100 * max_load:.0f} %): run the actuator loop on a private "
                        f"CAN at {contract.default_bitrate} bit/s (README: On a truck)")
    return BusCheck(problems, warnings, bitrate, load)


def bitrate_to_set(interface: str | None, bitrate_arg: int | None,
                   contract: BusContract) -> int | None:
    """The bit rate to hand python-can: --bitrate, else the DBC's where the interface sets
    it, else None."""
    if bitrate_arg is not None:
        return bitrate_arg
    if interface is None or interface in NO_BITRATE_INTERFACES:
        return None
    return contract.default_bitrate

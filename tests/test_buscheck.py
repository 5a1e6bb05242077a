"""The bus check at start-up, and the CAN filters each role hands python-can."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest

from ecu.buscheck import LinkInfo, bitrate_to_set, check_bus, parse_ip_link
from ecu.busconfig import node_filters
from ecu.contract import load_contract
from ecu.j1939 import make_frame_id


def ip_json(kind: str | None, up: bool = True, state: str | None = "ERROR-ACTIVE",
            bitrate: int | None = 500000) -> str:
    """What ``ip -details -json link show`` prints (the fields read, in iproute2's layout)."""
    entry: dict[str, object] = {"ifindex": 5, "ifname": "can0",
                                "flags": ["NOARP", "UP", "LOWER_UP"] if up else ["NOARP"],
                                "operstate": "UP" if up else "DOWN"}
    if kind is not None:
        data: dict[str, object] = {}
        if state:
            data["state"] = state
        if bitrate:
            data["bittiming"] = {"bitrate": bitrate, "sample_point": "0.875", "tq": 125}
        entry["linkinfo"] = {"info_kind": kind, "info_data": data}
    return json.dumps([entry])


def check(link: LinkInfo | str, bitrate_arg: int | None = None) -> list[str]:
    return check_bus("socketcan", "can0", bitrate_arg, load_contract(), {"production"},
                     link_reader=lambda _: link).problems


def test_a_healthy_can0_at_the_dbc_bitrate_passes() -> None:
    link = parse_ip_link(ip_json("can"), "can0")
    assert link == LinkInfo("can0", "can", True, "ERROR-ACTIVE", 500000)
    result = check_bus("socketcan", "can0", None, load_contract(), {"production"},
                       link_reader=lambda _: link)
    assert result.problems == [] and result.warnings == []
    assert result.load == pytest.approx(0.528, abs=0.001)


@pytest.mark.parametrize(("text", "expected"), [
    (ip_json("can", bitrate=250000), "can0 runs at 250000 bit/s, the DBC's Baudrate is 500000"),
    (ip_json("can", up=False, state="STOPPED"), "can0 is down"),
    (ip_json("can", state="BUS-OFF"), "can0 is BUS-OFF"),
    (ip_json(None), "can0 is not a CAN interface"),
])
def test_a_wrong_bus_is_refused_with_the_fix(text: str, expected: str) -> None:
    problems = check(parse_ip_link(text, "can0"))
    assert any(expected in p for p in problems), problems
    if "250000" in expected:  # the fix names the command; and the load there is too high
        assert any("type can bitrate 500000" in p for p in problems)
        assert any("105.7 % of a 250000 bit/s bus" in p for p in problems)


def test_vcan_has_no_bitrate_and_is_judged_at_the_dbcs() -> None:
    link = parse_ip_link(ip_json("vcan", state=None, bitrate=None), "vcan0")
    assert check(link) == []
    assert check(LinkInfo("vcan0", "vcan", False, None, None)) == [
        "vcan0 is down: sudo ip link set vcan0 up"]


def test_error_passive_warns_and_an_unreadable_link_is_only_a_warning() -> None:
    r = check_bus("socketcan", "can0", None, load_contract(), {"production"},
                  link_reader=lambda _: parse_ip_link(ip_json("can", state="ERROR-PASSIVE"), "c"))
    assert r.problems == [] and "ERROR-PASSIVE" in r.warnings[0]
    r = check_bus("socketcan", "can0", None, load_contract(), {"production"},
                  link_reader=lambda _: "Device \"can0\" does not exist.")
    assert r.problems == [] and "does not exist" in r.warnings[0]


def test_the_load_limit_applies_on_any_interface_and_the_dbc_bitrate_is_set_where_it_can_be() -> None:
    contract = load_contract()
    assert check_bus("pcan", "PCAN_USBBUS1", 250000, contract, {"production"}).problems
    assert not check_bus("pcan", "PCAN_USBBUS1", 500000, contract, {"production"}).problems
    assert bitrate_to_set("pcan", None, contract) == 500000
    assert bitrate_to_set("kvaser", 250000, contract) == 250000
    assert bitrate_to_set("socketcan", None, contract) is None
    assert bitrate_to_set("socketcand", None, contract) is None


def test_cli_refuses_a_bad_bus_in_one_line_and_force_starts_anyway() -> None:
    out = subprocess.run([sys.executable, "-m", "ecu", "-i", "virtual", "-c", "bc", "-b", "250000",
                          "--duration", "0.2", "--no-realtime"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: the contract needs 105.7 %")
    assert "--force" in lines[0]
    forced = subprocess.run([sys.executable, "-m", "ecu", "-i", "virtual", "-c", "bc", "-b",
                             "250000", "--duration", "0.2", "--no-realtime", "--force"],
                            capture_output=True, text=True, timeout=60)
    assert forced.returncode == 0, forced.stderr[-2000:]
    assert "bus (--force): the contract needs" in forced.stderr


def frames_through(filters: list[dict[str, object]], frame_ids: list[int]) -> list[int]:
    """The identifiers of ``frame_ids`` that python-can lets through ``filters``."""
    tx = can.Bus(interface="virtual", channel="filters")
    rx = can.Bus(interface="virtual", channel="filters", can_filters=filters)
    try:
        for frame_id in frame_ids:
            tx.send(can.Message(arbitration_id=frame_id, is_extended_id=True, data=b"\x00"))
        got = []
        while (m := rx.recv(timeout=0.05)) is not None:
            got.append(m.arbitration_id)
        return got
    finally:
        tx.shutdown()
        rx.shutdown()


def test_each_role_reads_only_its_frames() -> None:
    c = load_contract()
    ids = {name: c[name].frame_id for name in c.codecs}
    position_prio6 = (ids["ClutchPosition"] & 0x03FFFFFF) | (6 << 26)
    valve_from_0x81 = (ids["ValveCommand"] & ~0xFF) | 0x81
    request_to_ecu = make_frame_id(6, 0xEA00, 0xF9, 0x20)
    claim_of_other = make_frame_id(6, 0xEE00, 0x42)
    # a requester's CTS to the ECU's RTS of a long DM1, and another node's RTS to it (the
    # layer answers both: packets, or an Abort): the filters once dropped every TP.CM
    cts_to_ecu = make_frame_id(7, 0xEC00, 0xF9, 0x20)
    tp_data_to_ecu = make_frame_id(7, 0xEB00, 0xF9, 0x20)  # never read: RTS are refused
    position_from_other = (ids["ClutchPosition"] & ~0xFF) | 0x42
    candidates = [ids["ClutchPosition"], position_prio6, ids["PositionRequest"],
                  ids["PressureSensor"], ids["ValveCommand"], valve_from_0x81, ids["PlantTruth"],
                  ids["ObserverEstimates"], ids["ClutchECUStatus"], request_to_ecu,
                  claim_of_other, cts_to_ecu, tp_data_to_ecu, position_from_other, 0x18FEF100]
    ecu = frames_through(node_filters(c, "ecu"), candidates)
    assert ecu == [ids["ClutchPosition"], position_prio6, ids["PositionRequest"],
                   ids["PressureSensor"], request_to_ecu, claim_of_other, cts_to_ecu]
    listen = frames_through(node_filters(c, "ecu", listen_only=True), candidates)
    assert set(listen) - set(ecu) == {ids["ValveCommand"], valve_from_0x81}
    actuator = frames_through(node_filters(c, "actuator"), candidates)
    assert actuator == [ids["ValveCommand"], valve_from_0x81, request_to_ecu, claim_of_other,
                        cts_to_ecu]

"""DM1 (J1939-73 active DTCs) from the ECU: a DTC per fault flag, lamps, occurrence counts,
the 1 s cycle and the at-once update, BAM for two faults, read back with stock cantools."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import cantools
import pytest

from dbc import DBC_PATH
from ecu.contract import load_contract
from ecu.diagnostics import DTC_OF_FAULT, ActiveDtc, Dm1, Dm1Reporter, decode_dm1
from ecu.j1939 import PGN_DM1, BamReassembler, pgn_of
from ecu.safety import Fault, parse_fault
from sim_bus.cosim import SimResult, run_cosimulation
from sim_bus.scenario import FaultSpec, load_scenario, scenario_parameters

ROOT = Path(__file__).resolve().parent.parent
DB = cantools.database.load_file(str(DBC_PATH))
FAULT_SCENARIOS = sorted((ROOT / "scenarios" / "faults").glob("*.yaml"))


def stock_dtcs(payload: bytes) -> list[tuple[int, int, int]]:
    """(SPN, FMI, OC) of every DTC of a DM1 payload, decoded with cantools alone: DTC k sits
    at bytes 2 + 4k with the layout of DTC1."""
    out = []
    for k in range(2, len(payload) - 3, 4):
        v = DB.decode_message("DM1", payload[:2] + payload[k:k + 4] + b"\xff\xff")
        spn = v["DTC1_SPN_Low"] + (v["DTC1_SPN_High"] << 16)
        if spn or v["DTC1_FMI"]:
            out.append((spn, v["DTC1_FMI"], v["DTC1_OccurrenceCount"]))
    return out


def dm1s(result: SimResult) -> list[tuple[float, bytes]]:
    """Every DM1 the ECU put on the bus (single frames and reassembled BAMs), with the time
    its last frame left the wire."""
    rx = BamReassembler(load_contract())
    out = []
    for t, sender, frame_id, data in result.frames:
        if sender != "ecu":
            continue
        if pgn_of(frame_id) == PGN_DM1:
            out.append((t, data))
        elif (whole := rx.on_frame(frame_id, data, t)) is not None and whole[0] == PGN_DM1:
            out.append((t, whole[2]))
    return out


def simulate(path: Path, duration_s: float | None = None,
             faults: tuple[FaultSpec, ...] | None = None) -> SimResult:
    s = load_scenario(path)
    if duration_s is not None:
        s = replace(s, duration_s=duration_s)
    if faults is not None:
        s = replace(s, faults=faults)
    plant, ecu = scenario_parameters(s)
    return run_cosimulation(s, plant, ecu, record_frames=True)


@pytest.mark.parametrize("fault", list(DTC_OF_FAULT), ids=lambda f: f.name)
def test_each_fault_flag_is_one_dtc_that_stock_cantools_decodes(fault: Fault) -> None:
    reporter = Dm1Reporter(load_contract())
    reporter.observe(0.0, int(fault), latched=0)
    payload = reporter.payload()
    assert len(payload) == 8
    dtc = DTC_OF_FAULT[fault]
    assert stock_dtcs(payload) == [(dtc.spn, dtc.fmi, 1)]
    lamps = DB.decode_message("DM1", payload)
    assert lamps["AmberWarningLampStatus"] == 1 and lamps["RedStopLampStatus"] == 0
    assert lamps["MalfunctionIndicatorLampStatus"] == 0 and lamps["DTC1_SPNConversionMethod"] == 0
    assert 520192 <= dtc.spn <= 524287  # J1939's proprietary SPN range


def test_the_fmis_say_what_j1939_73_says_for_each_kind_of_fault() -> None:
    fmi = {f: d.fmi for f, d in DTC_OF_FAULT.items()}
    assert fmi[Fault.POSITION_TIMEOUT] == fmi[Fault.REQUEST_TIMEOUT] == 9   # update rate
    assert fmi[Fault.POSITION_E2E] == fmi[Fault.REQUEST_E2E] == 19          # network data
    assert fmi[Fault.IMPLAUSIBLE_POSITION] == 2
    assert fmi[Fault.NOT_FOLLOWING] == 7
    assert fmi[Fault.ESTIMATE_DIVERGED] == 31
    assert len(set(DTC_OF_FAULT.values())) == len(DTC_OF_FAULT)  # one DTC per flag
    assert Fault.ADDRESS_LOST not in DTC_OF_FAULT  # a node without an address sends no DM1


def test_a_latched_fault_lights_the_red_stop_lamp_and_no_fault_sends_the_empty_dtc() -> None:
    reporter = Dm1Reporter(load_contract())
    reporter.observe(0.0, int(Fault.NOT_FOLLOWING), latched=int(Fault.NOT_FOLLOWING))
    assert DB.decode_message("DM1", reporter.payload())["RedStopLampStatus"] == 1
    empty = Dm1Reporter(load_contract())
    empty.observe(0.0, 0, 0)
    payload = empty.payload()
    assert payload == bytes([0x00, 0xFF, 0, 0, 0, 0, 0xFF, 0xFF])
    assert stock_dtcs(payload) == []
    assert decode_dm1(load_contract()["DM1"], payload) == Dm1(0, 0, 0, 0, ())


def test_a_one_frame_fault_stays_active_for_a_second_and_counts_each_occurrence() -> None:
    r = Dm1Reporter(load_contract())
    flag = int(Fault.POSITION_E2E)
    r.observe(0.0, flag, 0)
    for t in (0.001, 0.5, 0.999):
        r.observe(t, 0, 0)
        assert r.active, t
    r.observe(1.0, 0, 0)
    assert not r.active
    r.observe(1.5, flag, 0)
    assert r.occurrences[DTC_OF_FAULT[Fault.POSITION_E2E]] == 2


@pytest.mark.parametrize("path", [p for p in FAULT_SCENARIOS if "fault:" in p.read_text()],
                         ids=lambda p: p.stem)
def test_a_fault_scenario_puts_the_dtc_of_each_expected_fault_into_a_dm1(path: Path) -> None:
    scenario = load_scenario(path)
    result = simulate(path)
    seen = dm1s(result)
    assert seen, "no DM1 at all"
    for e in scenario.expect:
        if e.fault is None:
            continue
        dtc = DTC_OF_FAULT[parse_fault(e.fault)]
        lo, hi = e.window
        # at once when the set changes; a DM1 of two or more DTCs takes its BAM's packets
        carrying = [t for t, payload in seen if lo <= t <= hi + 0.2
                    and (dtc.spn, dtc.fmi) in [(s, f) for s, f, _ in stock_dtcs(payload)]]
        assert carrying, f"{e.fault}: no DM1 with SPN {dtc.spn} FMI {dtc.fmi} in [{lo}, {hi + 0.2}]"


def test_two_faults_at_once_go_out_as_a_bam_that_a_client_reassembles() -> None:
    # stuck supply: NOT_FOLLOWING (latched: red lamp) while the request E2E errors go on
    faults = (FaultSpec(t_s=0.3, kind="stuck_valve", duration_s=0.3, valve="supply", state="open"),
              FaultSpec(t_s=0.3, kind="corrupt", duration_s=0.05, message="PositionRequest"))
    result = simulate(ROOT / "scenarios" / "faults" / "stuck-supply.yaml", faults=faults)
    frames = [(t, i, d) for t, s, i, d in result.frames if s == "ecu"]
    bams = [(t, DB.decode_message(i, d)) for t, i, d in frames if pgn_of(i) == 0xEC00]
    assert bams and all(b["ControlByte"] == 32 and b["PGNOfPacketedMessage"] == PGN_DM1
                        for _, b in bams)
    multi = [(t, p) for t, p in dm1s(result) if len(p) > 8]
    assert multi
    _, payload = multi[0]
    dtcs = {(s, f) for s, f, _ in stock_dtcs(payload)}
    assert {(d.spn, d.fmi) for d in (DTC_OF_FAULT[Fault.NOT_FOLLOWING],
                                     DTC_OF_FAULT[Fault.REQUEST_E2E])} <= dtcs
    assert len(payload) == 2 + 4 * len(dtcs)
    assert DB.decode_message("DM1", payload, allow_truncated=False)["RedStopLampStatus"] == 1


def test_the_first_dm1_goes_out_once_the_address_claim_stands() -> None:
    """At t = 0 the claim is still pending and the J1939 layer sends nothing: the first DM1
    waits for the claim (it was built then, swallowed, counted as sent and the next one
    not due for a second), then one a second."""
    result = simulate(ROOT / "scenarios" / "fig3-nominal.yaml")
    seen = dm1s(result)
    assert seen and seen[0][0] < 0.01, seen[:2]
    assert [round(t) for t, _ in seen[1:]] == [1]
    assert result.ecu_node.counters.dm1_sent == len(seen)


def test_dm1_every_second_and_empty_again_a_second_after_a_fault_has_gone() -> None:
    result = simulate(ROOT / "scenarios" / "faults" / "drop-position.yaml", duration_s=3.2)
    seen = dm1s(result)
    dtc = DTC_OF_FAULT[Fault.POSITION_TIMEOUT]
    with_fault = [t for t, p in seen if (dtc.spn, dtc.fmi, 1) in stock_dtcs(p)]
    assert with_fault and 0.3 < with_fault[0] < 0.31  # at once
    # the fault lasted 20 ms; its DTC stays active 1 s after it was last seen
    cleared = [t for t, p in seen if t > with_fault[0] and not stock_dtcs(p)]
    assert cleared and cleared[0] == pytest.approx(0.32 + 1.0, abs=0.01)
    # from then on one empty DM1 a second, lamps off
    later = [(t, p) for t, p in seen if t >= cleared[0]]
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(later)]
    assert len(later) >= 2 and all(g == pytest.approx(1.0, abs=0.002) for g in gaps)
    assert all(decode_dm1(load_contract()["DM1"], p).dtcs == () for _, p in later)
    assert DB.decode_message("DM1", later[-1][1])["AmberWarningLampStatus"] == 0


def test_an_active_dtc_reports_its_occurrence_count() -> None:
    faults = (FaultSpec(t_s=0.3, kind="drop", duration_s=0.02, message="ClutchPosition"),
              FaultSpec(t_s=1.6, kind="drop", duration_s=0.02, message="ClutchPosition"))
    result = simulate(ROOT / "scenarios" / "faults" / "drop-position.yaml", duration_s=2.0,
                      faults=faults)
    dtc = DTC_OF_FAULT[Fault.POSITION_TIMEOUT]
    counts = [oc for t, p in dm1s(result) for s, f, oc in stock_dtcs(p) if (s, f) == (dtc.spn, dtc.fmi)]
    assert counts[0] == 1 and counts[-1] == 2
    assert ActiveDtc(dtc.spn, dtc.fmi, 2) in decode_dm1(load_contract()["DM1"], dm1s(result)[-1][1]).dtcs


def _node_dm1s(trigger: str) -> list[tuple[float, bytes]]:
    """An EcuNode fed good position samples at 4 mm for 50 ms, then the fault ``trigger``
    through the node's own paths; the DM1 payloads of its ticks."""
    from ecu.core import EcuCore
    from ecu.node import EcuNode
    from ecu.params import load_parameters

    contract = load_contract()
    node = EcuNode(EcuCore(load_parameters()), contract)
    position, pressure = contract["ClutchPosition"], contract["PressureSensor"]
    request = contract["PositionRequest"]
    out: list[tuple[float, bytes]] = []
    dm1_id = contract["DM1"].frame_id
    for k in range(120):
        t = k * 1e-3
        status = 2 if trigger == "sensor" and k >= 60 else 0
        if k % 10 == 0:
            node.on_frame(request.frame_id, request.encode(
                {"Enable": int(k > 0), "TargetPosition": 4.0}, k // 10), t)
        if k == 60:
            if trigger == "internal":
                def broken(*_: object, **__: object) -> None:
                    raise RuntimeError("injected")
                node.core.step = broken  # type: ignore[method-assign]
            elif trigger == "diverged":
                node.core.step_divergence = lambda: "injected"  # type: ignore[method-assign]
            elif trigger == "transmit":
                node.transmit_failed(contract["ValveCommand"].frame_id)
            elif trigger == "pressure":
                node.on_frame(pressure.frame_id, pressure.encode(
                    {"SensorStatus": 2, "PressureA": 300.0}, 0), t)
        node.on_frame(position.frame_id, position.encode(
            {"SensorStatus": status, "PistonPosition": 4.0}, k), t)
        out += [(t, d) for i, d in node.on_tick(t) if i == dm1_id]
    return out


@pytest.mark.parametrize(("trigger", "fault"), [
    ("sensor", Fault.SENSOR_STATUS), ("pressure", Fault.PRESSURE_SENSOR),
    ("transmit", Fault.TRANSMIT), ("internal", Fault.INTERNAL),
    ("diverged", Fault.ESTIMATE_DIVERGED)])
def test_the_faults_no_scenario_raises_reach_the_dm1_through_the_ecu_node(
        trigger: str, fault: Fault) -> None:
    dtc = DTC_OF_FAULT[fault]
    seen = _node_dm1s(trigger)
    before = [p for t, p in seen if t < 0.06]
    assert before and all((dtc.spn, dtc.fmi) not in {(s, f) for s, f, _ in stock_dtcs(p)}
                          for p in before)
    at_once = [p for t, p in seen if 0.06 <= t <= 0.062]  # the tick of the fault, or the next
    assert at_once and (dtc.spn, dtc.fmi) in {(s, f) for s, f, _ in stock_dtcs(at_once[0])}

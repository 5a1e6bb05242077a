"""J1939 network management in virtual time: address claim, a contested address, Request,
NACK and the transport protocol (BAM, RTS/CTS), each frame read back with stock cantools."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import cantools
import pytest

from dbc import DBC_PATH
from ecu.contract import Frame, load_contract
from ecu.j1939 import (
    PGN_ADDRESS_CLAIMED,
    PGN_DM1,
    PGN_TP_CM,
    BamReassembler,
    ConnectionReceiver,
    J1939Config,
    J1939Name,
    TransportTransmitter,
    default_config,
    destination_of,
    make_frame_id,
    pgn_of,
)
from ecu.safety import Fault
from sim_bus.cosim import SimResult, run_cosimulation
from sim_bus.scenario import FaultSpec, load_scenario, scenario_parameters

ROOT = Path(__file__).resolve().parent.parent
DB = cantools.database.load_file(str(DBC_PATH))
ECU_SA, ACTUATOR_SA, TOOL_SA = 0x20, 0x21, 0xF9


class ScriptedNode:
    """Another node on the simulated bus: sends its frames at their times, keeps what it hears."""

    period_s = 0.001

    def __init__(self, script: list[tuple[float, Frame]]) -> None:
        self.script = sorted(script, key=lambda x: x[0])
        self.heard: list[tuple[float, int, bytes]] = []

    def on_frame(self, frame_id: int, data: bytes, t_s: float,
                 now_s: float | None = None) -> list[Frame]:
        self.heard.append((t_s, frame_id, data))
        return []

    def on_tick(self, t_s: float) -> list[Frame]:
        out = []
        while self.script and self.script[0][0] <= t_s + 1e-9:
            out.append(self.script.pop(0)[1])
        return out

    def on_stop(self, t_s: float) -> list[Frame]:
        return []


def claim_frame(name: J1939Name, source: int) -> Frame:
    return (make_frame_id(6, PGN_ADDRESS_CLAIMED, source),
            load_contract()["AddressClaimedECU"].encode(name.signals()))


def request_frame(pgn: int, destination: int, source: int = TOOL_SA) -> Frame:
    return (make_frame_id(6, 0xEA00, source, destination),
            pgn.to_bytes(3, "little"))


def run(script: list[tuple[float, Frame]] | None = None, duration_s: float = 1.0,
        ecu: J1939Config | None = None, scenario: str = "fig3-nominal") -> tuple[SimResult, ScriptedNode]:
    s = load_scenario(ROOT / "scenarios" / f"{scenario}.yaml")
    s = replace(s, duration_s=duration_s)
    plant, ecu_params = scenario_parameters(s)
    tool = ScriptedNode(script or [])
    identities = {"ecu": ecu} if ecu else None
    result = run_cosimulation(s, plant, ecu_params, j1939=identities, extra_nodes={"tool": tool},
                              record_frames=True)
    return result, tool


def sent_by(result: SimResult, sender: str, pgn: int | None = None,
            after: float = -1.0) -> list[tuple[float, int, bytes]]:
    return [(t, i, d) for t, s, i, d in result.frames
            if s == sender and t > after and (pgn is None or pgn_of(i) == pgn)]


def test_a_name_packs_its_fields_where_j1939_81_puts_them_and_cantools_reads_them() -> None:
    name = J1939Name(identity_number=0x1ABCD, manufacturer_code=0x3FF, ecu_instance=5,
                     function_instance=17, function=130, vehicle_system=100,
                     vehicle_system_instance=9, industry_group=1, arbitrary_address_capable=True)
    v = name.value
    assert v & 0x1FFFFF == 0x1ABCD and (v >> 21) & 0x7FF == 0x3FF
    assert (v >> 32) & 7 == 5 and (v >> 35) & 0x1F == 17 and (v >> 40) & 0xFF == 130
    assert (v >> 48) & 1 == 0 and (v >> 49) & 0x7F == 100 and (v >> 56) & 0xF == 9
    assert (v >> 60) & 7 == 1 and v >> 63 == 1
    data = load_contract()["AddressClaimedECU"].encode(name.signals())
    assert int.from_bytes(data, "little") == v  # least significant byte first
    decoded = DB.decode_message("AddressClaimedECU", data)
    assert decoded["IdentityNumber"] == 0x1ABCD and decoded["Function"] == 130
    assert J1939Name.from_value(v) == name
    with pytest.raises(ValueError, match="identity_number"):
        J1939Name(identity_number=1 << 21)


def test_both_nodes_claim_their_addresses_first_and_answer_a_request_for_address_claimed() -> None:
    result, _ = run([(0.2, request_frame(PGN_ADDRESS_CLAIMED, 255))], duration_s=0.3)
    for sender, sa, message in (("ecu", ECU_SA, "AddressClaimedECU"),
                                ("actuator", ACTUATOR_SA, "AddressClaimedActuator")):
        frames = sent_by(result, sender)
        _, frame_id, data = frames[0]  # the first thing each node says
        assert pgn_of(frame_id) == PGN_ADDRESS_CLAIMED and frame_id & 0xFF == sa
        assert destination_of(frame_id) == 255
        expected = default_config(load_contract(), sender).name
        assert DB.decode_message(frame_id, data) == DB.decode_message(
            message, load_contract()[message].encode(expected.signals()))
        answers = sent_by(result, sender, PGN_ADDRESS_CLAIMED, after=0.2)
        assert len(answers) == 1 and answers[0][0] < 0.205, sender
    # traffic ran as usual
    assert len(sent_by(result, "ecu", pgn_of(load_contract()["ValveCommand"].frame_id))) > 250


def test_a_lower_name_takes_the_ecus_address_and_the_ecu_falls_silent_within_one_frame() -> None:
    intruder = J1939Name(identity_number=7, industry_group=0)  # lower than the ECU's NAME
    assert intruder.value < default_config(load_contract(), "ecu").name.value
    result, _ = run([(0.5, claim_frame(intruder, ECU_SA))], duration_s=0.8)
    claim_end = next(t for t, s, i, _ in result.frames if s == "tool")
    after = sent_by(result, "ecu", after=claim_end)
    # no valve frame after the claim; Cannot Claim from the null address with its NAME; the
    # other frames were waiting for the bus when the claim came (the 10 ms status frames)
    valve_pgn = pgn_of(load_contract()["ValveCommand"].frame_id)
    assert not [f for f in after if pgn_of(f[1]) == valve_pgn]
    cannot = [f for f in after if f[1] & 0xFF == 254]
    assert len(cannot) == 1 and pgn_of(cannot[0][1]) == PGN_ADDRESS_CLAIMED
    assert DB.decode_message(cannot[0][1], cannot[0][2])["IdentityNumber"] == 1
    assert all(t < claim_end + 0.002 for t, _, _ in after)
    node = result.ecu_node
    assert node.latched & Fault.ADDRESS_LOST and not node.armed
    assert result.ecu_j1939.status().state == "lost"
    assert "LOST" in result.ecu_j1939.status().format()
    assert node.counters.address_lost == 1
    # the actuator, without commands, closed its valves at its own timeout, and takes none
    # from the new holder of 0x20 (another NAME)
    assert result.plant_node.command_timeouts == 1
    assert result.plant_node.valve_source is None
    assert result.plant_node.plant.commanded_valves == (False, False)
    assert result.ecu_j1939.counters.suppressed_frames > 250


def test_a_higher_name_claiming_the_address_gets_our_claim_back_and_the_loop_runs_on() -> None:
    rival = J1939Name(identity_number=7, industry_group=7)  # higher than the ECU's NAME
    result, _ = run([(0.5, claim_frame(rival, ECU_SA))], duration_s=0.8)
    claims = sent_by(result, "ecu", PGN_ADDRESS_CLAIMED, after=0.5)
    assert len(claims) == 1 and claims[0][1] & 0xFF == ECU_SA
    valve_pgn = pgn_of(load_contract()["ValveCommand"].frame_id)
    assert len(sent_by(result, "ecu", valve_pgn, after=0.51)) > 250
    assert not result.ecu_node.latched & Fault.ADDRESS_LOST


def test_an_arbitrary_address_capable_ecu_moves_waits_250_ms_disarmed_and_the_actuator_follows(
        ) -> None:
    base = default_config(load_contract(), "ecu")
    capable = J1939Config(replace(base.name, arbitrary_address_capable=True), ECU_SA, (128, 131))
    intruder = J1939Name(identity_number=7, industry_group=0)
    # address 128 is already held by another node: the ECU must take 129
    other = J1939Name(identity_number=9, industry_group=0)
    result, _ = run([(0.05, claim_frame(other, 128)), (0.5, claim_frame(intruder, ECU_SA))],
                    duration_s=1.2, ecu=capable)
    claim_end = [t for t, s, _, _ in result.frames if s == "tool"][1]
    after = sent_by(result, "ecu", after=claim_end)
    t_claim, first_id, _ = after[0]
    assert pgn_of(first_id) == PGN_ADDRESS_CLAIMED and first_id & 0xFF == 129
    # nothing else for 250 ms (a self-configurable address) but what was waiting for the
    # bus when the claim came (the 10 ms status frames, from 0x20), then the loop from 129
    quiet = [f for f in after[1:] if f[0] < t_claim + 0.25 - 0.001]
    assert all(f[1] & 0xFF == ECU_SA and f[0] < claim_end + 0.002 for f in quiet)
    valve_pgn = pgn_of(load_contract()["ValveCommand"].frame_id)
    assert not [f for f in quiet if pgn_of(f[1]) == valve_pgn]
    moved = [f for f in after if f[0] >= t_claim + 0.25 - 0.001]
    assert moved and {i & 0xFF for _, i, _ in moved} == {129}
    # the move disarmed it: from the new address only closed valves, Mode Disarmed, until
    # an Enable 0 -> 1 edge (this scenario's driver sends none)
    contract = load_contract()
    valve, status = contract["ValveCommand"], contract["ClutchECUStatus"]
    moved_valves = [valve.decode(d) for _, i, d in moved if pgn_of(i) == pgn_of(valve.frame_id)]
    assert moved_valves and not any(v["SupplyValve"] or v["ExhaustValve"] for v in moved_valves)
    modes = {status.decode(d)["Mode"] for _, i, d in moved if pgn_of(i) == pgn_of(status.frame_id)}
    assert modes == {5}
    assert result.ecu_node.latched & Fault.ADDRESS_LOST
    # the actuator follows the ECU's NAME to 129 (and never took the intruder's 0x20)
    assert result.plant_node.valve_source == 129
    assert result.plant_node.valve_frames > 800


def test_requests_dm1_answered_unsupported_nacked_when_directed_and_ignored_when_global() -> None:
    script = [(0.2, request_frame(PGN_DM1, ECU_SA)),          # supported, directed
              (0.3, request_frame(0xFEE5, ECU_SA)),           # unsupported, directed: NACK
              (0.4, request_frame(0xFEE5, 255)),              # unsupported, global: nothing
              (0.5, request_frame(0xFEE5, ACTUATOR_SA))]      # for the actuator, not the ECU
    result, _ = run(script, duration_s=0.6)
    dm1 = [f for f in sent_by(result, "ecu", PGN_DM1) if 0.2 <= f[0] < 0.203]
    assert len(dm1) == 1  # answered at once (the periodic DM1 is due at 1 s)
    assert DB.decode_message(dm1[0][1], dm1[0][2])["AmberWarningLampStatus"] == 0
    acks = sent_by(result, "ecu", 0xE800)
    assert len(acks) == 1 and 0.3 <= acks[0][0] < 0.303
    ack = DB.decode_message(acks[0][1], acks[0][2])
    assert ack["ControlByte"] == "NACK" and ack["AddressAcknowledged"] == TOOL_SA
    assert ack["GroupFunctionValue"] == 255 and acks[0][2][2:4] == b"\xff\xff"  # reserved
    assert ack["AcknowledgedPGN"] == 0xFEE5
    assert destination_of(acks[0][1]) == 255
    # the actuator's emulator supports no request either: it NACKs the directed one
    plant_acks = sent_by(result, "actuator", 0xE800)
    assert len(plant_acks) == 1 and plant_acks[0][0] >= 0.5


def test_after_losing_its_address_the_ecu_answers_a_request_for_claims_with_cannot_claim() -> None:
    intruder = J1939Name(identity_number=7, industry_group=0)
    result, _ = run([(0.2, claim_frame(intruder, ECU_SA)),
                     (0.4, request_frame(PGN_ADDRESS_CLAIMED, 255)),
                     (0.45, request_frame(PGN_DM1, ECU_SA))], duration_s=0.5)
    late = sent_by(result, "ecu", after=0.4)
    assert [(pgn_of(i), i & 0xFF) for _, i, _ in late] == [(PGN_ADDRESS_CLAIMED, 254)]


@pytest.mark.parametrize("size", [9, 10, 14, 15, 40])
def test_bam_announces_then_sends_packets_50_ms_apart_and_reassembles_exactly(size: int) -> None:
    contract = load_contract()
    tx, rx = TransportTransmitter(contract), BamReassembler(contract)
    payload = bytes(range(size))
    dm1_id = load_contract()["DM1"].frame_id
    frames = [(0.0, f) for f in tx.send(dm1_id, payload, 0.0, ECU_SA)]
    assert tx.send(dm1_id, b"\x01" * 12, 0.001, ECU_SA) == []  # one session at a time
    assert tx.send(dm1_id, b"\x02" * 8, 0.002, ECU_SA) == []  # a short DM1 waits too ...
    assert tx.send(dm1_id, b"\x01" * 12, 0.003, ECU_SA) == []  # ... and is replaced
    t = 0.0
    while tx.busy:
        t = round(t + 0.001, 6)
        frames += [(t, f) for f in tx.on_tick(t, ECU_SA)]
        if t > 2.0:
            break
    cm = DB.decode_message(frames[0][1][0], frames[0][1][1])
    assert cm["ControlByte"] == 32 and cm["TotalMessageSize"] == size
    assert cm["MaxPacketsPerCTS"] == 255
    for _, (frame_id, _) in frames:  # priority 7, to global, from the ECU
        assert frame_id >> 26 == 7 and destination_of(frame_id) == 255 and frame_id & 0xFF == ECU_SA
    assert cm["TotalNumberOfPackets"] == -(-size // 7) and cm["PGNOfPacketedMessage"] == PGN_DM1
    first_session = frames[:1 + cm["TotalNumberOfPackets"]]
    times = [t for t, _ in first_session]
    assert all(b - a == pytest.approx(0.05) for a, b in itertools.pairwise(times))
    got = [rx.on_frame(i, d, t) for t, (i, d) in first_session]
    assert got[-1] == (PGN_DM1, ECU_SA, payload) and all(g is None for g in got[:-1])
    last = first_session[-1][1][1]
    used = size - 7 * (cm["TotalNumberOfPackets"] - 1)  # payload bytes in the last packet
    assert last[1:1 + used] == payload[-used:] and last[1 + used:] == b"\xff" * (7 - used)
    # the waiting one follows; a packet out of order drops a session
    second = frames[1 + cm["TotalNumberOfPackets"]:]
    assert DB.decode_message(second[0][1][0], second[0][1][1])["TotalMessageSize"] == 12
    assert rx.on_frame(*second[0][1], 1.0) is None
    assert rx.on_frame(*second[2][1], 1.1) is None and rx.aborted == 1


def test_a_twin_with_our_own_name_or_a_directed_claim_also_takes_the_address() -> None:
    own = default_config(load_contract(), "ecu").name
    result, _ = run([(0.2, claim_frame(own, ECU_SA))], duration_s=0.3)
    assert result.ecu_j1939.status().state == "lost"  # NAMEs must be unique: it gives up
    lower = J1939Name(identity_number=7, industry_group=0)
    directed = (make_frame_id(6, PGN_ADDRESS_CLAIMED, ECU_SA, destination=0xF9),
                claim_frame(lower, ECU_SA)[1])
    result, _ = run([(0.2, directed)], duration_s=0.3)
    assert result.ecu_j1939.status().state == "lost"


def test_bam_packets_keep_50_ms_apart_after_a_stall_and_a_move_aborts_the_session() -> None:
    contract = load_contract()
    tx = TransportTransmitter(contract)
    dm1_id = contract["DM1"].frame_id
    tx.send(dm1_id, bytes(30), 0.0, ECU_SA)  # 5 packets
    sent = []
    for k in range(1000, 1400):  # the node wakes 1 s late, then ticks every 1 ms
        t = k * 0.001
        sent += [t for _ in tx.on_tick(t, ECU_SA)]
    assert len(sent) == 5
    assert all(b - a >= 0.05 - 1e-9 for a, b in itertools.pairwise(sent))
    tx.send(dm1_id, bytes(30), 2.0, ECU_SA)
    assert tx.on_tick(2.06, 0x81) == [] and tx.counters["bam_aborted"] == 1 and not tx.busy


def unanswered(tx: TransportTransmitter, payload: bytes, until_s: float = 3.0
               ) -> list[tuple[float, str, Frame]]:
    """An RTS/CTS session of ``payload`` from the ECU to a tool that never answers, ticking
    every 1 ms: every frame the ECU sent."""
    dm1_id = load_contract()["DM1"].frame_id
    log = [(0.0, "ecu", f) for f in tx.send(dm1_id, payload, 0.0, ECU_SA, TOOL_SA)]
    t = 0.0
    while t < until_s and tx.busy:
        t = round(t + 0.001, 6)
        log += [(t, "ecu", f) for f in tx.on_tick(t, ECU_SA)]
    return log


def test_receivers_drop_a_session_whose_next_packet_comes_after_t1() -> None:
    """J1939-21 T1 (750 ms) between two packets of a session: a later packet ends it, the
    BAM receiver silently, the connection receiver with Connection Abort reason 3 (timeout)
    to the sender; the same packet within T1 completes it."""
    contract = load_contract()
    dm1_id = contract["DM1"].frame_id
    payload = bytes(range(10))  # two packets
    for gap, whole in ((0.74, True), (0.76, False)):
        bam = TransportTransmitter(contract).send(dm1_id, payload, 0.0, ECU_SA)
        rx = BamReassembler(contract)
        rx.on_frame(*bam[0], 0.0)
        tx = TransportTransmitter(contract)
        tx.send(dm1_id, payload, 0.0, ECU_SA)
        packets = [f for t in range(1, 200) for f in tx.on_tick(t * 1e-3, ECU_SA)]
        assert len(packets) == 2
        assert rx.on_frame(*packets[0], 0.05) is None
        got = rx.on_frame(*packets[1], 0.05 + gap)
        assert (got == (PGN_DM1, ECU_SA, payload)) is whole
        assert rx.aborted == (0 if whole else 1)

        tx = TransportTransmitter(contract)
        rts = tx.send(dm1_id, payload, 0.0, ECU_SA, TOOL_SA)
        crx = ConnectionReceiver(contract, TOOL_SA)
        _, (cts,) = crx.on_frame(*rts[0], 0.0)
        tx.on_connection(*cts, 0.0)
        packets = [f for t in range(1, 5) for f in tx.on_tick(t * 1e-3, ECU_SA)]
        assert len(packets) == 2
        assert crx.on_frame(*packets[0], 0.001) == (None, [])
        done, replies = crx.on_frame(*packets[1], 0.001 + gap)
        assert (done == (PGN_DM1, ECU_SA, payload)) is whole
        (reply,) = replies
        answer = DB.decode_message("TP_CM_Connection", reply[1])
        if whole:
            assert answer["ControlByte"] == 19  # End of Message Acknowledgment
        else:
            assert answer["ControlByte"] == 255 and answer["ConnectionByte2"] == 3  # reason
            assert destination_of(reply[0]) == ECU_SA and crx.aborted == 1


def control_bytes(log: list[tuple[float, str, Frame]], who: str) -> list[int]:
    return [d[0] for _, w, (i, d) in log if w == who and pgn_of(i) == PGN_TP_CM]


@pytest.mark.parametrize("per_cts", [1, 2, 255])
@pytest.mark.parametrize("size", [9, 14, 15, 40])
def test_rts_cts_carries_a_long_answer_to_one_address_exactly(size: int, per_cts: int) -> None:
    """J1939-21 connection mode: RTS (16) to the requester, which clears packets with CTS
    (17); the packets go to it, in sequence, only as many as cleared; its End of Message
    Acknowledgment (19) ends the session. Every frame is destination-specific, priority 7."""
    contract = load_contract()
    tx, rx = TransportTransmitter(contract), ConnectionReceiver(contract, TOOL_SA, per_cts)
    payload = bytes(range(100, 100 + size))
    got = []
    dm1_id = contract["DM1"].frame_id
    log = [(0.0, "ecu", f) for f in tx.send(dm1_id, payload, 0.0, ECU_SA, TOOL_SA)]
    rts = DB.decode_message("TP_CM_ECU", log[0][2][1])  # its identifier: to the tool
    assert rts["ControlByte"] == 16 and rts["TotalMessageSize"] == size
    assert rts["TotalNumberOfPackets"] == -(-size // 7) and rts["PGNOfPacketedMessage"] == PGN_DM1
    pending = [log[0][2]]
    t = 0.0
    while tx.busy and t < 1.0:
        for frame_id, data in pending:
            whole, replies = rx.on_frame(frame_id, data, t)
            got += [whole] if whole else []
            for reply in replies:
                log.append((t, "tool", reply))
                assert tx.on_connection(*reply, t) == []
        t = round(t + 0.001, 6)
        pending = tx.on_tick(t, ECU_SA)
        log += [(t, "ecu", f) for f in pending]
    assert got == [(PGN_DM1, ECU_SA, payload)]
    assert tx.counters["rts_completed"] == 1 and tx.counters["rts_aborted"] == 0
    for _, who, (frame_id, _) in log:
        src, dst = (ECU_SA, TOOL_SA) if who == "ecu" else (TOOL_SA, ECU_SA)
        assert frame_id >> 26 == 7 and frame_id & 0xFF == src and destination_of(frame_id) == dst
    packets = -(-size // 7)
    assert control_bytes(log, "tool") == [17] * -(-packets // per_cts) + [19]
    cts = [DB.decode_message("TP_CM_Connection", d) for _, w, (i, d) in log
           if w == "tool" and d[0] == 17]
    assert [c["ConnectionByte3"] for c in cts] == list(range(1, packets + 1, per_cts))
    eoma = DB.decode_message("TP_CM_Connection", log[-1][2][1])
    assert eoma["ConnectionByte2"] + 256 * eoma["ConnectionByte3"] == size
    assert eoma["ConnectionByte4"] == packets
    # each packet went out after the CTS that cleared it, never more than cleared
    assert [d[0] for _, w, (i, d) in log if w == "ecu" and pgn_of(i) == 0xEB00] == list(
        range(1, packets + 1))


def test_rts_cts_times_out_aborts_and_ignores_what_belongs_to_no_session() -> None:
    """The originator's J1939-21 timeouts and aborts: no CTS for T3 = 1.25 s after the RTS
    (a tool that went away) ends the session with Connection Abort reason 3, not before; a
    CTS of 0 packets holds it open for T4 = 1.05 s; a second CTS while cleared packets are
    still going out aborts with reason 4; a CTS naming no packet of the message with 7; an
    abort from the receiver ends it; a CTS of no session is ignored and counted."""
    contract = load_contract()
    dm1_id = contract["DM1"].frame_id

    def cts(count: int, first: int, pgn: int = PGN_DM1) -> Frame:
        return (make_frame_id(7, PGN_TP_CM, TOOL_SA, ECU_SA), contract["TP_CM_Connection"].encode(
            {"ControlByte": 17, "ConnectionByte2": count, "ConnectionByte3": first,
             "ConnectionByte4": 255, "ConnectionByte5": 255, "PGNOfPacketedMessage": pgn}))

    def abort_reason(frames: list[Frame]) -> list[int]:
        return [d[1] for i, d in frames if pgn_of(i) == PGN_TP_CM and d[0] == 255]

    silent = unanswered(TransportTransmitter(contract), bytes(20))
    aborts = [(t, d[1]) for t, w, (i, d) in silent if w == "ecu" and d[0] == 255]
    assert aborts == [(pytest.approx(1.251), 3)]
    assert all(destination_of(i) == TOOL_SA for _, _, (i, _) in silent)

    tx = TransportTransmitter(contract)
    tx.send(dm1_id, bytes(20), 0.0, ECU_SA, TOOL_SA)
    assert tx.on_connection(*cts(0, 1), 1.0) == []  # hold: T4 from now
    assert abort_reason([f for k in range(1001, 2050) for f in tx.on_tick(k / 1000, ECU_SA)]) == []
    assert abort_reason(tx.on_tick(2.051, ECU_SA)) == [3] and not tx.busy

    tx.send(dm1_id, bytes(20), 3.0, ECU_SA, TOOL_SA)
    assert tx.on_connection(*cts(3, 1), 3.0) == []
    assert len(tx.on_tick(3.001, ECU_SA)) == 1
    assert abort_reason(tx.on_connection(*cts(3, 1), 3.001)) == [4] and not tx.busy

    tx.send(dm1_id, bytes(20), 4.0, ECU_SA, TOOL_SA)
    assert tx.on_connection(*cts(2, 4, pgn=0xFEE5), 4.0) == [] and tx.busy  # another PGN's
    assert tx.counters["tp_stray"] == 1
    assert abort_reason(tx.on_connection(*cts(2, 4), 4.0)) == [7] and not tx.busy

    tx.send(dm1_id, bytes(20), 5.0, ECU_SA, TOOL_SA)
    tool_abort = (make_frame_id(7, PGN_TP_CM, TOOL_SA, ECU_SA), contract[
        "TP_CM_Connection"].encode({"ControlByte": 255, "ConnectionByte2": 2, "ConnectionByte3":
                                    255, "ConnectionByte4": 255, "ConnectionByte5": 255,
                                    "PGNOfPacketedMessage": PGN_DM1}))
    assert tx.on_connection(*tool_abort, 5.0) == [] and not tx.busy
    assert tx.on_tick(5.001, ECU_SA) == []  # nothing more of that session
    assert tx.counters["rts_aborted"] == 4 and tx.counters["rts_sessions"] == 4


class DiagnosticTool(ScriptedNode):
    """A tool at 0xF9 that sends its scripted requests and takes RTS/CTS sessions to it."""

    def __init__(self, script: list[tuple[float, Frame]]) -> None:
        super().__init__(script)
        self.receiver = ConnectionReceiver(load_contract(), TOOL_SA)
        self.received: list[tuple[float, int, int, bytes]] = []
        self.replies: list[Frame] = []

    def on_frame(self, frame_id: int, data: bytes, t_s: float,
                 now_s: float | None = None) -> list[Frame]:
        super().on_frame(frame_id, data, t_s, now_s)
        whole, replies = self.receiver.on_frame(frame_id, data, t_s)
        if whole is not None:
            self.received.append((t_s, *whole))
        return replies


def test_a_long_dm1_asked_of_the_ecu_directly_comes_by_rts_cts_and_a_global_ask_by_bam() -> None:
    """Two active DTCs make the DM1 longer than 8 bytes. Asked for it by a Request directed
    at the ECU, the ECU answers the requester by RTS/CTS (J1939-21); asked by a global
    Request, with a BAM. The DM1 the tool reassembles carries both DTCs."""
    faults = (FaultSpec(t_s=0.3, kind="stuck_valve", duration_s=0.5, valve="supply",
                        state="open"),
              FaultSpec(t_s=0.3, kind="corrupt", duration_s=0.05, message="PositionRequest"))
    s = replace(load_scenario(ROOT / "scenarios" / "faults" / "stuck-supply.yaml"),
                duration_s=0.9, faults=faults)
    plant, ecu = scenario_parameters(s)
    tool = DiagnosticTool([(0.5, request_frame(PGN_DM1, ECU_SA)),
                           (0.7, request_frame(PGN_DM1, 255))])
    result = run_cosimulation(s, plant, ecu, extra_nodes={"tool": tool}, record_frames=True)
    ecu_cm = [(t, i, d) for t, who, i, d in result.frames if who == "ecu" and pgn_of(i) == PGN_TP_CM]
    rts = [(t, i) for t, i, d in ecu_cm if d[0] == 16]
    # at once, or after the BAM then under way (its packets 50 ms apart)
    assert len(rts) == 1 and 0.5 <= rts[0][0] < 0.61 and destination_of(rts[0][1]) == TOOL_SA
    assert [t for t, w, i, d in result.frames if w == "tool" and pgn_of(i) == PGN_TP_CM
            and d[0] == 19]  # the tool acknowledged the whole message
    assert len(tool.received) == 1 and tool.received[0][1:3] == (PGN_DM1, ECU_SA)
    payload = tool.received[0][3]
    assert len(payload) > 8 and DB.decode_message("DM1", payload[:8])["RedStopLampStatus"] == 1
    assert result.ecu_j1939.counts()["rts_completed"] == 1
    bams = [t for t, i, d in ecu_cm if d[0] == 32 and t >= 0.7]
    assert bams and bams[0] < 0.71  # the global request's answer: a BAM, at once


def rts_frame(size: int, pgn: int, destination: int = ECU_SA) -> Frame:
    """A tool's RTS (J1939-21: control 16, size, packets, 255 per CTS, PGN) to ``destination``."""
    data = bytes([16, size & 0xFF, size >> 8, -(-size // 7), 255]) + pgn.to_bytes(3, "little")
    return make_frame_id(7, PGN_TP_CM, TOOL_SA, destination), data


def test_an_rts_to_the_ecu_is_refused_at_once_and_its_own_session_goes_on() -> None:
    """The ECU takes no parameter group longer than 8 bytes: a node's RTS to it gets a
    Connection Abort (reason 2) for that PGN, to that node, at once (not the sender's T3 of
    silence), and a session the ECU has open with the same node is not disturbed."""
    contract = load_contract()
    tx = TransportTransmitter(contract)
    dm1_id = contract["DM1"].frame_id
    tx.send(dm1_id, bytes(20), 0.0, ECU_SA, TOOL_SA)
    refusal = tx.on_connection(*rts_frame(30, 0xFEE5), 0.01)
    assert len(refusal) == 1
    frame_id, data = refusal[0]
    assert frame_id & 0xFF == ECU_SA and destination_of(frame_id) == TOOL_SA
    abort = DB.decode_message("TP_CM_Connection", data)
    assert abort["ControlByte"] == 255 and abort["ConnectionByte2"] == 2
    assert abort["PGNOfPacketedMessage"] == 0xFEE5
    assert tx.busy and tx.counters["rts_refused"] == 1 and tx.counters["rts_aborted"] == 0
    # an RTS whose PGN has reserved bits set (found by make fuzz: the abort naming it could
    # not be encoded, an internal error) is malformed: counted, not answered
    assert tx.on_connection(*rts_frame(30, 0xB2E008), 0.015) == []
    assert tx.counters["tp_stray"] == 1 and tx.counters["rts_refused"] == 1
    cts = (make_frame_id(7, PGN_TP_CM, TOOL_SA, ECU_SA), contract["TP_CM_Connection"].encode(
        {"ControlByte": 17, "ConnectionByte2": 3, "ConnectionByte3": 1, "ConnectionByte4": 255,
         "ConnectionByte5": 255, "PGNOfPacketedMessage": PGN_DM1}))
    assert tx.on_connection(*cts, 0.02) == []
    assert [d[0] for k in (21, 22, 23) for _, d in tx.on_tick(k / 1000, ECU_SA)] == [1, 2, 3]

    # on the bus: from the ECU's claimed address, as soon as the wire is free (the RTS
    # queues behind the sample's position and valve frames)
    result, _ = run([(0.3, rts_frame(40, 0xFEE5)), (0.4, rts_frame(40, 0xFEE5, ACTUATOR_SA))],
                    duration_s=0.5)
    aborts = [(t, i, DB.decode_message("TP_CM_Connection", d))
              for t, i, d in sent_by(result, "ecu", PGN_TP_CM) if d[0] == 255]
    assert [(i & 0xFF, destination_of(i), a["ConnectionByte2"]) for t, i, a in aborts] == [
        (ECU_SA, TOOL_SA, 2)]  # the RTS to the actuator is not the ECU's to refuse
    assert 0.3 < aborts[0][0] < 0.305
    assert result.ecu_j1939.counts()["rts_refused"] == 1

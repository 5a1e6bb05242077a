"""The bus contract: the DBC file, the codec, E2E protection and the bus load."""

from __future__ import annotations

import random
from pathlib import Path

import cantools
import pytest

from dbc import DBC_PATH
from ecu.contract import (
    EVENT_MESSAGES,
    PROTECTED_MESSAGES,
    AliveCounter,
    AliveCounterMonitor,
    BusContract,
    ContractError,
    CrcError,
    FrameError,
    crc8_sae_j1850,
    frame_bits_worst_case,
)


def crc8_bitwise(data: bytes) -> int:
    """CRC-8 SAE J1850 bit by bit, straight from its definition."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_crc8_check_values() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogued check value
    rng = random.Random(1)
    for _ in range(200):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9)))
        assert crc8_sae_j1850(data) == crc8_bitwise(data)


def test_cantools_loads_the_file_as_j1939_with_cycle_times(contract: BusContract) -> None:
    db = cantools.database.load_file(str(DBC_PATH))
    assert {m.name for m in db.messages} >= set(contract.codecs)
    for m in db.messages:
        assert m.is_extended_frame and m.protocol == "j1939", m.name
        if m.name in EVENT_MESSAGES:
            assert m.cycle_time is None, m.name
        else:
            assert m.cycle_time in (1, 10, 1000), m.name
        for s in m.signals:
            assert s.comment, f"{m.name}.{s.name} has no comment"
            assert s.minimum is not None and s.maximum is not None
    periods = {m.name: m.cycle_time for m in db.messages}
    assert periods["ClutchPosition"] == periods["ValveCommand"] == 1
    assert periods["PositionRequest"] == periods["ClutchECUStatus"] == 10
    assert periods["DM1"] == 1000  # J1939-73: DM1 once a second
    # position resolution 1 µm or finer
    assert db.get_message_by_name("ClutchPosition").get_signal_by_name(
        "PistonPosition").scale <= 0.001


def test_j1939_identifiers_carry_priority_pgn_and_source_address() -> None:
    db = cantools.database.load_file(str(DBC_PATH))
    nodes = {n.name: n.dbc.attributes["NmStationAddress"].value for n in db.nodes}
    # the J1939 network-management and diagnostic messages have the standard's PGNs
    standard = {"AddressClaimedECU": 0xEE00, "AddressClaimedActuator": 0xEE00,
                "CannotClaimAddress": 0xEE00, "RequestToECU": 0xEA00, "RequestGlobal": 0xEA00,
                "AcknowledgmentECU": 0xE800, "DM1": 0xFECA, "TP_CM_ECU": 0xEC00,
                "TP_DT_ECU": 0xEB00, "TP_CM_Connection": 0xEC00}
    for m in db.messages:
        fid = cantools.j1939.frame_id_unpack(m.frame_id)
        if m.name == "CannotClaimAddress":
            assert fid.source_address == 254  # the null address
        else:
            assert fid.source_address == nodes[m.senders[0]], m.name
        pgn = cantools.j1939.pgn_from_frame_id(m.frame_id)
        if m.name in standard:
            assert pgn == standard[m.name], m.name
        else:
            assert 0xFF00 <= pgn <= 0xFFFF, f"{m.name}: not a proprietary B PGN"
    # the two 1 ms frames win arbitration over everything else
    ids = sorted((m.frame_id, m.name) for m in db.messages)
    assert {ids[0][1], ids[1][1]} == {"ClutchPosition", "ValveCommand"}


def _extremes(contract: BusContract, name: str, pick: str) -> dict[str, float]:
    codec = contract[name]
    return {s.name: (s.minimum if pick == "min" else s.maximum) for s in codec.signals
            if s.name not in ("CRC", "AliveCounter")}


@pytest.mark.parametrize("pick", ["min", "max"])
@pytest.mark.parametrize("name", sorted(BusContract().codecs))
def test_every_message_round_trips_at_its_signal_limits(contract: BusContract, name: str,
                                                        pick: str) -> None:
    codec = contract[name]
    values = _extremes(contract, name, pick)
    data = codec.encode(values, counter=15 if pick == "max" else 0)
    ours = codec.decode(data)
    theirs = codec.message.decode(data, decode_choices=False)
    for s in codec.signals:
        if s.name in values:
            assert ours[s.name] == pytest.approx(values[s.name], abs=s.scale / 2), s.name
        assert ours[s.name] == pytest.approx(theirs[s.name], abs=1e-9), s.name


@pytest.mark.parametrize("name", sorted(BusContract().codecs))
def test_fast_codec_matches_cantools_bit_for_bit(contract: BusContract, name: str) -> None:
    codec = contract[name]
    rng = random.Random(name)
    for _ in range(100):
        values = {s.name: rng.uniform(s.minimum, s.maximum) for s in codec.signals
                  if s.name not in ("CRC", "AliveCounter")}
        counter = rng.randrange(16)
        data = codec.encode(values, counter=counter)
        reference = dict(values)
        if codec.protected:
            reference["AliveCounter"] = counter
            reference["CRC"] = data[0]
        assert codec.message.encode(reference, scaling=True, strict=False) == data


@pytest.mark.parametrize("name", sorted(PROTECTED_MESSAGES))
def test_every_corrupted_bit_is_detected(contract: BusContract, name: str) -> None:
    codec = contract[name]
    data = codec.encode(_extremes(contract, name, "max"), counter=5)
    for i in range(len(data)):
        for bit in range(8):
            bad = bytearray(data)
            bad[i] ^= 1 << bit
            with pytest.raises(CrcError, match=name):
                codec.decode(bytes(bad))


def test_a_frame_of_one_message_does_not_pass_as_another(contract: BusContract) -> None:
    """Same layout, other PGN: the data ID in the CRC tells them apart."""
    data = contract.encode("ClutchPosition", {"SensorStatus": 0, "PistonPosition": 4.0}, 1)
    with pytest.raises(CrcError):
        contract.decode("PressureSensor", data)


def test_alive_counter_detects_lost_and_repeated_frames() -> None:
    sender, monitor = AliveCounter(), AliveCounterMonitor()
    counters = [sender.next() for _ in range(40)]
    assert counters[:17] == [*range(16), 0]
    assert [monitor.update(c) for c in counters] == [0] * 40
    assert monitor.update(counters[-1]) == -1  # repeated (stale) frame
    assert monitor.update((counters[-1] + 4) % 16) == 3  # three frames lost
    assert monitor.lost == 3 and monitor.repeated == 1


def test_an_old_counter_is_stale_not_fifteen_lost_frames() -> None:
    """A frame whose counter steps back by one (a replayed frame, a repeat_counter fault
    with probability < 1) 1 ms after the last read as a step of 15: 14 lost frames, and
    accepted (a probe counted 315 lost ClutchPosition frames in 100 ms with none lost).
    With the receive times, more frames than the clock allows is an old counter: stale,
    and the sequence goes on from the last good frame."""
    monitor, period = AliveCounterMonitor(), 1e-3
    assert [monitor.update(c, k * period, period) for k, c in enumerate(range(5))] == [0] * 5
    assert monitor.update(3, 5 * period, period) == -1  # back by one, 1 ms later
    assert monitor.update(5, 6 * period, period) == 0  # the sequence goes on
    assert monitor.update(8, 7.2 * period, period) == 2  # bunched stamps: still frames lost
    assert monitor.update(8 + 6, 7.3 * period, period) == -1  # 6 frames in 0.1 ms: old
    assert monitor.lost == 2 and monitor.repeated == 2
    # a long gap is still read on the clock: 20 frames lost over a counter cycle
    assert monitor.update((8 + 21) % 16, 28.2 * period, period) == 20
    # a sender that restarts its counter one period after its last frame (5): 0 is old
    # (a step of 11 in one period), 1 a period later counts on from it: followed from there
    # (it was judged old for up to 15 frames: a reset TCU's requests timed out, disarming)
    restart = AliveCounterMonitor()
    for k, c in enumerate(range(2, 6)):
        restart.update(c, k * period, period)
    assert [restart.update(c, (4 + c) * period, period) for c in range(4)] == [-1, 0, 0, 0]
    assert restart.restarts == 1
    # a replayed old counter (always the same) never resynchronises
    replay = AliveCounterMonitor()
    for k in range(5):
        replay.update(k, k * period, period)
    assert [replay.update(c, (5 + i) * period, period) for i, c in
            enumerate((3, 5, 3, 6, 3, 7))] == [-1, 0, -1, 0, -1, 0]
    assert replay.restarts == 0


def test_wrong_length_and_out_of_range_values_are_named(contract: BusContract) -> None:
    with pytest.raises(FrameError, match="ValveCommand: 3 data bytes, the DBC says 2"):
        contract.decode("ValveCommand", b"\x00\x00\x00")
    with pytest.raises(ContractError, match=r"PositionRequest.TargetPosition = 30.0 mm"):
        contract.encode("PositionRequest", {"Enable": 1, "TargetPosition": 30.0}, 0)
    with pytest.raises(ContractError, match="alive counter is required"):
        contract.encode("ValveCommand", {"SupplyValve": 1, "ExhaustValve": 0})
    with pytest.raises(ContractError, match=r"ValveCommand.SupplyValve = 2 is outside \[0"):
        contract.encode("ValveCommand", {"SupplyValve": 2, "ExhaustValve": 0}, 0)  # unitless
    est = contract.encode("ObserverEstimates", {"EstPressureA": 2000.0, "EstPressureB": 100.0,
                                                 "EstTheta1": 4, "EstTheta2": 5,
                                                 "EstDamping": 2000}, saturate=True)
    assert contract.decode("ObserverEstimates", est)["EstPressureA"] == pytest.approx(1310.7)


def test_dump_and_reload_keeps_every_message_and_signal(tmp_path: Path) -> None:
    db = cantools.database.load_file(str(DBC_PATH))
    dumped = tmp_path / "dumped.dbc"
    cantools.database.dump_file(db, str(dumped))
    again = cantools.database.load_file(str(dumped))
    assert len(again.messages) == len(db.messages)
    for m in db.messages:
        m2 = again.get_message_by_name(m.name)
        assert (m2.frame_id, m2.length, m2.cycle_time, m2.protocol, m2.senders, m2.comment) == (
            m.frame_id, m.length, m.cycle_time, m.protocol, m.senders, m.comment)
        for s in m.signals:
            s2 = m2.get_signal_by_name(s.name)
            assert (s2.start, s2.length, s2.byte_order, s2.is_signed, s2.scale, s2.offset,
                    s2.minimum, s2.maximum, s2.unit, s2.comment, s2.receivers) == (
                s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset,
                s.minimum, s.maximum, s.unit, s.comment, s.receivers), f"{m.name}.{s.name}"
    BusContract(dumped)  # and the reloaded file still passes our validation


def test_validation_names_what_is_wrong(tmp_path: Path) -> None:
    text = DBC_PATH.read_text()
    no_truth = tmp_path / "no_truth.dbc"
    start = text.index("BO_ 2633962785 PlantTruth")
    end = text.index("BO_ 2298418721")
    no_truth.write_text(text[:start] + text[end:])
    with pytest.raises(ContractError, match="message PlantTruth is missing"):
        BusContract(no_truth)
    bad_range = tmp_path / "bad_range.dbc"
    bad_range.write_text(text.replace("TargetPosition : 16|16@1+ (0.001,0) [0|25]",
                                      "TargetPosition : 16|16@1+ (0.001,0) [0|80]"))
    with pytest.raises(ContractError, match=r"PositionRequest.TargetPosition: range \[0.0, 80.0\]"):
        BusContract(bad_range)
    with pytest.raises(ContractError, match="cannot load"):
        BusContract(tmp_path / "missing.dbc")


def test_frame_bits_by_hand() -> None:
    # extended frame: 67 + 8n bits, stuffing floor((54 + 8n - 1) / 4)
    assert frame_bits_worst_case(0) == 67 + 13
    assert frame_bits_worst_case(2) == 67 + 16 + 17  # 100
    assert frame_bits_worst_case(4) == 67 + 32 + 21  # 120
    assert frame_bits_worst_case(8) == 67 + 64 + 29  # 160
    assert frame_bits_worst_case(8, extended=False) == 47 + 64 + 24  # 135


@pytest.mark.parametrize("bitrate", [250_000, 500_000])
def test_bus_load_matches_a_hand_computation(contract: BusContract, bitrate: int) -> None:
    rows = {r.name: r for r in contract.bus_load(bitrate)}
    # 1 ms: position (4 bytes, 120 bits) + valves (2 bytes, 100 bits) = 220 kbit/s
    fast = 220_000 / bitrate
    # 10 ms: request (4 B, 120) + status (8 B, 160) + estimates (8 B, 160) = 44 kbit/s
    slow = (120 + 160 + 160) * 100 / bitrate
    # 1 s: DM1 (8 B, 160 bits)
    diagnostics = 160 / bitrate
    production = sum(r.load for r in rows.values() if r.use == "production")
    assert production == pytest.approx(fast + slow + diagnostics, rel=1e-12)
    assert rows["PressureSensor"].load == pytest.approx(120_000 / bitrate)
    assert rows["PlantTruth"].use == "simulation"
    if bitrate == 500_000:
        assert rows["ClutchPosition"].load + rows["ValveCommand"].load == pytest.approx(0.44)

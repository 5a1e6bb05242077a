"""The bus contract: the one module that owns ``dbc/clutch.dbc``.

It loads the DBC with cantools, validates it once at start-up (every expected message and
signal present, J1939 framing, cycle times, little-endian layout, ranges representable),
and then encodes and decodes frames by message name. Nothing else in the project packs or
unpacks bytes.

End-to-end protection (as in AUTOSAR E2E profile 1/11): every frame that moves the clutch
carries

* ``CRC`` in byte 0: CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF)
  over the two bytes of the message's PGN (low byte first, the "data ID", so that a frame
  of one message can never pass as another) followed by payload bytes 1 .. DLC-1;
* ``AliveCounter`` in bits 8..11: +1 (mod 16) on every frame a sender sends.

The hot path is cheap: the per-message layout is compiled once from the cantools signal
definitions into integer shift / mask operations (about 1-2 µs a frame, against ~10 µs for
``cantools`` ``encode(strict=True)``); a test checks it against cantools bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import cantools
import cantools.database
from cantools.database.can import Message

from dbc import DBC_PATH

#: A CAN frame as the nodes see it: (29-bit identifier, data bytes).
Frame = tuple[int, bytes]

CRC_SIGNAL = "CRC"
COUNTER_SIGNAL = "AliveCounter"
COUNTER_MODULO = 16

#: The signals of a J1939 NAME (J1939-81), in the order of its 64 bits.
NAME_SIGNALS = ("IdentityNumber", "ManufacturerCode", "ECUInstance", "FunctionInstance",
                "Function", "VehicleSystem", "VehicleSystemInstance", "IndustryGroup",
                "ArbitraryAddressCapable")

#: Every message the product needs, with the signals it must carry.
EXPECTED_MESSAGES: dict[str, tuple[str, ...]] = {
    "ClutchPosition": (CRC_SIGNAL, COUNTER_SIGNAL, "SensorStatus", "PistonPosition"),
    "ValveCommand": (CRC_SIGNAL, COUNTER_SIGNAL, "SupplyValve", "ExhaustValve"),
    "PositionRequest": (CRC_SIGNAL, COUNTER_SIGNAL, "Enable", "TargetPosition"),
    "ClutchECUStatus": (
        CRC_SIGNAL,
        COUNTER_SIGNAL,
        "Mode",
        "FaultFlags",
        "EstimatedPosition",
        "EstimatedVelocity",
    ),
    "ObserverEstimates": (
        "EstPressureA",
        "EstPressureB",
        "EstTheta1",
        "EstTheta2",
        "EstDamping",
    ),
    "PlantTruth": ("TruePressureA", "TruePressureB", "TrueVelocity", "TruePosition"),
    "PressureSensor": (CRC_SIGNAL, COUNTER_SIGNAL, "SensorStatus", "PressureA"),
    # J1939 network management and diagnostics (``ecu.j1939``, ``ecu.diagnostics``)
    "AddressClaimedECU": NAME_SIGNALS,
    "AddressClaimedActuator": NAME_SIGNALS,
    "CannotClaimAddress": NAME_SIGNALS,
    "RequestToECU": ("RequestedPGN",),
    "RequestGlobal": ("RequestedPGN",),
    "AcknowledgmentECU": ("ControlByte", "GroupFunctionValue", "AddressAcknowledged",
                          "AcknowledgedPGN"),
    "DM1": ("ProtectLampStatus", "AmberWarningLampStatus", "RedStopLampStatus",
            "MalfunctionIndicatorLampStatus", "FlashProtectLamp", "FlashAmberWarningLamp",
            "FlashRedStopLamp", "FlashMalfunctionIndicatorLamp", "DTC1_SPN_Low", "DTC1_FMI",
            "DTC1_SPN_High", "DTC1_OccurrenceCount", "DTC1_SPNConversionMethod"),
    "TP_CM_ECU": ("ControlByte", "TotalMessageSize", "TotalNumberOfPackets", "MaxPacketsPerCTS",
                  "PGNOfPacketedMessage"),
    "TP_DT_ECU": ("SequenceNumber", "PacketData"),
    "TP_CM_Connection": ("ControlByte", "ConnectionByte2", "ConnectionByte3", "ConnectionByte4",
                         "ConnectionByte5", "PGNOfPacketedMessage"),
}

#: Event-driven messages (J1939 network management): no GenMsgCycleTime.
EVENT_MESSAGES = frozenset({"AddressClaimedECU", "AddressClaimedActuator", "CannotClaimAddress",
                            "RequestToECU", "RequestGlobal", "AcknowledgmentECU", "TP_CM_ECU",
                            "TP_DT_ECU", "TP_CM_Connection"})

#: Messages that move the clutch and therefore must be E2E protected.
PROTECTED_MESSAGES = frozenset(
    {"ClutchPosition", "ValveCommand", "PositionRequest", "ClutchECUStatus", "PressureSensor"}
)

#: Which messages a production truck carries; the others are optional or simulation-only.
USE_PRODUCTION = "production"


class ContractError(ValueError):
    """The DBC file, or a value given to encode, breaks the bus contract."""


class FrameError(ValueError):
    """A received frame cannot be accepted: wrong length, bad CRC, unknown identifier."""


class CrcError(FrameError):
    """The CRC-8 of a protected frame does not match its payload."""


class RangeError(FrameError):
    """A received signal lies outside its DBC range; the message names the signal."""


def crc8_sae_j1850(data: bytes | bytearray, crc: int = 0xFF) -> int:
    """CRC-8 SAE J1850: polynomial 0x1D, initial 0xFF, final XOR 0xFF (AUTOSAR ``Crc_CalculateCRC8``).

    The check value over ``b"123456789"`` is 0x4B.
    """
    for byte in data:
        crc = _CRC8_TABLE[crc ^ byte]
    return crc ^ 0xFF


def _make_crc8_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


_CRC8_TABLE = _make_crc8_table()


def frame_bits_worst_case(dlc: int, extended: bool = True) -> int:
    """Bits on the wire for one classic CAN data frame, with worst-case bit stuffing.

    Extended (29-bit) frame: 67 + 8·DLC bits, of which 54 + 8·DLC (SOF .. CRC) are subject to
    stuffing, adding at most floor((54 + 8·DLC - 1) / 4) stuff bits. Standard (11-bit) frame:
    47 + 8·DLC bits, floor((34 + 8·DLC - 1) / 4) stuff bits. Includes the 3-bit interframe space.
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC must be 0..8, got {dlc}")
    fixed, stuffable = (67, 54) if extended else (47, 34)
    return fixed + 8 * dlc + (stuffable + 8 * dlc - 1) // 4


def frame_time_s(dlc: int, bitrate: float, extended: bool = True) -> float:
    """Time one frame occupies the wire at ``bitrate`` [bit/s], worst-case stuffing [s]."""
    return frame_bits_worst_case(dlc, extended) / bitrate


@dataclass(frozen=True)
class SignalLayout:
    """One little-endian signal, compiled from the DBC: raw = round((value - offset) / scale)."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    mask: int  # (1 << length) - 1
    #: the raw range the signal's bits hold
    raw_min: int = field(init=False)
    raw_max: int = field(init=False)
    #: half a raw step: a value at the range's edge may round to either side
    tolerance: float = field(init=False)

    def __post_init__(self) -> None:  # computed once: decode checks them on every frame
        object.__setattr__(self, "raw_min", -(1 << (self.length - 1)) if self.signed else 0)
        object.__setattr__(self, "raw_max",
                           (1 << (self.length - 1)) - 1 if self.signed else self.mask)
        object.__setattr__(self, "tolerance", 0.5 * abs(self.scale))

    @property
    def unit_text(self) -> str:
        """The unit as it follows a value in a message: " mm", or nothing when unitless."""
        return f" {self.unit}" if self.unit else ""


@dataclass(frozen=True)
class BusLoadRow:
    """Load one periodic message puts on the bus."""

    name: str
    frame_id: int
    dlc: int
    cycle_time_ms: int
    bits_per_frame: int
    use: str
    load: float  # fraction of the bus, 0..1


class MessageCodec:
    """Encoder / decoder of one message, compiled from its cantools definition."""

    def __init__(self, message: Message, use: str) -> None:
        self.message = message
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.dlc: int = message.length
        self.is_extended: bool = message.is_extended_frame
        self.cycle_time_ms: int | None = message.cycle_time
        self.use = use
        self.protected = self.name in PROTECTED_MESSAGES
        pgn = (self.frame_id >> 8) & 0x3FFFF
        self.data_id = bytes((pgn & 0xFF, (pgn >> 8) & 0xFF))
        # the CRC register after the data ID, which every frame of the message starts with
        self._crc_after_data_id = crc8_sae_j1850(self.data_id) ^ 0xFF
        self.signals: tuple[SignalLayout, ...] = tuple(
            SignalLayout(
                name=s.name,
                start=s.start,
                length=s.length,
                signed=s.is_signed,
                scale=float(s.scale),
                offset=float(s.offset),
                minimum=-math.inf if s.minimum is None else float(s.minimum),
                maximum=math.inf if s.maximum is None else float(s.maximum),
                unit=s.unit or "",
                mask=(1 << s.length) - 1,
            )
            for s in message.signals
        )
        self.signal_names = tuple(s.name for s in self.signals)
        self._payload = tuple(
            s for s in self.signals if s.name not in (CRC_SIGNAL,)
        )
        # decode's per-signal constants as plain tuples (attribute lookups cost more than
        # the bit arithmetic): name, start, mask, sign bit (0: unsigned), scale, offset,
        # scaled or not, the range with its half-step tolerance
        self._unpack = tuple(
            (sig.name, sig.start, sig.mask, (1 << (sig.length - 1)) if sig.signed else 0,
             sig.scale, sig.offset, sig.scale != 1 or sig.offset != 0,
             sig.minimum - sig.tolerance, sig.maximum + sig.tolerance, sig)
            for sig in self.signals)
        # encode's: name, is the counter, minimum, maximum, exact integer (scale 1, no
        # offset), offset, scale, raw range, mask, start, the layout
        self._pack = tuple(
            (sig.name, sig.name == COUNTER_SIGNAL, sig.minimum, sig.maximum,
             sig.scale == 1 and not sig.offset, sig.offset, sig.scale, sig.raw_min, sig.raw_max,
             sig.mask, sig.start, sig)
            for sig in self._payload)

    @property
    def cycle_s(self) -> float:
        """The message's cycle time (GenMsgCycleTime) [s]."""
        if not self.cycle_time_ms:
            raise ContractError(f"{self.name}: has no GenMsgCycleTime")
        return self.cycle_time_ms * 1e-3

    def encode(
        self,
        values: Mapping[str, int | float],
        counter: int | None = None,
        saturate: bool = False,
        check_range: bool = True,
    ) -> bytes:
        """Encode physical ``values`` (every signal except CRC and AliveCounter) to bytes.

        For a protected message ``counter`` (0..15) is required and the CRC is computed.
        A value outside the signal's [minimum, maximum] is an error naming the message and
        signal, unless ``saturate`` (for diagnostic frames whose estimates may leave the range)
        or not ``check_range`` (fault injection: a valid frame carrying an out-of-range value;
        the raw value must still fit the signal's bits).
        """
        raw_frame = 0
        for (name, is_counter, minimum, maximum, exact, offset, scale, raw_min, raw_max, mask,
             start, sig) in self._pack:
            if is_counter:
                if counter is None:
                    raise ContractError(f"{self.name}: an alive counter is required")
                # Any, not float: compiled (ecu.native), a float variable turns an int into a
                # float, and a 56-bit TP.DT payload or the name of a value in a message with it
                value: Any = counter % COUNTER_MODULO
            else:
                try:
                    value = values[name]
                except KeyError:
                    raise ContractError(
                        f"{self.name}: signal {name!r} is missing from the values to encode"
                    ) from None
            if not minimum <= value <= maximum:
                if saturate and not math.isnan(value):
                    value = min(max(value, minimum), maximum)
                elif check_range or not math.isfinite(value):
                    raise ContractError(
                        f"{self.name}.{name} = {value!r}{sig.unit_text} is outside "
                        f"[{minimum}, {maximum}]"
                    )
            if exact and isinstance(value, int):
                raw = value  # exact: a 56-bit TP.DT payload does not survive a float
            else:
                raw = round((value - offset) / scale)
                if check_range or saturate:  # a range edge may round one step past the bits
                    raw = min(max(raw, raw_min), raw_max)
            if not check_range and not raw_min <= raw <= raw_max:
                raise ContractError(
                    f"{self.name}.{name} = {value!r}{sig.unit_text} does not fit in "
                    f"{sig.length} bits")
            raw_frame |= (raw & mask) << start
        data = bytearray(raw_frame.to_bytes(self.dlc, "little"))
        if self.protected:
            data[0] = crc8_sae_j1850(data[1:], self._crc_after_data_id)
        return bytes(data)

    def decode(self, data: bytes | bytearray, check_crc: bool = True,
               check_range: bool = False) -> dict[str, int | float]:
        """Decode bytes to physical values (CRC and AliveCounter included, as integers).

        A signal of scale 1 and offset 0 is an int (exact: a 56-bit TP.DT payload does not
        survive a float), a scaled one a float; hence ``int | float``, which compiled code
        (``ecu.native``) keeps apart where a ``float`` would turn every int into a float.

        Raises FrameError when the length is not the DLC, CrcError when a protected frame's
        CRC does not match, RangeError (with ``check_range``) when a signal lies outside its
        DBC [minimum, maximum].
        """
        if len(data) != self.dlc:
            raise FrameError(f"{self.name}: {len(data)} data bytes, the DBC says {self.dlc}")
        if self.protected and check_crc:
            expected = crc8_sae_j1850(data[1:], self._crc_after_data_id)
            if data[0] != expected:
                raise CrcError(
                    f"{self.name}: CRC 0x{data[0]:02X} does not match the payload "
                    f"(expected 0x{expected:02X})"
                )
        raw_frame = int.from_bytes(data, "little")
        out: dict[str, int | float] = {}
        for name, start, mask, sign_bit, scale, offset, scaled, low, high, sig in self._unpack:
            raw = (raw_frame >> start) & mask
            if sign_bit and raw & sign_bit:
                raw -= sign_bit << 1
            value: Any = raw  # an int stays an int (compiled, a float variable would not)
            if scaled:
                value = raw * scale + offset
            if check_range and not low <= value <= high:
                raise RangeError(
                    f"{self.name}.{name} = {value:g}{sig.unit_text} is outside its DBC range "
                    f"[{sig.minimum:g}, {sig.maximum:g}]")
            out[name] = value
        return out


#: An alive-counter step this many frames beyond the time elapsed (in sender periods) is an
#: old counter, not frames lost: room for receive stamps bunched by a queue (a burst of
#: frames delayed together), not for a counter stepping back.
OLD_FRAME_MARGIN = 3


class AliveCounterMonitor:
    """Receiver side of the alive counter: how many frames were lost, or a repeat.

    ``update(counter)`` returns the number of frames missing since the last one (0 when the
    counter advanced by exactly 1), or -1 when the counter did not advance (a stale or
    repeated frame). The first frame after ``reset`` is always accepted.

    With the receive time ``t_s`` and the sender's ``period_s`` the gap is judged on the
    clock too, so that a gap of 16 frames or more is not taken for a repeat (nor 17 lost
    frames for 1): of the frame counts that the counter step allows (step, step + 16, ...),
    the one closest to the time elapsed in periods since the last frame received (stale
    ones included) is taken; a step of 0 is a repeat when less than half a counter cycle
    (8 periods) has passed since that frame. A step more than ``OLD_FRAME_MARGIN`` frames
    beyond the time elapsed is an old counter (a frame replayed, a counter stepping back):
    stale too, and the next frame is judged against the last good one; but a second such
    frame one period and one count after the first is a sender that restarted its counter,
    and the monitor follows it from there (one frame lost to the restart, not up to 15).
    """

    def __init__(self) -> None:
        self.last: int | None = None
        self.last_t: float | None = None
        self.lost = 0
        self.repeated = 0
        self.restarts = 0  # the sender's counter restarted (resynchronised)
        self._old: tuple[int, float] | None = None  # the last frame judged old

    def reset(self) -> None:
        self.last = None
        self.last_t = None
        self._old = None

    def update(self, counter: int, t_s: float | None = None, period_s: float | None = None) -> int:
        last, last_t = self.last, self.last_t
        if last is None:
            self._old = None
            self.last, self.last_t = counter, t_s
            return 0
        step = (counter - last) % COUNTER_MODULO
        # the time elapsed since the last frame received, in sender periods (repeats
        # included: a sender stuck on one counter stays a repeat however long it repeats)
        elapsed = ((t_s - last_t) / period_s if t_s is not None and last_t is not None
                   and period_s else None)
        if elapsed is not None and t_s is not None and period_s and step > elapsed + OLD_FRAME_MARGIN:
            # more frames than the clock allows since the last one: not a jump ahead but an
            # old counter again (a replayed or repeated frame, a counter stepping back by one
            # read as 15 lost frames 1 ms later): stale, and the sequence's head stays where
            # it was; unless these "old" frames count on by one each, twice: a sender that
            # restarted its counter (a reset TCU), resynchronised
            restarted = (self._old is not None and t_s - self._old[1] < 2.5 * period_s
                         and (counter - self._old[0]) % COUNTER_MODULO == 1)
            self._old = (counter, t_s)
            if not restarted:
                self.repeated += 1
                return -1
            self.restarts += 1
            self.last, self.last_t = counter, t_s
            self._old = None
            return 0
        self._old = None
        self.last, self.last_t = counter, t_s
        if elapsed is not None:
            if step == 0 and elapsed < COUNTER_MODULO / 2:
                self.repeated += 1
                return -1
            cycles = max(round((elapsed - step) / COUNTER_MODULO), 1 if step == 0 else 0)
            step += COUNTER_MODULO * cycles
        elif step == 0:
            self.repeated += 1
            return -1
        self.lost += step - 1
        return step - 1


class AliveCounter:
    """Sender side of the alive counter: 0, 1, ..., 15, 0, ..."""

    def __init__(self) -> None:
        self.value = -1

    def next(self) -> int:
        self.value = (self.value + 1) % COUNTER_MODULO
        return self.value


class BusContract:
    """The validated DBC: codecs by name and by frame identifier, and the bus load."""

    def __init__(self, path: Path | str = DBC_PATH) -> None:
        self.path = Path(path)
        try:
            database = cantools.database.load_file(str(self.path), strict=True)
        except (OSError, ValueError, cantools.database.Error) as exc:  # ValueError: the format
            raise ContractError(f"{self.path}: cannot load the DBC: {exc}") from exc
        if not isinstance(database, cantools.database.can.Database):
            raise ContractError(f"{self.path}: not a CAN database")
        self.database: cantools.database.can.Database = database
        self.default_bitrate = int(str(self._network_attribute("Baudrate", 500000)))
        self.codecs: dict[str, MessageCodec] = {}
        for message in self.database.messages:
            self.codecs[message.name] = MessageCodec(message, self._use_of(message))
        self._by_id = {c.frame_id: c for c in self.codecs.values()}
        # J1939 receivers match on PGN + source address; the priority bits may differ.
        self._by_id_no_priority = {c.frame_id & 0x03FFFFFF: c for c in self.codecs.values()}
        self.validate()

    def node_address(self, node: str) -> int:
        """A node's J1939 source address (the DBC's NmStationAddress of BU_ ``node``)."""
        for n in self.database.nodes:
            if n.name == node and n.dbc is not None and "NmStationAddress" in n.dbc.attributes:
                return int(n.dbc.attributes["NmStationAddress"].value)
        raise ContractError(f"{self.path}: node {node!r} has no NmStationAddress")

    def _network_attribute(self, name: str, default: object) -> object:
        attrs = self.database.dbc.attributes if self.database.dbc else {}
        return attrs[name].value if name in attrs else default

    def _use_of(self, message: Message) -> str:
        attrs = message.dbc.attributes if message.dbc else {}
        if "ClutchUse" not in attrs:
            return USE_PRODUCTION
        value = attrs["ClutchUse"].value
        if isinstance(value, int):
            definition = self.database.dbc.attribute_definitions["ClutchUse"]  # type: ignore[union-attr]
            return str(definition.choices[value])
        return str(value)

    def validate(self) -> None:
        """Check the contract once; every problem is named with the message and signal."""
        problems: list[str] = []
        for name, signal_names in EXPECTED_MESSAGES.items():
            codec = self.codecs.get(name)
            if codec is None:
                problems.append(f"message {name} is missing")
                continue
            missing = [s for s in signal_names if s not in codec.signal_names]
            if missing:
                problems.append(f"{name}: signals {missing} are missing")
        for codec in self.codecs.values():
            msg = codec.message
            where = f"{codec.name} (0x{codec.frame_id:08X})"
            if not msg.is_extended_frame or msg.protocol != "j1939":
                problems.append(f"{where}: must be a J1939 (VFrameFormat J1939PG) 29-bit frame")
            if not msg.cycle_time and codec.name not in EVENT_MESSAGES:
                problems.append(f"{where}: GenMsgCycleTime is missing")
            if not msg.comment:
                problems.append(f"{where}: has no comment")
            if not 0 < codec.dlc <= 8:
                problems.append(f"{where}: DLC {codec.dlc} is not classic CAN")
            for sig, cs in zip(codec.signals, msg.signals, strict=True):
                swhere = f"{codec.name}.{sig.name}"
                if cs.byte_order != "little_endian":
                    problems.append(f"{swhere}: must be little-endian (Intel)")
                if not cs.comment:
                    problems.append(f"{swhere}: has no comment")
                if cs.minimum is None or cs.maximum is None:
                    problems.append(f"{swhere}: has no range")
                    continue
                if cs.is_float:
                    problems.append(f"{swhere}: float signals are not supported")
                raw_lo = -(1 << (sig.length - 1)) if sig.signed else 0
                raw_hi = (1 << (sig.length - 1)) - 1 if sig.signed else (1 << sig.length) - 1
                lo, hi = sorted((raw_lo * sig.scale + sig.offset, raw_hi * sig.scale + sig.offset))
                eps = 1e-9 * max(1.0, abs(lo), abs(hi))
                if not (lo - eps <= sig.minimum <= sig.maximum <= hi + eps):
                    problems.append(
                        f"{swhere}: range [{sig.minimum}, {sig.maximum}] is not representable "
                        f"in {sig.length} bits (raw range gives [{lo}, {hi}])"
                    )
                if sig.start + sig.length > 8 * codec.dlc:
                    problems.append(f"{swhere}: does not fit in {codec.dlc} bytes")
            if codec.protected:
                layout = {s.name: (s.start, s.length) for s in codec.signals}
                if layout.get(CRC_SIGNAL) != (0, 8) or layout.get(COUNTER_SIGNAL) != (8, 4):
                    problems.append(
                        f"{where}: a protected frame needs CRC at bits 0..7 and "
                        f"AliveCounter at bits 8..11"
                    )
        if problems:
            raise ContractError(f"{self.path}: " + "; ".join(problems))

    def __getitem__(self, name: str) -> MessageCodec:
        try:
            return self.codecs[name]
        except KeyError:
            raise ContractError(f"{self.path}: no message named {name!r}") from None

    def by_frame_id(self, frame_id: int) -> MessageCodec | None:
        """The codec of a received identifier (exact, else same PGN and source address)."""
        codec = self._by_id.get(frame_id)
        if codec is None:
            codec = self._by_id_no_priority.get(frame_id & 0x03FFFFFF)
        return codec

    def encode(
        self,
        name: str,
        values: Mapping[str, int | float],
        counter: int | None = None,
        saturate: bool = False,
    ) -> bytes:
        return self[name].encode(values, counter, saturate)

    def decode(self, name: str, data: bytes | bytearray) -> dict[str, int | float]:
        return self[name].decode(data)

    def bus_load(
        self, bitrate: float | None = None, uses: Iterable[str] | None = None
    ) -> list[BusLoadRow]:
        """Load of each periodic message on a bus of ``bitrate`` [bit/s], worst-case stuffing.

        load = bits_per_frame · (1000 / cycle_time_ms) / bitrate.
        """
        rate = float(bitrate or self.default_bitrate)
        wanted = set(uses) if uses is not None else None
        rows = []
        for codec in sorted(self.codecs.values(), key=lambda c: c.frame_id):
            if not codec.cycle_time_ms or (wanted is not None and codec.use not in wanted):
                continue
            bits = frame_bits_worst_case(codec.dlc, codec.is_extended)
            rows.append(
                BusLoadRow(
                    name=codec.name,
                    frame_id=codec.frame_id,
                    dlc=codec.dlc,
                    cycle_time_ms=codec.cycle_time_ms,
                    bits_per_frame=bits,
                    use=codec.use,
                    load=bits * 1000.0 / codec.cycle_time_ms / rate,
                )
            )
        return rows


@lru_cache(maxsize=4)
def load_contract(path: str | None = None) -> BusContract:
    """The validated contract (the packaged ``clutch.dbc`` by default), loaded once."""
    return BusContract(path or DBC_PATH)

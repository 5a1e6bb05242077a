"""J1939-73 DM1 (active diagnostic trouble codes) from the ECU's fault flags: pure, clock-free.

A DTC is a suspect parameter number (SPN: *what*) with a failure mode identifier (FMI: *how*).
The SPNs are in J1939's proprietary range (520192-524287); each names one input or function
of the ECU, and each fault flag of ``ecu.safety`` is one DTC:

======================  =======  ===  ==================================================
fault flag              SPN      FMI  J1939-73 meaning of the FMI
======================  =======  ===  ==================================================
POSITION_TIMEOUT        520192   9    abnormal update rate
POSITION_E2E            520192   19   received network data in error
IMPLAUSIBLE_POSITION    520192   2    data erratic, intermittent or incorrect
SENSOR_STATUS           520192   12   bad intelligent device or component
REQUEST_TIMEOUT         520193   9    abnormal update rate
REQUEST_E2E             520193   19   received network data in error
REQUEST_INVALID         520193   0    above the normal operational range
NOT_FOLLOWING           520194   7    mechanical system not responding
ESTIMATE_DIVERGED       520195   31   condition exists
INTERNAL                520196   12   bad intelligent device or component
PRESSURE_SENSOR         520197   2    data erratic, intermittent or incorrect
TRANSMIT                520198   31   condition exists
AIR_LEAK                520199   31   condition exists
NO_RESPONSE             520192   10   abnormal rate of change
======================  =======  ===  ==================================================

SPN 520192 is the piston position input (ClutchPosition), 520193 the position request
(PositionRequest), 520194 the actuator's motion against the valve commands, 520195 the
observer's estimate, 520196 the ECU itself, 520197 the chamber A pressure sensor, 520198 the
ECU's transmission, 520199 the air of chamber A (its exhaust valve, line and seal).
ADDRESS_LOST has no DTC: a node without an address sends no DM1.

Active: a DTC is active while its flag is set in the ECU's fault flags, and for
``hold_s`` (1 s) after the flag was last seen, so that a fault of one frame (a bad CRC) is
carried by at least one periodic DM1. The occurrence count (7 bits, at most 126) counts
the DTC's inactive -> active changes since the ECU started.

Lamps: amber warning while any DTC is active; red stop while a latched fault keeps the ECU
disarmed (until the next Enable 0 -> 1 edge; after NO_RESPONSE, one after the reading
moved); protect and malfunction-indicator lamps off; no flashing.

When: every ``period_s`` (1 s) and at once when the set of active DTCs changes. No active
DTC: lamps off and the empty DTC (SPN 0, FMI 0, count 0) in one frame; one DTC: one frame;
more: 2 + 4n bytes, which ``ecu.j1939`` sends as a BAM.
"""

from __future__ import annotations

from dataclasses import dataclass

from ecu.contract import BusContract, MessageCodec
from ecu.safety import Fault

LAMP_OFF, LAMP_ON = 0, 1
NO_FLASH = 3
OCCURRENCE_MAX = 126  # 127 = not available

SPN_POSITION = 520192
SPN_REQUEST = 520193
SPN_ACTUATOR_MOTION = 520194
SPN_ESTIMATE = 520195
SPN_ECU = 520196
SPN_PRESSURE_SENSOR = 520197
SPN_TRANSMIT = 520198
SPN_CHAMBER_A_AIR = 520199


@dataclass(frozen=True, order=True)
class Dtc:
    spn: int
    fmi: int


#: Each fault flag's DTC (the table of the module doc).
DTC_OF_FAULT: dict[Fault, Dtc] = {
    Fault.POSITION_TIMEOUT: Dtc(SPN_POSITION, 9),
    Fault.POSITION_E2E: Dtc(SPN_POSITION, 19),
    Fault.IMPLAUSIBLE_POSITION: Dtc(SPN_POSITION, 2),
    Fault.SENSOR_STATUS: Dtc(SPN_POSITION, 12),
    Fault.REQUEST_TIMEOUT: Dtc(SPN_REQUEST, 9),
    Fault.REQUEST_E2E: Dtc(SPN_REQUEST, 19),
    Fault.REQUEST_INVALID: Dtc(SPN_REQUEST, 0),
    Fault.NOT_FOLLOWING: Dtc(SPN_ACTUATOR_MOTION, 7),
    Fault.ESTIMATE_DIVERGED: Dtc(SPN_ESTIMATE, 31),
    Fault.INTERNAL: Dtc(SPN_ECU, 12),
    Fault.PRESSURE_SENSOR: Dtc(SPN_PRESSURE_SENSOR, 2),
    Fault.TRANSMIT: Dtc(SPN_TRANSMIT, 31),
    Fault.AIR_LEAK: Dtc(SPN_CHAMBER_A_AIR, 31),
    Fault.NO_RESPONSE: Dtc(SPN_POSITION, 10),
}
# the same as plain integers: the DM1 reporter looks at the flags every tick, and IntFlag
# arithmetic costs a microsecond an operation
_DTC_OF_BIT = tuple((int(fault), dtc) for fault, dtc in DTC_OF_FAULT.items())
_DTC_BITS = sum(bit for bit, _ in _DTC_OF_BIT)


@dataclass(frozen=True)
class ActiveDtc:
    spn: int
    fmi: int
    occurrences: int


@dataclass(frozen=True)
class Dm1:
    """One DM1 as decoded: lamp states and the active DTCs (empty: none active)."""

    amber_warning: int
    red_stop: int
    protect: int
    malfunction_indicator: int
    dtcs: tuple[ActiveDtc, ...]


def encode_dm1(codec: MessageCodec, amber: int, red: int, dtcs: list[ActiveDtc]) -> bytes:
    """DM1 bytes through the DBC's DM1 message: 8 bytes for 0 or 1 DTC, else 2 + 4n; each
    further DTC has the 4-byte layout of DTC1."""
    lamps = {"ProtectLampStatus": LAMP_OFF, "AmberWarningLampStatus": amber,
             "RedStopLampStatus": red, "MalfunctionIndicatorLampStatus": LAMP_OFF,
             "FlashProtectLamp": NO_FLASH, "FlashAmberWarningLamp": NO_FLASH,
             "FlashRedStopLamp": NO_FLASH, "FlashMalfunctionIndicatorLamp": NO_FLASH}

    def frame(d: ActiveDtc) -> bytes:
        return codec.encode({**lamps, "DTC1_SPN_Low": d.spn & 0xFFFF, "DTC1_FMI": d.fmi,
                             "DTC1_SPN_High": d.spn >> 16, "DTC1_OccurrenceCount": d.occurrences,
                             "DTC1_SPNConversionMethod": 0})

    if len(dtcs) <= 1:  # one frame: the DTC, or the empty one (SPN 0, FMI 0, count 0)
        return frame(dtcs[0] if dtcs else ActiveDtc(0, 0, 0))[:6] + b"\xff\xff"
    first = frame(dtcs[0])
    return first[:6] + b"".join(frame(d)[2:6] for d in dtcs[1:])


def decode_dm1(codec: MessageCodec, payload: bytes) -> Dm1:
    """A DM1 payload (one frame, or a BAM's 2 + 4n bytes) through the DBC's DM1 message."""
    if len(payload) < 6:
        raise ValueError(f"DM1: {len(payload)} bytes, at least 6 needed")
    head = codec.decode(payload[:8].ljust(8, b"\xff"))
    dtcs = []
    for k in range(2, len(payload) - 3, 4):
        v = codec.decode(payload[:2] + payload[k:k + 4] + b"\xff\xff")
        spn = int(v["DTC1_SPN_Low"]) + (int(v["DTC1_SPN_High"]) << 16)
        if spn == 0 and int(v["DTC1_FMI"]) == 0:
            continue  # the empty DTC of "no active fault"
        dtcs.append(ActiveDtc(spn, int(v["DTC1_FMI"]), int(v["DTC1_OccurrenceCount"])))
    return Dm1(int(head["AmberWarningLampStatus"]), int(head["RedStopLampStatus"]),
               int(head["ProtectLampStatus"]), int(head["MalfunctionIndicatorLampStatus"]),
               tuple(dtcs))


class Dm1Reporter:
    """Which DTCs are active, and when a DM1 is due (see the module doc)."""

    def __init__(self, contract: BusContract, period_s: float | None = None,
                 hold_s: float = 1.0) -> None:
        self.codec = contract["DM1"]
        self.period_s = period_s or self.codec.cycle_s
        self.hold_s = hold_s
        self._last_seen: dict[Dtc, float] = {}
        self.occurrences: dict[Dtc, int] = {}
        self.active: tuple[Dtc, ...] = ()
        self._sent_active: tuple[Dtc, ...] | None = None
        self._next_due: float | None = None
        self.red = False
        self.sent = 0

    def observe(self, t_s: float, flags: int, latched: int) -> None:
        """The fault flags at ``t_s``; ``latched``: the flags that keep the ECU disarmed."""
        flags, latched = int(flags) & _DTC_BITS, int(latched)
        if flags:
            for bit, dtc in _DTC_OF_BIT:
                if flags & bit:
                    self._last_seen[dtc] = t_s
        if self._last_seen:
            active = tuple(sorted(d for d, seen in self._last_seen.items()
                                  if t_s - seen < self.hold_s - 1e-9))
            for dtc in set(active) - set(self.active):
                self.occurrences[dtc] = min(self.occurrences.get(dtc, 0) + 1, OCCURRENCE_MAX)
            self.active = active
        self.red = bool(latched & _DTC_BITS)

    def due(self, t_s: float) -> bool:
        """A DM1 is due: the first, the periodic one, or the active set changed."""
        return (self._next_due is None or t_s >= self._next_due - 1e-9
                or self.active != self._sent_active)

    def payload(self) -> bytes:
        """The DM1 of the active DTCs now."""
        dtcs = [ActiveDtc(d.spn, d.fmi, self.occurrences[d]) for d in self.active]
        return encode_dm1(self.codec, LAMP_ON if dtcs else LAMP_OFF,
                          LAMP_ON if self.red and dtcs else LAMP_OFF, dtcs)

    def sent_at(self, t_s: float) -> None:
        self._sent_active = self.active
        self._next_due = t_s + self.period_s
        self.sent += 1

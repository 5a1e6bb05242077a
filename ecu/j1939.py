"""SAE J1939 network management for any clock-free node: address claim (J1939-81), Request and
Acknowledgment (J1939-21), and the transport protocol (J1939-21: BAM to global, RTS/CTS to one
address) for parameter groups longer than 8 bytes.

``J1939Node`` stands between a node (``EcuNode``, ``PlantNode``) and the bus; the node keeps
its frames, times and safety, the wrapper the network's rules:

* **Address claim.** At its first call it sends Address Claimed (PGN 60928, to global, its
  64-bit NAME) for its preferred address. The node's own traffic starts once the claim has
  stood ``claim_wait_s(address)``: 250 ms for the self-configurable addresses 128-247
  (J1939-81); 1 ms for the others, which J1939-81 lets start at once (the claim must reach
  the bus before the node's 1 ms frames, which win arbitration over it). A claim of its
  address by another NAME is contended: the numerically lower NAME wins. Winning, it
  claims again. Losing, a node that is not arbitrary-address capable sends Cannot Claim
  (PGN 60928 from the null address 254) and transmits nothing else from then on (the ECU's
  valves close at the actuator's own command timeout, and the ECU latches
  ``ADDRESS_LOST``); a capable one claims the next address of its configured range that no
  other node holds, or Cannot Claim when none is left. A Request for PGN 60928 (global or
  to its address) is answered with Address Claimed, or Cannot Claim once the address is
  lost.
* **Requests.** A Request (PGN 59904) for a parameter group the node supports
  (``on_request(pgn, t)`` of the wrapped node, e.g. DM1) is answered; one the node does not
  support, directed at its address, gets a NACK (Acknowledgment PGN 59392, control byte 1,
  to global, with the requester's address and the PGN); a global request for it gets none.
* **Destination.** A PDU1 frame (PF < 240) for another destination is not for this node.
* **Source address.** Every frame the node sends goes out from its claimed address.
* **Transport.** A frame longer than 8 bytes goes out as a BAM: TP.CM (PGN 60416, control
  32, size, packets, PGN) and then the TP.DT packets (PGN 60160) 50 ms apart (J1939-21
  allows 50-200 ms), priority 7, the last packet padded with 0xFF. The answer to a Request
  directed at the node goes to the requester in a connection-mode session instead: RTS
  (control 16) to it, the packets it clears with its CTS one per tick, until its End of
  Message Acknowledgment (``TransportTransmitter``: the timeouts and aborts). One session
  at a time; a newer frame of the same PGN and destination waiting for the transport
  replaces the older one.

``BamReassembler`` and ``ConnectionReceiver`` are the receiving sides, for clients and tests.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from enum import Enum

from ecu.contract import NAME_SIGNALS, BusContract, Frame, FrameError, MessageCodec
from ecu.runner import Node, NodeHalt

log = logging.getLogger("ecu.j1939")

GLOBAL_ADDRESS = 255
NULL_ADDRESS = 254
PGN_ACKNOWLEDGMENT = 0xE800   # 59392
PGN_REQUEST = 0xEA00          # 59904
PGN_TP_DT = 0xEB00            # 60160
PGN_TP_CM = 0xEC00            # 60416
PGN_ADDRESS_CLAIMED = 0xEE00  # 60928
PGN_DM1 = 0xFECA              # 65226
TP_CM_RTS = 16
TP_CM_CTS = 17
TP_CM_EOMA = 19
TP_CM_BAM = 32
TP_CM_ABORT = 255
ABORT_RESOURCES = 2            # J1939-21 Connection Abort reasons
ABORT_TIMEOUT = 3
ABORT_CTS_DURING_TRANSFER = 4
ABORT_BAD_SEQUENCE = 7
ACK_NACK = 1
PRIORITY_NM = 6
PRIORITY_TP = 7
BAM_PACKET_INTERVAL_S = 0.05  # J1939-21: 50..200 ms between the packets of a BAM
BAM_RECEIVE_TIMEOUT_S = 0.75  # J1939-21 T1: a receiver drops a BAM after this gap
CTS_TIMEOUT_S = 1.25          # J1939-21 T3: the originator waits this long for a CTS or EOMA
HOLD_TIMEOUT_S = 1.05         # J1939-21 T4: ... and this long after a CTS that holds
CLAIM_WAIT_S = 0.25           # J1939-81: how long a claim of 128..247 must stand
CLAIM_LEAD_S = 0.001          # the claim goes to the bus ahead of the node's other frames


def pgn_of(frame_id: int) -> int:
    """The parameter group number of a 29-bit identifier (PDU1: without the destination)."""
    pgn = (frame_id >> 8) & 0x3FFFF
    if (pgn >> 8) & 0xFF < 240:
        pgn &= 0x3FF00
    return pgn


def destination_of(frame_id: int) -> int:
    """The destination address of a PDU1 frame (PF < 240); GLOBAL_ADDRESS for PDU2."""
    if (frame_id >> 16) & 0xFF < 240:
        return (frame_id >> 8) & 0xFF
    return GLOBAL_ADDRESS


def make_frame_id(priority: int, pgn: int, source: int, destination: int = GLOBAL_ADDRESS) -> int:
    """29-bit identifier: priority (3 bits), PGN (18 bits; PDU1: PS = destination), source."""
    if (pgn >> 8) & 0xFF < 240:
        pgn = (pgn & 0x3FF00) | destination
    return ((priority & 7) << 26) | (pgn << 8) | (source & 0xFF)


def with_source(frame_id: int, source: int) -> int:
    return (frame_id & ~0xFF) | source


def claim_wait_s(address: int) -> float:
    """How long a claim must stand before other traffic: 250 ms for the self-configurable
    addresses 128-247 (J1939-81); the others may start at once, which here is one sample
    period (1 ms) later, so that the claim wins the bus ahead of the node's 1 ms frames,
    whose priority is higher."""
    return CLAIM_WAIT_S if 128 <= address <= 247 else CLAIM_LEAD_S


#: NAME fields (J1939-81) in bit order: (field, first bit, bits).
NAME_LAYOUT: tuple[tuple[str, int, int], ...] = (
    ("identity_number", 0, 21), ("manufacturer_code", 21, 11), ("ecu_instance", 32, 3),
    ("function_instance", 35, 5), ("function", 40, 8), ("vehicle_system", 49, 7),
    ("vehicle_system_instance", 56, 4), ("industry_group", 60, 3),
    ("arbitrary_address_capable", 63, 1),
)


@dataclass(frozen=True)
class J1939Name:
    """A node's 64-bit J1939 NAME (J1939-81); the numerically lower NAME wins an address.

    ``manufacturer_code`` is assigned by SAE (0 here is a placeholder: set yours);
    ``industry_group`` 1 is on-highway equipment; ``function`` and ``vehicle_system`` are
    codes of J1939's function tables (the defaults are this project's choice: check them
    against the tables your vehicle uses). Bit 48 is reserved (0).
    """

    identity_number: int
    manufacturer_code: int = 0
    ecu_instance: int = 0
    function_instance: int = 0
    function: int = 3
    vehicle_system: int = 0
    vehicle_system_instance: int = 0
    industry_group: int = 1
    arbitrary_address_capable: bool = False

    def __post_init__(self) -> None:
        for name, _, bits in NAME_LAYOUT:
            value = int(getattr(self, name))
            if not 0 <= value < 1 << bits:
                raise ValueError(f"J1939 NAME field {name} = {value} does not fit in {bits} "
                                 f"bits (0..{(1 << bits) - 1})")

    @property
    def value(self) -> int:
        """The NAME as one 64-bit integer (sent least significant byte first)."""
        return sum(int(getattr(self, name)) << first for name, first, _ in NAME_LAYOUT)

    @classmethod
    def from_value(cls, value: int) -> J1939Name:
        kw = {name: (value >> first) & ((1 << bits) - 1) for name, first, bits in NAME_LAYOUT}
        kw["arbitrary_address_capable"] = bool(kw["arbitrary_address_capable"])
        return cls(**kw)  # type: ignore[arg-type]

    def signals(self) -> dict[str, int | float]:
        """The NAME as the DBC's AddressClaimed signals."""
        return {sig: int(getattr(self, name))
                for sig, (name, _, _) in zip(NAME_SIGNALS, NAME_LAYOUT, strict=True)}

    @classmethod
    def from_signals(cls, values: dict[str, int | float]) -> J1939Name:
        kw = {name: int(values[sig])
              for sig, (name, _, _) in zip(NAME_SIGNALS, NAME_LAYOUT, strict=True)}
        kw["arbitrary_address_capable"] = bool(kw["arbitrary_address_capable"])
        return cls(**kw)  # type: ignore[arg-type]

    def __str__(self) -> str:
        return f"0x{self.value:016X}"


@dataclass(frozen=True)
class J1939Config:
    """A node's J1939 identity: NAME, preferred address, and the addresses an arbitrary-
    address-capable node may move to (default the self-configurable 128..247)."""

    name: J1939Name
    preferred_address: int
    address_range: tuple[int, int] = (128, 247)

    def __post_init__(self) -> None:
        if not 0 <= self.preferred_address <= 253:
            raise ValueError(f"J1939 address {self.preferred_address} is not a node address "
                             f"(0..253; 254 is null, 255 global)")
        lo, hi = self.address_range
        if not 0 <= lo <= hi <= 253:
            raise ValueError(f"J1939 address range {lo}..{hi} must lie within 0..253")


#: The DBC node of each role, and its default NAME (identity numbers are placeholders: a
#: serial number per device on a real network).
DEFAULT_NAMES: dict[str, tuple[str, J1939Name]] = {
    "ecu": ("ClutchECU", J1939Name(identity_number=1, function=3)),
    "actuator": ("ClutchActuator", J1939Name(identity_number=2, function=3, function_instance=1)),
}


def default_config(contract: BusContract, role: str) -> J1939Config:
    """The J1939 identity of ``role`` ("ecu", "actuator"): the DBC's address, the default NAME."""
    node, name = DEFAULT_NAMES[role]
    return J1939Config(name, contract.node_address(node))


class ClaimState(Enum):
    IDLE = "idle"            # nothing sent yet
    CLAIMING = "claiming"    # Address Claimed sent, waiting for it to stand
    CLAIMED = "claimed"
    LOST = "lost"            # Cannot Claim: transmits nothing else


class AddressClaim:
    """The J1939-81 address claim of one node, clock-free: frames and times in, frames out."""

    def __init__(self, config: J1939Config, encode_name: Callable[[J1939Name], bytes]) -> None:
        self.config = config
        self.name = config.name
        self._encode_name = encode_name
        self.address = config.preferred_address
        self.state = ClaimState.IDLE
        self.claimed_at = -math.inf
        self.others: dict[int, int] = {}    # address -> NAME value claimed by another node
        self.lost_to: J1939Name | None = None
        self.losses = 0                     # addresses lost (moved or given up)
        self.claims_sent = 0

    def _claimed(self, source: int) -> Frame:
        self.claims_sent += 1
        return make_frame_id(PRIORITY_NM, PGN_ADDRESS_CLAIMED, source), self._encode_name(self.name)

    def _claim(self, t_s: float) -> list[Frame]:
        self.state = ClaimState.CLAIMING
        self.claimed_at = t_s
        return [self._claimed(self.address)]

    def start(self, t_s: float) -> list[Frame]:
        return self._claim(t_s)

    def update(self, t_s: float) -> None:
        if self.state is ClaimState.CLAIMING and t_s >= self.claimed_at + claim_wait_s(self.address) - 1e-9:
            self.state = ClaimState.CLAIMED

    def may_transmit(self, t_s: float) -> bool:
        if self.state is ClaimState.CLAIMING:
            self.update(t_s)
        return self.state is ClaimState.CLAIMED

    def on_claim(self, source: int, name: J1939Name, t_s: float) -> list[Frame]:
        """Another node's Address Claimed (or Cannot Claim, source 254)."""
        if source == NULL_ADDRESS:
            return []
        self.others[source] = name.value
        if source != self.address or self.state in (ClaimState.IDLE, ClaimState.LOST):
            return []
        if self.name.value < name.value:  # ours is lower: we keep it and say so again
            return [self._claimed(self.address)]
        if name.value == self.name.value:  # a node never hears its own frames: a twin
            log.error("J1939: another node claims address %d (0x%02X) with our own NAME %s: "
                      "NAMEs must be unique (set --name-identity-number); giving the address "
                      "up", self.address, self.address, name)
        self.losses += 1
        self.lost_to = name
        if self.name.arbitrary_address_capable:
            lo, hi = self.config.address_range
            span = hi - lo + 1
            start = (self.address - lo + 1) % span if lo <= self.address <= hi else 0
            for i in range(span):
                candidate = lo + (start + i) % span
                if candidate != self.address and candidate not in self.others:
                    log.warning("J1939 address %d (0x%02X) lost to NAME %s: claiming %d (0x%02X)",
                                self.address, self.address, name, candidate, candidate)
                    self.address = candidate
                    return self._claim(t_s)
        log.error("J1939 address %d (0x%02X) lost to NAME %s (lower than ours, %s): Cannot "
                  "Claim sent, transmitting nothing more", self.address, self.address, name,
                  self.name)
        self.state = ClaimState.LOST
        return [self._cannot_claim()]

    def _cannot_claim(self) -> Frame:
        return (make_frame_id(PRIORITY_NM, PGN_ADDRESS_CLAIMED, NULL_ADDRESS),
                self._encode_name(self.name))

    def on_request(self) -> list[Frame]:
        """A Request for Address Claimed: our claim, Cannot Claim once lost, nothing while a
        claim is still waiting to stand."""
        if self.state is ClaimState.CLAIMED:
            return [self._claimed(self.address)]
        if self.state is ClaimState.LOST:
            return [self._cannot_claim()]
        return []


def connection_frame(codec: MessageCodec, source: int, destination: int, control: int, pgn: int,
                     byte2: int = 255, byte3: int = 255, byte4: int = 255) -> Frame:
    """A TP.CM frame of a connection-mode session in the ``TP_CM_Connection`` layout (CTS,
    End of Message Acknowledgment, Connection Abort), priority 7, bytes not given 0xFF."""
    data = codec.encode({"ControlByte": control, "ConnectionByte2": byte2,
                         "ConnectionByte3": byte3, "ConnectionByte4": byte4,
                         "ConnectionByte5": 255, "PGNOfPacketedMessage": pgn})
    return make_frame_id(PRIORITY_TP, PGN_TP_CM, source, destination), data


@dataclass
class _TransportSession:
    """One parameter group on its way out: a BAM (``destination`` global) or a
    connection-mode session with ``destination``."""

    pgn: int
    source: int
    destination: int
    packets: list[bytes]        # the TP.DT payloads, sequence number k + 1 at k
    next_index: int = 0         # the next packet to send
    window_end: int = 0         # connection mode: the packets before this one are cleared
    next_packet_s: float = 0.0  # BAM: not before this time
    deadline_s: float = math.inf  # connection mode: abort if the receiver is silent till then

    @property
    def broadcast(self) -> bool:
        return self.destination == GLOBAL_ADDRESS


class TransportTransmitter:
    """Sends parameter groups longer than 8 bytes with the J1939-21 transport protocol, one
    session at a time: to global as a BAM (TP.CM 32, then the packets ``interval_s``
    apart), to one address as a connection-mode session (TP.CM RTS 16; the receiver's CTS
    17 says how many packets from which one, each sent one per tick; its End of Message
    Acknowledgment 19 ends the session; a Connection Abort 255 from it ends it too).

    J1939-21's timeouts of the originator: no CTS or acknowledgment within
    ``CTS_TIMEOUT_S`` (T3) of the RTS or of the last packet cleared, or no CTS within
    ``HOLD_TIMEOUT_S`` (T4) of a CTS of 0 packets (hold the connection open), aborts the
    session with reason 3 (timeout). A CTS while cleared packets are still going out aborts
    it with reason 4; a CTS naming no packet of the message (0, or beyond the last) with
    reason 7. A CTS, acknowledgment or abort of no open session is ignored (counted).

    A frame of 8 bytes or less of a PGN whose session is under way waits for it (so that a
    receiver never gets an older DM1 after a newer one); the waiting frame of a PGN and
    destination is replaced by a newer one. A session is dropped when the node's address
    changes under it (its packets belong to an announcement from another address).
    """

    def __init__(self, contract: BusContract, interval_s: float = BAM_PACKET_INTERVAL_S) -> None:
        self.cm_codec = contract["TP_CM_ECU"]
        self.dt_codec = contract["TP_DT_ECU"]
        self.connection_codec = contract["TP_CM_Connection"]
        self.interval_s = interval_s
        self._session: _TransportSession | None = None
        # (pgn, destination) -> (frame id, payload)
        self._waiting: dict[tuple[int, int], tuple[int, bytes]] = {}
        self.counters = {"bam_sessions": 0, "bam_aborted": 0, "rts_sessions": 0,
                       "rts_completed": 0, "rts_aborted": 0, "rts_refused": 0, "tp_stray": 0}

    @property
    def busy(self) -> bool:
        return self._session is not None

    def send(self, frame_id: int, payload: bytes, t_s: float, source: int,
             destination: int = GLOBAL_ADDRESS) -> list[Frame]:
        """The frame (``frame_id`` with the node's source address) as it goes out now: at
        once, as the start of a session (to ``destination`` when longer than 8 bytes), or
        later."""
        pgn = pgn_of(frame_id)
        if self._session is not None and (len(payload) > 8 or self._session.pgn == pgn):
            self._waiting.pop((pgn, destination), None)
            self._waiting[(pgn, destination)] = (frame_id, payload)
            return []
        if len(payload) <= 8:
            return [(with_source(frame_id, source), payload)]
        return self._start(pgn, payload, t_s, source, destination)

    def _start(self, pgn: int, payload: bytes, t_s: float, source: int,
               destination: int) -> list[Frame]:
        n = math.ceil(len(payload) / 7)
        if not 9 <= len(payload) <= 1785:
            raise FrameError(f"transport of PGN {pgn}: {len(payload)} bytes (9..1785 allowed)")
        padded = payload + b"\xff" * (7 * n - len(payload))
        packets = [self.dt_codec.encode({"SequenceNumber": k + 1, "PacketData": int.from_bytes(
            padded[7 * k:7 * k + 7], "little")}) for k in range(n)]
        session = _TransportSession(pgn, source, destination, packets)
        if session.broadcast:
            session.window_end = n
            session.next_packet_s = t_s + self.interval_s
            self.counters["bam_sessions"] += 1
        else:
            session.deadline_s = t_s + CTS_TIMEOUT_S
            self.counters["rts_sessions"] += 1
        self._session = session
        cm = self.cm_codec.encode({"ControlByte": TP_CM_BAM if session.broadcast else TP_CM_RTS,
                                   "TotalMessageSize": len(payload), "TotalNumberOfPackets": n,
                                   "MaxPacketsPerCTS": 255, "PGNOfPacketedMessage": pgn})
        return [(make_frame_id(PRIORITY_TP, PGN_TP_CM, source, destination), cm)]

    def _abort(self, session: _TransportSession, reason: int) -> Frame:
        self._session = None
        self.counters["rts_aborted"] += 1
        return connection_frame(self.connection_codec, session.source, session.destination,
                                TP_CM_ABORT, session.pgn, reason)

    def on_connection(self, frame_id: int, data: bytes, t_s: float) -> list[Frame]:
        """A TP.CM frame to this node (``frame_id``'s destination is its address): the CTS,
        End of Message Acknowledgment or Connection Abort of the receiver of its session, or
        an RTS of a node that would send it a long message. The node takes no parameter group
        longer than 8 bytes, so an RTS is refused at once with a Connection Abort, reason 2
        (the reason the Linux kernel's J1939 stack gives for a message it cannot take),
        rather than left to the sender's T3 of 1.25 s; a session of the node's own goes on."""
        s = self._session
        try:  # a PGN with its 6 reserved bits set is out of range: malformed, not answered
            v = self.connection_codec.decode(data, check_range=True)
        except FrameError:  # a length or a PGN that no session has
            self.counters["tp_stray"] += 1
            return []
        control = int(v["ControlByte"])
        if control == TP_CM_RTS:
            self.counters["rts_refused"] += 1
            return [connection_frame(self.connection_codec, destination_of(frame_id),
                                     frame_id & 0xFF, TP_CM_ABORT,
                                     int(v["PGNOfPacketedMessage"]), ABORT_RESOURCES)]
        if (s is None or s.broadcast or frame_id & 0xFF != s.destination
                or int(v["PGNOfPacketedMessage"]) != s.pgn
                or control not in (TP_CM_CTS, TP_CM_EOMA, TP_CM_ABORT)):
            self.counters["tp_stray"] += 1
            return []
        if control in (TP_CM_ABORT, TP_CM_EOMA):
            self._session = None
            self.counters["rts_aborted" if control == TP_CM_ABORT else "rts_completed"] += 1
            return []
        if s.next_index < s.window_end:
            return [self._abort(s, ABORT_CTS_DURING_TRANSFER)]
        count, first = int(v["ConnectionByte2"]), int(v["ConnectionByte3"])
        if count == 0:  # hold the connection open
            s.deadline_s = t_s + HOLD_TIMEOUT_S
            return []
        if not 1 <= first <= len(s.packets):
            return [self._abort(s, ABORT_BAD_SEQUENCE)]
        s.next_index, s.window_end = first - 1, min(len(s.packets), first - 1 + count)
        s.deadline_s = math.inf
        return []

    def on_tick(self, t_s: float, source: int) -> list[Frame]:
        s = self._session
        out: list[Frame] = []
        if s is not None and s.source != source:  # the node's address changed under it
            self.counters["bam_aborted" if s.broadcast else "rts_aborted"] += 1
            self._session = s = None
        if s is not None and s.next_index < s.window_end and t_s >= s.next_packet_s - 1e-9:
            out.append((make_frame_id(PRIORITY_TP, PGN_TP_DT, source, s.destination),
                        s.packets[s.next_index]))
            s.next_index += 1
            if s.broadcast:
                s.next_packet_s = t_s + self.interval_s
                if s.next_index == len(s.packets):
                    self._session = None
            elif s.next_index == s.window_end:
                s.deadline_s = t_s + CTS_TIMEOUT_S  # the receiver's CTS or acknowledgment
        elif s is not None and t_s > s.deadline_s:
            out.append(self._abort(s, ABORT_TIMEOUT))
        while self._session is None and self._waiting:
            key = next(iter(self._waiting))
            frame_id, payload = self._waiting.pop(key)
            out += self.send(frame_id, payload, t_s, source, key[1])
        return out


@dataclass
class _Reassembly:
    """One parameter group arriving in TP.DT packets, by BAM or RTS/CTS (J1939-21): the
    packets numbered from 1, 7 bytes each, at most T1 (750 ms) apart."""

    pgn: int
    size: int      # bytes of the whole parameter group
    packets: int
    last_t: float  # when the announcement or the last packet came [s]
    data: bytearray = field(default_factory=bytearray)
    next_seq: int = 1

    @classmethod
    def announced(cls, cm: dict[str, int | float], t_s: float) -> _Reassembly:
        """From a decoded BAM or RTS."""
        return cls(int(cm["PGNOfPacketedMessage"]), int(cm["TotalMessageSize"]),
                   int(cm["TotalNumberOfPackets"]), t_s)

    def take(self, dt: dict[str, int | float], t_s: float) -> int:
        """Add the decoded TP.DT packet ``dt`` received at ``t_s``: 0 when taken, else the
        abort reason that ends the session, ``ABORT_BAD_SEQUENCE`` for a packet out of
        sequence, ``ABORT_TIMEOUT`` for one later than T1 after the last."""
        if int(dt["SequenceNumber"]) != self.next_seq:
            return ABORT_BAD_SEQUENCE
        if t_s - self.last_t > BAM_RECEIVE_TIMEOUT_S:
            return ABORT_TIMEOUT
        self.data += int(dt["PacketData"]).to_bytes(7, "little")
        self.next_seq += 1
        self.last_t = t_s
        return 0

    @property
    def complete(self) -> bool:
        return self.next_seq > self.packets

    def payload(self) -> bytes:
        """The parameter group (the last packet's padding cut off)."""
        return bytes(self.data[:self.size])


class BamReassembler:
    """The receiving side of BAM: TP.CM and TP.DT frames in, whole parameter groups out.

    ``on_frame`` returns ``(pgn, source, payload)`` when a session completes. A packet out
    of sequence, or a gap longer than 750 ms (J1939-21 T1), drops the session (counted).
    """

    def __init__(self, contract: BusContract) -> None:
        self.cm_codec = contract["TP_CM_ECU"]
        self.dt_codec = contract["TP_DT_ECU"]
        self._sessions: dict[int, _Reassembly] = {}
        self.aborted = 0

    def on_frame(self, frame_id: int, data: bytes, t_s: float) -> tuple[int, int, bytes] | None:
        pgn, source = pgn_of(frame_id), frame_id & 0xFF
        if destination_of(frame_id) != GLOBAL_ADDRESS or len(data) != 8:
            return None
        if pgn == PGN_TP_CM:
            v = self.cm_codec.decode(data)
            if int(v["ControlByte"]) == TP_CM_BAM:
                if source in self._sessions:
                    self.aborted += 1
                self._sessions[source] = _Reassembly.announced(v, t_s)
            return None
        s = self._sessions.get(source)
        if pgn != PGN_TP_DT or s is None:
            return None
        if s.take(self.dt_codec.decode(data), t_s):
            del self._sessions[source]
            self.aborted += 1
            return None
        if not s.complete:
            return None
        del self._sessions[source]
        return s.pgn, source, s.payload()


@dataclass
class _Connection:
    """A connection-mode session being received: the reassembly and the CTS window."""

    parts: _Reassembly
    max_per_cts: int     # the RTS's limit of packets per CTS
    window_end: int = 0  # the last sequence number of the packets cleared by the last CTS


class ConnectionReceiver:
    """The receiving side of connection-mode transport (RTS/CTS), for clients and tests: a
    node at ``address`` that answers each RTS to it with a CTS for ``packets_per_cts``
    packets at a time (J1939-21: at most the RTS's maximum), and the last packet with an
    End of Message Acknowledgment.

    ``on_frame`` returns ``(whole, replies)``: ``whole`` is ``(pgn, source, payload)`` when
    a session completes, else None; ``replies`` the frames to send. A packet out of
    sequence, or a gap longer than 750 ms (T1), aborts the session (reason 7 or 3; counted).
    """

    def __init__(self, contract: BusContract, address: int, packets_per_cts: int = 255) -> None:
        self.cm_codec = contract["TP_CM_ECU"]
        self.dt_codec = contract["TP_DT_ECU"]
        self.connection_codec = contract["TP_CM_Connection"]
        self.address = address
        self.packets_per_cts = packets_per_cts
        self._sessions: dict[int, _Connection] = {}
        self.aborted = 0

    def _cts(self, source: int, c: _Connection) -> Frame:
        s = c.parts
        count = min(self.packets_per_cts, c.max_per_cts, s.packets - s.next_seq + 1)
        c.window_end = s.next_seq + count - 1
        return connection_frame(self.connection_codec, self.address, source, TP_CM_CTS, s.pgn,
                                count, s.next_seq)

    def on_frame(self, frame_id: int, data: bytes, t_s: float
                 ) -> tuple[tuple[int, int, bytes] | None, list[Frame]]:
        pgn, source = pgn_of(frame_id), frame_id & 0xFF
        if destination_of(frame_id) != self.address or len(data) != 8:
            return None, []
        if pgn == PGN_TP_CM:
            control = int(self.connection_codec.decode(data)["ControlByte"])
            if control == TP_CM_RTS:
                v = self.cm_codec.decode(data)
                rts = _Connection(_Reassembly.announced(v, t_s), int(v["MaxPacketsPerCTS"]))
                self._sessions[source] = rts
                return None, [self._cts(source, rts)]
            if control == TP_CM_ABORT and source in self._sessions:
                del self._sessions[source]
                self.aborted += 1
            return None, []
        c = self._sessions.get(source)
        if pgn != PGN_TP_DT or c is None:
            return None, []
        s = c.parts
        reason = s.take(self.dt_codec.decode(data), t_s)
        if reason:
            del self._sessions[source]
            self.aborted += 1
            return None, [connection_frame(self.connection_codec, self.address, source,
                                           TP_CM_ABORT, s.pgn, reason)]
        if not s.complete:
            return None, [self._cts(source, c)] if s.next_seq > c.window_end else []
        del self._sessions[source]
        done = connection_frame(self.connection_codec, self.address, source, TP_CM_EOMA, s.pgn,
                                s.size & 0xFF, s.size >> 8, s.packets)
        return (s.pgn, source, s.payload()), [done]


@dataclass
class J1939Counters:
    requests_answered: int = 0
    nacks_sent: int = 0
    not_for_us: int = 0          # PDU1 frames for another destination
    suppressed_frames: int = 0   # the node's frames not sent: claim not standing, or lost
    bad_requests: int = 0        # a Request whose PGN has reserved bits set, or too short
    internal_errors: int = 0     # an exception in this layer (logged; the frame is dropped)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class J1939Status:
    """What the summary says of the node's address."""

    state: str
    address: int
    name: str
    lost_to: str | None = None
    others: dict[int, str] = field(default_factory=dict)

    def format(self) -> str:
        if self.state == ClaimState.LOST.value:
            return (f"J1939 address LOST to NAME {self.lost_to}: Cannot Claim sent, nothing "
                    f"transmitted since (NAME {self.name})")
        return f"J1939 address {self.address} (0x{self.address:02X}) {self.state}, NAME {self.name}"


class J1939Node:
    """A clock-free node on a J1939 network (see the module doc); the Node protocol."""

    def __init__(self, inner: Node, contract: BusContract, config: J1939Config) -> None:
        self.inner = inner
        self.contract = contract
        self.config = config
        self.period_s = inner.period_s
        self.sample_ids: frozenset[int] = getattr(inner, "sample_ids", frozenset())
        self.name_codec = contract["AddressClaimedECU"]  # every NAME has this layout
        self.request_codec = contract["RequestToECU"]
        self.ack_codec = contract["AcknowledgmentECU"]
        self.claim = AddressClaim(config, self._encode_name)
        self.transport = TransportTransmitter(contract)
        self.counters = J1939Counters()
        self._allowed: bool | None = None
        self._losses_told = 0
        self._on_claim: Callable[[int, J1939Name, float], None] | None = getattr(
            inner, "on_claim", None)
        self._on_address: Callable[[bool, float, str], None] | None = getattr(
            inner, "on_address", None)
        self._on_request: Callable[[int, float], list[Frame] | None] | None = getattr(
            inner, "on_request", None)
        self.transmit_failed: Callable[[int], None] | None = getattr(inner, "transmit_failed", None)

    def _encode_name(self, name: J1939Name) -> bytes:
        return self.name_codec.encode(name.signals())

    # ----------------------------------------------------------------- state
    def _begin(self, t_s: float) -> list[Frame]:
        out = self.claim.start(t_s) if self.claim.state is ClaimState.IDLE else []
        self._tell_inner(t_s)
        return out

    def _tell_inner(self, t_s: float) -> None:
        """The wrapped node hears when its frames stop or start reaching the bus, and every
        loss of its address (a move to another address included: the ECU disarms)."""
        c = self.claim
        if c.state is ClaimState.CLAIMED and self._allowed and c.losses == self._losses_told:
            return  # the claim stands and the node knows it: the usual case, every frame
        allowed = c.may_transmit(t_s)
        lost = c.losses != self._losses_told
        if allowed == self._allowed and not lost:
            return
        self._allowed = allowed
        self._losses_told = c.losses
        if self._on_address is None:
            return
        if lost:
            then = ("Cannot Claim" if c.state is ClaimState.LOST
                    else f"claiming {c.address} (0x{c.address:02X})")
            self._on_address(allowed, t_s, f"address lost to NAME {c.lost_to}; {then}")
        else:
            self._on_address(allowed, t_s, "" if allowed else "address claim pending")

    def status(self) -> J1939Status:
        c = self.claim
        return J1939Status(c.state.value, c.address, str(c.name),
                           str(c.lost_to) if c.lost_to else None,
                           {a: f"0x{n:016X}" for a, n in sorted(c.others.items())})

    # ----------------------------------------------------------------- frames out
    def _outgoing(self, frames: list[Frame], t_s: float,
                  reply_to: int = GLOBAL_ADDRESS) -> list[Frame]:
        """The node's frames as they go out from its address; one longer than 8 bytes by
        the transport protocol, to ``reply_to`` (global: BAM; an address: RTS/CTS)."""
        if not frames:
            return frames
        if not self.claim.may_transmit(t_s):
            self.counters.suppressed_frames += len(frames)
            return []
        source = self.claim.address
        if not self.transport.busy and all(len(data) <= 8 for _, data in frames):
            return [(with_source(frame_id, source), data) for frame_id, data in frames]
        out: list[Frame] = []
        for frame_id, data in frames:
            out += self.transport.send(frame_id, data, t_s, source, reply_to)
        return out

    def counts(self) -> dict[str, int]:
        """The layer's counters, with the claims and BAM sessions of their owners."""
        return {**self.counters.as_dict(), "claims_sent": self.claim.claims_sent,
                **self.transport.counters}

    # ----------------------------------------------------------------- Node protocol
    def on_frame(self, frame_id: int, data: bytes, t_s: float,
                 now_s: float | None = None) -> list[Frame]:
        try:
            return self._on_frame(frame_id, data, t_s, now_s)
        except NodeHalt:  # the node's model failed: the end of the run, not of a frame
            raise
        except Exception:  # never the end of the node: this frame is lost, logged
            self.counters.internal_errors += 1
            log.exception("J1939 layer: error on frame 0x%08X %s", frame_id, data.hex())
            return []

    def _on_frame(self, frame_id: int, data: bytes, t_s: float,
                  now_s: float | None) -> list[Frame]:
        now = t_s if now_s is None else max(now_s, t_s)
        out = self._begin(now)
        pgn = pgn_of(frame_id)
        destination = destination_of(frame_id)
        if pgn == PGN_ADDRESS_CLAIMED:  # a claim counts whatever its destination
            try:
                name = J1939Name.from_signals(self.name_codec.decode(data))
            except (FrameError, ValueError):
                return out
            out += self.claim.on_claim(frame_id & 0xFF, name, now)
            self._tell_inner(now)
            if self._on_claim is not None:
                self._on_claim(frame_id & 0xFF, name, now)
            return out
        if destination not in (GLOBAL_ADDRESS, self.claim.address):
            self.counters.not_for_us += 1
            return out
        if pgn == PGN_REQUEST:
            return out + self._request(frame_id, data, destination, now)
        if pgn == PGN_TP_CM and destination == self.claim.address:
            if not self.claim.may_transmit(now):
                return out
            return out + self.transport.on_connection(frame_id, data, now)
        if pgn in (PGN_ACKNOWLEDGMENT, PGN_TP_CM, PGN_TP_DT):
            return out
        return out + self._outgoing(self.inner.on_frame(frame_id, data, t_s, now_s), now)

    def _request(self, frame_id: int, data: bytes, destination: int, t_s: float) -> list[Frame]:
        if len(data) < 3:
            self.counters.bad_requests += 1
            return []
        requested = int(self.request_codec.decode(data[:3])["RequestedPGN"])
        if requested > 0x3FFFF:  # 18 bits: the upper 6 bits of the 3 bytes are reserved
            self.counters.bad_requests += 1
            return []
        if requested == PGN_ADDRESS_CLAIMED:
            answer = self.claim.on_request()
            self.counters.requests_answered += bool(answer)
            return answer
        if not self.claim.may_transmit(t_s):
            return []
        frames = self._on_request(requested, t_s) if self._on_request is not None else None
        if frames is not None:  # a long answer to a directed request: to the requester
            self.counters.requests_answered += 1
            requester = frame_id & 0xFF  # one at the null address is answered to global
            directed = destination != GLOBAL_ADDRESS and requester != NULL_ADDRESS
            return self._outgoing(frames, t_s, requester if directed else GLOBAL_ADDRESS)
        if destination != self.claim.address:  # a global request is never NACKed
            return []
        self.counters.nacks_sent += 1
        nack = self.ack_codec.encode({"ControlByte": ACK_NACK, "GroupFunctionValue": 255,
                                      "AddressAcknowledged": frame_id & 0xFF,
                                      "AcknowledgedPGN": requested})
        # bytes 3-4 are reserved: 0xFF
        nack = nack[:2] + b"\xff\xff" + nack[4:]
        return [(make_frame_id(PRIORITY_NM, PGN_ACKNOWLEDGMENT, self.claim.address), nack)]

    def on_tick(self, t_s: float) -> list[Frame]:
        try:
            return self._on_tick(t_s)
        except NodeHalt:
            raise
        except Exception:
            self.counters.internal_errors += 1
            log.exception("J1939 layer: error on the tick at %.6f s", t_s)
            return []

    def _on_tick(self, t_s: float) -> list[Frame]:
        out = self._begin(t_s)
        out += self._outgoing(self.inner.on_tick(t_s), t_s)
        if self.claim.may_transmit(t_s):
            out += self.transport.on_tick(t_s, self.claim.address)
        return out

    def on_stop(self, t_s: float) -> list[Frame]:
        try:
            return self._outgoing(self.inner.on_stop(t_s), t_s)
        except NodeHalt:
            raise
        except Exception:
            self.counters.internal_errors += 1
            log.exception("J1939 layer: error at stop")
            return []

"""The embedded software bus: a socketcand raw-mode server on loopback.

Every stock python-can client joins it with ``can.Bus(interface="socketcand",
channel=NAME, host="127.0.0.1", port=29536, tcp_tune=True)``. The subset of the socketcand
protocol (linux-can/socketcand, doc/protocol.md) served here:

    server: < hi >
    client: < open CHANNEL >             server: < ok >     (a channel exists once opened)
    client: < rawmode >                  server: < ok >
    client: < send ID DLC B0 B1 ... >    (ID hex, 3 digits standard / 8 extended; bytes hex)
    server: < frame ID SECS.USECS DATAHEX >  to every *other* raw-mode client of the channel
    client: < echo >                     server: < echo >

Robustness: a line that is not a command or too long is answered with ``< error REASON >``
(at most one log line per client), a send that is no frame (malformed, or a DLC its bytes
do not match, as python-can sends a remote frame) is logged and counted but not answered,
as socketcand does (python-can's client would read the answer as an error frame and fail
on it from then on), and the client stays; a client
whose unsent data exceeds ``max_buffer_bytes`` (a reader too slow to keep up; the kernel's
send buffer per client is capped at ``socket_buffer_bytes`` too) is dropped so that memory
stays bounded and nobody else waits; at most ``max_clients`` clients at once.
Frames for a newly raw-mode client are held back for ``join_grace_s`` after its ``< ok >``
(the stock client reads the ``< ok >`` with one exact-match recv; a frame in the same read
would fail its handshake) and then sent in order: buffered, never dropped.

Fault injection (``faults``, from a scenario file, for ``make demo`` with a fault
scenario): the scenario's message faults are applied to every frame a client sends, the
sender taken from the DBC, from the scenario's t = 0 (a wall-clock time the demo writes
to ``epoch_file`` once every process is up).

Pacing (``bitrate``): frames then leave the hub one at a time, each at the end of the
worst-case bit-stuffed time it occupies a CAN wire at that bitrate, the lowest identifier
first among those waiting: the hub behaves like a loaded bus. At most
``max_pending_frames`` wait (a sender faster than the bus finds the queue full, as on a
CAN controller; refused frames are counted).
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import logging
import signal
import socket
import time
from dataclasses import dataclass, field

from ecu.contract import BusContract, frame_bits_worst_case, frame_time_s
from sim_bus.faults import FaultInjector, read_epoch, sender_of

log = logging.getLogger("sim_bus.hub")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
TIMER_RESOLUTION_S = 0.0005  # half of the event loop's timer resolution (epoll: 1 ms)
MAX_LINE = 128  # "< send 1FFFFFFF 8 ff ff ff ff ff ff ff ff >" is 43 characters


@dataclass
class ChannelStats:
    frames: int = 0
    bytes: int = 0
    bits: int = 0
    dropped_clients: int = 0
    injected: int = 0  # frames dropped, changed or delayed by fault injection
    overflow: int = 0  # frames refused by a paced channel whose queue was full
    #: sends that are no frame (malformed, a DLC its bytes do not match: python-can's
    #: remote frame, ``< send ID 4  >``), dropped unanswered as socketcand does
    bad_sends: int = 0
    started: float = field(default_factory=time.monotonic)

    def load(self, bitrate: float) -> float:
        elapsed = max(time.monotonic() - self.started, 1e-9)
        return self.bits / elapsed / bitrate


class Channel:
    def __init__(self, name: str, hub: Hub) -> None:
        self.name = name
        self.hub = hub
        self.clients: set[Client] = set()
        self.stats = ChannelStats()
        self._pending: list[tuple[tuple[int, int, int], int, Client, int, bool, bytes]] = []
        self._seq = 0
        self._busy_until = 0.0
        self._idle = True  # the wire is free (nothing in flight since the last frame ended)
        self._in_flight: tuple[Client, int, bool, bytes] | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at = 0.0

    def submit(self, sender: Client, can_id: int, extended: bool, data: bytes) -> None:
        faults = self.hub.faults
        if faults is not None and extended and faults.epoch is not None:
            out = faults.injector.outgoing(sender_of(faults.contract, can_id) or "?", can_id,
                                           data, time.time() - faults.epoch)
            if out is None:
                self.stats.injected += 1
                return
            delay = out[0] - (time.time() - faults.epoch)
            if out[1] != data or delay > 0:
                self.stats.injected += 1
            if delay > 0:
                asyncio.get_running_loop().call_later(
                    delay, self._submit_now, sender, can_id, extended, out[1])
                return
            data = out[1]
        self._submit_now(sender, can_id, extended, data)

    def _submit_now(self, sender: Client, can_id: int, extended: bool, data: bytes) -> None:
        if self.hub.bitrate is None:
            self._forward(sender, can_id, extended, data)
            return
        # arbitration: the 11 base bits first; a standard frame beats an extended frame with
        # the same base identifier; then the 18 extension bits
        key = (can_id >> 18, 1, can_id & 0x3FFFF) if extended else (can_id, 0, 0)
        if len(self._pending) >= self.hub.max_pending_frames:  # a full controller queue
            self.stats.overflow += 1
            return
        heapq.heappush(self._pending, (key, self._seq, sender, can_id, extended, data))
        self._seq += 1
        self._pump()

    def _pump(self) -> None:
        """The wire, on the event loop's clock: the lowest waiting identifier takes it when
        it is free, and its receivers get it at its end of frame (as a CAN receiver does).
        The loop's timers have a resolution of 1 ms (epoll), so every frame whose end has
        passed, or is less than ``TIMER_RESOLUTION_S`` away, is delivered now (early by less
        than its own wire time rather than up to 1 ms late), and the next starts where the
        last ended, not when the timer fired: the wire keeps its bit rate."""
        loop = asyncio.get_running_loop()
        now = loop.time()
        assert self.hub.bitrate is not None
        while True:
            if self._in_flight is not None:
                if self._busy_until > now + TIMER_RESOLUTION_S:
                    break
                frame, self._in_flight = self._in_flight, None
                self._forward(*frame)
            if not self._pending:
                break
            _, _, sender, can_id, extended, data = heapq.heappop(self._pending)
            start = max(now if self._idle else self._busy_until, self._busy_until)
            self._busy_until = start + frame_time_s(len(data), self.hub.bitrate, extended)
            self._in_flight = (sender, can_id, extended, data)
            self._idle = False
        if self._in_flight is None:
            self._idle = True
        elif self._timer is None or self._timer_at != self._busy_until:
            if self._timer is not None:
                self._timer.cancel()
            self._timer_at = self._busy_until
            self._timer = loop.call_at(self._busy_until, self._timer_fired)

    def _timer_fired(self) -> None:
        self._timer = None
        self._pump()

    def _forward(self, sender: Client, can_id: int, extended: bool, data: bytes) -> None:
        now = time.time()
        ident = f"{can_id:08X}" if extended else f"{can_id:03X}"
        line = f"< frame {ident} {int(now)}.{int(now * 1e6) % 1_000_000:06d} {data.hex().upper()} >"
        encoded = line.encode("ascii")
        self.stats.frames += 1
        self.stats.bytes += len(data)
        self.stats.bits += frame_bits_worst_case(len(data), extended)
        for client in tuple(self.clients):
            if client is not sender:
                client.deliver(encoded)


class Client(asyncio.Protocol):
    """One TCP connection, speaking the socketcand raw-mode subset."""

    def __init__(self, hub: Hub) -> None:
        self.hub = hub
        self.transport: asyncio.Transport | None = None
        self.peer = "?"
        self.buffer = bytearray()
        self.channel: Channel | None = None
        self.raw_since: float | None = None
        self.held: list[bytes] | None = None  # frames during the join grace
        self.held_bytes = 0
        self.errors = 0
        self.dropped = False

    # -------------------------------------------------------------- asyncio callbacks
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.peer = str(transport.get_extra_info("peername"))
        if len(self.hub.clients) >= self.hub.max_clients:
            log.warning("refusing %s: already %d clients", self.peer, self.hub.max_clients)
            transport.write(b"< error too many clients >")
            transport.close()
            return
        self.hub.clients.add(self)
        with contextlib.suppress(OSError):
            sock = transport.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                # bound the kernel's share of a slow reader's backlog too
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.hub.socket_buffer_bytes)
        transport.write(b"< hi >")

    def connection_lost(self, exc: Exception | None) -> None:
        self.hub.clients.discard(self)
        if self.channel is not None:
            self.channel.clients.discard(self)

    def data_received(self, data: bytes) -> None:
        self.buffer += data
        buf = self.buffer
        while buf:
            start = buf.find(b"<")
            if start != 0:
                # bytes before a command's '<' (or with none at all) are garbage
                garbage = buf if start < 0 else buf[:start]
                if garbage.strip():
                    self._error("garbage outside < >")
                del buf[:len(garbage)]
                continue
            end = buf.find(b">")
            if end < 0:
                if len(buf) > MAX_LINE:
                    self._error("line too long")
                    buf.clear()
                break
            if end > MAX_LINE:
                self._error("line too long")
            else:
                self._command(bytes(buf[1:end]).decode("ascii", "replace").split())
            del buf[:end + 1]

    # -------------------------------------------------------------- protocol
    def _command(self, words: list[str]) -> None:
        if not words:
            self._error("empty command")
            return
        verb = words[0]
        if verb == "send" and self.raw_since is not None:
            self._send(words)
        elif verb == "open" and len(words) == 2 and self.channel is None:
            self.channel = self.hub.channel(words[1])
            self._write(b"< ok >")
        elif verb == "rawmode" and self.channel is not None and self.raw_since is None:
            self._write(b"< ok >")
            self.raw_since = time.monotonic()
            self.held = []
            asyncio.get_running_loop().call_later(self.hub.join_grace_s, self._release)
            self.channel.clients.add(self)
        elif verb == "echo":
            self._write(b"< echo >")
        else:
            self._error(f"unexpected command {verb!r}")

    def _send(self, words: list[str]) -> None:
        assert self.channel is not None
        try:
            ident, dlc = words[1], int(words[2], 16)
            can_id = int(ident, 16)
            data = bytes(int(b, 16) for b in words[3:])
        except (IndexError, ValueError):
            self._bad_send("malformed send")
            return
        extended = len(ident) > 3
        if (not 0 <= dlc <= 8 or len(data) != dlc or any(b > 0xFF for b in data) or
                can_id > (0x1FFFFFFF if extended else 0x7FF)):
            self._bad_send("invalid frame")
            return
        self.channel.submit(self, can_id, extended, data)

    def _bad_send(self, reason: str) -> None:
        """A send that is no frame: logged (once per client) and counted, not answered, as
        socketcand does. python-can's socketcand client reads any ``< error ... >`` as an
        error frame ``< error ID SECS.USECS >``, and one without an identifier broke its
        receive for good (every later recv raised): a remote frame, which it sends as
        ``< send ID DLC >`` without data bytes, did that to a stock client."""
        assert self.channel is not None
        self.channel.stats.bad_sends += 1
        self._error(reason, reply=False)

    def _release(self) -> None:
        """The join grace is over: send the frames held meanwhile, in order."""
        held, self.held = self.held, None
        if held and self.transport is not None and not self.dropped:
            self.transport.write(b"".join(held))

    def deliver(self, line: bytes) -> None:
        if self.raw_since is None or self.transport is None or self.dropped:
            return
        if self.held is not None:
            self.held.append(line)
            self.held_bytes += len(line)
            if self.held_bytes <= self.hub.max_buffer_bytes:
                return
            self.held = None  # a flood during the grace: treated like a slow reader below
        if (self.transport.get_write_buffer_size() > self.hub.max_buffer_bytes
                or self.held_bytes > self.hub.max_buffer_bytes):
            self.dropped = True
            log.warning("dropping %s: %d bytes unsent (a reader too slow to keep up)",
                        self.peer, self.transport.get_write_buffer_size())
            if self.channel is not None:
                self.channel.stats.dropped_clients += 1
                self.channel.clients.discard(self)
            self.transport.abort()
            return
        self.transport.write(line)

    def _write(self, line: bytes) -> None:
        if self.transport is not None:
            self.transport.write(line)

    def _error(self, reason: str, reply: bool = True) -> None:
        self.errors += 1
        if self.errors == 1:
            log.warning("client %s: %s (further errors of this client not logged)",
                        self.peer, reason)
        if reply:
            self._write(f"< error {reason} >".encode("ascii", "replace"))


@dataclass
class HubFaults:
    """A fault scenario's message faults, applied by the hub to every frame it is sent
    (the sender known from the DBC), from the scenario's t = 0 at wall time ``epoch``."""

    injector: FaultInjector
    contract: BusContract
    epoch_file: str
    epoch: float | None = None


class Hub:
    """The server: channels by name, clients, limits."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 bitrate: float | None = None, max_clients: int = 64,
                 max_buffer_bytes: int = 1 << 20, join_grace_s: float = 0.02,
                 socket_buffer_bytes: int = 256 << 10, faults: HubFaults | None = None,
                 max_pending_frames: int = 1024) -> None:
        self.host = host
        self.port = port
        self.bitrate = bitrate
        self.max_clients = max_clients
        self.max_buffer_bytes = max_buffer_bytes
        self.join_grace_s = join_grace_s
        self.socket_buffer_bytes = socket_buffer_bytes
        self.max_pending_frames = max_pending_frames
        self.faults = faults
        self.channels: dict[str, Channel] = {}
        self.clients: set[Client] = set()
        self.server: asyncio.Server | None = None

    def channel(self, name: str) -> Channel:
        if name not in self.channels:
            self.channels[name] = Channel(name, self)
        return self.channels[name]

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self.server = await loop.create_server(lambda: Client(self), self.host, self.port,
                                               reuse_address=True)
        if self.port == 0:
            self.port = self.server.sockets[0].getsockname()[1]

    def report(self) -> str:
        lines = []
        for name, ch in sorted(self.channels.items()):
            load = f", load {100 * ch.stats.load(self.bitrate):.1f} %" if self.bitrate else ""
            injected = f", {ch.stats.injected} frames faulted" if self.faults else ""
            if ch.stats.overflow:
                injected += f", {ch.stats.overflow} frames refused (paced queue full)"
            if ch.stats.bad_sends:
                injected += f", {ch.stats.bad_sends} sends that were no frame (dropped)"
            lines.append(f"channel {name}: {ch.stats.frames} frames, {ch.stats.bytes} data bytes"
                         f"{load}, {len(ch.clients)} clients, "
                         f"{ch.stats.dropped_clients} dropped{injected}")
        return "\n".join(lines) or "no channel was opened"

    async def serve(self, stop: asyncio.Event, stats_interval_s: float = 0.0) -> None:
        """Listen and serve until ``stop`` is set."""
        await self.start()
        log.info("hub listening on %s:%d%s", self.host, self.port,
                 f", paced at {self.bitrate:.0f} bit/s" if self.bitrate else "")
        await self.serve_started(stop, stats_interval_s)

    async def serve_started(self, stop: asyncio.Event, stats_interval_s: float = 0.0) -> None:
        """Serve (``start`` already called) until ``stop`` is set, then close everything."""
        try:
            while self.faults is not None and self.faults.epoch is None and not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), 0.05)
                self.faults.epoch = read_epoch(self.faults.epoch_file)
            while not stop.is_set():
                if stats_interval_s > 0:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(stop.wait(), stats_interval_s)
                    log.info("%s", self.report())
                else:
                    await stop.wait()
        finally:
            assert self.server is not None
            self.server.close()
            for client in tuple(self.clients):
                if client.transport is not None:
                    client.transport.close()
            await self.server.wait_closed()


def run_hub(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, bitrate: float | None = None,
            stats_interval_s: float = 0.0, max_clients: int = 64,
            faults: HubFaults | None = None) -> int:
    """Serve until SIGINT / SIGTERM; print the channel statistics at the end."""

    async def main() -> Hub:
        hub = Hub(host, port, bitrate, max_clients=max_clients, faults=faults)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await hub.serve(stop, stats_interval_s)
        return hub

    hub = asyncio.run(main())
    print(hub.report(), flush=True)
    return 0

"""The software bus hub with real sockets on loopback: stock clients, bad clients, limits."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Iterator

import can
import pytest

from ecu.contract import frame_time_s
from sim_bus.hub import TIMER_RESOLUTION_S, Hub


class HubThread:
    """A hub on an ephemeral loopback port, served by its own event loop in a thread."""

    def __init__(self, **kwargs: object) -> None:
        self.hub = Hub(port=0, **kwargs)  # type: ignore[arg-type]
        self.ready = threading.Event()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.stop_event: asyncio.Event | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        assert self.ready.wait(5)

    def _run(self) -> None:
        async def main() -> None:
            self.loop = asyncio.get_running_loop()
            self.stop_event = asyncio.Event()
            await self.hub.start()
            self.ready.set()
            await self.hub.serve_started(self.stop_event)

        asyncio.run(main())

    @property
    def port(self) -> int:
        return self.hub.port

    def close(self) -> None:
        assert self.loop is not None and self.stop_event is not None
        self.loop.call_soon_threadsafe(self.stop_event.set)
        self.thread.join(5)


@pytest.fixture
def hub() -> Iterator[HubThread]:
    h = HubThread(join_grace_s=0.0)
    yield h
    h.close()


def client(port: int, channel: str = "ch") -> can.BusABC:
    return can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port,
                   tcp_tune=True)


def raw(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=2)
    assert s.recv(64) == b"< hi >"
    return s


def enter_rawmode(s: socket.socket) -> None:
    """Open channel ``ch`` and switch to raw mode, each answered ``< ok >``."""
    s.sendall(b"< open ch >")
    expect(s, b"< ok >")
    s.sendall(b"< rawmode >")
    expect(s, b"< ok >")


def expect(s: socket.socket, text: bytes) -> None:
    got = b""
    deadline = time.monotonic() + 2
    while len(got) < len(text) and time.monotonic() < deadline:
        got += s.recv(len(text) - len(got))
    assert got == text


def frames_received(bus: can.BusABC, n: int, timeout: float = 5.0) -> list[can.Message]:
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.1)
        if msg is not None:
            out.append(msg)
    return out


def test_handshake_and_echo_exactly_as_socketcand(hub: HubThread) -> None:
    s = raw(hub.port)
    s.sendall(b"< open vcan0 >")
    expect(s, b"< ok >")
    s.sendall(b"< rawmode >")
    expect(s, b"< ok >")
    s.sendall(b"< echo >")
    expect(s, b"< echo >")
    s.close()


def test_every_other_client_gets_the_frame_and_the_sender_does_not(hub: HubThread) -> None:
    buses = [client(hub.port) for _ in range(4)]
    other_channel = client(hub.port, "elsewhere")
    try:
        time.sleep(0.05)
        buses[0].send(can.Message(arbitration_id=0x08FF1021, data=b"\x01\x02\x03\x04",
                                  is_extended_id=True))
        buses[1].send(can.Message(arbitration_id=0x123, data=b"\xAA", is_extended_id=False))
        for i, bus in enumerate(buses):
            got = frames_received(bus, 2 if i > 1 else 1, timeout=2)
            ids = sorted(m.arbitration_id for m in got)
            expected = {0: [0x123], 1: [0x08FF1021]}.get(i, [0x123, 0x08FF1021])
            assert ids == expected, i
        assert other_channel.recv(timeout=0.2) is None  # channels are separate buses
    finally:
        for b in (*buses, other_channel):
            b.shutdown()


def test_garbage_overlong_and_invalid_lines_get_errors_and_nobody_else_notices(
        hub: HubThread) -> None:
    listener = client(hub.port)
    bad = raw(hub.port)
    try:
        enter_rawmode(bad)
        for line, reason in [(b"hello there", b"garbage"),
                             (b"< " + b"x" * 500 + b" >", b"too long"),
                             (b"< fly >", b"unexpected command")]:
            bad.sendall(line)
            reply = bad.recv(200)
            assert reply.startswith(b"< error ") and reason in reply, (line, reply)
        # a send that is no frame is dropped unanswered, as socketcand does: the next
        # answer is the echo's (python-can reads "< error ... >" as an error frame)
        for line in (b"< send 123 9 1 2 3 4 5 6 7 8 9 >", b"< send 123 2 1 >",
                     b"< send 800 1 1 >", b"< send zz 1 1 >", b"< send 0CFF1203 4  >"):
            bad.sendall(line)
        bad.sendall(b"< echo >")
        assert bad.recv(200) == b"< echo >"
        assert hub.hub.channels["ch"].stats.bad_sends == 5
        bad.sendall(b"< send 123 2 de ad >")  # after all that, a good frame still works
        got = frames_received(listener, 1)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x123, b"\xde\xad")]
    finally:
        bad.close()
        listener.shutdown()


def test_a_stock_client_that_sends_a_remote_frame_still_receives(hub: HubThread) -> None:
    """python-can sends a remote frame as ``< send ID 4  >`` (no data bytes): not a frame
    socketcand can carry. The hub drops it unanswered; an ``< error ... >`` answer made
    that client's every later recv raise (it reads the line as an error frame)."""
    sender, other = client(hub.port), client(hub.port)
    time.sleep(0.1)  # past the join grace of both
    try:
        sender.send(can.Message(arbitration_id=0x0CFF1203, is_extended_id=True,
                                is_remote_frame=True, dlc=4))
        other.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"))
        got = frames_received(sender, 1)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x123, b"\x01\x02")]
        assert frames_received(other, 1, timeout=0.3) == []  # the remote frame went nowhere
    finally:
        sender.shutdown()
        other.shutdown()


def test_abrupt_disconnect_mid_line_leaves_the_others_running(hub: HubThread) -> None:
    a, b = client(hub.port), client(hub.port)
    s = raw(hub.port)
    s.sendall(b"< open ch >< rawmode >< send 12")
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    s.close()  # RST, mid-command
    try:
        time.sleep(0.05)
        a.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
        assert [m.arbitration_id for m in frames_received(b, 1)] == [0x100]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_slow_reader_is_dropped_and_the_others_get_everything() -> None:
    h = HubThread(join_grace_s=0.0, max_buffer_bytes=64 * 1024, socket_buffer_bytes=16 * 1024)
    sender, fast = client(h.port), client(h.port)
    slow = raw(h.port)
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    enter_rawmode(slow)
    n = 20_000
    received = 0
    done = threading.Event()

    def reader() -> None:
        nonlocal received
        while received < n and not done.is_set():
            if fast.recv(timeout=0.5) is not None:
                received += 1

    t = threading.Thread(target=reader)
    t.start()
    try:
        t0 = time.monotonic()
        for i in range(n):
            sender.send(can.Message(arbitration_id=0x200 + (i % 256), data=bytes(8),
                                    is_extended_id=False))
            if i % 100 == 99:  # ~10,000 frames/s: a rate a Python reader keeps up with
                time.sleep(max(0.0, t0 + (i + 1) / 10_000 - time.monotonic()))
        t.join(60)
        assert received == n  # the fast reader missed nothing
        stats = h.hub.channels["ch"].stats
        assert stats.dropped_clients == 1  # the one that never read
        assert stats.frames == n
    finally:
        done.set()
        t.join(5)
        slow.close()
        sender.shutdown()
        fast.shutdown()
        h.close()


def test_client_cap() -> None:
    h = HubThread(join_grace_s=0.0, max_clients=2)
    a, b = raw(h.port), raw(h.port)
    try:
        c = socket.create_connection(("127.0.0.1", h.port), timeout=2)
        assert c.recv(100).startswith(b"< error too many clients")
        assert c.recv(100) == b""  # and closed
        c.close()
    finally:
        a.close()
        b.close()
        h.close()


def test_pacing_serialises_by_priority_and_takes_the_bit_time() -> None:
    bitrate = 125_000
    h = HubThread(join_grace_s=0.0, bitrate=bitrate)
    tx, rx = raw(h.port), client(h.port)
    try:
        enter_rawmode(tx)
        time.sleep(0.05)
        ids = [0x700, 0x300, 0x500, 0x100, 0x600, 0x200]
        t0 = time.monotonic()
        tx.sendall(b"".join(f"< send {i:03X} 8 0 0 0 0 0 0 0 0 >".encode() for i in ids))
        got = frames_received(rx, len(ids))
        elapsed = time.monotonic() - t0
        # the first takes the wire at once; the rest wait and leave lowest identifier first
        assert [m.arbitration_id for m in got] == [0x700, 0x100, 0x200, 0x300, 0x500, 0x600]
        # a lower bound (what pacing guarantees, not a timing of this machine): each of the
        # 6 frames is delivered at the end of its wire time, the last one early by at most
        # the hub's timer allowance
        assert elapsed >= 6 * frame_time_s(8, bitrate, extended=False) - TIMER_RESOLUTION_S
    finally:
        tx.close()
        rx.shutdown()
        h.close()


def test_frames_during_a_new_clients_join_grace_are_held_not_dropped() -> None:
    """Frames sent to a client during its first join_grace_s arrive after it, in order."""
    h = HubThread(join_grace_s=0.05)
    sender = raw(h.port)
    joiner = raw(h.port)
    try:
        for s in (sender, joiner):
            s.sendall(b"< open ch >")
            expect(s, b"< ok >")
        sender.sendall(b"< rawmode >")
        expect(sender, b"< ok >")
        joiner.sendall(b"< rawmode >")
        expect(joiner, b"< ok >")  # the handshake reply alone: nothing in the same read
        for k in range(5):
            sender.sendall(f"< send 1{k}0 1 0{k} >".encode())
        got = b""
        deadline = time.monotonic() + 2
        while got.count(b"< frame") < 5 and time.monotonic() < deadline:
            got += joiner.recv(4096)
        ids = [line.split()[2] for line in got.split(b">") if line.strip().startswith(b"< frame")]
        assert ids == [b"100", b"110", b"120", b"130", b"140"]
    finally:
        sender.close()
        joiner.close()
        h.close()


def test_fuzzing_clients_lose_no_frame_between_two_stock_clients() -> None:
    """Three raw clients send random bytes and random protocol lines (bounded: 300 writes
    each) while two stock python-can clients exchange 1000 frames each: every one arrives,
    in order, and the hub keeps serving."""
    import random

    h = HubThread()  # the default join grace (20 ms): stock clients must still get everything
    a, b = client(h.port), client(h.port)
    stop = threading.Event()
    words = [b"open", b"rawmode", b"send", b"echo", b"frame", b"ch", b"1FFFFFFF", b"8", b"zz",
             b"<", b">", b"\x00", b"\xff", b"123", b"-1", b"08FF1021"]

    def fuzzer(seed: int) -> None:
        rng = random.Random(seed)
        s = socket.create_connection(("127.0.0.1", h.port), timeout=2)
        try:
            for i in range(300):
                if stop.is_set():
                    break
                if i == 5 + seed:  # part of the time in raw mode on the same channel
                    s.sendall(b"< open ch >< rawmode >")
                if rng.random() < 0.5:
                    s.sendall(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))))
                else:
                    s.sendall(b"< " + b" ".join(rng.choice(words) for _ in range(rng.randrange(6)))
                              + b" >")
                time.sleep(0.001)
        except OSError:
            pass  # the hub may close a client that floods it with garbage; that is its right
        finally:
            s.close()

    threads = [threading.Thread(target=fuzzer, args=(seed,)) for seed in range(3)]
    try:
        time.sleep(0.05)
        for t in threads:
            t.start()
        n = 1000
        got_a: list[can.Message] = []
        got_b: list[can.Message] = []
        for k in range(n):
            a.send(can.Message(arbitration_id=0x08FF1021, data=k.to_bytes(2, "little"),
                               is_extended_id=True))
            b.send(can.Message(arbitration_id=0x08FF1120, data=k.to_bytes(2, "little"),
                               is_extended_id=True))
            while (m := a.recv(timeout=0.0)) is not None:
                got_a.append(m)
            while (m := b.recv(timeout=0.0)) is not None:
                got_b.append(m)
        got_a += frames_received(a, n - len([m for m in got_a if m.arbitration_id == 0x08FF1120]))
        got_b += frames_received(b, n - len([m for m in got_b if m.arbitration_id == 0x08FF1021]))
        seq_a = [int.from_bytes(m.data, "little") for m in got_a if m.arbitration_id == 0x08FF1120]
        seq_b = [int.from_bytes(m.data, "little") for m in got_b if m.arbitration_id == 0x08FF1021]
        assert seq_a == list(range(n)) and seq_b == list(range(n))
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        a.shutdown()
        b.shutdown()
        h.close()


def test_a_paced_channel_refuses_frames_beyond_its_queue_and_counts_them() -> None:
    """A sender far faster than a 10 kbit/s bus: the waiting queue stays bounded (as a CAN
    controller's), the refused frames are counted, the hub keeps serving."""
    h = HubThread(join_grace_s=0.0, bitrate=10_000, max_pending_frames=50)
    tx = raw(h.port)
    try:
        enter_rawmode(tx)
        tx.sendall(b"< send 123 8 0 0 0 0 0 0 0 0 >" * 400)
        deadline = time.monotonic() + 2
        stats = None
        while time.monotonic() < deadline:
            stats = h.hub.channels["ch"].stats
            if stats.overflow:
                break
            time.sleep(0.01)
        assert stats is not None and stats.overflow >= 300
        assert len(h.hub.channels["ch"]._pending) <= 50
        tx.sendall(b"< echo >")
        expect(tx, b"< echo >")
    finally:
        tx.close()
        h.close()


def test_the_hub_and_the_scenario_format_do_not_load_the_numerical_kernels() -> None:
    """The hub (and what reads a scenario or a spread file) runs no model: importing it
    must not pull in numba and the plant (60 MB and 0.2 s more, once, for every hub)."""
    import subprocess
    import sys

    code = ("import sys, sim_bus.hub, sim_bus.faults, sim_bus.scenario, sim_bus.spread; "
            "print(sorted(m for m in ('numba', 'sim_bus.plant') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "[]", out.stdout

"""Real-time figures: the hub's one-hop latency and throughput, the ECU's rx -> tx latency
and cycle lateness with and without real-time priority. Printed side by side, never asserted.

Every process binds or connects to 127.0.0.1 only; every load is bounded in count and time.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ecu.busconfig import free_port, wait_for_port
from ecu.contract import AliveCounter, load_contract

HOST = "127.0.0.1"
# the stock client logs every TCP read that ends mid-frame at WARNING (python-can 4.x)
logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)



def start_hub(port: int, *extra: str) -> subprocess.Popen[bytes]:
    hub = subprocess.Popen([sys.executable, "-m", "sim_bus", "hub", "--port", str(port), *extra],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for_port(HOST, port, 10)
    return hub


def stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> None:
    proc.send_signal(sig)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


# ------------------------------------------------------------------ hub latency
def _bus(port: int, channel: str = "bench"):  # type: ignore[no-untyped-def]
    """A stock python-can socketcand client on the hub."""
    import can

    return can.Bus(interface="socketcand", channel=channel, host=HOST, port=port,
                   tcp_tune=True)


def _receiver(port: int, n: int, ready: Any, out: Any) -> None:
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    bus = _bus(port)
    ready.set()
    lat: list[int] = []
    deadline = time.monotonic() + n / 1000 + 10
    while len(lat) < n and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.5)
        if msg is not None and len(msg.data) == 8:
            lat.append(time.monotonic_ns() - struct.unpack("<q", msg.data)[0])
    bus.shutdown()
    out.put(lat)


def hub_latency(n: int = 5000, receivers: int = 3) -> dict[str, float]:
    """A sender at 1 kHz and ``receivers`` stock python-can clients (4 clients in all), each
    in its own process; one hop = send() in one process to recv() in another."""
    import can

    port = free_port()
    hub = start_hub(port)
    ctx = mp.get_context("spawn")
    out: mp.Queue = ctx.Queue()  # type: ignore[type-arg]
    readies = [ctx.Event() for _ in range(receivers)]
    procs = [ctx.Process(target=_receiver, args=(port, n, r, out)) for r in readies]
    for p in procs:
        p.start()
    for r in readies:
        r.wait(20)
    time.sleep(0.2)
    bus = _bus(port)
    t0 = time.perf_counter()
    for k in range(n):
        deadline = t0 + k * 1e-3
        while (rest := deadline - time.perf_counter()) > 0:
            time.sleep(rest)
        bus.send(can.Message(arbitration_id=0x08FF1021, is_extended_id=True,
                             data=struct.pack("<q", time.monotonic_ns())))
    lat = np.concatenate([np.array(out.get(timeout=60), dtype=float) for _ in procs]) / 1e3
    for p in procs:
        p.join(10)
    bus.shutdown()
    stop(hub, signal.SIGINT)
    return {"hop_p50_us": float(np.percentile(lat, 50)), "hop_p99_us": float(np.percentile(lat, 99)),
            "hop_max_us": float(lat.max()), "hop_samples": float(len(lat))}


def _tcp_echo_receiver(port: int, n: int, ready: Any, out: Any) -> None:
    srv = socket.create_server((HOST, port))
    ready.set()
    conn, _ = srv.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    lat: list[int] = []
    buf = b""
    while len(lat) < n:
        chunk = conn.recv(4096)
        if not chunk:
            break
        buf += chunk
        while len(buf) >= 8:
            lat.append(time.monotonic_ns() - struct.unpack("<q", buf[:8])[0])
            buf = buf[8:]
    conn.close()
    srv.close()
    out.put(lat)


def tcp_floor(n: int = 3000) -> dict[str, float]:
    """The floor under any hop: plain TCP over loopback between two processes, no hub."""
    port = free_port()
    ctx = mp.get_context("spawn")
    out: mp.Queue = ctx.Queue()  # type: ignore[type-arg]
    ready = ctx.Event()
    proc = ctx.Process(target=_tcp_echo_receiver, args=(port, n, ready, out))
    proc.start()
    ready.wait(20)
    s = socket.create_connection((HOST, port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    t0 = time.perf_counter()
    for k in range(n):
        while (rest := t0 + k * 1e-3 - time.perf_counter()) > 0:
            time.sleep(rest)
        s.sendall(struct.pack("<q", time.monotonic_ns()))
    lat = np.array(out.get(timeout=60), dtype=float) / 1e3
    proc.join(10)
    s.close()
    return {"p50_us": float(np.percentile(lat, 50)), "p99_us": float(np.percentile(lat, 99))}


# ------------------------------------------------------------------ hub throughput
def hub_throughput(n: int = 100_000) -> dict[str, float]:
    """One raw sender writing pre-formatted frames as fast as the hub takes them, one raw
    reader counting what arrives: frames/s through the hub (not through a Python client)."""
    port = free_port()
    hub = start_hub(port)

    def handshake() -> socket.socket:
        s = socket.create_connection((HOST, port))
        s.recv(16)
        s.sendall(b"< open bench >")
        s.recv(16)
        s.sendall(b"< rawmode >")
        s.recv(16)
        return s

    rx, tx = handshake(), handshake()
    time.sleep(0.1)
    counted = 0
    t_last = [0.0]

    def reader() -> None:
        nonlocal counted
        rx.settimeout(5)
        try:
            while counted < n:
                chunk = rx.recv(1 << 16)
                if not chunk:
                    break
                counted += chunk.count(b"< frame")
                t_last[0] = time.perf_counter()
        except TimeoutError:
            pass

    thread = threading.Thread(target=reader)
    thread.start()
    line = b"< send 08FF1021 8 1 2 3 4 5 6 7 8 >"
    t0 = time.perf_counter()
    for _ in range(n // 1000):
        tx.sendall(line * 1000)
    thread.join(60)
    elapsed = t_last[0] - t0
    rx.close()
    tx.close()
    stop(hub, signal.SIGINT)
    return {"frames_per_s": counted / elapsed if elapsed > 0 else float("nan"),
            "frames_delivered": float(counted)}


# ------------------------------------------------------------------ ECU latency
def ecu_latency(duration_s: float, realtime: bool, spin_us: float = 0.0) -> dict[str, float]:
    """Hub + plant + ECU processes, a driver stepping the target inside the area; with
    ``realtime`` the hub, the plant and the ECU ask for SCHED_FIFO, without it none does."""
    import can

    port = free_port()
    rt = [] if realtime else ["--no-realtime"]
    hub = start_hub(port, *rt)
    bus_args = ["-i", "socketcand", "-c", "clutch", "--bus-arg", f"port={port}"]
    summary_file = Path(tempfile.mkstemp(suffix=".json")[1])
    plant = subprocess.Popen([sys.executable, "-m", "sim_bus", "plant", *bus_args, *rt],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ecu = subprocess.Popen([sys.executable, "-m", "ecu", *bus_args, *rt, "--spin-us", str(spin_us),
                            "--duration", str(duration_s + 2), "--summary-json", str(summary_file)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    contract = load_contract()
    req = contract["PositionRequest"]
    driver = _bus(port, "clutch")
    counter = AliveCounter()
    t0 = time.perf_counter()
    k = 0
    while k * 0.01 < duration_s + 1.5:
        enable = int(k >= 1)  # Enable 0 first: the arming edge
        while (rest := t0 + k * 0.01 - time.perf_counter()) > 0:
            time.sleep(rest)
        while driver.recv(timeout=0.0) is not None:
            pass  # a client that never reads is dropped by the hub (its backlog is capped)
        target = (3.5, 5.5, 4.0, 6.0, 3.0)[int(k * 0.01 / 0.3) % 5]
        driver.send(can.Message(arbitration_id=req.frame_id, is_extended_id=True,
                                data=req.encode({"Enable": enable, "TargetPosition": target},
                                                counter.next())))
        k += 1
    ecu.wait(30)
    driver.shutdown()
    stop(plant)
    stop(hub, signal.SIGINT)
    summary = json.loads(summary_file.read_text())
    summary_file.unlink()
    runner, node = summary["runner"], summary["node"]
    return {**{key: float(v) for key, v in runner.items() if isinstance(v, int | float)},
            "watchdog_trips": float(node["watchdog_trips"]),
            "accepted_samples": float(node["accepted_samples"])}


def main(argv: list[str] | None = None) -> dict[str, object]:
    p = argparse.ArgumentParser()
    p.add_argument("--ecu-seconds", type=float, default=10.0)
    p.add_argument("--hop-frames", type=int, default=5000)
    args = p.parse_args(argv)
    from ecu.realtime import measure_timer_jitter

    jitter = [measure_timer_jitter(1.0) for _ in range(3)]
    print("machine: a 1 kHz sleep loop at SCHED_FIFO for 1 s, 3 times (lateness p50 / p99 / "
          "p99.9 / max [us]): " + "; ".join(
              f"{j['p50_us']:.0f} / {j['p99_us']:.0f} / {j['p999_us']:.0f} / {j['max_us']:.0f}"
              for j in jitter))
    print("hub (socketcand raw mode over loopback):")
    lat = hub_latency(args.hop_frames)
    print(f"  one hop at 1 kHz, 4 clients (1 sender, 3 receivers, separate processes): "
          f"p50 {lat['hop_p50_us']:.0f} us, p99 {lat['hop_p99_us']:.0f} us, max "
          f"{lat['hop_max_us']:.0f} us over {lat['hop_samples']:.0f} deliveries "
          f"(target p99 < 200 us)")
    lat2 = hub_latency(args.hop_frames, receivers=1)
    print(f"  one hop at 1 kHz, 2 clients (1 sender, 1 receiver), for comparison: "
          f"p50 {lat2['hop_p50_us']:.0f} us, p99 {lat2['hop_p99_us']:.0f} us, max "
          f"{lat2['hop_max_us']:.0f} us")
    floor = tcp_floor()
    print(f"  floor, plain TCP between two processes at 1 kHz, no hub: p50 {floor['p50_us']:.0f} "
          f"us, p99 {floor['p99_us']:.0f} us")
    thr = hub_throughput()
    print(f"  throughput: {thr['frames_per_s']:.0f} frames/s ({thr['frames_delivered']:.0f} "
          f"frames, one raw sender, one raw reader; target >= 20000)")
    print(f"ECU on the hub with the plant, {args.ecu_seconds:.0f} s each:")
    configs = {"real-time priority": (True, 0.0), "real-time + 300 us spin": (True, 300.0),
               "ordinary scheduling": (False, 0.0)}
    results = {name: ecu_latency(args.ecu_seconds, rt, spin) for name, (rt, spin) in configs.items()}
    print(f"  {'':30}" + "".join(f"{name:>25}" for name in configs))
    rows = [("rx -> tx latency p50 [us]", "latency_p50_us"),
            ("rx -> tx latency p99 [us]", "latency_p99_us"),
            ("rx -> tx latency max [us]", "latency_max_us"),
            ("tick lateness p99 [us]", "lateness_p99_us"),
            ("tick lateness p99.9 [us]", "lateness_p999_us"),
            ("tick lateness max [us]", "lateness_max_us"),
            ("ticks", "ticks"), ("missed deadlines", "missed_deadlines"),
            ("samples accepted", "accepted_samples"), ("watchdog trips", "watchdog_trips")]
    for label, key in rows:
        print(f"  {label:<30}" + "".join(f"{results[name][key]:>25.0f}" for name in configs))
    print(f"  (real-time priority granted: {bool(results['real-time priority']['realtime'])}; "
          f"rx -> tx runs from the hub's send stamp of the position frame to the end of the "
          f"ECU's send of its answer; targets: latency p99 < 300 us, lateness p99.9 < 200 us "
          f"with real-time priority)")
    return {"machine_jitter": jitter, "hub_latency": lat, "hub_latency_2_clients": lat2,
            "tcp_floor": floor,
            "hub_throughput": thr,
            "ecu": results}


if __name__ == "__main__":
    main()

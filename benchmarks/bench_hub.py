"""Benchmark of the loopback hub `lap-vcan`: relay throughput and one-way latency.

    python benchmarks/bench_hub.py [--frames 200000] [--clients 2] [--json FILE]

The hub runs in its own process, as in use. Throughput: one sender process writes frames as fast
as TCP takes them; each receiver process counts frames from the first to the last and the rate is
frames / (last - first). Latency: two clients in this process, one frame at a time, 1 ms apart;
one-way = receive time - send time on the same monotonic clock. Reported for raw-socket clients
(the hub's own cost) and for python-can's socketcand client (what our tools see).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import socket
import statistics
import subprocess
import sys
import time

import can

from lap_vehicle.bus import open_bus
from lap_vehicle.bus.hub import JOIN_HOLD_S


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _connect(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    assert sock.recv(64) == b"< hi >"
    sock.sendall(b"< open vcan0 >")
    assert sock.recv(64) == b"< ok >"
    sock.sendall(b"< rawmode >")
    assert sock.recv(64) == b"< ok >"
    return sock


def _receiver(port: int, frames: int, ready, result) -> None:
    sock = _connect(port)
    ready.set()
    count, first, tail = 0, None, b""
    while count < frames:
        chunk = sock.recv(1 << 20)
        if not chunk:
            break
        if first is None:
            first = time.perf_counter()
        data = tail + chunk
        cut = data.rfind(b">") + 1
        count += data[:cut].count(b"< frame")
        tail = data[cut:]
    result.put((count, time.perf_counter() - first))


def _sender(port: int, frames: int) -> None:
    sock = _connect(port)
    time.sleep(JOIN_HOLD_S + 0.1)
    batch = b"< send 123 8 1 2 3 4 5 6 7 8 >" * 1000
    for _ in range(frames // 1000):
        sock.sendall(batch)
    time.sleep(1.0)
    sock.close()


def throughput(port: int, frames: int, clients: int) -> dict:
    ctx = mp.get_context("spawn")
    result = ctx.Queue()
    receivers = []
    for _ in range(clients - 1):
        ready = ctx.Event()
        proc = ctx.Process(target=_receiver, args=(port, frames, ready, result))
        proc.start()
        ready.wait(10)
        receivers.append(proc)
    time.sleep(JOIN_HOLD_S + 0.1)
    sender = ctx.Process(target=_sender, args=(port, frames))
    sender.start()
    outcomes = [result.get(timeout=300) for _ in receivers]
    sender.join()
    for proc in receivers:
        proc.join()
    rates = [count / seconds for count, seconds in outcomes]
    return {"clients": clients, "frames": frames, "received": [c for c, _ in outcomes],
            "frames_per_s_per_receiver": min(rates), "frames_per_s_delivered_total": sum(rates)}


def _percentiles(samples_s: list[float]) -> dict:
    ms = sorted(s * 1e3 for s in samples_s)
    pick = lambda q: ms[min(len(ms) - 1, int(q * len(ms)))]  # noqa: E731
    return {"n": len(ms), "p50_ms": pick(0.50), "p90_ms": pick(0.90), "p99_ms": pick(0.99),
            "max_ms": ms[-1], "mean_ms": statistics.fmean(ms)}


def latency_raw(port: int, samples: int) -> dict:
    a, b = _connect(port), _connect(port)
    time.sleep(JOIN_HOLD_S + 0.1)
    out = []
    for _ in range(samples):
        t0 = time.perf_counter()
        a.sendall(b"< send 123 8 1 2 3 4 5 6 7 8 >")
        data = b""
        while not data.endswith(b">"):
            data += b.recv(4096)
        out.append(time.perf_counter() - t0)
        time.sleep(0.001)
    a.close()
    b.close()
    return _percentiles(out)


def latency_python_can(port: int, samples: int) -> dict:
    a = open_bus(f"socketcand://127.0.0.1:{port}/vcan0")
    b = open_bus(f"socketcand://127.0.0.1:{port}/vcan0")
    time.sleep(JOIN_HOLD_S + 0.1)
    msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)
    out = []
    for _ in range(samples):
        t0 = time.perf_counter()
        a.send(msg)
        while b.recv(1.0) is None:
            pass
        out.append(time.perf_counter() - t0)
        time.sleep(0.001)
    a.shutdown()
    b.shutdown()
    return _percentiles(out)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--clients", type=int, nargs="+", default=[2, 4])
    parser.add_argument("--latency-samples", type=int, default=3000)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    hub = subprocess.Popen([sys.executable, "-m", "lap_vehicle.bus.hub", "--port", "0"],
                           stdout=subprocess.PIPE, text=True)
    port = int(hub.stdout.readline().split("listening on ")[1].split()[0].rsplit(":", 1)[1])
    try:
        results = {"machine": f"{cpu_model()}, "
                              f"{mp.cpu_count()} cores, Python {platform.python_version()}",
                   "date": time.strftime("%Y-%m-%d"),
                   "throughput": [throughput(port, args.frames, n) for n in args.clients],
                   "latency_raw_client": latency_raw(port, args.latency_samples),
                   "latency_python_can_client": latency_python_can(port, args.latency_samples)}
    finally:
        hub.terminate()
        hub.wait(10)
    print(f"lap-vcan benchmark ({results['machine']}, {results['date']})")
    print(f"{'clients':>8} {'frames':>8} {'frames/s per receiver':>22} {'delivered frames/s':>19}")
    for row in results["throughput"]:
        print(f"{row['clients']:>8} {row['frames']:>8} {row['frames_per_s_per_receiver']:>22,.0f} "
              f"{row['frames_per_s_delivered_total']:>19,.0f}")
    for name in ("latency_raw_client", "latency_python_can_client"):
        lat = results[name]
        print(f"one-way latency, {name[8:].replace('_', ' ')}: p50 {lat['p50_ms']:.3f} ms, "
              f"p90 {lat['p90_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms, max {lat['max_ms']:.3f} ms "
              f"(n={lat['n']})")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

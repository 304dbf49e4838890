"""`lap-bench bus`: the loopback hub `lap-vcan`, relay throughput and one-way latency.

The hub runs in its own process, as in use. For each client count N (default 2 and 4):

- throughput: one sender process writes frames as fast as TCP takes them, N - 1 receiver
  processes count them; a receiver's rate is frames / (last - first arrival). Reported: the
  slowest receiver's rate and the total delivered (sum over receivers), and whether every receiver
  got every frame;
- one-way latency: one sender and N - 1 receivers in this process, one frame at a time, 1 ms
  apart; one-way = receive time - send time on the same monotonic clock, for every receiver.
  Once for raw-socket clients (the hub's own cost), once for python-can's socketcand client
  (what the project's tools see).
"""
from __future__ import annotations

import multiprocessing as mp
import socket
import subprocess
import sys
import time

from . import percentiles_ms

FRAME = b"< send 123 8 1 2 3 4 5 6 7 8 >"
RECV_TIMEOUT_S = 10.0  # a receiver that hears nothing this long stops counting (lost frames)


def _join_hold() -> float:
    from lap_vehicle.bus.hub import JOIN_HOLD_S

    return JOIN_HOLD_S


def _connect(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    for request, answer in ((None, b"< hi >"), (b"< open vcan0 >", b"< ok >"), (b"< rawmode >", b"< ok >")):
        if request:
            sock.sendall(request)
        got = sock.recv(64)
        if got != answer:
            raise RuntimeError(f"hub handshake: expected {answer!r}, got {got!r}")
    return sock


def _receiver(port: int, frames: int, ready, result) -> None:
    sock = _connect(port)
    sock.settimeout(RECV_TIMEOUT_S)
    ready.set()
    count, first, last, tail = 0, None, None, b""
    while count < frames:
        try:
            chunk = sock.recv(1 << 20)
        except socket.timeout:
            break
        if not chunk:
            break
        last = time.perf_counter()
        if first is None:
            first = last
        data = tail + chunk
        cut = data.rfind(b">") + 1
        count += data[:cut].count(b"< frame")
        tail = data[cut:]
    result.put((count, (last - first) if first is not None else 0.0))


def _sender(port: int, frames: int) -> None:
    sock = _connect(port)
    time.sleep(_join_hold() + 0.1)
    batch = FRAME * 1000
    for _ in range(frames // 1000):
        sock.sendall(batch)
    sock.sendall(FRAME * (frames % 1000))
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
        ready.wait(30)
        receivers.append(proc)
    time.sleep(_join_hold() + 0.1)
    sender = ctx.Process(target=_sender, args=(port, frames))
    sender.start()
    outcomes = [result.get(timeout=600) for _ in receivers]
    sender.join()
    for proc in receivers:
        proc.join()
    rates = [count / seconds if seconds > 0 else 0.0 for count, seconds in outcomes]
    received = [count for count, _ in outcomes]
    return {"clients": clients, "frames": frames, "received": received, "all_delivered": all(c == frames for c in received),
            "frames_per_s_per_receiver": min(rates), "frames_per_s_delivered_total": sum(rates)}


def latency_raw(port: int, samples: int, clients: int = 2) -> dict:
    tx = _connect(port)
    rx = [_connect(port) for _ in range(clients - 1)]
    time.sleep(_join_hold() + 0.1)
    out = []
    for _ in range(samples):
        t0 = time.perf_counter()
        tx.sendall(FRAME)
        for sock in rx:
            data = b""
            while not data.endswith(b">"):
                data += sock.recv(4096)
            out.append(time.perf_counter() - t0)
        time.sleep(0.001)
    for sock in (tx, *rx):
        sock.close()
    return {"clients": clients, **_ms(out)}


def latency_python_can(port: int, samples: int, clients: int = 2) -> dict:
    import can

    from lap_vehicle.bus import open_bus

    spec = f"socketcand://127.0.0.1:{port}/vcan0"
    tx = open_bus(spec)
    rx = [open_bus(spec) for _ in range(clients - 1)]
    time.sleep(_join_hold() + 0.1)
    msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)
    out = []
    for _ in range(samples):
        t0 = time.perf_counter()
        tx.send(msg)
        for bus in rx:
            while bus.recv(1.0) is None:
                pass
            out.append(time.perf_counter() - t0)
        time.sleep(0.001)
    for bus in (tx, *rx):
        bus.shutdown()
    return {"clients": clients, **_ms(out)}


def _ms(samples_s: list[float]) -> dict:
    p = percentiles_ms(samples_s)
    return {"n": p["n"], "p50_ms": p["p50"], "p90_ms": p["p90"], "p99_ms": p["p99"], "max_ms": p["max"],
            "mean_ms": p["mean"]}


class Hub:
    """`lap-vcan` on a free port in its own process."""

    def __enter__(self) -> "Hub":
        self.proc = subprocess.Popen([sys.executable, "-m", "lap_vehicle.bus.hub", "--port", "0"],
                                     stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        self.port = int(line.split("listening on ")[1].split()[0].rsplit(":", 1)[1])
        return self

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)


def run(args) -> dict:
    with Hub() as hub:
        res = {"throughput": [throughput(hub.port, args.frames, n) for n in args.clients]}
        if args.latency_samples > 0:
            res["latency_raw_client"] = [latency_raw(hub.port, args.latency_samples, n) for n in args.clients]
            res["latency_python_can_client"] = [latency_python_can(hub.port, args.latency_samples, n) for n in args.clients]
    return res


def table(res: dict) -> str:
    lines = ["lap-bench bus (lap-vcan loopback hub, 1 sender)",
             f"{'clients':>8} {'frames':>8} {'all delivered':>13} {'frames/s per receiver':>22} {'delivered frames/s':>19}"]
    for row in res["throughput"]:
        lines.append(f"{row['clients']:>8} {row['frames']:>8} {str(row['all_delivered']):>13} "
                     f"{row['frames_per_s_per_receiver']:>22,.0f} {row['frames_per_s_delivered_total']:>19,.0f}")
    for key, label in (("latency_raw_client", "raw socket"), ("latency_python_can_client", "python-can")):
        for lat in res.get(key, []):
            lines.append(f"one-way latency, {label} clients, {lat['clients']} clients: p50 {lat['p50_ms']:.3f} ms, "
                         f"p90 {lat['p90_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms, max {lat['max_ms']:.3f} ms (n={lat['n']})")
    return "\n".join(lines)


def add_args(p) -> None:
    p.add_argument("--frames", type=int, default=200_000, help="frames the sender writes per client count (default 200000)")
    p.add_argument("--clients", type=int, nargs="+", default=[2, 4], help="client counts, sender included (default 2 4)")
    p.add_argument("--latency-samples", type=int, default=3000, help="frames sent one at a time per case (0: skip)")

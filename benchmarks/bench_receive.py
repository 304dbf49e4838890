"""What the bus receive thread costs the planning thread, on a recorded bus, receive path by receive path.

    python benchmarks/bench_receive.py BUS_LOG [--seconds 20] [--rounds 3] [--receivers notifier,batch]
                                       [--json FILE]

BUS_LOG is a `bus.log` of a `lap-rig` run (a crowded scenario's is the hard case: 32 objects, about
1,200 accepted frames a second). A loopback hub (`lap-vcan`) and a replayer, each a process of its
own pinned with this one's receive side to the first CPU, send every frame of the log that the
planner does not send itself, at the log's own pace, through the hub to this process. Here the
runtime's own receive side (the filtering socketcand client, the E2E decoder and the InputCache)
runs as `lap-vehicle` runs it, and a stand-in for the planning thread, pinned to the last CPU,
alternates pure-Python work (the runtime's features, tracking, selection and smoothing hold the
GIL) with GIL-free waits (inference: torch releases the GIL). For each Python unit it records wall
time, its own CPU time and its run-queue time; what is left of the wall time is *blocked*, the
time the stand-in waited for the GIL that the receive thread held or was handing back.

Receivers (each runs `--seconds` per round, taking turns over `--rounds` so a drift of the host's
speed falls on all alike):
- `notifier`: python-can's Notifier calling `InputCache.on_message_received`, as shipped up to
  session 31 (`[runtime] receive_batch_ms = 0`);
- `batch:MS`: `lap_vehicle.runtime.inputs.BatchReceiver`, which waits for the socket, lets a burst
  settle for MS and reads it all in one C call without the GIL, then parses it and hands the
  cache the batch (decoded outside its lock, the lock taken per frame), at normal priority;
- `batch:MS:rtN`: the same thread under SCHED_FIFO N, as `lap-vehicle` runs it (`[runtime]
  receive_rt_priority`; the shipped configuration is `batch:5:rt8`). Without the privilege the
  JSON's `receive_priority` says it was not granted.

Printed and in the JSON: the stand-in's blocked time per second of its Python work (p50 / p99 of
its units, and the total), the receive thread's CPU time per accepted frame and its wake-ups.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

PYTHON_UNIT_LOOPS = 6000  # one unit of the stand-in's Python work: about 1 ms on this machine kind
UNITS_PER_CYCLE = 15  # the runtime's Python stages of one planning cycle: about 15 ms
INFERENCE_S = 0.020  # [s] the GIL-free part of one cycle (torch's inference)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def replay(log: str, port: int) -> None:
    """Send the log's frames that PLANNER does not send, at the log's pace (the replayer process)."""
    import can

    from lap_vehicle.bus.dbc import acceptance_filters, load_database

    own = {m.frame_id for m in load_database().messages if "PLANNER" in m.senders}
    frames = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in can.LogReader(log)
              if m.arbitration_id not in own]
    del acceptance_filters
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def expect(reply: bytes) -> None:
        got = b""
        while b">" not in got:
            got += sock.recv(64)
        assert got.strip() == reply, got

    expect(b"< hi >")
    sock.sendall(b"< open vcan0 >")
    expect(b"< ok >")
    sock.sendall(b"< rawmode >")
    expect(b"< ok >")
    start_log, start = frames[0][0], time.monotonic() + 0.5
    while True:  # loop the log until killed
        for stamp, can_id, data in frames:
            due = start + (stamp - start_log)
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            # one send per frame, as every node of the rig sends them
            sock.sendall(f"< send {can_id:03X} {len(data)} {' '.join(f'{b:x}' for b in data)} >".encode())
        start += frames[-1][0] - start_log + 0.01


def _python_unit() -> int:
    total = 0
    for i in range(PYTHON_UNIT_LOOPS):
        total += i * i % 7
    return total


def run_receiver(kind: str, port: int, seconds: float, batch_ms: float, rt_priority: int = 0) -> dict:
    """One receiver for `seconds`: the stand-in's blocked times and the receive thread's costs."""
    import can

    from lap_vehicle.bus.dbc import acceptance_filters
    from lap_vehicle.bus.transport import open_bus
    from lap_vehicle.runtime.inputs import BatchReceiver, InputCache
    from lap_vehicle.runtime.timing import ThreadTimesReader, thread_cpu_report

    bus = open_bus(f"socketcand://127.0.0.1:{port}/vcan0", can_filters=acceptance_filters("PLANNER"))
    cache = InputCache(time.monotonic)
    if kind == "notifier":
        receiver = can.Notifier(bus, [cache], timeout=0.1)
        stop = receiver.stop
        thread_name = None
    elif kind == "batch":
        receiver = BatchReceiver(bus, cache, batch_s=batch_ms / 1e3, rt_priority=rt_priority)
        receiver.start()
        stop = receiver.stop
        thread_name = receiver.thread_name
    else:
        raise SystemExit(f"unknown receiver {kind!r}; use notifier or batch")
    time.sleep(1.0)  # frames flowing, caches warm
    before = thread_cpu_report()
    frames_before = cache.frames
    blocked, cpu_units, cycle_blocked = [], [], []

    def stand_in() -> None:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        read = ThreadTimesReader()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for _ in range(UNITS_PER_CYCLE):
                t0, s0 = time.perf_counter(), read()
                _python_unit()
                t1, s1 = time.perf_counter(), read().since(s0)
                blocked.append(max(0.0, (t1 - t0) - s1.cpu - s1.queued))
                cpu_units.append(s1.cpu)
            cycle_blocked.append(sum(blocked[-UNITS_PER_CYCLE:]))
            time.sleep(INFERENCE_S)

    worker = threading.Thread(target=stand_in, name="stand-in")
    worker.start()
    worker.join()
    after = thread_cpu_report()
    frames = cache.frames - frames_before
    stop()
    bus.shutdown()
    names = [n for n in after if n.startswith("Thread-") or n == thread_name or "Notifier" in n
             or n.startswith("can.notifier")]
    receive = {}
    for name in names:
        if name in before:
            receive = {k: after[name][k] - before[name][k] for k in ("cpu_s", "queued_s", "slices")}
            receive["thread"] = name
    blocked_ms = np.array(blocked) * 1e3
    python_s = float(np.sum(cpu_units))
    return {
        "receiver": kind if kind != "batch" else f"batch:{batch_ms:g}" + (f":rt{rt_priority}" if rt_priority else ""),
        "batch_ms": batch_ms if kind == "batch" else None,
        "receive_priority": receiver.priority if kind == "batch" else "normal",
        "frames": frames,
        "frames_per_s": frames / seconds,
        "stand_in_units": len(blocked),
        "stand_in_python_s": python_s,
        "blocked_ms_per_python_s": float(np.sum(blocked_ms) / python_s),
        "blocked_unit_ms": {"p50": float(np.percentile(blocked_ms, 50)), "p99": float(np.percentile(blocked_ms, 99)),
                            "max": float(blocked_ms.max())},
        # per stand-in cycle (UNITS_PER_CYCLE units, the Python stages of one planning cycle): the
        # figure to hold against the watchdog's waits.blocked of a rig run
        "blocked_cycle_ms": {q: float(np.percentile(np.array(cycle_blocked) * 1e3, p))
                             for q, p in (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))},
        "receive_thread": receive,
        "receive_cpu_us_per_frame": receive.get("cpu_s", float("nan")) / max(frames, 1) * 1e6,
        "receive_slices_per_frame": receive.get("slices", float("nan")) / max(frames, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bus_log", nargs="?")
    ap.add_argument("--seconds", type=float, default=20.0, help="[s] per receiver and round (default 20)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--receivers", default="notifier,batch:5",
                    help="comma-separated: notifier, batch:MS (settle time in ms), batch:MS:rtN (under SCHED_FIFO N, "
                         "as [runtime] receive_rt_priority; the shipped default is batch:5:rt8)")
    ap.add_argument("--switch-interval-ms", type=float, default=1.0,
                    help="[ms] sys.setswitchinterval, as lap-vehicle sets it ([runtime] gil_switch_interval_ms, default 1)")
    ap.add_argument("--json", default=None, metavar="FILE")
    ap.add_argument("--replay", default=None, help=argparse.SUPPRESS)  # the replayer process
    ap.add_argument("--port", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.replay:
        replay(args.replay, args.port)
        return 0
    if not args.bus_log:
        ap.error("give a BUS_LOG (a lap-rig run's bus.log)")
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        raise SystemExit("needs two CPUs: the stand-in planning thread takes the last one alone")
    os.sched_setaffinity(0, set(cpus[:-1]))  # everything but the stand-in stays off its CPU
    sys.setswitchinterval(args.switch_interval_ms / 1e3)
    port = _free_port()
    hub = subprocess.Popen([sys.executable, "-m", "lap_vehicle.bus.hub", "--port", str(port)])
    time.sleep(1.5)
    replayer = subprocess.Popen([sys.executable, __file__, "--replay", args.bus_log, "--port", str(port)])
    time.sleep(1.0)
    rows = []
    try:
        for round_no in range(args.rounds):
            for spec in args.receivers.split(","):
                kind, _, rest = spec.strip().partition(":")
                batch, _, rt = rest.partition(":")
                if rt and not rt.startswith("rt"):
                    raise SystemExit(f"receiver {spec!r}: the third part is rtN (a SCHED_FIFO priority), e.g. batch:5:rt8")
                row = run_receiver(kind, port, args.seconds, float(batch or 5), int(rt[2:] or 0) if rt else 0)
                row["round"] = round_no
                rows.append(row)
                print(f"round {round_no} {row['receiver']:>11}: {row['frames_per_s']:.0f} frames/s, blocked "
                      f"{row['blocked_ms_per_python_s']:.1f} ms per s of Python work (per cycle p50 "
                      f"{row['blocked_cycle_ms']['p50']:.2f} / p99 {row['blocked_cycle_ms']['p99']:.2f} / max "
                      f"{row['blocked_cycle_ms']['max']:.2f} ms), "
                      f"receive thread {row['receive_cpu_us_per_frame']:.1f} us CPU and "
                      f"{row['receive_slices_per_frame']:.2f} wake-ups per frame", flush=True)
    finally:
        replayer.kill()
        hub.terminate()
        replayer.wait()
        hub.wait()
    summary = {}
    for kind in dict.fromkeys(r["receiver"] for r in rows):
        mine = [r for r in rows if r["receiver"] == kind]
        summary[kind] = {k: float(np.median([r[k] for r in mine]))
                         for k in ("blocked_ms_per_python_s", "receive_cpu_us_per_frame", "receive_slices_per_frame",
                                   "frames_per_s")}
        for q in ("p50", "p99", "max"):
            summary[kind][f"blocked_cycle_{q}_ms"] = float(np.median([r["blocked_cycle_ms"][q] for r in mine]))
        print(f"{kind:>11} (median of {len(mine)}): blocked {summary[kind]['blocked_ms_per_python_s']:.1f} ms/s, "
              f"per cycle p50 {summary[kind]['blocked_cycle_p50_ms']:.2f} / p99 {summary[kind]['blocked_cycle_p99_ms']:.2f}"
              f" / max {summary[kind]['blocked_cycle_max_ms']:.2f} ms, "
              f"receive {summary[kind]['receive_cpu_us_per_frame']:.1f} us/frame, "
              f"{summary[kind]['receive_slices_per_frame']:.2f} wake-ups/frame")
    if args.json:
        Path(args.json).write_text(json.dumps({"bus_log": args.bus_log, "seconds": args.seconds, "rounds": args.rounds,
                                               "switch_interval_ms": args.switch_interval_ms, "summary": summary, "rows": rows},
                                              indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

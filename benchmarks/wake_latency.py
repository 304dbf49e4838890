"""How late a real-time thread wakes on this host: a cyclictest in Python, in a process of its own.

    python benchmarks/wake_latency.py --seconds 300 --cpu 0 --priority 10

One thread under SCHED_FIFO sleeps to absolute 20 ms deadlines, as the setpoint thread does, and
records how late each wake-up came and the period error between wake-ups. It has its own GIL
and sends nothing, so next to a rig run (`lap-bench loop`, on the CPU the setpoint thread shares
with the hub, the ECU and the world) its tail is what the host and the scheduler give any thread
there: the floor under the setpoint stream's jitter, and what a stream in its own process would
get. Bins of 0.05 ms, upper edges (DelayHistogram).
"""
import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from lap_vehicle.runtime.timing import CONTROL_PERIOD_S, DelayHistogram, apply_realtime_priority  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--cpu", type=int, default=None, help="pin to this CPU (default: as started)")
    p.add_argument("--priority", type=int, default=10, help="SCHED_FIFO priority, 0 = normal")
    args = p.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    granted = apply_realtime_priority(args.priority)
    late, period_error = DelayHistogram(), DelayHistogram()
    start = time.monotonic() + CONTROL_PERIOD_S
    last = None
    for k in range(int(args.seconds / CONTROL_PERIOD_S)):
        deadline = start + k * CONTROL_PERIOD_S
        remaining = deadline - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        woke = time.monotonic()
        late.add(woke - deadline)
        if last is not None and woke - last < 1.5 * CONTROL_PERIOD_S:
            period_error.add(abs(woke - last - CONTROL_PERIOD_S))
        last = woke
    for name, h in (("wake-up lateness", late), ("period error", period_error)):
        d = h.to_dict()
        print(f"{name}: n {d['n']} p50 {d['p50_ms']:.2f} ms p99 {d['p99_ms']:.2f} ms max {d['max_ms']:.2f} ms "
              f"(CPU {args.cpu if args.cpu is not None else 'any'}, {granted})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

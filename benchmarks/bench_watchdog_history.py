"""What the watchdog's history costs the loop against the drive's length: a report written, a full
collection, the memory held, and a record.

    python benchmarks/bench_watchdog_history.py [--hours 1]

The loop hands the watchdog a `CycleRecord` per planning cycle (10 Hz). This records the cycles
of 30 s, 5 min and `--hours` of driving, with the stages and thread times a real cycle carries,
and at each length times, in one process as the loop would:
- one full `gc.collect()`: Python's own full collections walk every object that survived since
  startup's `gc.freeze()`, holding the GIL; then the same after a `gc.freeze()`, what
  `GcMonitor.settle` (`[runtime] gc_settle_each_cycle`) leaves it to walk;
- `write_report(html=False)`: the summary and report.json, what the running loop writes every 10 s
  (before matplotlib is imported: the running loop never imports it);
and then, in a watchdog of its own, `write_report()`: the same with report.html and its two
matplotlib figures (the first one with matplotlib's import), what the loop wrote every 10 s until
session 32 and now writes at exit; and last, in a third, under tracemalloc, the memory the
watchdog holds at each length; and what `record()` costs a cycle, in 5 fresh watchdogs.

Since session 34 the watchdog keeps bounded histograms, not the records, so the figures should
not grow with the drive (but for the timeline's float per cycle); run it with the watchdog of an
earlier commit on PYTHONPATH to see what they were.
"""
from __future__ import annotations

import argparse
import gc
import random
import tempfile
import time
import tracemalloc

from lap_vehicle.runtime.timing import ThreadTimes
from lap_vehicle.runtime.watchdog import CycleRecord, LatencyWatchdog

STAGES = ("input_age", "tracking", "features", "inference", "inference_cpu", "selection", "smoothing", "transmit")


def _ms(fn) -> float:
    began = time.perf_counter()
    fn()
    return (time.perf_counter() - began) * 1e3


def _record(i: int, rng: random.Random) -> CycleRecord:
    """A cycle with the stages and thread times of a real one."""
    return CycleRecord(index=i, start=i * 0.1, stages={s: rng.random() * 0.01 for s in STAGES},
                       total=0.04, missed=False, cpu=0.035, queued=0.0, slices=10.0, steal=0.0,
                       stage_times={s: ThreadTimes(0.001, 0.0, 2.0) for s in STAGES})


def _cycles(watchdog: LatencyWatchdog) -> int:
    return watchdog.cycles if hasattr(watchdog, "cycles") else len(watchdog.records)  # records: before session 34


def _grow(watchdog: LatencyWatchdog, cycles: int, rng=random.Random(0)) -> None:
    """Record cycles until `cycles` are on record."""
    while _cycles(watchdog) < cycles:
        watchdog.record(_record(_cycles(watchdog), rng))


def _record_us(cycles: int = 20000, rounds: int = 5) -> list[float]:
    """[us] what `record()` costs a cycle, in `rounds` fresh watchdogs fed the same records."""
    records = [_record(i, random.Random(i)) for i in range(cycles)]
    costs = []
    for _ in range(rounds):
        watchdog = LatencyWatchdog(budget_s=0.06)
        began = time.perf_counter()
        for record in records:
            watchdog.record(record)
        costs.append((time.perf_counter() - began) / cycles * 1e6)
    return costs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="the longest drive, at 10 Hz (default 1)")
    ap.add_argument("--record-cycles", type=int, default=20000,
                    help="records fed to each of 5 fresh watchdogs to time record() (default 20000)")
    args = ap.parse_args(argv)
    gc.collect()
    gc.freeze()  # as lap-vehicle does before its loop
    out = tempfile.mkdtemp(prefix="watchdog-history-")
    lengths = (300, 3000, int(args.hours * 36000))
    # First what the running loop pays, before matplotlib is imported (the loop never imports it:
    # its figures are drawn at exit), then the figures, in a watchdog of their own.
    watchdog = LatencyWatchdog(budget_s=0.06)
    for cycles in lengths:
        _grow(watchdog, cycles)
        collect_ms = _ms(gc.collect)
        json_ms = _ms(lambda: watchdog.write_report(out, html=False))
        print(f"{cycles:6d} cycles ({cycles / 600:6.1f} min): one full collection {collect_ms:6.1f} ms; "
              f"report.json {json_ms:6.1f} ms", flush=True)
    gc.freeze()
    print(f"the same records frozen (GcMonitor.settle, each cycle): one full collection {_ms(gc.collect):.2f} ms",
          flush=True)
    del watchdog
    gc.unfreeze()
    gc.collect()
    watchdog = LatencyWatchdog(budget_s=0.06)
    for cycles in lengths:
        _grow(watchdog, cycles)
        html_ms = _ms(lambda: watchdog.write_report(out))
        html_again_ms = _ms(lambda: watchdog.write_report(out))
        print(f"{cycles:6d} cycles: report.json and report.html {html_ms:7.1f} ms, again {html_again_ms:7.1f} ms",
              flush=True)
    del watchdog
    gc.collect()
    # The memory last: tracemalloc slows every allocation, so nothing above is timed under it.
    tracemalloc.start()
    watchdog = LatencyWatchdog(budget_s=0.06)
    for cycles in lengths:
        _grow(watchdog, cycles)
        held_mb = tracemalloc.get_traced_memory()[0] / 1e6
        print(f"{cycles:6d} cycles: the watchdog holds {held_mb:7.1f} MB ({held_mb * 1e6 / cycles:7.0f} B a cycle)",
              flush=True)
    tracemalloc.stop()
    del watchdog
    gc.collect()
    costs = _record_us(args.record_cycles)
    print(f"record(): {' '.join(f'{c:.1f}' for c in costs)} us a cycle ({len(costs)} rounds of "
          f"{args.record_cycles} records), best {min(costs):.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What the watchdog's growing history costs the loop: a report written, and a full collection.

    python benchmarks/bench_watchdog_history.py [--hours 1]

The runtime keeps a `CycleRecord` per planning cycle (10 Hz) for its report. This builds the
records of 30 s, 5 min and `--hours` of driving, with the stages and thread times a real cycle
carries, and at each length times, in one process as the loop would:
- one full `gc.collect()`: Python's own full collections walk every object that survived since
  startup's `gc.freeze()`, holding the GIL; then the same after a `gc.freeze()`, what
  `GcMonitor.settle` (`[runtime] gc_settle_each_cycle`) leaves it to walk;
- `write_report(html=False)`: the summary and report.json, what the running loop writes every 10 s
  (before matplotlib is imported: the running loop never imports it);
and then, in a watchdog of its own, `write_report()`: the same with report.html and its two
matplotlib figures (the first one with matplotlib's import), what the loop wrote every 10 s until
session 32 and now writes at exit.
"""
from __future__ import annotations

import argparse
import gc
import random
import tempfile
import time

from lap_vehicle.runtime.timing import ThreadTimes
from lap_vehicle.runtime.watchdog import CycleRecord, LatencyWatchdog

STAGES = ("input_age", "tracking", "features", "inference", "inference_cpu", "selection", "smoothing", "transmit")


def _ms(fn) -> float:
    began = time.perf_counter()
    fn()
    return (time.perf_counter() - began) * 1e3


def _grow(watchdog: LatencyWatchdog, cycles: int, rng=random.Random(0)) -> None:
    """Record cycles until `cycles` are on record, each with the stages and thread times of a real one."""
    while len(watchdog.records) < cycles:
        i = len(watchdog.records)
        watchdog.record(CycleRecord(index=i, start=i * 0.1, stages={s: rng.random() * 0.01 for s in STAGES},
                                    total=0.04, missed=False, cpu=0.035, queued=0.0, slices=10.0, steal=0.0,
                                    stage_times={s: ThreadTimes(0.001, 0.0, 2.0) for s in STAGES}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="the longest drive, at 10 Hz (default 1)")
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

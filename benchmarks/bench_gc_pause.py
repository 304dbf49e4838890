"""How long one full garbage collection holds the GIL as the watchdog's history grows.

    python benchmarks/bench_gc_pause.py [--hours 1]

The runtime keeps a `CycleRecord` per planning cycle (10 Hz) for its report. Python's own full
collections walk every object that survived since startup's `gc.freeze()`, so their pause grows
with the drive; `GcMonitor.settle` (`[runtime] gc_settle_each_cycle`) freezes each cycle's
survivors so that no collection walks them again. This builds the records of `--hours` of
driving, with the stages and thread times a real cycle carries, and times one full collection
after a tenth of it, after all of it, and after a freeze.
"""
from __future__ import annotations

import argparse
import gc
import random
import time

from lap_vehicle.runtime.timing import ThreadTimes
from lap_vehicle.runtime.watchdog import CycleRecord, LatencyWatchdog

STAGES = ("input_age", "tracking", "features", "inference", "inference_cpu", "selection", "smoothing", "transmit")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="of driving at 10 Hz (default 1)")
    args = ap.parse_args(argv)
    gc.collect()
    gc.freeze()  # as lap-vehicle does before its loop
    watchdog = LatencyWatchdog(budget_s=0.06)
    rng = random.Random(0)
    total = int(args.hours * 36000)
    for cycles in (total // 10, total):
        while len(watchdog.records) < cycles:
            i = len(watchdog.records)
            watchdog.record(CycleRecord(index=i, start=i * 0.1, stages={s: rng.random() * 0.01 for s in STAGES},
                                        total=0.04, missed=False, cpu=0.035, queued=0.0, slices=10.0, steal=0.0,
                                        stage_times={s: ThreadTimes(0.001, 0.0, 2.0) for s in STAGES}))
        began = time.perf_counter()
        gc.collect()
        print(f"{cycles} cycle records ({cycles / 36000:.2f} h at 10 Hz): one full collection "
              f"{(time.perf_counter() - began) * 1e3:.1f} ms")
    gc.freeze()
    began = time.perf_counter()
    gc.collect()
    print(f"the same records frozen (what GcMonitor.settle does each cycle): {(time.perf_counter() - began) * 1e3:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

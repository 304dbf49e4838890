"""The tracker's cost per sensor cycle on a recorded rig run.

    python benchmarks/bench_tracker_replay.py RUN_DIR [--out DIR]

Replays one scenario directory of a `lap-rig` run (`bus.log`, `scenario.json.gz`) through
`lap-vehicle replay` and times every `MultiObjectTracker.step` (predict, gate, assign, update,
birth) on the wall clock. Compare two versions of the tracker on the same log, and diff the two
replays' `setpoints.csv` to check that they track alike (docs/performance.md, 2026-12-18).
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, help="one scenario's directory of a lap-rig run")
    ap.add_argument("--out", type=Path, default=None, help="replay output (default reports/bench_tracker/<scenario>)")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=FutureWarning)
    import lap_vehicle.cli as cli
    import lap_vehicle.runtime.tracking as tracking

    spent: list[float] = []
    step = tracking.MultiObjectTracker.step

    def timed_step(self, t, detections):
        start = time.perf_counter()
        step(self, t, detections)
        spent.append(time.perf_counter() - start)

    tracking.MultiObjectTracker.step = timed_step
    out = args.out or Path("reports") / "bench_tracker" / args.run_dir.name
    code = cli.main(["replay", str(args.run_dir / "bus.log"), "--map", str(args.run_dir / "scenario.json.gz"),
                     "--out", str(out)])
    if code or not spent:
        return code or 2
    spent.sort()
    print(f"tracker.step: {len(spent)} sensor cycles, mean {sum(spent) / len(spent) * 1e3:.3f} ms, "
          f"p50 {spent[len(spent) // 2] * 1e3:.3f} ms, max {spent[-1] * 1e3:.3f} ms; setpoints in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

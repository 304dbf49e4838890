"""Where a planner's time goes, by ATen operator: torch.profiler over the shipped artifact.

    python benchmarks/profile_planner.py [ARTIFACT] [--plans 40] [--by-shape] [--rows 30]

Loads ARTIFACT (default `model/artifacts/lap.pt`) as the runtime does (`load_planner`), plans the
8 smoke scenes of `lap-bench latency` at one torch thread, warms up (the profiling executor
specialises on its first calls), prints the median of 100 timed plans, then profiles `--plans`
plans and prints the operators by self CPU time (`--by-shape`: split by input shapes, which also
slows the profiled plans). Divide a row's total by `--plans` for its share of one plan. A tool for
deciding what to optimise; the figures that count are `lap-bench latency`'s.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("artifact", nargs="?", default=str(ROOT / "model" / "artifacts" / "lap.pt"))
    ap.add_argument("--plans", type=int, default=40)
    ap.add_argument("--by-shape", action="store_true")
    ap.add_argument("--rows", type=int, default=30)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    from torch.profiler import ProfilerActivity, profile

    from lap_bench import quiet_torchscript
    from lap_bench.latency import scene_features
    from lap_vehicle.planner_artifact import load_planner

    scenes, _ = scene_features(8)
    with quiet_torchscript():
        planner = load_planner(args.artifact)
    for i in range(20):
        planner.plan(scenes[i % 8])
    times = []
    for i in range(100):
        t0 = time.perf_counter()
        planner.plan(scenes[i % 8])
        times.append(time.perf_counter() - t0)
    times.sort()
    print(f"{Path(args.artifact).name}: p50 {times[50] * 1e3:.2f} ms per plan over 100 plans (1 thread)")
    with profile(activities=[ProfilerActivity.CPU], record_shapes=args.by_shape) as prof:
        for i in range(args.plans):
            planner.plan(scenes[i % 8])
    table = prof.key_averages(group_by_input_shape=args.by_shape)
    print(f"{args.plans} profiled plans:")
    print(table.table(sort_by="self_cpu_time_total", row_limit=args.rows, max_name_column_width=48,
                      max_shapes_column_width=70))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

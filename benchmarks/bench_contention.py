"""How much the other core's work slows the planner's inference on this machine.

    python benchmarks/bench_contention.py [--iters 20] [--rounds 8] [--json FILE]

The rig runs the world, the ECU, the hub and lap-vehicle's own bus threads next to inference on
two cores, and inference inside it ran 1.5x slower than `lap-bench latency` on a quiet machine
(docs/performance.md, 2026-12-17). This times the shipped `lap.pt` (one torch thread, the
runtime's call, after warm-up) three ways, taking turns in rounds: with the other core idle, with a
pure-Python busy loop on it (what the GIL-bound processes of the rig do), and with a numpy
matmul loop on it (work that competes for the same floating-point units, caches and memory
bandwidth). Each load runs in a process of its own, pinned to the core inference is not on when
the machine has two or more. The medians say whether the cores share more than the scheduler.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings

import numpy as np

LOADS = {
    "idle": None,
    "python_busy_loop": "while True: pass",
    "numpy_matmul_loop": ("import numpy as np\na = np.random.rand(1000, 1000).astype(np.float32)\n"
                          "while True: a @ a"),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=20, help="timed plans per load and round (after 15 warm-up plans)")
    ap.add_argument("--rounds", type=int, default=8, help="rounds in which the loads take turns")
    ap.add_argument("--model", default="model/artifacts/lap.pt")
    ap.add_argument("--json", default=None, metavar="FILE")
    args = ap.parse_args(argv)

    import torch
    warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=FutureWarning)
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    from lap_bench.latency import scene_features
    from lap_vehicle.planner_artifact import load_planner

    cores = sorted(os.sched_getaffinity(0))
    here, other = cores[0], cores[-1]
    if len(cores) > 1:
        os.sched_setaffinity(0, {here})
    scenes, source = scene_features(4)
    planner = load_planner(args.model)
    for i in range(15):
        planner.plan(scenes[i % len(scenes)])
    result = {"model": args.model, "scenes": source, "iters": args.iters, "rounds": args.rounds, "cores": cores,
              "loads": {}}
    # The loads take turns in rounds, so that a drift of the machine's speed (this project's
    # machines share their host) falls on all of them alike rather than on whichever ran last.
    times: dict[str, list[float]] = {name: [] for name in LOADS}
    for _ in range(args.rounds):
        for name, code in LOADS.items():
            load = None
            if code is not None:
                load = subprocess.Popen([sys.executable, "-c", code])
                if len(cores) > 1:
                    os.sched_setaffinity(load.pid, {other})
                time.sleep(0.5)  # let it get going
            try:
                for i in range(args.iters):
                    t = time.perf_counter()
                    planner.plan(scenes[i % len(scenes)])
                    times[name].append(time.perf_counter() - t)
            finally:
                if load is not None:
                    load.kill()
                    load.wait()
    for name, values in times.items():
        ms = np.array(values) * 1e3
        result["loads"][name] = {"p50_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)), "n": len(ms)}
        print(f"{name:<20} inference p50 {np.median(ms):6.1f} ms  p90 {np.percentile(ms, 90):6.1f} ms", flush=True)
    idle = result["loads"]["idle"]["p50_ms"]
    result["slowdown_vs_idle"] = {k: v["p50_ms"] / idle for k, v in result["loads"].items()}
    result["utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    result["load_average_1_5_15"] = list(os.getloadavg())
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Whether the rig's inputs, rather than the rig, make inference slower inside it.

    python benchmarks/bench_rig_inputs.py RUN_DIR [--iters 30] [--json FILE]

RUN_DIR is one scenario's directory of a `lap-rig` run (its `bus.log` and `scenario.json.gz`).
The bus log is replayed through `lap-vehicle replay` (the runtime's own tracker and feature
builder, on the log's timestamps) and every cycle's features are kept; then the shipped `lap.pt`
(one torch thread, the runtime's call, after warm-up) plans on 8 of those scenes and on the 8
scenes of `lap-bench latency`, taking turns, each also with denormals flushed. Equal medians
mean the static-shape network costs the same on what the rig feeds it (docs/performance.md,
2026-12-18).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np


def rig_features(run_dir: Path) -> list[dict]:
    """The features of every planning cycle of a replay of `run_dir/bus.log`."""
    import lap_vehicle.cli as cli

    recorded: list[dict] = []
    load = cli._load_planner

    def recording_loader(path, config, seed):
        artifact, plan = load(path, config, seed)

        def plan_and_keep(features):
            recorded.append({k: np.array(v) for k, v in features.items()})
            return plan(features)
        return artifact, plan_and_keep

    cli._load_planner = recording_loader
    try:
        out = Path("reports") / "bench_rig_inputs" / run_dir.name
        cli.main(["replay", str(run_dir / "bus.log"), "--map", str(run_dir / "scenario.json.gz"), "--out", str(out)])
    finally:
        cli._load_planner = load
    return recorded


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, help="one scenario's directory of a lap-rig run")
    ap.add_argument("--iters", type=int, default=30, help="timed plans per input set and denormal mode")
    ap.add_argument("--model", default="model/artifacts/lap.pt")
    ap.add_argument("--json", default=None, metavar="FILE")
    args = ap.parse_args(argv)
    for name in ("bus.log", "scenario.json.gz"):
        if not (args.run_dir / name).is_file():
            print(f"bench_rig_inputs: {args.run_dir / name}: missing (give one scenario's directory of a "
                  "lap-rig run)", file=sys.stderr)
            return 2

    import torch

    from lap_bench.latency import scene_features
    from lap_vehicle.planner_artifact import FEATURE_SHAPES, load_planner

    warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=FutureWarning)
    rig = rig_features(args.run_dir)
    if len(rig) < 8:
        print(f"bench_rig_inputs: the replay planned only {len(rig)} cycles; need 8", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    bench, _ = scene_features(8)
    as_inputs = lambda scene: {k: torch.from_numpy(np.ascontiguousarray(scene[k]))[None] for k in FEATURE_SHAPES}
    sets = {"bench_scenes": [as_inputs(s) for s in bench],
            "rig_scenes": [as_inputs(rig[i]) for i in np.linspace(0, len(rig) - 1, 8).astype(int)]}
    module = load_planner(args.model).module
    times: dict[str, list[float]] = {f"{n}{suffix}": [] for n in sets for suffix in ("", "_flush_denormal")}
    with torch.inference_mode():
        for i in range(10):  # warm-up
            for scenes in sets.values():
                module(scenes[i % 8], None)
        for i in range(args.iters):
            for name, scenes in sets.items():
                for flush in (False, True):
                    torch.set_flush_denormal(flush)
                    start = time.perf_counter()
                    module(scenes[i % 8], None)
                    times[name + ("_flush_denormal" if flush else "")].append(time.perf_counter() - start)
        torch.set_flush_denormal(False)
    result = {"run_dir": str(args.run_dir), "replayed_cycles": len(rig), "iters": args.iters,
              "command": "python benchmarks/bench_rig_inputs.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              **{f"{k}_p50_ms": round(float(np.median(v)) * 1e3, 2) for k, v in times.items()}}
    for key, value in result.items():
        if key.endswith("_ms"):
            print(f"{key:36s} {value:7.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

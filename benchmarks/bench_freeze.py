"""Frozen and inference-optimised TorchScript against the artifact as loaded, same process.

    python benchmarks/bench_freeze.py [--iters 300] [--warmup 20] [--threads 1] [--json FILE]

For each shipped planner (`model/artifacts/lap.pt`, `dp.pt`) three forms of the same module:
`loaded` (what `load_planner` returns today), `frozen` (`torch.jit.freeze`: parameters and
attributes folded into the graph as constants) and `optimized` (`torch.jit.optimize_for_inference`
on the frozen module: oneDNN-fused linear layers and the like). Parity first: each form against
`loaded` on every scene with the same noise, max |difference| in metres; a form above 1e-4 m is
reported and not timed. Then all forms plan the same scenes round robin, the order rotating each
iteration (as `lap-bench latency`), after a warm-up that lets the profiling executor specialise.
The question it answers: is either worth putting into `load_planner` (docs/performance.md)?
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lap_bench.latency import interleaved, scene_features  # noqa: E402
from lap_vehicle.features import FEATURE_SHAPES  # noqa: E402
from lap_vehicle.planner_artifact import PlannerArtifact, load_planner  # noqa: E402
from model.export import quiet_torchscript  # noqa: E402

PARITY_TOL_M = 1e-4  # [m] the eager-vs-TorchScript bound


def forms(artifact: PlannerArtifact) -> dict[str, PlannerArtifact]:
    with quiet_torchscript():
        frozen = torch.jit.freeze(artifact.module.eval())
        optimized = torch.jit.optimize_for_inference(torch.jit.freeze(artifact.module.eval()))
    return {"loaded": artifact,
            "frozen": PlannerArtifact(frozen, artifact.metadata, artifact.path),
            "optimized": PlannerArtifact(optimized, artifact.metadata, artifact.path)}


def max_difference_m(a: PlannerArtifact, b: PlannerArtifact, scenes: list[dict], noise_shape: tuple) -> float:
    worst = 0.0
    for i, scene in enumerate(scenes):
        batch = {k: torch.from_numpy(np.ascontiguousarray(scene[k]))[None] for k in FEATURE_SHAPES}
        noise = torch.randn(noise_shape, generator=torch.Generator().manual_seed(i))
        with torch.inference_mode():
            ta = a.module(batch, noise)["trajectories"]
            tb = b.module(batch, noise)["trajectories"]
        worst = max(worst, float((ta - tb).abs().max()))
    return worst


def noise_shape_of(artifact: PlannerArtifact) -> tuple:
    shape = artifact.metadata["noise"]["shape"]  # ["B", K, agents, ...]
    return tuple(1 if d == "B" else int(d) for d in shape)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lap", default=str(ROOT / "model/artifacts/lap.pt"))
    ap.add_argument("--dp", default=str(ROOT / "model/artifacts/dp.pt"))
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    scenes, source = scene_features(args.scenes)
    planners, parity = {}, {}
    for name, path in (("lap", args.lap), ("dp", args.dp)):
        art = load_planner(path)
        for form, variant in forms(art).items():
            key = f"{name}_{form}"
            if form != "loaded":
                parity[key] = max_difference_m(art, variant, scenes, noise_shape_of(art))
                if not parity[key] <= PARITY_TOL_M:
                    print(f"{key}: {parity[key]:.3g} m from the loaded module, over {PARITY_TOL_M} m: not timed")
                    continue
            planners[key] = variant
    times = interleaved(planners, scenes, args.iters, args.warmup)
    rows = {k: {"p50": float(np.percentile(v, 50) * 1e3), "p90": float(np.percentile(v, 90) * 1e3),
                "p99": float(np.percentile(v, 99) * 1e3)} for k, v in times.items()}
    print(f"{args.iters} iterations after {args.warmup} warm-up, {args.threads} thread(s), scenes: {source}")
    print(f"{'form':<16}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'paired vs loaded':>18}{'parity m':>11}")
    for key, r in rows.items():
        base = key.split("_")[0] + "_loaded"
        paired = float(np.median(np.asarray(times[key]) / np.asarray(times[base])))
        r["paired_vs_loaded"] = paired
        print(f"{key:<16}{r['p50']:9.2f}{r['p90']:9.2f}{r['p99']:9.2f}{paired:18.3f}"
              f"{parity.get(key, 0.0):11.1e}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"command": " ".join(sys.argv), "scenes": source, "threads": args.threads,
                                               "iters": args.iters, "warmup": args.warmup, "parity_max_abs_m": parity,
                                               "ms": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

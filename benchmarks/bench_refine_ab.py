"""Two versions of the refinement on the same recorded cycles: identical choices, and the cost.

    python benchmarks/bench_refine_ab.py BEFORE_TREE [--set smoke] [--steps 80] [--repeats 3]
                                         [--inputs FILE] [--json FILE]

BEFORE_TREE is a checkout of the other version (`git worktree add /tmp/before <commit>`). The
inputs of every `refine()` call are recorded once, by `lap-bench refine`'s recorder (each
scenario of `--set` driven closed-loop by `lap-refine` through the shipped `lap.pt` for
`--steps` cycles), with this tree's code, and kept in `--inputs` (default
reports/bench_refine_ab/<set>-<steps>.pkl) so a second comparison replays the same cycles. Then
both versions refine each cycle, interleaved, `--repeats` passes, one thread, and every cycle's
choice, candidates and scores are compared. A change meant to be exact must show 0 differences.
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
import warnings
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path, help="checkout of the version to compare against")
    ap.add_argument("--set", default="smoke")
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--inputs", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if not (args.before / "lap_vehicle" / "runtime" / "refine.py").exists():
        ap.error(f"{args.before}: no lap_vehicle/runtime/refine.py there; give a checkout of this repository")
    warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=FutureWarning)
    import torch

    torch.set_num_threads(1)
    from lap_bench import machine_info, percentiles_ms

    inputs = args.inputs or Path("reports/bench_refine_ab") / f"{args.set}-{args.steps}.pkl"
    if not inputs.exists():
        from lap_bench.refine import cycles

        recorded, _ = cycles(args.set, args.steps)
        inputs.parent.mkdir(parents=True, exist_ok=True)
        inputs.write_bytes(pickle.dumps(recorded))
    # Each version gets the cycles as objects of its own classes (the drivable index's queries
    # are part of what is timed): unpickled once with this tree's modules, once with the other's.
    blob = inputs.read_bytes()
    import lap_vehicle.runtime.refine as after
    recorded = pickle.loads(blob)
    for name in [m for m in sys.modules if m == "lap_vehicle" or m.startswith("lap_vehicle.")]:
        del sys.modules[name]
    sys.path.insert(0, str(args.before.resolve()))
    import lap_vehicle.runtime.refine as before
    recorded_before = pickle.loads(blob)
    sys.path.pop(0)
    if not Path(before.__file__).resolve().is_relative_to(args.before.resolve()):
        raise SystemExit(f"could not import the refinement of {args.before} (got {before.__file__})")

    spent = {"before": [], "after": []}
    other_choice, worst = 0, 0.0
    for _ in range(args.repeats):
        for cycle_after, cycle_before in zip(recorded, recorded_before):
            choices = {}
            for label, module, (call_args, kwargs) in (("before", before, cycle_before), ("after", after, cycle_after)):
                t = time.perf_counter()
                choices[label] = module.refine(*call_args, **kwargs)
                spent[label].append(time.perf_counter() - t)
            b, a = choices["before"], choices["after"]
            other_choice += b.index != a.index
            if b.candidates.shape != a.candidates.shape:
                worst = float("inf")
                continue
            worst = max(worst, float(np.abs(b.candidates - a.candidates).max()), float(np.abs(b.scores - a.scores).max()))
    res = {"set": args.set, "cycles": len(recorded), "repeats": args.repeats, "before": str(args.before),
           "other_choice": int(other_choice), "max_abs_difference": worst,
           "before_ms": percentiles_ms(spent["before"]), "after_ms": percentiles_ms(spent["after"]),
           "machine": machine_info(1), "benchmark": "refine_ab"}
    res["speedup_p50"] = res["before_ms"]["p50"] / res["after_ms"]["p50"]
    print(f"{res['cycles']} cycles x {args.repeats}: other choice in {other_choice}, max |difference| {worst:.3g}")
    for label in ("before", "after"):
        p = res[f"{label}_ms"]
        print(f"  {label:6s} refine p50 {p['p50']:.2f}  p90 {p['p90']:.2f}  p99 {p['p99']:.2f}  max {p['max']:.2f} ms")
    print(f"  p50 before / after: {res['speedup_p50']:.2f}x")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

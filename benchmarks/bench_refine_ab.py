"""Two versions of the proposal step on the same recorded cycles: identical choices, and the cost.

    python benchmarks/bench_refine_ab.py BEFORE_TREE [--set smoke] [--steps 80] [--repeats 3]
                                         [--inputs FILE] [--json FILE]

BEFORE_TREE is a checkout of the other version (`git worktree add /tmp/before <commit>`). The
inputs of every `refine()` call are recorded once, by `lap-bench refine`'s recorder (each
scenario of `--set` driven closed-loop by `lap-refine` through the shipped `lap.pt` for
`--steps` cycles), with this tree's code, and kept in `--inputs` (default
reports/bench_refine_ab/<set>-<steps>.pkl) so a second comparison replays the same cycles. Then
both versions run each cycle's proposal step, interleaved, `--repeats` passes, one thread: the
pick (`select_proposal`), the light refinement of the picked proposal (the runtime's late cycles,
`[loop] refine_lite`) and the whole refinement (`refine`), as `lap-bench refine` times them; every
cycle's picks, choices, candidates and scores are compared. A change meant to be exact must show
0 differences.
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
    import lap_vehicle.runtime.selection as selection_after
    recorded = pickle.loads(blob)
    for name in [m for m in sys.modules if m == "lap_vehicle" or m.startswith("lap_vehicle.")]:
        del sys.modules[name]
    sys.path.insert(0, str(args.before.resolve()))
    import lap_vehicle.runtime.refine as before
    import lap_vehicle.runtime.selection as selection_before
    recorded_before = pickle.loads(blob)
    sys.path.pop(0)
    if not all(Path(m.__file__).resolve().is_relative_to(args.before.resolve()) for m in (before, selection_before)):
        raise SystemExit(f"could not import the refinement of {args.before} (got {before.__file__})")

    steps = ("pick", "lite", "refine")
    spent = {(label, step): [] for label in ("before", "after") for step in steps}
    other_choice, worst = 0, 0.0
    for _ in range(args.repeats):
        for cycle_after, cycle_before in zip(recorded, recorded_before):
            choices = {}
            for label, module, picker, (call_args, kwargs) in (
                    ("before", before, selection_before, cycle_before), ("after", after, selection_after, cycle_after)):
                proposals, agents, drivable, ego_xy, heading = call_args[:5]
                t = time.perf_counter()
                pick = picker.select_proposal(proposals, agents, drivable, ego_xy, heading,
                                              static_objects=kwargs.get("static_objects", ()))
                spent[label, "pick"].append(time.perf_counter() - t)
                t = time.perf_counter()
                lite = module.refine(proposals[pick.index:pick.index + 1], *call_args[1:], **kwargs)
                spent[label, "lite"].append(time.perf_counter() - t)
                t = time.perf_counter()
                whole = module.refine(*call_args, **kwargs)
                spent[label, "refine"].append(time.perf_counter() - t)
                choices[label] = pick, lite, whole
            (pb, lb, wb), (pa, la, wa) = choices["before"], choices["after"]
            other_choice += (pb.index != pa.index) + (lb.index != la.index) + (wb.index != wa.index)
            worst = max(worst, float(np.abs(pb.scores - pa.scores).max()))
            for b, a in ((lb, la), (wb, wa)):
                if b.candidates.shape != a.candidates.shape:
                    worst = float("inf")
                    continue
                worst = max(worst, float(np.abs(b.candidates - a.candidates).max()), float(np.abs(b.scores - a.scores).max()))
    res = {"set": args.set, "cycles": len(recorded), "repeats": args.repeats, "before": str(args.before),
           "other_choice": int(other_choice), "max_abs_difference": worst,
           "before_ms": percentiles_ms(spent["before", "refine"]), "after_ms": percentiles_ms(spent["after", "refine"]),
           **{f"{label}_{step}_ms": percentiles_ms(spent[label, step]) for label in ("before", "after")
              for step in ("pick", "lite")},
           "machine": machine_info(1), "benchmark": "refine_ab"}
    res["speedup_p50"] = res["before_ms"]["p50"] / res["after_ms"]["p50"]
    late = {label: np.add(spent[label, "pick"], spent[label, "lite"]) for label in ("before", "after")}
    res.update({f"{label}_pick_then_lite_ms": percentiles_ms(late[label]) for label in late})
    print(f"{res['cycles']} cycles x {args.repeats}: other pick or choice in {other_choice}, max |difference| {worst:.3g}")
    for step, key in (("pick", "{}_pick_ms"), ("light refinement", "{}_lite_ms"), ("pick + light", "{}_pick_then_lite_ms"),
                      ("refine (whole)", "{}_ms")):
        for label in ("before", "after"):
            p = res[key.format(label)]
            print(f"  {step:17s} {label:6s} p50 {p['p50']:.2f}  p90 {p['p90']:.2f}  p99 {p['p99']:.2f}  max {p['max']:.2f} ms")
    print(f"  refine p50 before / after: {res['speedup_p50']:.2f}x")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

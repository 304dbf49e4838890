"""`lap-bench latency`: the planners side by side, in one process, on the same scenes.

Planners (all loaded with torch.jit.load through the runtime's loader, all timed through
`PlannerArtifact.plan`, the call the planning loop makes):

    lap_o1s2      the shipped LAP artifact (model/artifacts/lap.pt: DPM-Solver order 1, 2 steps, K = 3)
    lap_o1s1      the same weights, order 1, 1 step, K = 3
    lap_k8        the same weights, order 1, 1 step, K = 8
    lap_o1s1_k1   the same weights, order 1, 1 step, K = 1 (what "one proposal" costs)
    dp_10step     the shipped waypoint baseline (model/artifacts/dp.pt: DPM-Solver++(2M), 10 steps, K = 3)

Each is loaded as lap-vehicle loads it, so `plan` cuts the scene's trailing padded slots where the
artifact passes the load check (lap_vehicle/planner_artifact.py); `--full-padding` times every plan
at the feature spec's full shapes instead, and `--compare-padding` adds full-shape twins
(`lap_o1s1_full`, `lap_o1s2_full`, `dp_10step_full`) of the same modules to the same interleaving.

The variants are real TorchScript artifacts: the eager modules are rebuilt from the config in the
shipped artifact's metadata, its weights are loaded from the scripted module's state_dict, a new
sampler is scripted and saved with `model.export.save_artifact`, and a parity check (the rebuilt
o1s2 against the shipped file, same noise) proves the weights came across.

Method: warm-up iterations first (TorchScript's profiling executor optimises on the first calls),
then per iteration every planner plans the same scene once, the order rotating (round robin), so a
burst of other load hits all planners alike. torch threads are fixed (`--threads`, default 1 as on
the vehicle). FLOPs are counted with torch.utils.flop_counter on the eager modules (matmuls,
attention; elementwise work is not counted), per plan at batch 1, on the inputs each plan gets,
mean over the scenes. The CPU's fp32 peak is a timed
large torch.mm at the same thread count (best of a few, before and after the plans); share of peak = FLOPs / p50 time / peak;
the FLOP floor is FLOPs / peak.
"""
from __future__ import annotations

import gc
import math
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from model.from_artifact import parity, rebuild_dp, rebuild_lap

from . import percentiles_ms, quiet_torchscript, scenario_for_spec

REPO = Path(__file__).resolve().parent.parent
DEFAULT_LAP = REPO / "model" / "artifacts" / "lap.pt"
DEFAULT_DP = REPO / "model" / "artifacts" / "dp.pt"
# name: (steps, order, K) of the LAP variants built from the shipped artifact's weights
VARIANTS = {"lap_o1s1": (1, 1, 3), "lap_k8": (1, 1, 8), "lap_o1s1_k1": (1, 1, 1)}
ORDER = ("lap_o1s1", "lap_o1s2", "lap_k8", "lap_o1s1_k1", "dp_10step")
COMPARED_AT_FULL_SHAPES = ("lap_o1s1", "lap_o1s2", "dp_10step")  # --compare-padding
PARITY_TOL = 1e-4  # max |difference| [m] between the rebuilt and the shipped module, same noise


# ----------------------------------------------------------------------------- artifacts
# The rebuild from an artifact's own weights is model/from_artifact.py's (rebuild_lap, rebuild_dp,
# parity; lap-model export --from-artifact uses it too).
def derive_artifact(artifact, out_path: Path, steps: int, order: int, proposals: int) -> Path:
    """Script a LAP sampler with other settings from the artifact's weights and save it."""
    from model.from_artifact import derive_artifact as derive

    note = (f"lap-bench variant of {artifact.path.name}: same weights, DPM-Solver order {order}, "
            f"{steps} step(s), K = {proposals}. " + str(artifact.metadata.get("note", "")))
    return derive(artifact, out_path, steps, order, proposals, note)


def prepare_planners(lap_path: Path, dp_path: Path, workdir: Path, scene: dict,
                     cut_padding: bool = True, compare_padding: bool = False) -> tuple[dict, dict]:
    """{name: (PlannerArtifact, eager module)} for every planner, and the parity figures.

    cut_padding: as the runtime loads them (plan() cuts trailing padding where the artifact passes
    the load check); False: every plan at the feature spec's full shapes. compare_padding adds a
    full-shape twin `<name>_full` of each of COMPARED_AT_FULL_SHAPES: the same loaded module.
    """
    from lap_vehicle.planner_artifact import load_planner

    def load(path):
        return load_planner(path, cut_padding=cut_padding)

    shipped = load(lap_path)
    dp = load(dp_path)
    planners = {}
    for name, (steps, order, k) in VARIANTS.items():
        path = derive_artifact(shipped, workdir / f"{name}.pt", steps, order, k)
        planners[name] = (load(path), rebuild_lap(shipped, steps, order, k))
    s = shipped.metadata["sampler"]
    planners["lap_o1s2"] = (shipped, rebuild_lap(shipped, int(s["steps"]), int(s["order"]), shipped.num_proposals))
    planners["dp_10step"] = (dp, rebuild_dp(dp))
    checks = {"lap_rebuilt_vs_shipped_max_abs_m": parity(shipped, planners["lap_o1s2"][1], scene),
              "dp_rebuilt_vs_shipped_max_abs_m": parity(dp, planners["dp_10step"][1], scene)}
    for key, value in checks.items():
        if not value <= PARITY_TOL:
            raise RuntimeError(f"{key} = {value:.3g} > {PARITY_TOL}: the rebuilt modules do not hold the shipped weights")
    ordered = {n: planners[n] for n in ORDER}
    if compare_padding:
        for name in COMPARED_AT_FULL_SHAPES:
            art, eager = planners[name]
            full = replace(art, padding_check={"cut": False, "why": "full-shape twin (--compare-padding)",
                                               "max_abs_diff_m": None})
            ordered[f"{name}_full"] = (full, eager)
    return ordered, checks


# ----------------------------------------------------------------------------- inputs
def scene_features(count: int, data: str | None = None) -> tuple[list[dict], str]:
    """`count` feature dicts (numpy, no batch dim) and where they came from.

    With `data`: validation rows of those shards (model/data.py). Without: the world simulator's
    `smoke` scenarios, one snapshot 3 s into each (expert ego, ground-truth history), built with
    lap_vehicle.features.build_features: works on a fresh clone and never writes under data/.
    """
    from lap_vehicle.features import FEATURE_SHAPES

    if data:
        from model.data import ShardLoader

        batches = ShardLoader(data, 1, "val").fixed_batches(count) or ShardLoader(data, 1, "all").fixed_batches(count)
        scenes = [{k: b[k][0].numpy() for k in FEATURE_SHAPES} for b in batches[:count]]
        return scenes, f"{len(scenes)} validation rows of {data}"
    from firmware_sim.world.datagen import snapshot_at
    from firmware_sim.world.sets import set_specs
    from lap_vehicle.features import build_features

    specs = set_specs("smoke")
    scenes, ids = [], []
    for i in range(count):
        scn = scenario_for_spec(specs[i % len(specs)])
        k = min(scn.start_step + 30 + 10 * (i // len(specs)), scn.num_steps - 1)
        feats = build_features(snapshot_at(scn, k))
        scenes.append({key: feats[key] for key in FEATURE_SHAPES})
        ids.append(f"{scn.id}@{k}")
    return scenes, "smoke scenarios: " + ", ".join(ids)


# ----------------------------------------------------------------------------- measurements
def matmul_peak_gflops(n: int = 2048, repeats: int = 5, threads: int | None = None) -> float:
    """Best fp32 torch.mm rate [GFLOP/s] for n x n matrices at the current (or given) thread count."""
    if threads is not None:
        torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    out = torch.empty(n, n)
    torch.mm(a, b, out=out)  # warm-up
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b, out=out)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n**3 / best / 1e9


def count_flops(module: torch.nn.Module, scene: dict) -> tuple[int, dict]:
    """FLOPs of one plan (batch 1) and their split over the first levels of submodules."""
    from torch.utils.flop_counter import FlopCounterMode

    batch = {k: torch.from_numpy(np.ascontiguousarray(v))[None] for k, v in scene.items()}
    with torch.inference_mode(), FlopCounterMode(display=False, depth=3) as counter:
        module(batch, None)
    by_module = {}
    for name, ops in counter.get_flop_counts().items():
        if "." in name and name.count(".") <= 2:  # "Root.planner.dit", "Root.vae", ...: not Global, not Root
            by_module[name.split(".", 1)[1]] = int(sum(ops.values()))
    return int(counter.get_total_flops()), by_module


def mean_flops(art, module: torch.nn.Module, scenes: list[dict]) -> tuple[float, dict]:
    """count_flops of the inputs each plan really gets (`art.model_inputs`), mean over scenes."""
    totals, split = [], {}
    for scene in scenes:
        total, by_module = count_flops(module, art.model_inputs(scene))
        totals.append(total)
        for key, value in by_module.items():
            split[key] = split.get(key, 0) + value / len(scenes)
    return float(np.mean(totals)), split


def interleaved(planners: dict, scenes: list[dict], iters: int, warmup: int) -> dict[str, list[float]]:
    """Per planner, the time [s] of each measured plan; index i of every list is iteration i."""
    names = list(planners)
    times: dict[str, list[float]] = {n: [] for n in names}
    gc.collect()
    gc.freeze()  # as the runtime does: what exists now is never scanned again
    for it in range(warmup + iters):
        scene = scenes[it % len(scenes)]
        r = it % len(names)
        for name in names[r:] + names[:r]:
            art = planners[name]
            t0 = time.perf_counter()
            art.plan(scene)
            dt = time.perf_counter() - t0
            if it >= warmup:
                times[name].append(dt)
    gc.unfreeze()
    return times


def _ratio(num: list[float], den: list[float]) -> dict:
    """Ratio of medians, and the median of per-iteration ratios (pairs share the machine's state)."""
    return {"of_medians": float(np.median(num) / np.median(den)),
            "paired_median": float(np.median(np.asarray(num) / np.asarray(den)))}


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # can be set once per process
    torch.manual_seed(args.seed)
    scenes, source = scene_features(args.scenes, args.data)
    with tempfile.TemporaryDirectory(prefix="lap-bench-") as tmp:
        workdir = Path(args.artifact_dir) if args.artifact_dir else Path(tmp)
        with quiet_torchscript():
            planners, checks = prepare_planners(Path(args.lap), Path(args.dp), workdir, scenes[0],
                                                cut_padding=not args.full_padding, compare_padding=args.compare_padding)
        peak_before = matmul_peak_gflops(args.peak_size, args.peak_repeats)
        flops = {name: mean_flops(art, eager, scenes) for name, (art, eager) in planners.items()}
        arts = {name: art for name, (art, _) in planners.items()}
        times = interleaved(arts, scenes, args.iters, args.warmup)
        peak_after = matmul_peak_gflops(args.peak_size, args.peak_repeats)
    peak = max(peak_before, peak_after)  # measured before and after the plans: a drop says the machine got busy
    res: dict = {"method": {"iterations": args.iters, "warmup_iterations": args.warmup, "scenes": len(scenes),
                            "scene_source": source, "threads": args.threads, "interop_threads": torch.get_num_interop_threads(),
                            "order": "round robin, start rotating per iteration", "call": "PlannerArtifact.plan (batch 1)",
                            "peak_matmul": f"fp32 torch.mm {args.peak_size}^2, best of {args.peak_repeats}",
                            "flops": "torch.utils.flop_counter on the eager modules, batch 1, on the inputs "
                                     "each plan gets (trailing padding cut where the planner cuts it), mean over the scenes",
                            "padding": "full shapes (--full-padding)" if args.full_padding else
                                       "trailing padding cut where the artifact passes the load check, as lap-vehicle runs"},
                 "weights_check": checks, "cpu_peak_gflops": peak,
                 "cpu_peak_gflops_before_after": [peak_before, peak_after], "planners": {}}
    for name, (art, _) in planners.items():
        s = art.metadata["sampler"]
        total, split = flops[name]
        stats = percentiles_ms(times[name])
        res[f"{name}_ms"] = {k: stats[k] for k in ("p50", "p90", "p99", "max", "mean")}
        achieved = total / (stats["p50"] / 1e3) / 1e9
        res["planners"][name] = {
            "artifact": str(art.path), "solver": s["solver"], "order": s["order"], "steps": s["steps"],
            "network_calls": s["network_calls"], "K": art.num_proposals, "padding_check": art.padding_check,
            "parameters": int(sum(p.numel() for p in art.module.parameters())),
            "gflops_per_plan": total / 1e9, "gflops_by_module": {k: v / 1e9 for k, v in split.items()},
            "achieved_gflops_per_s": achieved, "share_of_peak": achieved / peak,
            "flop_floor_ms": total / (peak * 1e9) * 1e3, "p50_over_floor": stats["p50"] / (total / (peak * 1e9) * 1e3),
            "ms": stats}
    pairs = {"speedup_o1s1_vs_dp": ("dp_10step", "lap_o1s1"), "speedup_o1s2_vs_dp": ("dp_10step", "lap_o1s2"),
             "cost_k8_vs_o1s1_k3": ("lap_k8", "lap_o1s1"), "cost_k8_vs_o1s1_k1": ("lap_k8", "lap_o1s1_k1")}
    for name in COMPARED_AT_FULL_SHAPES:
        if f"{name}_full" in times:
            pairs[f"cost_cut_vs_full_{name}"] = (name, f"{name}_full")
    res["ratios"] = {key: _ratio(times[num], times[den]) for key, (num, den) in pairs.items()}
    for key, ratio in res["ratios"].items():
        res[key] = ratio["of_medians"]
    res["gflops_lap"] = res["planners"]["lap_o1s1"]["gflops_per_plan"]
    res["gflops_dp"] = res["planners"]["dp_10step"]["gflops_per_plan"]
    res["lap_o1s1_over_flop_floor"] = res["planners"]["lap_o1s1"]["p50_over_floor"]
    res["targets"] = {
        "speedup_o1s1_vs_dp >= 5 (stretch 8)": res["speedup_o1s1_vs_dp"] >= 5.0,
        "lap_o1s1 p50 within 3x of its FLOP floor": res["lap_o1s1_over_flop_floor"] <= 3.0,
        "K=8 costs <= 1.5x one proposal (k8 / o1s1_k1)": res["cost_k8_vs_o1s1_k1"] <= 1.5}
    return res


def table(res: dict) -> str:
    m = res["method"]
    lines = [f"lap-bench latency: {m['iterations']} interleaved iterations after {m['warmup_iterations']} warm-up, "
             f"{m['scenes']} scenes, {m['threads']} torch thread(s); CPU fp32 matmul peak {res['cpu_peak_gflops']:.1f} GFLOP/s",
             f"scenes: {m['scene_source']}",
             f"{'planner':15s} {'solver':18s} {'st':>2s} {'K':>2s} {'params':>9s} {'GFLOP':>6s} {'p50 ms':>8s} "
             f"{'p90 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'floor ms':>8s} {'x floor':>7s} {'% peak':>6s}"]
    for name, p in res["planners"].items():
        ms = p["ms"]
        lines.append(f"{name:15s} {p['solver']:18.18s} {p['steps']:2d} {p['K']:2d} {p['parameters']:9,d} "
                     f"{p['gflops_per_plan']:6.3f} {ms['p50']:8.2f} {ms['p90']:8.2f} {ms['p99']:8.2f} {ms['max']:8.2f} "
                     f"{p['flop_floor_ms']:8.2f} {p['p50_over_floor']:7.1f} {100 * p['share_of_peak']:6.1f}")
    r = res["ratios"]
    lines.append("ratios (of medians; paired = median of per-iteration ratios):")
    for key, label in (("speedup_o1s1_vs_dp", "speed-up LAP o1s1 vs DP 10 steps"),
                       ("speedup_o1s2_vs_dp", "speed-up LAP o1s2 vs DP 10 steps"),
                       ("cost_k8_vs_o1s1_k3", "cost K=8 vs K=3 (o1s1)"),
                       ("cost_k8_vs_o1s1_k1", "cost K=8 vs K=1 (o1s1)")):
        lines.append(f"  {label:34s} {r[key]['of_medians']:6.2f}x  (paired {r[key]['paired_median']:.2f}x)")
    for name in COMPARED_AT_FULL_SHAPES:
        key = f"cost_cut_vs_full_{name}"
        if key in r:
            label = f"padding cut vs full ({name})"
            lines.append(f"  {label:34s} {r[key]['of_medians']:6.2f}x  (paired {r[key]['paired_median']:.2f}x)")
    lines.append("targets (issue 8): " + "; ".join(f"{k}: {'met' if v else 'not met'}" for k, v in res["targets"].items()))
    return "\n".join(lines)


def add_args(p) -> None:
    p.add_argument("--iters", type=int, default=300, help="measured iterations; each plans once per planner (default 300)")
    p.add_argument("--warmup", type=int, default=10, help="warm-up iterations, not measured (default 10)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, as lap-vehicle)")
    p.add_argument("--scenes", type=int, default=8, help="distinct scenes, used in turn (default 8)")
    p.add_argument("--data", default=None, metavar="DIR", help="take the scenes from validation rows of these shards")
    p.add_argument("--lap", default=str(DEFAULT_LAP), metavar="FILE", help="LAP artifact (default: shipped lap.pt)")
    p.add_argument("--dp", default=str(DEFAULT_DP), metavar="FILE", help="waypoint baseline artifact (default: shipped dp.pt)")
    p.add_argument("--artifact-dir", default=None, metavar="DIR",
                   help="keep the derived o1s1 / K=8 / K=1 artifacts here (default: a temporary directory)")
    padding = p.add_mutually_exclusive_group()
    padding.add_argument("--full-padding", action="store_true",
                         help="plan at the feature spec's full shapes (lap-vehicle cuts trailing padding, "
                              "[runtime] cut_padding; before 2026-12-25 every plan was at full shapes)")
    padding.add_argument("--compare-padding", action="store_true",
                         help="also time lap_o1s1, lap_o1s2 and dp_10step at full shapes, in the same interleaving")
    p.add_argument("--peak-size", type=int, default=2048, help="matrix size of the peak measurement (default 2048)")
    p.add_argument("--peak-repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)

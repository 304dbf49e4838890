"""Closed-loop evaluation of a planner over a scenario set: per-scenario nuPlan-style scores,
a per-type table and the aggregate CLS (CLS-NR with log replay, CLS-R with IDM agents)."""
from __future__ import annotations

import json
import multiprocessing as mp
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from . import planners
from .sets import default_cache, list_set, load_item
from .sim import run_scenario

FIELDS = ("score", "collision", "drivable", "direction", "making_progress", "progress", "ttc", "speed", "comfort")


def _work(args):
    item, planner_name, reactive, cache, noise_seed = args
    scn = load_item(item, cache)
    planner = planners.make(planner_name, noise_seed)
    t0 = time.perf_counter()
    res = run_scenario(scn, planner, reactive=reactive)
    out = dict(res.score)
    out["wall_s"] = time.perf_counter() - t0
    return out


def evaluate(set_name: str, planner_name: str, reactive: bool = False, jobs: int = 1, cache: Path | None = None, progress=None,
             noise_seed: int | None = None) -> dict:
    """noise_seed: a learned planner's sampler seed in every run (None: LAP_EVAL_NOISE_SEED, else 0)."""
    items = list_set(set_name)
    cache = cache if cache is not None else default_cache()
    noise_seed = planners.noise_seed() if noise_seed is None else int(noise_seed)
    args = [(it, planner_name, reactive, cache, noise_seed) for it in items]
    results = []
    if jobs > 1 and len(args) > 1:
        ctx = mp.get_context("fork")
        with ctx.Pool(jobs) as pool:
            for r in pool.imap(_work, args):
                results.append(r)
                if progress:
                    progress(r)
    else:
        for a in args:
            r = _work(a)
            results.append(r)
            if progress:
                progress(r)
    cls = float(np.mean([r["score"] for r in results])) if results else 0.0
    return {
        "cls": cls,
        "metric": "CLS-R" if reactive else "CLS-NR",
        "planner": planner_name,
        "set": str(set_name),
        "noise_seed": noise_seed,
        "num_scenarios": len(results),
        "at_fault_collision_rate": float(np.mean([r["collision"] < 1 for r in results])) if results else 0.0,
        "red_light_entries": int(sum(r.get("red_light_entries", 0) for r in results)),  # reported, not scored
        "scenarios": results,
    }


def table(report: dict) -> str:
    by = defaultdict(list)
    for r in report["scenarios"]:
        by[r["type"]].append(r)
    cols = ("n",) + FIELDS + ("red lts",)  # red lights run: a count, beside the score
    w = max([len(t) for t in by] + [8])
    lines = [f"{'type':<{w}} " + " ".join(f"{c[:9]:>9}" for c in cols)]

    def reds(rs) -> int:
        return int(sum(r.get("red_light_entries", 0) for r in rs))

    for t in sorted(by):
        rs = by[t]
        vals = [len(rs)] + [float(np.mean([r[f] for r in rs])) for f in FIELDS]
        lines.append(f"{t:<{w}} {vals[0]:>9d} " + " ".join(f"{v:>9.3f}" for v in vals[1:]) + f" {reds(rs):>9d}")
    allv = [float(np.mean([r[f] for r in report["scenarios"]])) for f in FIELDS] if report["scenarios"] else [0.0] * len(FIELDS)
    lines.append(f"{'all':<{w}} {report['num_scenarios']:>9d} " + " ".join(f"{v:>9.3f}" for v in allv)
                 + f" {reds(report['scenarios']):>9d}")
    lines.append(f"{report['metric']} ({report['planner']} on {report['set']}): {report['cls']:.4f}")
    return "\n".join(lines)


def write_json(report: dict, path: str | Path) -> None:
    Path(path).write_text(json.dumps(report, indent=1, default=float))

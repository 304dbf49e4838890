"""`lap-bench features`: the feature builder, per planning cycle, with and without the lane cache.

Scenes are real: each scenario of the set is driven by the expert for `--steps` steps, and the
snapshot of every `--every`-th step is kept (agents, lanes with their light states, statics, as
the planner sees them). Then, interleaved over the scenes, `build_features(snapshot)` (every lane
cut and resampled on every call, as before the cache) and `build_features(snapshot, cache)` with
one LaneCache per scenario (what the runtime loop and closed-loop evaluation do). Pure numpy,
single thread. The tensors of both are checked equal before anything is timed.
"""
from __future__ import annotations

import time

import numpy as np

from . import percentiles_ms


def snapshots(set_name: str, steps: int, every: int) -> list[tuple[str, list]]:
    from firmware_sim.world.planners import make
    from firmware_sim.world.sets import default_cache, list_set, load_item
    from firmware_sim.world.sim import ClosedLoopSim, build_snapshot

    out = []
    for item in list_set(set_name):
        sim = ClosedLoopSim(load_item(item, default_cache()), planner=make("expert"))
        snaps = []
        for k in range(steps):
            if k % every == 0:
                snaps.append(build_snapshot(sim.observation()))
            if sim.k >= sim.end:
                break
            sim.step()
        out.append((str(item), snaps))
    return out


def run(args) -> dict:
    from lap_vehicle.features import LaneCache, build_features

    scenes = snapshots(args.set, args.steps, args.every)
    caches = [LaneCache() for _ in scenes]
    for (name, snaps), cache in zip(scenes, caches):  # warm-up and the equality check
        for snap in snaps:
            a, b = build_features(snap), build_features(snap, cache)
            bad = [k for k in a if not np.array_equal(a[k], b[k])]
            if bad:
                raise AssertionError(f"{name}: cached features differ in {bad}")
    uncached, cached = [], []
    for _ in range(args.repeats):
        for (_, snaps), cache in zip(scenes, caches):
            for snap in snaps:
                t = time.perf_counter()
                build_features(snap)
                uncached.append(time.perf_counter() - t)
                t = time.perf_counter()
                build_features(snap, cache)
                cached.append(time.perf_counter() - t)
    lanes = [len(s.lanes) for _, snaps in scenes for s in snaps]
    agents = [len(s.agents) for _, snaps in scenes for s in snaps]
    res = {"set": args.set, "scenarios": len(scenes), "snapshots": len(lanes), "repeats": args.repeats,
           "lanes_per_snapshot": {"mean": float(np.mean(lanes)), "max": int(np.max(lanes))},
           "agents_per_snapshot": {"mean": float(np.mean(agents)), "max": int(np.max(agents))},
           "uncached_ms": percentiles_ms(uncached), "cached_ms": percentiles_ms(cached)}
    res["speedup_p50"] = res["uncached_ms"]["p50"] / res["cached_ms"]["p50"]
    return res


def table(res: dict) -> str:
    lines = [f"lap-bench features ({res['set']}: {res['scenarios']} scenarios, {res['snapshots']} snapshots x "
             f"{res['repeats']}; lanes per snapshot mean {res['lanes_per_snapshot']['mean']:.1f}, max "
             f"{res['lanes_per_snapshot']['max']}; agents mean {res['agents_per_snapshot']['mean']:.1f})",
             f"{'build_features':<22} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'max ms':>8}"]
    for key, label in (("uncached_ms", "every lane, every call"), ("cached_ms", "LaneCache")):
        r = res[key]
        lines.append(f"{label:<22} {r['p50']:>8.2f} {r['p90']:>8.2f} {r['p99']:>8.2f} {r['max']:>8.2f}")
    lines.append(f"speed-up (p50): {res['speedup_p50']:.2f}x")
    return "\n".join(lines)


def add_args(p) -> None:
    p.add_argument("--set", default="smoke", help="scenario set (smoke, val[N], test[N], ...)")
    p.add_argument("--steps", type=int, default=60, help="expert-driven steps per scenario (10 Hz)")
    p.add_argument("--every", type=int, default=5, help="keep every N-th step's snapshot")
    p.add_argument("--repeats", type=int, default=5, help="timed passes over all snapshots")

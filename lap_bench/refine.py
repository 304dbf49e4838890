"""`lap-bench refine`: the runtime's proposal step per planning cycle, picking against refining.

Inputs are real: each scenario of the set is driven closed-loop by `lap-refine` (the shipped
`lap.pt`, refined as `lap-vehicle` does by default) for up to `--steps` cycles, and every cycle's
inputs to the proposal step are kept (the artifact's K proposals, the agents, the static objects,
the ego state, the map's drivable index). Then, interleaved over those cycles, `select_proposal`
(the learned planner alone), the light refinement of the picked proposal alone (the runtime's
late cycles, `[loop] refine_lite`) and `refine` (lap_vehicle/runtime/refine.py) are timed on
the same inputs, and then the step after them, `TrajectorySmoother.smooth` (ruckig, default limits) of the
refined plan from the cycle's speed and acceleration (curvature 0: the simulator does not record
the command's). The drivable-area raster is built once per map before anything is timed, as the runtime
builds it on its first cycle; its build time is reported apart. Pure numpy, single thread.
"""
from __future__ import annotations

import time

import numpy as np

from . import percentiles_ms


def cycles(set_name: str, steps: int) -> tuple[list[tuple], list[float]]:
    """(inputs of every recorded cycle, raster build time [s] per scenario)."""
    import model.closed_loop as closed_loop
    from firmware_sim.world.planners import make
    from firmware_sim.world.sets import default_cache, list_set, load_item
    from firmware_sim.world.sim import ClosedLoopSim

    recorded, builds = [], []
    real_refine = closed_loop.refine

    def recording(*args, **kwargs):
        recorded.append((args, kwargs))
        return real_refine(*args, **kwargs)

    closed_loop.refine = recording
    try:
        for item in list_set(set_name):
            scn = load_item(item, default_cache())
            planner = make("lap-refine")
            index = planner.drivable(ClosedLoopSim(scn, planner=None).observation())
            t = time.perf_counter()
            index.area_outside(np.zeros((1, 2)))  # the raster, built on first use
            builds.append(time.perf_counter() - t)
            sim = ClosedLoopSim(scn, planner=planner)
            for _ in range(steps):
                if sim.k >= sim.end:
                    break
                sim.step()
    finally:
        closed_loop.refine = real_refine
    return recorded, builds


def run(args) -> dict:
    from lap_vehicle.runtime.refine import refine
    from lap_vehicle.runtime.selection import DT, select_proposal
    from lap_vehicle.runtime.smoothing import TrajectorySmoother, VehicleNow

    recorded, builds = cycles(args.set, args.steps)
    select_s, refine_s, lite_s, smooth_s, candidates, lite_candidates = [], [], [], [], 0, 0
    smoother = TrajectorySmoother()
    for _ in range(args.repeats):
        for (proposals, agents, drivable, ego_xy, heading, speed, accel), kwargs in recorded:
            t = time.perf_counter()
            picked = select_proposal(proposals, agents, drivable, ego_xy, heading,
                                     static_objects=kwargs.get("static_objects", ())).index
            select_s.append(time.perf_counter() - t)
            # the runtime's late cycles: the picked proposal refined alone (LoopConfig.refine_lite)
            t = time.perf_counter()
            lite = refine(proposals[picked:picked + 1], agents, drivable, ego_xy, heading, speed, accel,
                          **kwargs)
            lite_s.append(time.perf_counter() - t)
            lite_candidates = len(lite.scores)
            t = time.perf_counter()
            choice = refine(proposals, agents, drivable, ego_xy, heading, speed, accel, **kwargs)
            refine_s.append(time.perf_counter() - t)
            candidates = len(choice.scores)
            plan = np.concatenate([np.zeros((1, 2)), choice.trajectory[:, :2]])
            t = time.perf_counter()
            smoother.smooth(plan, DT, VehicleNow(speed=float(speed), accel=float(accel), curvature=0.0))
            smooth_s.append(time.perf_counter() - t)
    proposals = recorded[0][0][0] if recorded else np.zeros((0, 0, 0))
    return {"set": args.set, "cycles": len(recorded), "repeats": args.repeats, "proposals": int(proposals.shape[0]),
            "agents_per_cycle": float(np.mean([len(a[1]) for a, _ in recorded])) if recorded else 0.0,
            "candidates": candidates, "select_ms": percentiles_ms(select_s), "refine_ms": percentiles_ms(refine_s),
            "lite_candidates": lite_candidates, "refine_lite_ms": percentiles_ms(lite_s),
            "smooth_ms": percentiles_ms(smooth_s),
            "raster_build_ms": percentiles_ms(builds)}


def table(res: dict) -> str:
    lines = [f"lap-bench refine ({res['set']}: {res['cycles']} planning cycles x {res['repeats']}, K = "
             f"{res['proposals']}, {res['agents_per_cycle']:.1f} agents per cycle)",
             f"{'step':<34} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'max ms':>8}"]
    for key, label in (("select_ms", "select_proposal (pick the best)"), ("refine_ms", f"refine ({res.get('candidates', '?')} candidates)"),
                       ("refine_lite_ms", f"refine the pick alone ({res.get('lite_candidates', '?')})"),
                       ("smooth_ms", "smooth (the refined plan)"),
                       ("raster_build_ms", "drivable raster, once per map")):
        r = res.get(key)
        if r is None:  # a file from before the figure existed
            continue
        lines.append(f"{label:<34} {r['p50']:>8.2f} {r['p90']:>8.2f} {r['p99']:>8.2f} {r['max']:>8.2f}")
    return "\n".join(lines)


def add_args(p) -> None:
    p.add_argument("--set", default="smoke", help="scenario set (smoke, val[N], test[N], ...)")
    p.add_argument("--steps", type=int, default=80, help="closed-loop cycles recorded per scenario (10 Hz)")
    p.add_argument("--repeats", type=int, default=3, help="timed passes over all recorded cycles")

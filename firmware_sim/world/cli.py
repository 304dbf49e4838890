"""lap-sim: the world simulator's command line.

  lap-sim eval --planner expert --set smoke [--reactive] [--json out.json] [--jobs 2]
  lap-sim gen-set --set val --out DIR            write a named set as scenario files
  lap-sim render --scenario NAME|FILE --out scene.png [--planner expert] [--gif run.gif]
  lap-sim gen-data --out data/train --samples 200000 [--workers 2]
  lap-sim run --can SPEC --scenario NAME|FILE [--lockstep [--ack]] [--json result.json]

A scenario NAME is TYPE-SEED (e.g. left_turn-7) or TYPE-SEED-DURATION; a FILE is .json/.json.gz.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def resolve_scenario(name: str, duration: float = 15.0):
    from .generator import SCENARIO_TYPES, generate
    from .scenario import load_scenario

    p = Path(name)
    if p.exists():
        return load_scenario(p)
    for split in (2, 1):
        bits = name.rsplit("-", split)
        if bits[0] in SCENARIO_TYPES:
            try:
                seed = int(bits[1])
                dur = float(bits[2]) if split == 2 else duration
            except (ValueError, IndexError):
                continue
            return generate(bits[0], seed, duration=dur)
    raise SystemExit(f"lap-sim: {name!r} is neither a scenario file nor TYPE-SEED[-DURATION] (types: {', '.join(SCENARIO_TYPES)})")


def cmd_eval(a) -> int:
    from .evaluate import evaluate, table, write_json

    t0 = time.perf_counter()
    n = [0]

    def prog(r):
        n[0] += 1
        print(f"[{n[0]}] {r['id']:<34} score {r['score']:.3f}  ({r['wall_s']:.1f} s)", file=sys.stderr, flush=True)

    rep = evaluate(a.set, a.planner, reactive=a.reactive, jobs=a.jobs, progress=None if a.quiet else prog,
                   noise_seed=a.noise_seed)
    rep["wall_s"] = time.perf_counter() - t0
    print(table(rep))
    if a.json:
        write_json(rep, a.json)
        print(f"wrote {a.json}")
    return 0


def cmd_gen_set(a) -> int:
    from .scenario import save_scenario
    from .sets import scenario_for, set_specs

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for spec in set_specs(a.set):
        scn = scenario_for(spec, None)
        f = out / f"{scn.id}.json.gz"
        save_scenario(scn, f)
        print(f)
    return 0


def cmd_render(a) -> int:
    from . import planners
    from .render import render_run_gif, render_scene
    from .sim import ClosedLoopSim

    scn = resolve_scenario(a.scenario)
    plan = None
    if a.planner:
        sim = ClosedLoopSim(scn, planners.make(a.planner), reactive=a.reactive, record_plans=True)
        if a.gif:
            res = sim.run()
            render_run_gif(scn, res, a.gif, every=a.every)
            print(f"wrote {a.gif}  score {res.score['score']:.3f}")
            sim = ClosedLoopSim(scn, planners.make(a.planner), reactive=a.reactive, record_plans=True)
        for _ in range(a.step):
            sim.step()
        obs = sim.observation()
        plan = sim.planner(obs)
        render_scene(scn, a.out, step=sim.k, agents=obs.agents, ego=(obs.ego_x, obs.ego_y, obs.ego_hd), plan=plan,
                     lights=obs.lights, title=f"{scn.id}  t={obs.t:.1f}s  planner={a.planner}")
    else:
        render_scene(scn, a.out, step=scn.start_step + a.step, title=scn.id)
    print(f"wrote {a.out}")
    return 0


def cmd_gen_data(a) -> int:
    from .datagen import gen_data

    rng = None
    if a.shard_range:
        lo, _, hi = a.shard_range.partition(":")
        rng = (int(lo), int(hi))
    return gen_data(a.out, a.samples, workers=a.workers, shard_size=a.shard_size, seed=a.seed, features=a.features,
                    duration=a.duration, every=a.every, split=a.split, shard_range=rng,
                    replan_every=a.replan_every)


def cmd_run(a) -> int:
    from .hil import run_hil

    return run_hil(a)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="lap-sim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    e = sub.add_parser("eval", help="closed-loop evaluation of a planner on a scenario set")
    e.add_argument("--planner", required=True, help="registered name (expert, idm, ...) or module:factory")
    e.add_argument("--set", required=True, help="smoke, ci50, val[N], test[N], or a directory of scenario files")
    e.add_argument("--reactive", action="store_true", help="IDM agents (CLS-R) instead of log replay (CLS-NR)")
    e.add_argument("--json", help="write the report here")
    e.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    e.add_argument("--quiet", action="store_true")
    e.add_argument("--noise-seed", type=int, default=None,
                   help="learned planners: seed of each run's sampler noise (default 0, or LAP_EVAL_NOISE_SEED); "
                        "several seeds give the spread of a score, not only its value")
    e.set_defaults(fn=cmd_eval)

    g = sub.add_parser("gen-set", help="write a named scenario set to a directory")
    g.add_argument("--set", required=True)
    g.add_argument("--out", required=True)
    g.set_defaults(fn=cmd_gen_set)

    r = sub.add_parser("render", help="PNG of a scene (and a GIF of a closed-loop run)")
    r.add_argument("--scenario", required=True, help="TYPE-SEED[-DURATION] or a scenario file")
    r.add_argument("--out", default="scene.png")
    r.add_argument("--planner", help="draw this planner's trajectory and proposals")
    r.add_argument("--step", type=int, default=0, help="simulate this many steps first")
    r.add_argument("--gif", help="also write an animated GIF of the whole run")
    r.add_argument("--every", type=int, default=2, help="GIF: one frame every N steps")
    r.add_argument("--reactive", action="store_true")
    r.set_defaults(fn=cmd_render)

    d = sub.add_parser("gen-data", help="training samples from expert drives (sharded, resumable)")
    d.add_argument("--out", required=True)
    d.add_argument("--samples", type=int, required=True)
    d.add_argument("--workers", type=int, default=2)
    d.add_argument("--shard-size", type=int, default=512)
    d.add_argument("--seed", type=int, default=0, help="base seed; shards are independent work units")
    d.add_argument("--split", default="train", choices=["train", "val", "test"])
    d.add_argument("--features", default="auto", choices=["auto", "on", "off"],
                   help="store lap_vehicle.features tensors (auto: when the builder exists) or raw snapshots")
    d.add_argument("--duration", type=float, default=20.0, help="[s] per drive incl. the 8 s future")
    d.add_argument("--shard-range", help="LO:HI: only these shards (for spreading over machines)")
    d.add_argument("--every", type=int, default=4, help="sample every N steps (0.1 s each)")
    d.add_argument("--replan-every", type=int, default=2, help="the logging expert re-plans every N steps (2 = 5 Hz)")
    d.set_defaults(fn=cmd_gen_data)

    h = sub.add_parser("run", help="HIL world process on a CAN bus")
    h.add_argument("--can", required=True, help="bus spec, e.g. vcan0 or socketcand://127.0.0.1:29536/vcan0")
    h.add_argument("--scenario", required=True)
    h.add_argument("--lockstep", action="store_true", help="step the world once per EGO_POSE instead of on wall time")
    h.add_argument("--ack", action="store_true",
                   help="with --lockstep: print 'pose K t_us=T frames=N last=0|1' (flushed) once the world has sent "
                        "every frame for pose K, for a lock-step master")
    h.add_argument("--json", default="hil_result.json")
    h.add_argument("--log", help="ground-truth log (.npz)")
    h.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    h.add_argument("--duration", type=float, help="[s] stop after this much scenario time")
    h.add_argument("--timeout", type=float, default=10.0, help="[s] give up when no EGO_POSE arrives this long")
    h.set_defaults(fn=cmd_run)

    a = ap.parse_args(argv)
    return int(a.fn(a) or 0)


if __name__ == "__main__":
    sys.exit(main())

"""Training data from expert drives: sharded, resumable, multi-process.

Work unit = one shard (shard_size samples): its scenario seeds are a pure function of
(split, base seed, shard index), so shards are independent and can be produced anywhere in any
order. Spreading over many machines needs no scheduler of ours: run one `lap-sim gen-data` per
machine with the same --out/--samples and a disjoint shard range, e.g. with GNU parallel

    parallel -j 8 lap-sim gen-data --out /data/train --samples 2000000 --shard-range {}:{=$_+1=} ::: $(seq 0 3906)

or a SLURM array job (`--shard-range $SLURM_ARRAY_TASK_ID:$((SLURM_ARRAY_TASK_ID+1))`).
Existing shard files are skipped, so re-running resumes.

Each sample (one drive, one time step):
  features    lap_vehicle.features.build_features(snapshot) tensors (when --features on/auto)
  target, target_valid   lap_vehicle.features.build_targets(...) (ego frame, ego + 10 neighbours)
  ego_pose    [3]  x, y, heading now (map frame)
  ego_future  [80, 3]  x, y, heading at t+0.1 ... 8.0 s (map frame)
  agents_future [32, 80, 3]  same for the neighbour slots of neighbor_ids, NaN = not present
  meta: scenario id, type, step
"""
from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import pickle
import time
from pathlib import Path

import numpy as np

from lap_vehicle.features.snapshot import HISTORY_STEPS

from .generator import SCENARIO_TYPES, generate
from .mapindex import map_index
from .scenario import Scenario
from .sets import SEED_BASE
from .sim import Observation, agent_rows_from_log, build_snapshot
from .vehicle import WHEELBASE

FUTURE = 80  # steps (8 s at 10 Hz)
NUM_SLOTS = 32


def _features_available() -> bool:
    try:
        from lap_vehicle.features import build_features  # noqa: F401

        return True
    except ImportError:
        return False


def snapshot_at(scn: Scenario, k: int):
    """SceneSnapshot of the logged expert ego at step k (ground truth, 21-step history)."""
    ex = scn.expert
    v = np.hypot(ex.vx, ex.vy)
    km, kp = max(k - 1, 0), min(k + 1, scn.num_steps - 1)
    a = float((v[kp] - v[km]) / ((kp - km) * scn.dt))
    dh = math.atan2(math.sin(ex.heading[kp] - ex.heading[km]), math.cos(ex.heading[kp] - ex.heading[km]))
    yaw = dh / ((kp - km) * scn.dt)
    steer = math.atan(yaw * WHEELBASE / v[k]) if v[k] > 0.5 else 0.0
    hist = [(kk, agent_rows_from_log(scn, kk)) for kk in range(max(0, k - HISTORY_STEPS + 1), k + 1)]
    lights = {tl.lane_id: int(tl.states[k]) for tl in scn.traffic_lights}
    obs = Observation(scenario=scn, mi=map_index(scn), step=k, t=(k - scn.start_step) * scn.dt, ego_x=float(ex.x[k]), ego_y=float(ex.y[k]),
                      ego_hd=float(ex.heading[k]), ego_v=float(v[k]), ego_a=a, ego_steer=steer, agents=hist[-1][1], lights=lights,
                      statics=scn.static_objects, history=hist, ego_yaw_rate=yaw)
    return build_snapshot(obs)


def futures_at(scn: Scenario, k: int):
    """(ego future [80, 3], {agent id: [80, 3] with NaN where absent}) in the map frame."""
    ex = scn.expert
    sl = slice(k + 1, k + 1 + FUTURE)
    ego = np.stack([ex.x[sl], ex.y[sl], ex.heading[sl]], 1)
    fut = {}
    for a in scn.agents:
        val = a.valid[sl]
        if not val.any():
            continue
        f = np.stack([a.x[sl], a.y[sl], a.heading[sl]], 1).astype(np.float64)
        f[~val] = np.nan
        fut[a.id] = f
    return ego, fut


def samples_from_scenario(scn: Scenario, every: int, features: bool) -> list[dict]:
    out = []
    k_last = scn.num_steps - 1 - FUTURE
    for k in range(scn.start_step, k_last + 1, every):
        snap = snapshot_at(scn, k)
        ego_f, fut = futures_at(scn, k)
        rec = {"scenario_id": scn.id, "type": scn.type, "step": k}
        pose = np.array([snap.ego.x, snap.ego.y, snap.ego.heading])
        if features:
            from lap_vehicle.features import NEIGHBOR_IDS_KEY, build_features, build_targets

            feats = build_features(snap)
            ids = feats[NEIGHBOR_IDS_KEY]
            tg = build_targets(pose, ego_f, ids, fut)
            af = np.full((len(ids), FUTURE, 3), np.nan, dtype=np.float32)
            for i, aid in enumerate(ids.tolist()):
                if aid >= 0 and aid in fut:
                    af[i] = fut[aid]
            rec.update(feats)
            rec.update(tg)
            rec["agents_future"] = af
        else:
            rec["snapshot"] = snap
            rec["agent_futures"] = fut
        rec["ego_pose"] = pose.astype(np.float32)
        rec["ego_future"] = ego_f.astype(np.float32)
        out.append(rec)
    return out


def shard_scenarios(split: str, seed: int, shard: int):
    """Infinite, deterministic stream of (type, seed) for one shard."""
    # (type, seed) pairs are unique per (seed, shard, j) for shard < 10000 and stay inside the
    # split's seed range, so train never meets val/test scenarios
    n = len(SCENARIO_TYPES)
    j = 0
    while True:
        yield SCENARIO_TYPES[(j + shard) % n], SEED_BASE[split] + seed * 500_000 + shard * 50 + j // n
        j += 1


_queue = None


def _init(q):
    global _queue
    _queue = q
    try:
        import torch

        torch.set_num_threads(1)  # the feature builder is numpy; never oversubscribe cores
    except ImportError:
        pass


def write_shard(path: Path, recs: list[dict], features: bool) -> None:
    tmp = path.with_name(path.name + ".tmp")
    if features:
        meta_keys = ("scenario_id", "type", "step")
        arrays = {}
        for key in recs[0]:
            if key in meta_keys:
                continue
            arrays[key] = np.stack([r[key] for r in recs])
        arrays["scenario_id"] = np.array([r["scenario_id"] for r in recs])
        arrays["type"] = np.array([r["type"] for r in recs])
        arrays["step"] = np.array([r["step"] for r in recs], dtype=np.int32)
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
    else:
        with open(tmp, "wb") as f:
            pickle.dump(recs, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


def shard_name(shard: int, features: bool) -> str:
    return f"shard_{shard:06d}.{'npz' if features else 'pkl'}"


def _work(args):
    out, shard, size, split, seed, features, duration, every, replan = args
    t0 = time.perf_counter()
    recs: list[dict] = []
    drives = 0
    for stype, s in shard_scenarios(split, seed, shard):
        if len(recs) >= size:
            break
        scn = generate(stype, s, duration=duration, replan_every=replan)
        new = samples_from_scenario(scn, every, features)
        new = new[: size - len(recs)]
        recs.extend(new)
        drives += 1
        if _queue is not None:
            _queue.put(len(new))
    write_shard(Path(out) / shard_name(shard, features), recs, features)
    return shard, len(recs), drives, time.perf_counter() - t0


def gen_data(out: str, samples: int, workers: int = 2, shard_size: int = 512, seed: int = 0, features: str = "auto",
             duration: float = 20.0, every: int = 4, split: str = "train", shard_range: tuple[int, int] | None = None,
             replan_every: int = 2) -> int:
    from tqdm import tqdm

    use_feat = {"on": True, "off": False}.get(features, None)
    if use_feat is None:
        use_feat = _features_available()
    if duration <= FUTURE * 0.1:
        raise SystemExit("gen-data: --duration must exceed the 8 s future")
    outp = Path(out)
    outp.mkdir(parents=True, exist_ok=True)
    n_shards = math.ceil(samples / shard_size)
    lo, hi = shard_range or (0, n_shards)
    todo, done = [], 0
    for i in range(lo, min(hi, n_shards)):
        size = min(shard_size, samples - i * shard_size)
        if (outp / shard_name(i, use_feat)).exists():
            done += size
        else:
            todo.append((str(outp), i, size, split, seed, use_feat, duration, every, replan_every))
    total = sum(a[2] for a in todo) + done
    print(f"gen-data: {len(todo)} shards to write ({done} samples already there), features={'on' if use_feat else 'off'}, workers={workers}")
    t0 = time.perf_counter()
    made = 0
    if todo:
        q = mp.get_context("fork").Queue()
        bar = tqdm(total=total, initial=done, unit="sample", smoothing=0.05, dynamic_ncols=True)
        with mp.get_context("fork").Pool(workers, initializer=_init, initargs=(q,)) as pool:
            res = pool.map_async(_work, todo, chunksize=1)
            while not res.ready() or not q.empty():
                try:
                    n = q.get(timeout=0.5)
                    bar.update(n)
                    made += n
                except Exception:
                    pass
            results = res.get()
        bar.close()
    else:
        results = []
    wall = time.perf_counter() - t0
    n_new = sum(r[1] for r in results)
    rate = n_new / wall * 3600 if wall > 0 and n_new else 0.0
    manifest = {
        "samples": samples,
        "shard_size": shard_size,
        "shards": n_shards,
        "split": split,
        "seed": seed,
        "features": use_feat,
        "duration_s": duration,
        "every_steps": every,
        "expert_replan_every": replan_every,
        "written_now": n_new,
        "wall_s": wall,
        "samples_per_hour": rate,
        "workers": workers,
    }
    if use_feat:
        from lap_vehicle.features import FEATURE_SPEC_VERSION

        manifest["feature_spec_version"] = FEATURE_SPEC_VERSION
    (outp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"gen-data: wrote {n_new} samples in {wall:.1f} s ({rate:,.0f} samples/hour) to {outp}")
    return 0

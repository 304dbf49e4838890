"""Interim training-data writer used for the shipped `small` artifacts (before `lap-sim gen-data`
existed): world-simulator generator scenarios (expert drive, reactive traffic) -> shards of
build_features + build_targets at every step, `scenario_seed` per sample.

    python -m model.scenario_shards OUT_DIR N_SCENARIOS FIRST_SEED EVERY
    (shipped artifacts: checkpoints/data_fallback 180 1000 1)

Prefer `lap-sim gen-data` for new data; model/data.py reads both.
"""
import math, sys, time
from collections import deque
from pathlib import Path
import numpy as np
from firmware_sim.world.generator import generate, SCENARIO_TYPES
from firmware_sim.world.sim import Observation, agent_rows_from_log, build_snapshot
from firmware_sim.world.mapindex import map_index
from lap_vehicle.features import build_features, build_targets
from model.data import write_shard

def samples(scn, every):
    mi = map_index(scn)
    ex = scn.expert
    T = scn.num_steps
    lights = {tl.lane_id: tl.states for tl in scn.traffic_lights}
    v = np.hypot(ex.vx, ex.vy)
    out = []
    for k in range(scn.start_step, T - 80, every):
        hist = deque([(j, agent_rows_from_log(scn, j)) for j in range(max(0, k - 20), k + 1)], maxlen=21)
        a = (v[k] - v[k - 1]) / scn.dt
        yr = math.remainder(ex.heading[k] - ex.heading[k - 1], 2 * math.pi) / scn.dt
        obs = Observation(scenario=scn, mi=mi, step=k, t=0.0, ego_x=float(ex.x[k]), ego_y=float(ex.y[k]), ego_hd=float(ex.heading[k]),
                          ego_v=float(v[k]), ego_a=float(a), ego_steer=float(math.atan(2.8 * yr / max(v[k], 0.5))), agents=hist[-1][1],
                          lights={lid: int(s[min(k, len(s) - 1)]) for lid, s in lights.items()}, statics=scn.static_objects,
                          history=hist, ego_yaw_rate=float(yr))
        snap = build_snapshot(obs)
        f = build_features(snap)
        fut = lambda tr: np.stack([tr.x[k + 1:k + 81], tr.y[k + 1:k + 81], tr.heading[k + 1:k + 81]], -1)
        af = {}
        for ag in scn.agents:
            x = fut(ag).astype(float)
            x[~ag.valid[k + 1:k + 81]] = np.nan
            af[ag.id] = x
        f.update(build_targets((snap.ego.x, snap.ego.y, snap.ego.heading), fut(ex), f["neighbor_ids"], af))
        out.append(f)
    return out


def main():
    out, n_scen, start_seed, every = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    buf, seeds, shard = [], [], 0
    t0 = time.time()
    for i in range(n_scen):
        seed = start_seed + i
        st = SCENARIO_TYPES[i % len(SCENARIO_TYPES)]
        try:
            scn = generate(st, seed)
        except Exception as e:  # noqa: BLE001
            print("skip", st, seed, e, flush=True); continue
        s = samples(scn, every)
        buf += s; seeds += [seed] * len(s)
        if len(buf) >= 512 or i == n_scen - 1:
            write_shard(out / f"fb_{start_seed}_{shard:04d}.npz", buf, seeds); shard += 1; buf, seeds = [], []
            print(f"{i+1} scenarios, shard {shard}, {time.time()-t0:.0f}s", flush=True)


if __name__ == "__main__":
    main()

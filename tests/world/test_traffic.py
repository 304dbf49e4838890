"""IDM + MOBIL traffic with intersection rules: no agent-agent collision over 1000 scenario-seconds."""
import numpy as np

from firmware_sim.world.generator import BUILDERS, _fix_lights, _populate, type_seed, vehicle_params
from firmware_sim.world.geometry import boxes_overlap
from firmware_sim.world.mapindex import MapIndex
from firmware_sim.world.traffic import Traffic

DT = 0.1
SCENES = [("crowded_low_speed", 1), ("left_turn", 2), ("unprotected_t_junction", 3), ("merge", 4), ("lane_drop", 5),
          ("high_speed_cruise", 6), ("pedestrian_crossing", 7), ("right_turn", 8), ("pass_static_obstacle", 9), ("stop_behind_traffic", 10)]
SECONDS = 100.0  # per scene: 10 scenes x 100 s = 1000 scenario-seconds


def _run(stype, seed):
    rng = type_seed(stype, seed)
    sc = BUILDERS[stype](rng)
    n = int(SECONDS / DT) + 1
    lights = _fix_lights(sc, rng, n, 0, DT) if getattr(sc, "_junction", None) is not None else {}
    mi = MapIndex(sc.mb.build())
    tr = Traffic(mi, DT, lights, list(sc.statics), rng, spawn_rate=sc.spawn_rate, spawn_params=lambda r: vehicle_params(r, sc.bike_mix))
    _populate(tr, mi, sc, rng, np.array([1e6, 1e6]))
    hits, seen, moved = [], set(), 0.0
    for k in range(n):
        tr.step(None)
        rows = tr.agent_states()
        if len(rows) > 1:
            a = np.array([r[4:7] + r[2:4] for r in rows])  # x, y, h, l, w
            i, j = np.triu_indices(len(rows), 1)
            ov = boxes_overlap(a[i, 0], a[i, 1], a[i, 2], a[i, 3], a[i, 4], a[j, 0], a[j, 1], a[j, 2], a[j, 3], a[j, 4])
            both_peds = np.array([rows[a][1] == "pedestrian" and rows[b][1] == "pedestrian" for a, b in zip(i, j)])
            ov &= ~both_peds  # people walking past each other on a crosswalk is not a collision
            for p in np.nonzero(ov)[0]:
                hits.append((stype, k, rows[i[p]][0], rows[j[p]][0], rows[i[p]][1], rows[j[p]][1]))
        seen.update(r[0] for r in rows)
        moved += sum(v.v for v in tr.vehicles) * DT
    return hits, len(seen), moved


def test_no_agent_agent_collision_1000_seconds():
    total_hits, agents, metres = [], 0, 0.0
    for stype, seed in SCENES:
        hits, n, m = _run(stype, seed)
        total_hits += hits
        agents += n
        metres += m
    assert agents > 200, "traffic must actually be there"
    assert metres > 50_000, "and it must drive"
    assert not total_hits, f"collisions (type, step, id, id): {total_hits[:10]}"

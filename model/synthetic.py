"""Hand-made scenes for tests and development: a few parallel curved lanes, agents that follow them.

Not training data for the shipped artifacts (that comes from the world simulator); this only gives
build_features realistic snapshots of any occupancy, with consistent futures for build_targets.
"""
from __future__ import annotations

import numpy as np

from lap_vehicle.features import build_features, build_targets
from lap_vehicle.features.snapshot import (
    HISTORY_STEPS,
    AgentHistory,
    EgoState,
    LanePolyline,
    SceneSnapshot,
    StaticObject,
)

DT = 0.1  # [s]
FUTURE = 80


def _road(rng: np.random.Generator, n_lanes: int):
    """Parallel lanes along a gentle arc; returns (lanes, centre function)."""
    curv = rng.uniform(-0.01, 0.01)  # [1/m]
    width = 3.5  # [m]
    s = np.arange(-150.0, 250.0, 2.0)
    lanes = []
    heading = curv * s
    # integrate the reference line
    ref = np.zeros((s.size, 2))
    ref[:, 0] = np.concatenate([[0], np.cumsum(np.cos(heading[:-1]) * 2.0)])
    ref[:, 1] = np.concatenate([[0], np.cumsum(np.sin(heading[:-1]) * 2.0)])
    ref -= ref[np.argmin(np.abs(s))]
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    for k in range(n_lanes):
        off = (k - (n_lanes - 1) / 2) * width
        c = ref + normal * off
        lanes.append(
            LanePolyline(
                id=100 + k,
                centerline=c,
                left_boundary=c + normal * width / 2,
                right_boundary=c - normal * width / 2,
                speed_limit=None if rng.random() < 0.2 else float(rng.choice([13.9, 16.7, 22.2])),
                traffic_light=int(rng.integers(0, 4)),
            )
        )
    return lanes, s, ref, normal, heading


def _along(s_ref, ref, normal, heading, s, off):
    x = np.interp(s, s_ref, ref[:, 0]) + np.interp(s, s_ref, normal[:, 0]) * off
    y = np.interp(s, s_ref, ref[:, 1]) + np.interp(s, s_ref, normal[:, 1]) * off
    h = np.interp(s, s_ref, heading)
    return np.stack([x, y], -1), h


def random_scene(rng: np.random.Generator, n_agents: int | None = None, n_static: int | None = None):
    """(snapshot, ego_future [80,3], agent_futures {id: [80,3]}) in the map frame."""
    n_lanes = int(rng.integers(1, 5))
    lanes, s_ref, ref, normal, heading = _road(rng, n_lanes)
    lane_offsets = [(k - (n_lanes - 1) / 2) * 3.5 for k in range(n_lanes)]
    n_agents = int(rng.integers(0, 40)) if n_agents is None else n_agents
    n_static = int(rng.integers(0, 7)) if n_static is None else n_static
    t_hist = (np.arange(HISTORY_STEPS) - (HISTORY_STEPS - 1)) * DT
    t_fut = np.arange(1, FUTURE + 1) * DT

    def _traj(s0, v, a, off):
        t = np.concatenate([t_hist, t_fut])
        vv = np.maximum(v + a * t, 0.0)
        s = s0 + np.concatenate([[0.0], np.cumsum(vv[1:] * DT)])
        s = s - s[HISTORY_STEPS - 1] + s0
        xy, h = _along(s_ref, ref, normal, heading, s, off)
        vel = np.stack([np.cos(h), np.sin(h)], -1) * vv[:, None]
        return xy, h, vel

    ego_off = float(rng.choice(lane_offsets))
    ego_v, ego_a = float(rng.uniform(0, 15)), float(rng.uniform(-1, 1))
    exy, eh, _ = _traj(0.0, ego_v, ego_a, ego_off)
    ego = EgoState(
        x=float(exy[HISTORY_STEPS - 1, 0]), y=float(exy[HISTORY_STEPS - 1, 1]),
        heading=float(eh[HISTORY_STEPS - 1]), vx=ego_v, ax=ego_a,
    )
    ego_future = np.concatenate([exy[HISTORY_STEPS:], eh[HISTORY_STEPS:, None]], -1)
    agents, futures = [], {}
    for i in range(n_agents):
        s0 = float(rng.uniform(-60, 90))
        xy, h, vel = _traj(s0, float(rng.uniform(0, 15)), float(rng.uniform(-1, 1)), float(rng.choice(lane_offsets)))
        valid = np.ones(HISTORY_STEPS, dtype=bool)
        valid[: int(rng.integers(0, HISTORY_STEPS))] = False
        aid = 1000 + i
        agents.append(
            AgentHistory(
                id=aid, kind=int(rng.integers(0, 3)), length=float(rng.uniform(3.5, 5.5)),
                width=float(rng.uniform(1.6, 2.2)), xy=xy[:HISTORY_STEPS],
                heading=h[:HISTORY_STEPS], velocity=vel[:HISTORY_STEPS], valid=valid,
            )
        )
        fut = np.concatenate([xy[HISTORY_STEPS:], h[HISTORY_STEPS:, None]], -1)
        fut[int(rng.integers(40, FUTURE + 1)):] = np.nan  # some leave the scene
        futures[aid] = fut
    statics = []
    for _ in range(n_static):
        p, hh = _along(s_ref, ref, normal, heading, np.array([rng.uniform(-50, 90)]), rng.uniform(-8, 8))
        statics.append(StaticObject(float(p[0, 0]), float(p[0, 1]), float(hh[0]), 1.0, 1.0, int(rng.integers(0, 4))))
    route_idx = lane_offsets.index(ego_off)
    snap = SceneSnapshot(
        timestamp=0.0, ego=ego, agents=agents, lanes=lanes,
        route_lane_ids=[lanes[route_idx].id], static_objects=statics,
    )
    return snap, ego_future, futures


def random_sample(rng: np.random.Generator, **kw) -> dict[str, np.ndarray]:
    """Features + targets of one random scene, the same dict a data shard row holds."""
    snap, ego_future, futures = random_scene(rng, **kw)
    f = build_features(snap)
    f.update(build_targets((snap.ego.x, snap.ego.y, snap.ego.heading), ego_future, f["neighbor_ids"], futures))
    return f

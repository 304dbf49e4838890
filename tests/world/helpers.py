"""Constructed scenes for unit tests: a straight two-lane road along +x."""
from __future__ import annotations

import numpy as np

from firmware_sim.world.metrics import RunLog
from firmware_sim.world.scenario import AgentTrack, EgoInit, Lane, MapData, Scenario, Track

WIDTH = 3.5  # [m]
LIMIT = 10.0  # [m/s]


def straight_map(length: float = 300.0) -> MapData:
    x = np.arange(0.0, length + 1e-9, 2.0)
    lanes = []
    for lid, y in ((1, 0.0), (2, WIDTH)):
        c = np.stack([x, np.full_like(x, y)], 1)
        lanes.append(Lane(id=lid, centerline=c, left_boundary=c + [0, WIDTH / 2], right_boundary=c - [0, WIDTH / 2], speed_limit=LIMIT))
    lanes[0].left_neighbor, lanes[1].right_neighbor = 2, 1
    return MapData(lanes=lanes)


def track(x, y, h, v, valid=None) -> dict:
    n = len(x)
    return dict(x=np.asarray(x, float), y=np.asarray(y, float), heading=np.full(n, h) if np.isscalar(h) else np.asarray(h, float),
                vx=np.asarray(v, float) * np.cos(h), vy=np.asarray(v, float) * np.sin(h),
                valid=np.ones(n, bool) if valid is None else np.asarray(valid, bool))


def scenario(n: int = 101, agents=(), expert=None) -> Scenario:
    return Scenario(id="test", type="unit", map=straight_map(), route=[1], ego=EgoInit(10.0, 0.0, 0.0, 10.0), num_steps=n,
                    agents=list(agents), expert=expert, metadata={"source": "unit test"})


def run_log(x, y, h, v, agents=(), dt=0.1) -> RunLog:
    """RunLog with the ego along (x, y, h, v) and agents as AgentTrack-like dicts."""
    T = len(x)
    rows = []
    for k in range(T):
        r = []
        for a in agents:
            if a.valid[k]:
                r.append((a.id, a.type, a.length, a.width, a.x[k], a.y[k], a.heading[k], a.vx[k], a.vy[k]))
        rows.append(r)
    ego = np.stack([x, y, np.full(T, h) if np.isscalar(h) else h, v], 1)
    return RunLog.from_steps(dt, ego, rows, 4.8, 2.0, [])


def agent(aid, x, y, h, v, kind="vehicle") -> AgentTrack:
    return AgentTrack(id=aid, type=kind, length=4.5, width=1.9, **track(x, y, h, v))

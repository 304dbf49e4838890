"""Fast closed-loop simulator (no bus): 10 Hz, tracker + kinematic bicycle for the ego,
non-reactive log replay or reactive IDM agents, any planner callable(Observation) -> trajectory.

A planner returns either an array [N >= 10, 3] of map-frame poses (x, y, heading) at
t + 0.1, t + 0.2, ... s (8 s = 80 rows is the convention) or a Plan with .trajectory (and
optionally .proposals for rendering).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from lap_vehicle.features.snapshot import (
    AGENT_BICYCLE,
    AGENT_PEDESTRIAN,
    AGENT_VEHICLE,
    HISTORY_STEPS,
    AgentHistory,
    EgoState as SnapEgo,
    LanePolyline,
    SceneSnapshot,
    StaticObject as SnapStatic,
)

from .mapindex import MapIndex, map_index
from .metrics import RunLog, score_run
from .scenario import STATIC_KINDS, Scenario
from .traffic import EgoObj, LogReplay, ReactiveLogTraffic
from .vehicle import WHEELBASE, EgoState, bicycle_step, track

AGENT_KIND = {"vehicle": AGENT_VEHICLE, "pedestrian": AGENT_PEDESTRIAN, "bicycle": AGENT_BICYCLE}
SNAPSHOT_LANE_RADIUS = 120.0  # [m] lanes handed to the feature builder (it keeps 100 m)


@dataclass
class Plan:
    trajectory: np.ndarray  # [N, 3] map frame, t+dt ... t+N*dt
    proposals: list = field(default_factory=list)  # [M, 3] arrays, for pictures
    info: dict = field(default_factory=dict)


@dataclass
class Observation:
    """What a planner sees at one step. Ground truth (the sensor model is for the HIL rig)."""

    scenario: Scenario  # map, route, goal; planners must not read scenario.agents / expert
    mi: MapIndex
    step: int  # scenario step index
    t: float  # [s] since start_step
    ego_x: float
    ego_y: float
    ego_hd: float
    ego_v: float
    ego_a: float
    ego_steer: float
    agents: list  # (id, type, length, width, x, y, heading, vx, vy), present now
    lights: dict  # lane id -> light state now
    statics: list  # StaticObject
    history: Any = None  # deque of (step, agents rows) oldest first, incl. now
    ego_history: Any = None  # deque of (x, y, hd, v)
    ego_yaw_rate: float = 0.0
    memory: dict = field(default_factory=dict)  # per-run scratch space for stateful planners

    def snapshot(self) -> SceneSnapshot:
        return build_snapshot(self)


def build_snapshot(obs: Observation) -> SceneSnapshot:
    """SceneSnapshot for the ego now: 21-step 10 Hz agent history from ground truth, lanes
    within SNAPSHOT_LANE_RADIUS with boundaries, limit and light state, route ids, statics."""
    hist = list(obs.history) if obs.history is not None else [(obs.step, obs.agents)]
    hist = hist[-HISTORY_STEPS:]
    pad = HISTORY_STEPS - len(hist)
    rows_by_id: dict[int, list] = {}
    meta: dict[int, tuple] = {}
    for k, (_, rows) in enumerate(hist):
        for r in rows:
            rows_by_id.setdefault(r[0], [None] * len(hist))[k] = r
            meta[r[0]] = (r[1], r[2], r[3])
    now_ids = {r[0] for r in obs.agents}
    agents = []
    for aid in sorted(now_ids):
        seq = rows_by_id.get(aid, [])
        xy = np.zeros((HISTORY_STEPS, 2))
        hd = np.zeros(HISTORY_STEPS)
        vel = np.zeros((HISTORY_STEPS, 2))
        val = np.zeros(HISTORY_STEPS, dtype=bool)
        for k, r in enumerate(seq):
            if r is None:
                continue
            i = pad + k
            xy[i] = r[4:6]
            hd[i] = r[6]
            vel[i] = r[7:9]
            val[i] = True
        kind, length, width = meta[aid]
        agents.append(AgentHistory(id=int(aid), kind=AGENT_KIND.get(kind, AGENT_VEHICLE), length=float(length), width=float(width),
                                   xy=xy, heading=hd, velocity=vel, valid=val))
    ex, ey = obs.ego_x, obs.ego_y
    lanes = []
    for ln in obs.scenario.map.lanes:
        c = ln.centerline
        if np.min((c[:, 0] - ex) ** 2 + (c[:, 1] - ey) ** 2) > SNAPSHOT_LANE_RADIUS**2:
            continue
        lanes.append(LanePolyline(id=ln.id, centerline=c, left_boundary=ln.left_boundary, right_boundary=ln.right_boundary,
                                  speed_limit=ln.speed_limit, traffic_light=int(obs.lights.get(ln.id, 0))))
    statics = [SnapStatic(x=o.x, y=o.y, heading=o.heading, length=o.length, width=o.width, kind=STATIC_KINDS.index(o.kind))
               for o in obs.statics]
    # route ids from the lane the ego is on, forward
    route = list(obs.scenario.route)
    ego = SnapEgo(x=ex, y=ey, heading=obs.ego_hd, vx=obs.ego_v, vy=0.0, ax=obs.ego_a,
                  ay=obs.ego_v * obs.ego_yaw_rate, steer=obs.ego_steer, yaw_rate=obs.ego_yaw_rate)
    return SceneSnapshot(timestamp=obs.step * obs.scenario.dt, ego=ego, agents=agents, lanes=lanes, route_lane_ids=route, static_objects=statics)


def as_trajectory(out) -> tuple[np.ndarray, Plan | None]:
    if isinstance(out, Plan):
        return np.asarray(out.trajectory, dtype=float), out
    if hasattr(out, "trajectory"):
        return np.asarray(out.trajectory, dtype=float), None
    return np.asarray(out, dtype=float), None


@dataclass
class SimResult:
    scenario: Scenario
    log: RunLog
    score: dict
    plans: list  # Plan or trajectory per step (when recorded)


def agent_rows_from_log(scn: Scenario, k: int) -> list:
    out = []
    for a in scn.agents:
        if 0 <= k < scn.num_steps and a.valid[k]:
            out.append((a.id, a.type, a.length, a.width, float(a.x[k]), float(a.y[k]), float(a.heading[k]), float(a.vx[k]), float(a.vy[k])))
    return out


class ClosedLoopSim:
    """One scenario, one planner. step() is exactly one 0.1 s cycle; run() loops to the end."""

    def __init__(self, scn: Scenario, planner: Callable, reactive: bool = False, record_plans: bool = False,
                 traffic=None, max_steps: int | None = None):
        self.scn = scn
        self.mi = map_index(scn)
        self.planner = planner
        self.reactive = reactive
        self.record_plans = record_plans
        k0 = scn.start_step
        self.k = k0
        self.end = scn.num_steps - 1 if max_steps is None else min(scn.num_steps - 1, k0 + max_steps)
        self.lights = {tl.lane_id: tl.states for tl in scn.traffic_lights}
        e = scn.ego
        a0 = 0.0
        self.ego = EgoState.make(e.x, e.y, e.heading, e.speed, a0, 0.0)
        if traffic is not None:
            self.world = traffic
        elif reactive:
            self.world = ReactiveLogTraffic(scn, self.mi, k0, self.lights)
        else:
            self.world = LogReplay(scn, k0)
        self.history: deque = deque(maxlen=HISTORY_STEPS)
        self.ego_history: deque = deque(maxlen=HISTORY_STEPS)
        for k in range(max(0, k0 - HISTORY_STEPS + 1), k0):
            self.history.append((k, agent_rows_from_log(scn, k)))
            if scn.expert is not None and scn.expert.valid[k]:
                ex = scn.expert
                self.ego_history.append((ex.x[k], ex.y[k], ex.heading[k], math.hypot(ex.vx[k], ex.vy[k])))
        self.history.append((k0, self.world.agent_states()))
        self.ego_history.append((e.x, e.y, e.heading, e.speed))
        self.ego_rows = [(e.x, e.y, e.heading, e.speed)]
        self.agent_rows = [self.history[-1][1]]
        self.plans: list = []
        self.memory: dict = {}
        self.ego_path = None

    def observation(self) -> Observation:
        st = self.ego
        lights = {lid: int(s[min(self.k, len(s) - 1)]) for lid, s in self.lights.items()}
        return Observation(scenario=self.scn, mi=self.mi, step=self.k, t=(self.k - self.scn.start_step) * self.scn.dt,
                           ego_x=float(st.x[0]), ego_y=float(st.y[0]), ego_hd=float(st.hd[0]), ego_v=float(st.v[0]),
                           ego_a=float(st.a[0]), ego_steer=float(st.steer[0]), agents=self.history[-1][1], lights=lights,
                           statics=self.scn.static_objects, history=self.history, ego_history=self.ego_history,
                           ego_yaw_rate=float(st.yaw_rate[0]), memory=self.memory)

    def ego_obj(self) -> EgoObj:
        st = self.ego
        eo = EgoObj(x=float(st.x[0]), y=float(st.y[0]), hd=float(st.hd[0]), v=float(st.v[0]), length=self.scn.ego_length, width=self.scn.ego_width)
        # the ego's intended path for the intersection rules of reactive agents
        if self.ego_path is None:
            lanes = self.mi.extend(list(self.scn.route), 1e9, prefer=set(self.scn.route))
            self.ego_path = self.mi.path(lanes)
            self._ego_s = None
        s, _ = self.ego_path.project(np.array([[eo.x, eo.y]]), s_hint=self._ego_s, window=80.0)
        self._ego_s = float(s[0])
        eo.path, eo.s = self.ego_path, self._ego_s
        return eo

    def step(self) -> None:
        obs = self.observation()
        out = self.planner(obs)
        traj, plan = as_trajectory(out)
        if traj.ndim != 2 or traj.shape[0] < 2 or traj.shape[1] < 3 or not np.isfinite(traj[:, :3]).all():
            raise ValueError(f"planner returned an invalid trajectory of shape {traj.shape}")
        if self.record_plans:
            self.plans.append(plan if plan is not None else Plan(trajectory=traj))
        # the tracker acts on the rear axle; trajectories are of the box centre
        a, kap = track(self._rear(self.ego), self._rear_ref(traj[:, :3]), self.scn.dt)
        rear = bicycle_step(self._rear(self.ego), a, kap, self.scn.dt)
        self.ego = self._centre(rear)
        ego_obj = self.ego_obj() if self.reactive or hasattr(self.world, "vehicles") else None
        self.world.step(ego_obj)
        self.k += 1
        rows = self.world.agent_states()
        self.history.append((self.k, rows))
        st = self.ego
        self.ego_history.append((float(st.x[0]), float(st.y[0]), float(st.hd[0]), float(st.v[0])))
        self.ego_rows.append((float(st.x[0]), float(st.y[0]), float(st.hd[0]), float(st.v[0])))
        self.agent_rows.append(rows)

    # the ego state is kept at the box centre; the bicycle integrates the rear axle
    def _rear(self, st: EgoState) -> EgoState:
        off = WHEELBASE / 2
        return EgoState(st.x - off * np.cos(st.hd), st.y - off * np.sin(st.hd), st.hd, st.v, st.a, st.steer)

    def _centre(self, st: EgoState) -> EgoState:
        off = WHEELBASE / 2
        return EgoState(st.x + off * np.cos(st.hd), st.y + off * np.sin(st.hd), st.hd, st.v, st.a, st.steer)

    @staticmethod
    def _rear_ref(ref: np.ndarray) -> np.ndarray:
        off = WHEELBASE / 2
        r = ref.copy()
        r[:, 0] -= off * np.cos(ref[:, 2])
        r[:, 1] -= off * np.sin(ref[:, 2])
        return r

    def run(self) -> SimResult:
        while self.k < self.end:
            self.step()
        log = self.log()
        return SimResult(scenario=self.scn, log=log, score=score_run(self.scn, log, self.mi), plans=self.plans)

    def log(self) -> RunLog:
        return RunLog.from_steps(self.scn.dt, self.ego_rows, self.agent_rows, self.scn.ego_length, self.scn.ego_width, self.scn.static_objects)


def run_scenario(scn: Scenario, planner: Callable, reactive: bool = False, record_plans: bool = False) -> SimResult:
    return ClosedLoopSim(scn, planner, reactive=reactive, record_plans=record_plans).run()

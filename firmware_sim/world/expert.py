"""Expert driver, PDM-Closed style.

Each cycle: candidate lane paths (current lane and its same-direction neighbours inside the route
corridor) x lateral offsets x IDM speed factors. Every proposal is simulated forward with the
IDM longitudinal law, a pure-pursuit tracker and the kinematic bicycle (the same model the
closed-loop simulator uses), agents forecast at constant velocity, and scored with the metric
definitions of metrics.py: no-collision x drivable x (5 progress + 5 TTC + 4 speed + 2 comfort).
The best proposal is returned as an 8 s trajectory. Stop lines, signals and right of way come
from the same IntersectionRules the traffic agents use, so expert and agents agree on who goes.

Multi-modality: a Style (desired speed, headway, lane preference, eagerness to change lanes)
is drawn per demonstration, so the same scene can be driven in different plausible ways.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import boxes_overlap, box_corners, smoothstep5, smoothstep5_d, wrap
from .mapindex import PATH_DS, MapIndex, Path
from .traffic import APPROACH_DIST, Approach, IntersectionRules, idm_accel
from .vehicle import WHEELBASE, EgoState, bicycle_step

DT = 0.2  # [s] internal simulation step (the output is resampled to 0.1 s)
OUT_DT = 0.1  # [s]
HORIZON = 40  # internal steps (8 s)
OUT_STEPS = 80  # returned poses (8 s at 10 Hz)
SCORE_STEPS = 20  # internal steps scored (4 s, as PDM-Closed)
A_BRAKE = -6.0  # [m/s^2] hardest braking the expert plans with (emergencies only)
A_COMFORT = -4.0  # [m/s^2] normal braking floor (nuPlan comfort: -4.05)
JERK_PLAN = 2.5  # [m/s^3] jerk limit of planned accelerations (nuPlan comfort: 4.13 lon)
LIGHT_RED = 3


@dataclass
class Style:
    speed_factors: tuple = (0.2, 0.4, 0.6, 0.8, 1.0)  # x the lane's speed cap (PDM: 0.2..1.0)
    offsets: tuple = (-1.0, 0.0, 1.0)  # [m] lateral offsets on the current lane
    desired: float = 0.97  # fraction of the speed cap the driver aims for
    a: float = 1.4  # [m/s^2] IDM acceleration
    b: float = 2.2  # [m/s^2] IDM comfortable deceleration
    T: float = 1.3  # [s] headway
    s0: float = 2.5  # [m] standstill gap
    lane_bias: float = 0.0  # > 0 prefers right lanes, < 0 left
    eagerness: float = 0.02  # score bonus a faster lane needs to beat staying
    lane_changes: bool = True
    score: bool = True

    @staticmethod
    def sample(rng: np.random.Generator) -> "Style":
        return Style(
            desired=float(rng.uniform(0.88, 1.0)),
            a=float(rng.uniform(1.1, 1.8)),
            b=float(rng.uniform(1.8, 2.6)),
            T=float(rng.uniform(1.1, 1.8)),
            s0=float(rng.uniform(2.0, 3.0)),
            lane_bias=float(rng.choice([-0.015, 0.0, 0.015])),
            eagerness=float(rng.uniform(0.0, 0.04)),
        )


@dataclass
class Geometry:
    lane_path: Path
    s_e: float  # ego projection on the lane path [m]
    xy: np.ndarray  # [K, 2] centre path
    hd: np.ndarray  # [K]
    rear: np.ndarray  # [K, 2] rear-axle path
    vmax: np.ndarray  # [K]
    lim: np.ndarray  # [K]
    offset: float
    start_lane: int
    on_route: bool
    stops: list = field(default_factory=list)  # s along this geometry of virtual stop lines
    end_penalty: float = 0.0


def _corridor_lane(mi: MapIndex, corridor: set, x: float, y: float, hd: float):
    sel = np.isin(mi.seg_lane, list(corridor))
    a, dvec, L = mi.seg_a[sel], mi.seg_dir[sel], mi.seg_len[sel]
    p = np.array([x, y])
    rel = p - a
    t = np.clip((rel * dvec).sum(1), 0.0, L)
    dist = np.linalg.norm(p - (a + t[:, None] * dvec), axis=1)
    dh = np.abs(wrap(hd - mi.seg_hd[sel]))
    k = int(np.argmin(dist + 3.0 * (dh > np.pi / 2) + 0.5 * dh))
    return int(mi.seg_lane[sel][k]), float(mi.seg_s0[sel][k] + t[k]), float(dist[k])


def agent_approaches(mi: MapIndex, rules: IntersectionRules, step: int, agents: list) -> list[Approach]:
    """Right-of-way view of other vehicles from their map-matched lane (a planner's view: it
    does not know their intentions, so a car may be approaching any connector of its lane)."""
    veh = [r for r in agents if r[1] != "pedestrian"]
    if not veh:
        return []
    pts = np.array([[r[4], r[5]] for r in veh])
    lane, s_in, d, _, _ = mi.project(pts, np.array([r[6] for r in veh]))
    out = []
    for r, lid, s, dd in zip(veh, lane.tolist(), s_in.tolist(), d.tolist()):
        if abs(dd) > 2.5:
            continue
        ln = mi.lanes[lid]
        v = math.hypot(r[7], r[8])
        length = r[2]
        if ln.is_intersection:
            out.append(Approach(key=int(r[0]), conn=lid, dist=-(s + length / 2), v=v, length=length, priority=ln.priority,
                                blocked_by_light=False, s_on_conn=s - length / 2))
            continue
        dist = float(mi.lane_s[lid][-1]) - s - length / 2
        if dist > APPROACH_DIST:
            continue
        for c in ln.successors:
            if mi.lanes[c].is_intersection:
                out.append(Approach(key=int(r[0]), conn=c, dist=dist, v=v, length=length, priority=mi.lanes[c].priority,
                                    blocked_by_light=rules.stop_for_light(c, step, dist, v)))
        # cars just inside a connector map to the connector (handled above)
    return out


class ExpertPlanner:
    """replan_every=N re-plans every N-th call and otherwise returns the last plan advanced by
    one step (data generation uses 2, i.e. 5 Hz planning, to halve its cost)."""

    def __init__(self, style: Style | None = None, replan_every: int = 1):
        self.style = style or Style()
        self.replan_every = max(1, int(replan_every))

    # ------------------------------------------------------------------ per-run cache
    def _mem(self, obs):
        mem = obs.memory.setdefault("expert", {})
        if mem.get("scn") is not obs.scenario:
            mem.clear()
            mem["scn"] = obs.scenario
            mem["ri"] = obs.mi.route_info(obs.scenario.route)
            lights = {tl.lane_id: tl.states for tl in obs.scenario.traffic_lights}
            mem["rules"] = IntersectionRules(obs.mi, lights)
            mem["entered"] = set()
            mem["prev"] = None
        return mem

    def __call__(self, obs):
        from .sim import Plan

        mem = self._mem(obs)
        last = mem.get("last_plan")
        if self.replan_every > 1 and last is not None and obs.step - last[0] < self.replan_every:
            k = obs.step - last[0]
            tr = last[1].trajectory
            ext = tr[-1] + (tr[-1] - tr[-2]) * np.arange(1, k + 1)[:, None]
            ext[:, 2] = tr[-1, 2]
            return Plan(trajectory=np.concatenate([tr[k:], ext]), proposals=[], info=dict(last[1].info, reused=k))
        plan = self._plan(obs, mem)
        mem["last_plan"] = (obs.step, plan)
        return plan

    def _plan(self, obs, mem):
        from .sim import Plan

        st = self.style
        mi = obs.mi
        ri, rules = mem["ri"], mem["rules"]
        L_e, W_e = obs.scenario.ego_length, obs.scenario.ego_width
        v = obs.ego_v
        lane_now, s_now, d_now, _, _ = mi.project(np.array([[obs.ego_x, obs.ego_y]]), np.array([obs.ego_hd]))
        cur, s_in = int(lane_now[0]), float(s_now[0])
        on_corridor = cur in ri.corridor and abs(float(d_now[0])) < 2.5
        if not on_corridor:
            # off the lane it was matched to: use the nearest corridor lane if it is close
            c2, s2, dist2 = _corridor_lane(mi, ri.corridor, obs.ego_x, obs.ego_y, obs.ego_hd)
            if dist2 < 1.5:
                cur, s_in, on_corridor = c2, s2, True
        starts = [cur]
        Lt = float(np.clip(3.0 * v + 10.0, 15.0, 90.0))
        lane_left = float(mi.lane_s[cur][-1]) - s_in
        if st.lane_changes and on_corridor and not mi.lanes[cur].is_intersection and lane_left > max(Lt * 0.7, 15.0):
            for side in ("left_neighbor", "right_neighbor"):
                nb = getattr(mi.lanes[cur], side)
                if nb is not None and nb in ri.corridor:
                    starts.append(nb)
        need = max(70.0, v * 8.0 + 50.0)  # [m] path length ahead
        route_set = set(ri.lane_ids)
        geoms: list[Geometry] = []
        apps = agent_approaches(mi, rules, obs.step, obs.agents)
        for lid in starts:
            lanes = [lid]
            preds = mi.lanes[lid].predecessors
            if s_in < 15.0 and preds:
                p0 = [p for p in preds if p in ri.corridor] or preds
                lanes = [p0[0]] + lanes
            # long enough to cover the horizon from the ego's position (not from the lane start)
            before = sum(float(mi.lane_s[l][-1]) for l in lanes[:-1]) + s_in
            ext = mi.extend(lanes, before + need + 40.0, prefer=route_set | ri.corridor)
            # stay inside the route corridor: a lane leaving it ends the path (forces a change)
            trunc = False
            keep = []
            for i, l in enumerate(ext):
                if i > 0 and l not in ri.corridor and on_corridor:
                    trunc = True
                    break
                keep.append(l)
            path = mi.path(keep)
            s_e, d_e = path.project(np.array([[obs.ego_x, obs.ego_y]]))
            s_e, d_e = float(s_e[0]), float(d_e[0])
            # lateral offsets only on the own lane and never inside a junction
            offs = st.offsets if lid == cur and not mi.lanes[cur].is_intersection else (0.0,)
            stops = self._stops(obs, path, s_e, L_e, v, trunc, mem, rules, apps)
            on_route = any(l in route_set for l in keep[1:] if True) or lid in route_set
            # the lane ends before the route goes on: the closer, the stronger the urge to leave it
            end_pen = 0.0
            if trunc or path.dead_end:
                end_pen = 0.15 * float(np.clip(1.0 - (path.length - s_e) / 220.0, 0.0, 1.0)) + 0.03
            for off in offs:
                e_h = obs.ego_hd - float(path.at(s_e)[1])
                g = self._geometry(path, s_e, d_e, off, v, need, lid, lid in route_set, stops, e_h, cur_lane=cur)
                g.end_penalty = end_pen
                geoms.append(g)
        # proposals: geometry x speed factor (+ an emergency brake on the current lane)
        factors = st.speed_factors if st.score else (1.0,)
        props = [(g, f) for g in range(len(geoms)) for f in factors]
        if not st.score:
            props = [(self._centre_index(geoms, cur), 1.0)]
        props.append((self._centre_index(geoms, cur), -1.0))
        traj, extra = self._rollout(obs, geoms, props, L_e, W_e)
        if st.score and len(props) > 1:
            scores, parts = self._score(obs, geoms, props, traj, extra, L_e, W_e, mem)
            best = int(np.argmax(scores))
        else:
            best, scores, parts = 0, np.zeros(len(props)), {}
        g, f = props[best]
        mem["prev"] = (geoms[g].start_lane, geoms[g].offset)
        out = self._resample(obs, traj["x"][best], traj["y"][best], traj["hd"][best], traj["v"][best])
        proposals = [np.stack([traj["x"][i], traj["y"][i], traj["hd"][i]], 1) for i in range(len(props))]
        return Plan(trajectory=out, proposals=proposals,
                    info={"best": best, "factor": f, "lane": geoms[g].start_lane, "offset": geoms[g].offset,
                          "scores": scores.tolist() if hasattr(scores, "tolist") else scores})

    @staticmethod
    def _resample(obs, x, y, hd, v) -> np.ndarray:
        """Internal DT rollout -> OUT_DT poses at t + 0.1 ... 8.0 s, cubic Hermite in position
        with the simulated velocity as tangent (so speed along the output is smooth)."""
        xs = np.concatenate([[obs.ego_x], x])
        ys = np.concatenate([[obs.ego_y], y])
        hs = np.unwrap(np.concatenate([[obs.ego_hd], hd]))
        vs = np.concatenate([[obs.ego_v], v])
        to = (np.arange(OUT_STEPS) + 1) * OUT_DT
        f = to / DT
        i = np.minimum(f.astype(int), len(xs) - 2)
        u = f - i
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        tx0, ty0 = vs[i] * np.cos(hs[i]) * DT, vs[i] * np.sin(hs[i]) * DT
        tx1, ty1 = vs[i + 1] * np.cos(hs[i + 1]) * DT, vs[i + 1] * np.sin(hs[i + 1]) * DT
        ox = h00 * xs[i] + h10 * tx0 + h01 * xs[i + 1] + h11 * tx1
        oy = h00 * ys[i] + h10 * ty0 + h01 * ys[i + 1] + h11 * ty1
        oh = hs[i] * (1 - u) + hs[i + 1] * u
        return np.stack([ox, oy, wrap(oh)], axis=1)

    @staticmethod
    def _centre_index(geoms, cur) -> int:
        for i, g in enumerate(geoms):
            if g.start_lane == cur and g.offset == 0.0:
                return i
        return 0

    # ------------------------------------------------------------------ geometry
    def _geometry(self, path: Path, s_e, d_e, off, v, need, lid, on_route, stops, e_h=0.0, cur_lane=None) -> Geometry:
        K = int(need / PATH_DS) + 1
        s = s_e + np.arange(K) * PATH_DS
        base, bhd, _ = path.at(s)
        over = np.maximum(s - path.length, 0.0)
        # past the end of the path: extend straight (a stop is placed before it when needed)
        base = base + over[:, None] * np.stack([np.cos(bhd), np.sin(bhd)], 1)
        # [m] transition length: a lane change is spread over ~3 s; returning to the own lane
        # (a tracking correction) is quick, or every re-plan would accept drift in a turn
        if lid == cur_lane:
            Lt = float(np.clip(1.0 * v + 6.0, 8.0, 30.0))
        else:
            Lt = float(np.clip(3.0 * v + 10.0, 15.0, 90.0))
        # quintic in arc length from the ego's lateral offset AND lateral slope (its heading
        # error) to the target offset with zero slope/curvature: starting each replan from a
        # zero slope would stall a lane change that is under way
        slope0 = math.tan(float(np.clip(wrap(e_h), -0.6, 0.6)))
        dlt = off - d_e
        c3 = (20 * dlt - 12 * slope0 * Lt) / (2 * Lt**3)
        c4 = (-30 * dlt + 16 * slope0 * Lt) / (2 * Lt**4)
        c5 = (12 * dlt - 6 * slope0 * Lt) / (2 * Lt**5)
        x = np.minimum(s - s_e, Lt)
        d = d_e + slope0 * x + c3 * x**3 + c4 * x**4 + c5 * x**5
        dd = np.where(s - s_e < Lt, slope0 + 3 * c3 * x**2 + 4 * c4 * x**3 + 5 * c5 * x**4, 0.0)
        n = np.stack([-np.sin(bhd), np.cos(bhd)], 1)
        xy = base + d[:, None] * n
        hd = bhd + np.arctan(dd)
        rear = xy - WHEELBASE / 2 * np.stack([np.cos(hd), np.sin(hd)], 1)
        idx = np.clip((s / PATH_DS).astype(int), 0, len(path.vmax) - 1)
        return Geometry(lane_path=path, s_e=s_e, xy=xy, hd=hd, rear=rear, vmax=path.vmax[idx], lim=path.lim[idx], offset=off,
                        start_lane=lid, on_route=on_route, stops=list(stops))

    def _stops(self, obs, path: Path, s_e, L_e, v, trunc, mem, rules: IntersectionRules, apps) -> list:
        """Virtual stop positions (s relative to the ego) on this lane path."""
        stops = []
        front = s_e + L_e / 2
        for cid, s0, s1 in path.connectors:
            if s1 < front - L_e - 0.5:
                continue
            dist = s0 - front
            if dist > APPROACH_DIST + 20:
                break
            if dist < -0.3:
                mem["entered"].add(cid)
            if cid in mem["entered"]:
                continue
            me = Approach(key=-1, conn=cid, dist=dist, v=v, length=L_e, priority=mi_prio(obs.mi, cid), blocked_by_light=False)
            stop = rules.stop_for_light(cid, obs.step, dist, v) or rules.must_yield(me, apps)
            if stop:
                stops.append(s0 - s_e - L_e / 2 + self.style.s0 - 1.0)
            break
        if trunc or path.dead_end:
            stops.append(path.length - s_e - L_e / 2 + self.style.s0 - 1.5)
        return stops

    # ------------------------------------------------------------------ simulation
    def _rollout(self, obs, geoms, props, L_e, W_e):
        st = self.style
        P = len(props)
        G = len(geoms)
        K = min(len(g.xy) for g in geoms)
        RX = np.stack([g.rear[:K, 0] for g in geoms])
        RY = np.stack([g.rear[:K, 1] for g in geoms])
        VM = np.stack([g.vmax[:K] for g in geoms])
        gi = np.array([p[0] for p in props])
        fac = np.array([p[1] for p in props])
        # obstacles along each geometry: agents in the corridor + statics + virtual stops
        s_obs, v_obs, l_obs = self._obstacles(obs, geoms, K, L_e, W_e)
        so, vo, lo = s_obs[gi], v_obs[gi], l_obs[gi]  # [P, M]
        x0 = obs.ego_x - WHEELBASE / 2 * math.cos(obs.ego_hd)
        y0 = obs.ego_y - WHEELBASE / 2 * math.sin(obs.ego_hd)
        state = EgoState.make(x0, y0, obs.ego_hd, obs.ego_v, obs.ego_a, obs.ego_steer, batch=P)
        sp = np.zeros(P)  # progress along the geometry [m]
        rows = np.arange(P)
        X = np.empty((P, HORIZON)); Y = np.empty((P, HORIZON)); H = np.empty((P, HORIZON))
        V = np.empty((P, HORIZON)); A = np.empty((P, HORIZON)); KAP = np.empty((P, HORIZON)); SP = np.empty((P, HORIZON))
        brake = fac < 0
        a_prev = np.full(P, obs.ego_a)
        for k in range(HORIZON):
            t = (k + 1) * DT
            pos = so + vo * t
            gap = pos - sp[:, None] - (L_e + lo) / 2
            gap = np.where(pos > sp[:, None] - 1.0, gap, 1e3)
            j = np.argmin(gap, axis=1)
            g_min = gap[rows, j]
            v_lead = np.where(g_min < 1e3, np.maximum(vo[rows, j], 0.0), 0.0)
            idx = np.minimum(sp.astype(int), K - 1)
            v0 = np.maximum(fac, 0.0) * st.desired * VM[gi, idx]
            # IDM with the free-road term bounded: slowing for limits and curves is gentle (the
            # speed cap already anticipates them); only the interaction term may brake hard
            free = np.maximum(st.a * (1.0 - (state.v / np.maximum(v0, 0.1)) ** 4), -1.5)
            inter = idm_accel(state.v, v0, g_min, state.v - v_lead, a=st.a, b=st.b, T=st.T, s0=st.s0) - st.a * (1.0 - (state.v / np.maximum(v0, 0.1)) ** 4)
            a = np.where(fac > 0, free + inter, idm_accel(state.v, v0, g_min, state.v - v_lead, a=st.a, b=st.b, T=st.T, s0=st.s0))
            # comfort: jerk-limit the IDM command unless it asks for real emergency braking
            urgent = a < -4.5
            a = np.where(urgent, a, np.minimum(np.maximum(a, a_prev - JERK_PLAN * DT), a_prev + JERK_PLAN * DT))
            a = np.where(urgent, np.maximum(a, A_BRAKE), np.minimum(np.maximum(a, A_COMFORT), st.a))
            a = np.where(brake, np.maximum(a_prev - 8.0 * DT, -4.0), a)
            a_prev = a
            # pure pursuit on the rear-axle path (the tracker law of vehicle.track)
            Ld = np.maximum(4.0, 0.9 * state.v)
            jt = np.minimum((sp + Ld).astype(int), K - 1)
            dx = RX[gi, jt] - state.x
            dy = RY[gi, jt] - state.y
            c, s = np.cos(state.hd), np.sin(state.hd)
            xl = dx * c + dy * s
            yl = -dx * s + dy * c
            kap = 2.0 * yl / np.maximum(xl * xl + yl * yl, 1.0)
            prev_x, prev_y = state.x, state.y
            state = bicycle_step(state, a, kap, DT)
            ds = np.hypot(state.x - prev_x, state.y - prev_y)
            ghd = np.arctan2(RY[gi, np.minimum(idx + 1, K - 1)] - RY[gi, idx], RX[gi, np.minimum(idx + 1, K - 1)] - RX[gi, idx])
            sp = sp + ds * np.cos(state.hd - ghd)
            X[:, k] = state.x + WHEELBASE / 2 * np.cos(state.hd)
            Y[:, k] = state.y + WHEELBASE / 2 * np.sin(state.hd)
            H[:, k] = state.hd
            V[:, k] = state.v
            A[:, k] = state.a
            KAP[:, k] = np.tan(state.steer) / WHEELBASE
            SP[:, k] = sp
        return {"x": X, "y": Y, "hd": H, "v": V, "a": A, "kappa": KAP, "sp": SP}, {"gi": gi, "fac": fac, "K": K}

    def _obstacles(self, obs, geoms, K, L_e, W_e):
        """Per geometry: s (from the ego), speed along the path and length of objects in its
        corridor, padded with +inf. Pedestrians also appear at their 1 s / 2 s positions."""
        X, Y, H, Vs, L, W = [], [], [], [], [], []
        ex, ey = obs.ego_x, obs.ego_y
        for r in obs.agents:
            if (r[4] - ex) ** 2 + (r[5] - ey) ** 2 > 150.0**2:
                continue
            X.append(r[4]); Y.append(r[5]); H.append(r[6]); Vs.append(math.hypot(r[7], r[8])); L.append(r[2]); W.append(r[3])
            if r[1] == "pedestrian":
                sp = math.hypot(r[7], r[8])
                if sp > 0.2:
                    for tau in (1.0, 2.0):
                        X.append(r[4] + r[7] * tau); Y.append(r[5] + r[8] * tau); H.append(r[6]); Vs.append(0.0); L.append(1.0); W.append(1.6)
                    Vs[-3] = 0.0  # a walking pedestrian is a stopping reason, not a leader
        for o in obs.statics:
            if (o.x - ex) ** 2 + (o.y - ey) ** 2 > 150.0**2:
                continue
            X.append(o.x); Y.append(o.y); H.append(o.heading); Vs.append(0.0); L.append(o.length); W.append(o.width)
        G = len(geoms)
        nstop = max(len(g.stops) for g in geoms)
        N = len(X)
        M = N + nstop
        s_obs = np.full((G, max(M, 1)), 1e4)
        v_obs = np.zeros((G, max(M, 1)))
        l_obs = np.zeros((G, max(M, 1)))
        if N:
            P_ = np.stack([X, Y], 1)
            Hh, Vv, Ll, Ww = map(np.asarray, (H, Vs, L, W))
            for gi, g in enumerate(geoms):
                q = g.xy[:K]
                d2 = ((P_[:, None, :] - q[None]) ** 2).sum(-1)
                k = np.argmin(d2, 1)
                rel = P_ - q[k]
                h = g.hd[k]
                c, s = np.cos(h), np.sin(h)
                s_al = k * PATH_DS + rel[:, 0] * c + rel[:, 1] * s
                lat = -rel[:, 0] * s + rel[:, 1] * c
                inc = (np.abs(lat) < (W_e + Ww) / 2 + 0.3) & (k > 0) & (k < K - 1) & (s_al > 0.0)
                s_obs[gi, :N] = np.where(inc, s_al, 1e4)
                v_obs[gi, :N] = Vv * np.cos(Hh - h)
                l_obs[gi, :N] = Ll * np.abs(np.cos(Hh - h)) + Ww * np.abs(np.sin(Hh - h))
        for gi, g in enumerate(geoms):
            for i, sv in enumerate(g.stops):
                s_obs[gi, N + i] = sv
        return s_obs, v_obs, l_obs

    # ------------------------------------------------------------------ scoring
    def _score(self, obs, geoms, props, tr, extra, L_e, W_e, mem):
        st = self.style
        P = len(props)
        T = SCORE_STEPS
        X, Y, H, V, A, KAP, SP = (tr[k][:, :T] for k in ("x", "y", "hd", "v", "a", "kappa", "sp"))
        gi = extra["gi"]
        # objects at constant velocity
        objs = [r for r in obs.agents if (r[4] - obs.ego_x) ** 2 + (r[5] - obs.ego_y) ** 2 < 120.0**2]
        c0, s0 = math.cos(obs.ego_hd), math.sin(obs.ego_hd)
        keep = []
        follower = []
        for r in objs:
            rx = (r[4] - obs.ego_x) * c0 + (r[5] - obs.ego_y) * s0
            same_dir = abs(wrap(r[6] - obs.ego_hd)) < 1.0
            keep.append(r)
            # followers are responsible for not hitting us, unless we change into their lane
            follower.append(rx < -L_e / 2 and same_dir and r[1] != "pedestrian")
        ox = [r[4] for r in keep] + [o.x for o in obs.statics]
        oy = [r[5] for r in keep] + [o.y for o in obs.statics]
        oh = [r[6] for r in keep] + [o.heading for o in obs.statics]
        ovx = [r[7] for r in keep] + [0.0] * len(obs.statics)
        ovy = [r[8] for r in keep] + [0.0] * len(obs.statics)
        ol = [r[2] for r in keep] + [o.length for o in obs.statics]
        ow = [r[3] for r in keep] + [o.width for o in obs.statics]
        is_static = np.array([False] * len(keep) + [True] * len(obs.statics))
        is_fol = np.array(follower + [False] * len(obs.statics), dtype=bool)
        keeps_lane = np.array([geoms[g].start_lane == geoms[0].start_lane for g, _ in props])
        col = np.ones(P)
        ttc = np.ones(P)
        if ox:
            t = (np.arange(T) + 1) * DT
            ox, oy, oh, ovx, ovy, ol, ow = map(np.asarray, (ox, oy, oh, ovx, ovy, ol, ow))
            OX, OY, OHt = forecast(obs.mi, keep, len(obs.statics), ox, oy, oh, ovx, ovy, t)
            oh = OHt  # [T, N]
            near = (np.abs(X[:, :, None] - OX[None]) < 12.0) & (np.abs(Y[:, :, None] - OY[None]) < 12.0)
            if near.any():
                # exact box test only where the boxes are near each other
                pi, ti, ni = np.nonzero(near)
                hit = np.zeros(near.shape, dtype=bool)
                hit[pi, ti, ni] = boxes_overlap(X[pi, ti], Y[pi, ti], H[pi, ti], L_e + 0.6, W_e + 0.3,
                                                OX[ti, ni], OY[ti, ni], oh[ti, ni], ol[ni], ow[ni])
                hit &= (V[:, :, None] > 0.1)
                hit &= ~(is_fol[None, None, :] & keeps_lane[:, None, None])
                any_dyn = (hit & ~is_static[None, None]).any(axis=(1, 2))
                any_sta = (hit & is_static[None, None]).any(axis=(1, 2))
                col = np.where(any_dyn, 0.0, np.where(any_sta, 0.5, 1.0))
                # TTC: from every 4th step, project ego and objects 0.5 / 0.95 s ahead
                ks = np.arange(0, T, 4)
                for tau in (0.5, 0.95):
                    ex = X[:, ks] + V[:, ks] * np.cos(H[:, ks]) * tau
                    ey = Y[:, ks] + V[:, ks] * np.sin(H[:, ks]) * tau
                    kt = np.minimum(ks + int(round(tau / DT)), T - 1)
                    qx = OX[kt]
                    qy = OY[kt]
                    nr = (np.abs(ex[:, :, None] - qx[None]) < 12.0) & (np.abs(ey[:, :, None] - qy[None]) < 12.0)
                    pi, ti, ni = np.nonzero(nr)
                    h2 = np.zeros(nr.shape, dtype=bool)
                    ohk = oh[kt]
                    h2[pi, ti, ni] = boxes_overlap(ex[pi, ti], ey[pi, ti], H[:, ks][pi, ti], L_e, W_e, qx[ti, ni], qy[ti, ni],
                                                   ohk[ti, ni], ol[ni], ow[ni])
                    h2 &= (V[:, ks, None] > 0.1)
                    h2 &= ~is_fol[None, None, :]
                    ttc = np.where(h2.any(axis=(1, 2)), 0.0, ttc)
        # drivable area
        corners = box_corners(X, Y, H, L_e, W_e)
        # already outside (e.g. pushed there)? then only penalise getting worse, so it can recover
        now = float(obs.mi.offroad(box_corners(obs.ego_x, obs.ego_y, obs.ego_hd, L_e, W_e)).max())
        drv = np.where(obs.mi.offroad(corners).max(axis=(1, 2)) > max(0.2, now + 0.05), 0.0, 1.0)
        # driving direction: the centre must stay inside a lane of its own direction (a lateral
        # offset or a wide turn must not put it over the centre line)
        ks = np.arange(1, T, 3)
        pts = np.stack([X[:, ks], Y[:, ks]], -1).reshape(-1, 2)
        _, _, dl, lh, hw = obs.mi.project(pts, H[:, ks].reshape(-1))
        bad = ((np.abs(dl) > hw + 0.5) | (np.abs(wrap(H[:, ks].reshape(-1) - lh)) > 1.6)).reshape(P, -1)
        drv = drv * np.where(bad.any(1), 0.5, 1.0)
        # progress along the geometry (all geometries start at the ego, ~ route progress)
        prog_m = SP[:, -1]
        ok = col * drv > 0
        best_prog = max(float(prog_m[ok].max()) if ok.any() else float(prog_m.max()), 1.0)
        prog = np.clip(prog_m / best_prog, 0.0, 1.0)
        # comfort from the simulated signals
        jerk = np.diff(A, axis=1) / DT
        lat = V * V * KAP
        yaw = V * KAP
        comf = ((A.min(1) >= -4.05) & (A.max(1) <= 2.4) & (np.abs(lat).max(1) < 4.0) & (np.abs(jerk).max(1) < 4.0) & (np.abs(yaw).max(1) < 0.9)).astype(float)
        # speed limit
        LIM = np.stack([g.lim for g in geoms])
        idx = np.minimum(SP.astype(int), LIM.shape[1] - 1)
        over = np.maximum(0.0, V - LIM[gi[:, None], idx])
        spd = np.clip(1.0 - over.sum(1) * DT / (2.23 * T * DT), 0.0, 1.0)
        score = col * drv * (5 * prog + 5 * ttc + 4 * spd + 2 * comf) / 16.0
        # tie-breaks: route lanes, the driver's lane preference, and keeping the last choice
        prev = mem.get("prev")
        cur_lane = geoms[0].start_lane
        for i, (g, f) in enumerate(props):
            geo = geoms[g]
            bonus = 0.0
            if geo.on_route:
                bonus += 0.01
            if geo.start_lane != cur_lane:
                bonus -= st.eagerness + 0.01
                side = 1.0 if obs.mi.lanes[cur_lane].right_neighbor == geo.start_lane else -1.0
                bonus += st.lane_bias * side
            if geo.offset != 0.0:
                bonus -= 0.004
            bonus -= geo.end_penalty
            if prev is not None and geo.start_lane == prev[0]:
                # commitment: finish a lane change once started, don't dither between lanes
                bonus += 0.03 + (0.005 if geo.offset == prev[1] else 0.0)
            if f < 0:
                bonus -= 0.02
            score[i] = score[i] + bonus * (score[i] > 0)
        if not (col * drv > 0).any():
            # everything collides: brake (PDM-Closed's emergency stop)
            score = np.where(extra["fac"] < 0, 1.0, 0.0)
        return score, {"col": col, "drv": drv, "prog": prog, "ttc": ttc, "comfort": comf, "speed": spd}


def forecast(mi: MapIndex, rows: list, n_static: int, ox, oy, oh, ovx, ovy, t):
    """[T, N] x, y, heading of objects: vehicles matched to a lane follow it at constant speed
    (constant-velocity lines cut curves and would make every oncoming car a threat); others
    (pedestrians, unmatched, statics) move at constant velocity."""
    OX = ox[None, :] + ovx[None, :] * t[:, None]
    OY = oy[None, :] + ovy[None, :] * t[:, None]
    OH = np.broadcast_to(oh[None, :], OX.shape).copy()
    veh = [i for i, r in enumerate(rows) if r[1] != "pedestrian" and math.hypot(r[7], r[8]) > 0.5]
    if not veh:
        return OX, OY, OH
    pts = np.array([[rows[i][4], rows[i][5]] for i in veh])
    lane, s_in, d, lh, _ = mi.project(pts, np.array([rows[i][6] for i in veh]))
    for j, i in enumerate(veh):
        if abs(d[j]) > 2.0 or abs(wrap(rows[i][6] - lh[j])) > 0.8:
            continue
        sp = math.hypot(rows[i][7], rows[i][8])
        lanes = mi.extend([int(lane[j])], s_in[j] + sp * t[-1] + 10.0)
        path = mi.path(lanes)
        s_path = float(path.lane_start.get(int(lane[j]), 0.0)) + float(s_in[j])
        xy, hd, _ = path.at(s_path + sp * t)
        nrm = np.stack([-np.sin(hd), np.cos(hd)], 1)
        OX[:, i] = xy[:, 0] + d[j] * nrm[:, 0]
        OY[:, i] = xy[:, 1] + d[j] * nrm[:, 1]
        OH[:, i] = hd
    return OX, OY, OH


def mi_prio(mi: MapIndex, cid: int) -> int:
    return mi.lanes[cid].priority


class IDMPlanner(ExpertPlanner):
    """Baseline: IDM along the route lane (no lane changes, no proposal scoring)."""

    def __init__(self):
        super().__init__(Style(lane_changes=False, score=False, offsets=(0.0,)))

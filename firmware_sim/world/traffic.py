"""Reactive traffic: IDM car following, MOBIL lane changes, intersection rules (signals,
priority, first-come-first-served), crossing pedestrians with gap acceptance, spawning at map
entries. Also the log-replay (non-reactive) agent source.

The leader search is vectorised: every object is projected onto every vehicle's path window in
one numpy operation; only the rule logic at intersections loops over the few vehicles near one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import smoothstep5, smoothstep5_d, wrap
from .mapindex import PATH_DS, MapIndex, Path
from .scenario import AgentTrack, Scenario, StaticObject

LIGHT_GREEN, LIGHT_YELLOW, LIGHT_RED = 1, 2, 3
WINDOW_BACK = 8  # [path points] searched behind a vehicle's own position
WINDOW = 170  # [path points] total window (1 m each): ~160 m ahead
CORRIDOR_MARGIN = 0.4  # [m] lateral clearance treated as "in my lane"
B_MAX = 8.0  # [m/s^2] physical braking limit of agents
YIELD_GAP = 1.5  # [s] extra time a lower-priority vehicle keeps from a priority vehicle
APPROACH_DIST = 60.0  # [m] intersection rules start this far before the stop line


@dataclass
class IDMParams:
    v_factor: float = 1.0  # desired speed as a fraction of the lane's vmax profile
    a: float = 1.5  # [m/s^2] max acceleration
    b: float = 2.5  # [m/s^2] comfortable deceleration
    T: float = 1.4  # [s] time headway
    s0: float = 2.0  # [m] standstill gap
    politeness: float = 0.3  # MOBIL p
    v_cap: float | None = None  # [m/s] absolute desired speed (bicycles)


def idm_accel(v, v0, gap, dv, p: IDMParams | None = None, a=None, b=None, T=None, s0=None):
    """IDM acceleration [m/s^2]; gap [m] bumper to bumper, dv = v - v_lead [m/s]."""
    if p is not None:
        a, b, T, s0 = p.a, p.b, p.T, p.s0
    v = np.asarray(v, float)
    v0 = np.maximum(np.asarray(v0, float), 0.1)
    s_star = s0 + np.maximum(0.0, v * T + v * dv / (2.0 * np.sqrt(a * b)))
    gap = np.maximum(np.asarray(gap, float), 0.1)
    return a * (1.0 - (v / v0) ** 4 - (s_star / gap) ** 2)


@dataclass
class ScriptedChange:
    """A lane change the scenario prescribes (a cut-in), not one MOBIL chooses.

    From traffic time `t` on, the vehicle moves onto `lanes` (a lane path) with a lateral move
    of `duration` seconds as soon as the bumper gap to the follower there (the ego included) is
    at least `min_gap` and the gap ahead is safe; it waits while someone is beside it. A vehicle
    with a script never makes MOBIL lane changes."""

    t: float  # [s] earliest start (Traffic.t)
    lanes: list  # target lane ids (extended to a path when the change starts)
    duration: float = 2.5  # [s] lateral move
    min_gap: float = 5.0  # [m] bumper to bumper to the follower in the target lane
    agent: int = -1  # vehicle id, once placed
    from_lanes: list = field(default_factory=list)
    started: float | None = None  # [s] Traffic.t when the move began
    gap: float | None = None  # [m] follower gap then


@dataclass
class Vehicle:
    id: int
    kind: str
    length: float
    width: float
    path: Path
    s: float
    v: float
    p: IDMParams
    d: float = 0.0  # [m] lateral offset from the path (lane change in progress)
    lc_d0: float = 0.0
    lc_t: float = 1e9  # [s] time since the lane change started
    lc_T: float = 4.0  # [s] lane change duration
    a: float = 0.0
    entered: set = field(default_factory=set)
    yielding: bool = False
    next_mobil: float = 0.0
    lanes_seen: list = field(default_factory=list)
    active: bool = True
    x: float = 0.0
    y: float = 0.0
    hd: float = 0.0
    ddot: float = 0.0
    script: ScriptedChange | None = None

    def pose(self) -> None:
        xy, hd, _ = self.path.at(self.s)
        n = np.array([-math.sin(hd), math.cos(hd)])
        self.x, self.y = float(xy[0] + self.d * n[0]), float(xy[1] + self.d * n[1])
        self.hd = float(hd + math.atan2(self.ddot, max(self.v, 0.5)))


@dataclass
class Pedestrian:
    id: int
    start: np.ndarray  # [2] curb point
    end: np.ndarray  # [2]
    speed: float  # [m/s]
    t_start: float  # [s] earliest time it wants to cross
    state: str = "waiting"  # waiting / walking / done
    pos: np.ndarray = None
    length: float = 0.6
    width: float = 0.6
    linger: float = 2.0  # [s] stays visible at the far curb

    def __post_init__(self):
        self.pos = np.array(self.start, dtype=float)

    @property
    def heading(self) -> float:
        d = self.end - self.start
        return math.atan2(d[1], d[0])

    @property
    def vel(self) -> np.ndarray:
        if self.state != "walking":
            return np.zeros(2)
        d = self.end - self.start
        return d / max(np.linalg.norm(d), 1e-6) * self.speed


@dataclass
class EgoObj:
    """What traffic knows about the ego (for reactive agents)."""

    x: float
    y: float
    hd: float
    v: float
    length: float
    width: float
    path: Path | None = None  # the ego's route path (for intersection rules)
    s: float = 0.0


@dataclass
class Approach:
    """A road user heading into (or inside) an intersection connector."""

    key: int  # vehicle id, or -1 for the ego
    conn: int
    dist: float  # [m] front bumper to the connector entry (negative: inside)
    v: float
    length: float
    priority: int
    blocked_by_light: bool
    s_on_conn: float = -1.0  # [m] when inside: rear position along the connector


def eta(dist: float, v: float, a: float = 1.5) -> float:
    """[s] time to cover dist from speed v accelerating at a (then cruising is ignored)."""
    if dist <= 0:
        return 0.0
    return (-v + math.sqrt(v * v + 2 * a * dist)) / a


class IntersectionRules:
    """Who may enter a connector. Shared by traffic agents and the expert so they agree."""

    def __init__(self, mi: MapIndex, lights: dict[int, np.ndarray]):
        self.mi = mi
        self.lights = lights

    def light(self, conn: int, step: int) -> int:
        st = self.lights.get(conn)
        if st is None:
            return 0
        return int(st[min(max(step, 0), len(st) - 1)])

    def stop_for_light(self, conn: int, step: int, dist: float, v: float) -> bool:
        s = self.light(conn, step)
        if s == LIGHT_RED:
            return dist > -0.5
        if s == LIGHT_YELLOW:
            return dist > v * v / (2 * 3.0) + 1.0  # stop if it can at <= 3 m/s^2
        return False

    def must_yield(self, me: Approach, others: list[Approach]) -> bool:
        if me.dist < -0.3:
            return False  # committed: already inside
        conf = self.mi.conflicts.get(me.conn, [])
        if not conf:
            return False
        my_clear = None
        for c2, s_me, s_other, s_clear in conf:
            for o in others:
                if o.key == me.key or o.conn != c2:
                    continue
                if o.dist < -0.3:  # inside: yield until its rear has cleared the conflict zone
                    if o.s_on_conn < s_clear:
                        return True
                    continue
                if o.blocked_by_light or o.dist > APPROACH_DIST:
                    continue
                # the same ETA model for both sides, so two road users agree on who is first
                t_o = eta(o.dist + s_other, o.v)
                if my_clear is None:
                    my_clear = eta(me.dist + s_me + me.length, me.v)
                if o.priority > me.priority:
                    if t_o < my_clear + YIELD_GAP:
                        return True
                elif o.priority == me.priority:
                    t_me = eta(me.dist + s_me, me.v)
                    if (t_o, o.key) < (t_me, me.key) and t_o < my_clear + YIELD_GAP:
                        return True
        return False


def next_connector(path: Path, s_front: float, entered: set) -> tuple[int, float, float] | None:
    for cid, s0, s1 in path.connectors:
        if s1 > s_front - 0.1 and cid not in entered:
            return cid, s0, s1
    return None


class Traffic:
    """Reactive agents stepped at dt. Objects it knows: its vehicles, pedestrians, statics, ego."""

    def __init__(self, mi: MapIndex, dt: float, lights: dict[int, np.ndarray], statics: list[StaticObject], rng: np.random.Generator,
                 spawn_rate: float = 0.0, spawn_params=None):
        self.mi = mi
        self.dt = dt
        self.rules = IntersectionRules(mi, lights)
        self.vehicles: list[Vehicle] = []
        self.peds: list[Pedestrian] = []
        self.statics = statics
        self.rng = rng
        self.step_i = 0
        self.t = 0.0
        self.next_id = 1
        self.spawn_rate = spawn_rate  # [vehicles/s] per entry lane
        self.spawn_params = spawn_params  # callable(rng) -> (IDMParams, length, width, kind)
        self.entries = [ln.id for ln in mi.map.lanes if not ln.predecessors and not ln.is_intersection and not mi.dead_end[ln.id]]
        self.replay: list[AgentTrack] = []  # agents replayed from a log (pedestrians in reactive eval)
        self.replay_offset = 0

    # ------------------------------------------------------------------ population
    def add_vehicle(self, lanes: list[int], s: float, v: float, p: IDMParams, length=4.6, width=1.9, kind="vehicle", vid=None) -> Vehicle:
        path = self.mi.path(lanes)
        if vid is None:
            vid = self.next_id
        self.next_id = max(self.next_id, vid + 1)
        veh = Vehicle(id=vid, kind=kind, length=length, width=width, path=path, s=s, v=v, p=p)
        veh.next_mobil = float(self.rng.uniform(0, 1.0))
        veh.pose()
        veh.lanes_seen.append(int(path.lane[min(int(s / PATH_DS), len(path.lane) - 1)]))
        self.vehicles.append(veh)
        return veh

    def add_pedestrian(self, start, end, speed, t_start, pid=None) -> Pedestrian:
        if pid is None:
            pid = self.next_id
        self.next_id = max(self.next_id, pid + 1)
        ped = Pedestrian(id=pid, start=np.asarray(start, float), end=np.asarray(end, float), speed=speed, t_start=t_start)
        self.peds.append(ped)
        return ped

    # ------------------------------------------------------------------ objects
    def objects(self, ego: EgoObj | None, ped_preview=(1.0, 2.0)):
        """Arrays of everything a vehicle may have to follow or stop for.
        Returns x, y, hd, v, length, width, owner (vehicle index or -1), static flag."""
        X, Y, H, V, L, W, OWN, ST = [], [], [], [], [], [], [], []
        for i, veh in enumerate(self.vehicles):
            X.append(veh.x); Y.append(veh.y); H.append(veh.hd); V.append(veh.v); L.append(veh.length); W.append(veh.width); OWN.append(i); ST.append(False)
        if ego is not None:
            X.append(ego.x); Y.append(ego.y); H.append(ego.hd); V.append(ego.v); L.append(ego.length); W.append(ego.width); OWN.append(-1); ST.append(False)
        for ped in self.peds:
            if ped.state == "done" and ped.linger <= 0:
                continue
            pts = [ped.pos]
            if ped.state == "walking":
                pts += [ped.pos + ped.vel * t for t in ped_preview]
            for q in pts:
                X.append(q[0]); Y.append(q[1]); H.append(ped.heading); V.append(0.0); L.append(1.0); W.append(1.6); OWN.append(-2); ST.append(True)
        for tr in self._replay_states():
            X.append(tr[0]); Y.append(tr[1]); H.append(tr[2]); V.append(tr[3]); L.append(tr[4]); W.append(tr[5]); OWN.append(-3); ST.append(tr[3] < 0.2)
        for o in self.statics:
            X.append(o.x); Y.append(o.y); H.append(o.heading); V.append(0.0); L.append(o.length); W.append(o.width); OWN.append(-4); ST.append(True)
        return tuple(np.asarray(a, dtype=float) for a in (X, Y, H, V, L, W)) + (np.asarray(OWN, dtype=int), np.asarray(ST, dtype=bool))

    def _replay_states(self):
        k = self.step_i + self.replay_offset
        out = []
        for tr in self.replay:
            if 0 <= k < len(tr.x) and tr.valid[k]:
                out.append((tr.x[k], tr.y[k], tr.heading[k], float(math.hypot(tr.vx[k], tr.vy[k])), tr.length, tr.width))
        return out

    # ------------------------------------------------------------------ leader search
    def leaders(self, ego: EgoObj | None):
        """Per vehicle: (gap [m], lead speed along path [m/s]) of the nearest object ahead in its corridor."""
        n = len(self.vehicles)
        gaps = np.full(n, 1e3)
        vl = np.zeros(n)
        if n == 0:
            return gaps, vl
        X, Y, H, V, L, W, OWN, ST = self.objects(ego)
        P = np.stack([X, Y], 1)
        vx = np.array([v.x for v in self.vehicles])
        vy = np.array([v.y for v in self.vehicles])
        vh = np.array([v.hd for v in self.vehicles])
        # candidate pairs first (cheap): near, not behind, not self; then project only those
        dx = X[None, :] - vx[:, None]
        dy = Y[None, :] - vy[:, None]
        fwd = dx * np.cos(vh)[:, None] + dy * np.sin(vh)[:, None]
        cand = (dx * dx + dy * dy < (WINDOW * PATH_DS) ** 2) & (fwd > -6.0) & (OWN[None, :] != np.arange(n)[:, None])
        I, J = np.nonzero(cand)
        self._objs = (X, Y, H, V, L, W, OWN, ST)
        if len(I) == 0:
            self._last_lead_idx = np.full(n, -1)
            return gaps, vl
        stride = 2  # window points every 2 m; the tangent refinement below restores precision
        Wn = WINDOW // stride
        base = np.empty(n, dtype=int)
        Q = np.empty((n, Wn, 2))
        QH = np.empty((n, Wn))
        for i, veh in enumerate(self.vehicles):
            k0 = int(veh.s / PATH_DS) - WINDOW_BACK
            idx = np.clip(k0 + stride * np.arange(Wn), 0, len(veh.path.xy) - 1)
            base[i] = k0
            Q[i] = veh.path.xy[idx]
            QH[i] = veh.path.hd[idx]
        d2 = ((P[J][:, None, :] - Q[I]) ** 2).sum(-1)  # [pairs, Wn]
        k = np.argmin(d2, axis=1)
        q = Q[I, k]
        qh = QH[I, k]
        rel = P[J] - q
        c, sn = np.cos(qh), np.sin(qh)
        s_al = (base[I] + stride * k) * PATH_DS + rel[:, 0] * c + rel[:, 1] * sn
        d_lat = -rel[:, 0] * sn + rel[:, 1] * c
        s_me = np.array([v.s for v in self.vehicles])[I]
        d_me = np.array([v.d for v in self.vehicles])[I]
        l_me = np.array([v.length for v in self.vehicles])[I]
        w_me = np.array([v.width for v in self.vehicles])[I]
        half = (w_me + W[J]) / 2 + CORRIDOR_MARGIN
        inc = (np.abs(d_lat - d_me) < half) | (np.abs(d_lat) < half)
        interior = (k > 0) & (k < Wn - 1)
        ahead = s_al > s_me + 0.1
        ok = inc & interior & ahead
        gap_p = np.where(ok, s_al - s_me - (l_me + L[J]) / 2, 1e3)
        v_al = V[J] * np.cos(H[J] - qh)
        # per vehicle: the nearest gap (scatter-min over pairs)
        order = np.lexsort((gap_p, I))
        Is, first = np.unique(I[order], return_index=True)
        best = order[first]
        gaps[Is] = gap_p[best]
        vl[Is] = np.where(gap_p[best] < 1e3, v_al[best], 0.0)
        j = np.full(n, -1)
        j[Is] = np.where(gap_p[best] < 1e3, J[best], -1)
        self._last_lead_idx = j
        return gaps, vl

    # ------------------------------------------------------------------ intersection bookkeeping
    def approaches(self, ego: EgoObj | None, ego_conn_info=None) -> list[Approach]:
        out = []
        for veh in self.vehicles:
            front = veh.s + veh.length / 2
            rear = veh.s - veh.length / 2
            # connectors it occupies now (others must see it there, entered or not)
            for cid, s0, s1 in veh.path.connectors:
                if s0 < front - 0.3 and rear < s1 and (cid in veh.entered or not veh.yielding):
                    ln = self.mi.lanes[cid]
                    out.append(Approach(key=veh.id, conn=cid, dist=s0 - front, v=veh.v, length=veh.length, priority=ln.priority,
                                        blocked_by_light=False, s_on_conn=rear - s0))
            nc = next_connector(veh.path, front, veh.entered)
            if nc is None:
                continue
            cid, s0, s1 = nc
            dist = s0 - front
            if dist > APPROACH_DIST + 20 or any(a.key == veh.id and a.conn == cid for a in out[-3:]):
                continue
            blocked = self.rules.stop_for_light(cid, self.step_i, dist, veh.v) or (veh.yielding and dist > 0.5 and veh.v < 0.5 and self.rules.light(cid, self.step_i) == LIGHT_RED)
            ln = self.mi.lanes[cid]
            out.append(Approach(key=veh.id, conn=cid, dist=dist, v=veh.v, length=veh.length, priority=ln.priority,
                                blocked_by_light=blocked, s_on_conn=veh.s - veh.length / 2 - s0))
        if ego is not None and ego.path is not None:
            out.extend(ego_approaches(ego, self.rules, self.step_i))
        return out

    # ------------------------------------------------------------------ step
    def step(self, ego: EgoObj | None = None) -> None:
        dt = self.dt
        gaps, vlead = self.leaders(ego)
        apps = self.approaches(ego)
        by_key = {}
        for a in apps:  # a vehicle's own decision is about the connector it has not entered yet
            if a.key not in by_key or a.dist > by_key[a.key].dist:
                by_key[a.key] = a
        n = len(self.vehicles)
        acc = np.zeros(n)
        for i, veh in enumerate(self.vehicles):
            front = veh.s + veh.length / 2
            k = min(int(veh.s / PATH_DS), len(veh.path.vmax) - 1)
            v0 = veh.path.vmax[k] * veh.p.v_factor
            if veh.p.v_cap is not None:
                v0 = min(v0, veh.p.v_cap)
            gap, vl = gaps[i], vlead[i]
            stop_gap = 1e3
            was_yielding = veh.yielding
            veh.yielding = False
            ap = by_key.get(veh.id)
            if ap is not None and ap.dist <= -0.3 and was_yielding and ap.conn not in veh.entered:
                # overshot the line while stopping for someone: still not allowed in
                ap = Approach(**{**ap.__dict__, "dist": 0.0})
            if ap is not None and ap.dist > -0.3:
                stop = ap.blocked_by_light or self.rules.stop_for_light(ap.conn, self.step_i, ap.dist, veh.v)
                if not stop:
                    stop = self.rules.must_yield(ap, apps)
                if not stop:
                    # don't block the box: the exit must have room for us
                    s1 = [c for c in veh.path.connectors if c[0] == ap.conn][0][2]
                    if gap < 1e3 and vl < 2.0 and veh.s + gap + veh.length / 2 < s1 + veh.length + 1.0 and ap.dist < 15:
                        stop = True
                if stop:
                    veh.yielding = True
                    stop_gap = ap.dist + veh.p.s0 - 0.6
            elif ap is not None and ap.dist <= -0.3:
                veh.entered.add(ap.conn)
            if veh.path.dead_end:
                stop_gap = min(stop_gap, veh.path.length - front + veh.p.s0 - 1.0)
            a1 = idm_accel(veh.v, v0, gap, veh.v - vl, veh.p)
            a2 = idm_accel(veh.v, v0, stop_gap, veh.v, veh.p) if stop_gap < 1e3 else 1e9
            acc[i] = max(-B_MAX, min(a1, a2))
        # MOBIL lane changes (each vehicle about once a second)
        for i, veh in enumerate(self.vehicles):
            if veh.script is not None:
                self._scripted_change(veh)
            elif self.t >= veh.next_mobil:
                veh.next_mobil = self.t + 1.0
                self._mobil(i, veh, acc[i], ego)
        # integrate
        alive = []
        for i, veh in enumerate(self.vehicles):
            a = acc[i]
            v_new = max(0.0, veh.v + a * dt)
            veh.s += 0.5 * (veh.v + v_new) * dt
            veh.a = (v_new - veh.v) / dt
            veh.v = v_new
            if veh.lc_t < veh.lc_T:
                veh.lc_t += dt
                u = veh.lc_t / veh.lc_T
                veh.d = veh.lc_d0 * (1.0 - float(smoothstep5(u)))
                veh.ddot = -veh.lc_d0 * float(smoothstep5_d(u)) / veh.lc_T
                if veh.lc_t >= veh.lc_T:
                    veh.d, veh.ddot = 0.0, 0.0
            veh.pose()
            k = min(int(veh.s / PATH_DS), len(veh.path.lane) - 1)
            lid = int(veh.path.lane[k])
            if not veh.lanes_seen or veh.lanes_seen[-1] != lid:
                veh.lanes_seen.append(lid)
            if veh.s > veh.path.length - 1.0 and not veh.path.dead_end:
                veh.active = False
            else:
                alive.append(veh)
        self.vehicles = alive
        self._step_peds(ego)
        if self.spawn_rate > 0:
            self._spawn(ego)
        self.step_i += 1
        self.t += dt

    def _mobil(self, i: int, veh: Vehicle, a_cur: float, ego: EgoObj | None) -> None:
        if veh.lc_t < veh.lc_T or veh.kind != "vehicle":
            return
        k = min(int(veh.s / PATH_DS), len(veh.path.lane) - 1)
        lane = self.mi.lanes[int(veh.path.lane[k])]
        if lane.is_intersection:
            return
        front = veh.s + veh.length / 2
        rear = veh.s - veh.length / 2
        # no lane changes within 40 m of a junction or while any part of the car is in one
        near_junction = any(s0 - front < 40.0 and s1 > rear - 5.0 for _, s0, s1 in veh.path.connectors)
        dead = veh.path.dead_end and veh.path.length - front < 250.0
        if near_junction and not dead:
            return
        if veh.v < 1.0 and not dead and a_cur > -0.5:
            return
        best = None
        for side in ("left_neighbor", "right_neighbor"):
            nb = getattr(lane, side)
            if nb is None:
                continue
            lanes = self.mi.extend([nb], 1e9, prefer=set(veh.path.lane_ids))
            path = self.mi.path(lanes)
            if path.dead_end and path.length - path.project(np.array([[veh.x, veh.y]]))[0][0] < 250.0 and not dead:
                continue
            res = self._evaluate_change(veh, path, ego)
            if res is None:
                continue
            s_new, d_new, a_new, a_fol_new = res
            incentive = a_new - a_cur + veh.p.politeness * min(a_fol_new, 0.0)
            incentive += 0.1 if side == "right_neighbor" else -0.1  # keep right
            if dead and not path.dead_end:
                incentive += 5.0
            if incentive > 0.3 and (best is None or incentive > best[0]):
                best = (incentive, path, s_new, d_new)
        if best is not None:
            _, path, s_new, d_new = best
            veh.path, veh.s, veh.d = path, s_new, d_new
            veh.lc_d0, veh.lc_t = d_new, 0.0
            veh.lc_T = float(np.clip(3.0 + 0.05 * veh.v, 3.0, 5.0))

    def _scripted_change(self, veh: Vehicle) -> None:
        sc = veh.script
        if sc.started is not None or self.t < sc.t - 1e-9:
            return
        path = self.mi.path(self.mi.extend(list(sc.lanes), 1e9, prefer=set(sc.lanes)))
        X, Y, H, V, L, W, OWN, ST = self._objs
        s_new, d_new = path.project(np.array([[veh.x, veh.y]]))
        s_new, d_new = float(s_new[0]), float(d_new[0])
        if abs(d_new) > 6.0:
            return
        s_o, d_o = path.project(np.stack([X, Y], 1), s_hint=s_new, window=200.0)
        inlane = (np.abs(d_o) < (veh.width + W) / 2 + 0.5) & (OWN != self._index_of(veh))
        g = s_o - s_new
        half = (veh.length + L) / 2
        lead = inlane & (g >= 0)
        fol = inlane & (g < 0)
        lead_gap = float((g[lead] - half[lead]).min()) if lead.any() else 1e3
        fol_gap = float((-g[fol] - half[fol]).min()) if fol.any() else 1e3
        if fol_gap < sc.min_gap or lead_gap < 1.0 + 0.3 * veh.v:
            return  # someone beside or too close: wait
        veh.path, veh.s, veh.d = path, s_new, d_new
        veh.lc_d0, veh.lc_t, veh.lc_T = d_new, 0.0, float(sc.duration)
        sc.started, sc.gap = self.t, fol_gap

    def _evaluate_change(self, veh: Vehicle, path: Path, ego: EgoObj | None):
        X, Y, H, V, L, W, OWN, ST = self._objs
        s_new, d_new = path.project(np.array([[veh.x, veh.y]]))
        s_new, d_new = float(s_new[0]), float(d_new[0])
        if abs(d_new) > 5.0 or s_new < 1.0:
            return None
        P = np.stack([X, Y], 1)
        s_o, d_o = path.project(P, s_hint=s_new, window=200.0)
        me = OWN == self._index_of(veh)
        inlane = (np.abs(d_o) < (veh.width + W) / 2 + 0.5) & ~me & (s_o > s_new - 120) & (s_o < s_new + 160)
        v_al = V * np.cos(H - path.at(s_o)[1])
        lead_gap, lead_v = 1e3, 0.0
        fol_gap, fol_v, fol_p = 1e3, 0.0, None
        for j in np.nonzero(inlane)[0]:
            g = s_o[j] - s_new
            if g >= 0:
                gg = g - (veh.length + L[j]) / 2
                if gg < lead_gap:
                    lead_gap, lead_v = gg, v_al[j]
            else:
                gg = -g - (veh.length + L[j]) / 2
                if gg < fol_gap:
                    fol_gap, fol_v = gg, max(v_al[j], 0.0)
                    fol_p = self.vehicles[OWN[j]].p if OWN[j] >= 0 else IDMParams(a=1.5, b=3.0, T=1.0, s0=2.0)
        if lead_gap < 1.0 + 0.3 * veh.v or fol_gap < 2.0 + 0.5 * fol_v:
            return None
        k = min(int(s_new / PATH_DS), len(path.vmax) - 1)
        v0 = path.vmax[k] * veh.p.v_factor
        a_new = float(idm_accel(veh.v, v0, lead_gap, veh.v - lead_v, veh.p))
        if path.dead_end:
            a_new = min(a_new, float(idm_accel(veh.v, v0, path.length - s_new - veh.length / 2, veh.v, veh.p)))
        a_fol = 0.0
        if fol_p is not None:
            a_fol = float(idm_accel(fol_v, max(fol_v, 5.0), fol_gap, fol_v - veh.v, fol_p))
            if a_fol < -2.5:  # MOBIL safety criterion
                return None
        return s_new, d_new, a_new, a_fol

    def _index_of(self, veh: Vehicle) -> int:
        for i, v in enumerate(self.vehicles):
            if v is veh:
                return i
        return -99

    def _step_peds(self, ego: EgoObj | None) -> None:
        for ped in self.peds:
            if ped.state == "waiting" and self.t >= ped.t_start:
                if self._crossing_clear(ped, ego):
                    ped.state = "walking"
            elif ped.state == "walking":
                d = ped.end - ped.pos
                dist = float(np.linalg.norm(d))
                step = ped.speed * self.dt
                if dist <= step:
                    ped.pos = ped.end.copy()
                    ped.state = "done"
                else:
                    ped.pos = ped.pos + d / dist * step
            elif ped.state == "done":
                ped.linger -= self.dt

    def _crossing_clear(self, ped: Pedestrian, ego: EgoObj | None) -> bool:
        mid = 0.5 * (ped.start + ped.end)
        half = 0.5 * float(np.linalg.norm(ped.end - ped.start)) + 2.0
        cars = [(v.x, v.y, v.hd, v.v) for v in self.vehicles]
        if ego is not None:
            cars.append((ego.x, ego.y, ego.hd, ego.v))
        for x, y, h, v in cars:
            rel = mid - np.array([x, y])
            ahead = rel[0] * math.cos(h) + rel[1] * math.sin(h)
            lat = -rel[0] * math.sin(h) + rel[1] * math.cos(h)
            if abs(lat) > half:
                continue
            if -3.0 < ahead < 3.0 and v > 0.3:
                return False  # a car is on the crossing
            if 0 < ahead < 80 and v > 1.0 and ahead / v < 6.0:
                return False
        return True

    def _spawn(self, ego: EgoObj | None) -> None:
        for lid in self.entries:
            if self.rng.random() > self.spawn_rate * self.dt:
                continue
            start = self.mi.lane_xy[lid][0]
            near = min([math.hypot(v.x - start[0], v.y - start[1]) for v in self.vehicles] + [1e3])
            if ego is not None:
                near = min(near, math.hypot(ego.x - start[0], ego.y - start[1]))
            if near < 35.0:
                continue
            p, length, width, kind = self.spawn_params(self.rng)
            lanes = self.mi.extend([lid], 1e9, rng=self.rng)
            path = self.mi.path(lanes)
            v0 = float(path.vmax[5] * p.v_factor) if len(path.vmax) > 5 else 5.0
            if p.v_cap is not None:
                v0 = min(v0, p.v_cap)
            v0 = min(v0, max(0.0, (near - 12.0) / 2.0))
            self.add_vehicle(lanes, 3.0, v0, p, length, width, kind)

    # ------------------------------------------------------------------ reporting
    def agent_states(self) -> list[tuple]:
        """(id, type, length, width, x, y, heading, vx, vy) of every agent present now."""
        out = []
        for v in self.vehicles:
            out.append((v.id, v.kind, v.length, v.width, v.x, v.y, v.hd, v.v * math.cos(v.hd), v.v * math.sin(v.hd)))
        for p in self.peds:
            if p.state == "done" and p.linger <= 0:
                continue
            vel = p.vel
            out.append((p.id, "pedestrian", p.length, p.width, float(p.pos[0]), float(p.pos[1]), p.heading, float(vel[0]), float(vel[1])))
        return out


def ego_approaches(ego: EgoObj, rules: IntersectionRules, step: int) -> list[Approach]:
    front = ego.s + ego.length / 2
    out = []
    for cid, s0, s1 in ego.path.connectors:
        if s1 < front - ego.length - 0.5:
            continue
        dist = s0 - front
        if dist > APPROACH_DIST + 20:
            break
        out.append(Approach(key=-1, conn=cid, dist=dist, v=ego.v, length=ego.length, priority=rules.mi.lanes[cid].priority,
                            blocked_by_light=rules.stop_for_light(cid, step, dist, ego.v), s_on_conn=ego.s - ego.length / 2 - s0))
        if dist > -0.3:
            break
    return out


def infer_lane_path(mi: MapIndex, tr: AgentTrack, start: int) -> list[int]:
    """Lane ids a logged vehicle drives through, by map matching its valid future poses."""
    ks = np.nonzero(tr.valid[start:])[0][::5] + start
    if len(ks) == 0:
        return []
    lane, _, _, _, _ = mi.project(np.stack([tr.x[ks], tr.y[ks]], 1), tr.heading[ks])
    seq: list[int] = []
    for lid in lane.tolist():
        if not seq or seq[-1] != lid:
            if seq and lid not in mi.lanes[seq[-1]].successors:
                # keep the graph connected: skip a mismatch unless it is a neighbour (lane change)
                ln = mi.lanes[seq[-1]]
                if lid not in (ln.left_neighbor, ln.right_neighbor):
                    continue
                seq[-1] = lid
                continue
            seq.append(lid)
    return mi.extend(seq, 1e9)


def traffic_from_log(scn: Scenario, mi: MapIndex, start: int, lights: dict[int, np.ndarray]) -> Traffic:
    """Reactive replay (CLS-R): vehicles become IDM agents (nuPlan's IDM parameters, desired
    speed = lane limit), pedestrians replay their log. Agents appearing later spawn at their
    first valid step."""
    tr = Traffic(mi, scn.dt, lights, list(scn.static_objects), np.random.default_rng(0))
    tr.replay_offset = start
    tr.pending = []
    for a in scn.agents:
        if a.type == "pedestrian":
            tr.replay.append(a)
            continue
        valid = np.nonzero(a.valid[start:])[0]
        if len(valid) == 0:
            continue
        k0 = int(valid[0]) + start
        tr.pending.append((k0, a))
    tr.pending.sort(key=lambda x: x[0])
    tr.next_id = max([a.id for a in scn.agents] + [0]) + 1
    # scripted lane changes (cut-ins) of the log: the agent starts on its own lane and changes
    # at the logged time, as soon as the gap allows (a planner beside it holds it back)
    tr.scripts = {int(e["agent"]): e for e in (scn.metadata or {}).get("lane_changes", [])}
    tr.log_start = start
    _spawn_pending(tr, mi, start)
    return tr


def _spawn_pending(tr: Traffic, mi: MapIndex, k: int) -> None:
    rest = []
    for k0, a in tr.pending:
        if k0 > k:
            rest.append((k0, a))
            continue
        script = getattr(tr, "scripts", {}).get(a.id)
        if script is not None and k0 <= int(script["step"]):
            lanes = mi.extend([int(i) for i in script["from_lanes"]], 1e9)
        else:
            script = None
            lanes = a.lane_path or infer_lane_path(mi, a, k0)
        if not lanes:
            continue
        path = mi.path(lanes)
        s, d = path.project(np.array([[a.x[k0], a.y[k0]]]))
        v = float(math.hypot(a.vx[k0], a.vy[k0]))
        # nuPlan IDM agent parameters: a_max 1, decel 2, headway 1.5 s, min gap 1 m
        p = IDMParams(v_factor=1.0, a=1.0, b=2.0, T=1.5, s0=1.0, politeness=0.3,
                      v_cap=5.5 if a.type == "bicycle" else None)
        if script is not None:
            # a scripted agent keeps its logged speed (a cut-in car is faster than the lane)
            p.v_factor = max(1.0, v / max(float(path.vmax[min(int(s[0] / PATH_DS), len(path.vmax) - 1)]), 0.1))
        veh = tr.add_vehicle(lanes, float(s[0]), v, p, a.length, a.width, a.type, vid=a.id)
        veh.d = float(np.clip(d[0], -2.0, 2.0))
        veh.lc_d0, veh.lc_t, veh.lc_T = veh.d, 0.0, 3.0
        if script is not None:
            veh.script = ScriptedChange(t=(int(script["step"]) - tr.log_start) * tr.dt, lanes=[int(i) for i in script["to_lanes"]],
                                        duration=float(script["duration_s"]), min_gap=float(script["min_gap_m"]), agent=a.id)
        veh.pose()
    tr.pending = rest


class ReactiveLogTraffic:
    """Wraps Traffic for CLS-R: spawns logged agents when they first appear."""

    def __init__(self, scn: Scenario, mi: MapIndex, start: int, lights):
        self.tr = traffic_from_log(scn, mi, start, lights)
        self.mi = mi
        self.k = start

    def step(self, ego: EgoObj | None) -> None:
        self.tr.step(ego)
        self.k += 1
        _spawn_pending(self.tr, self.mi, self.k)

    def agent_states(self):
        out = self.tr.agent_states()
        k = self.k
        for a in self.tr.replay:
            if 0 <= k < len(a.x) and a.valid[k]:
                out.append((a.id, a.type, a.length, a.width, float(a.x[k]), float(a.y[k]), float(a.heading[k]), float(a.vx[k]), float(a.vy[k])))
        return out


class LogReplay:
    """Non-reactive agents (CLS-NR): every agent follows its log."""

    def __init__(self, scn: Scenario, start: int):
        self.scn = scn
        self.k = start
        n = len(scn.agents)
        self.X = np.array([a.x for a in scn.agents]).reshape(n, -1)
        self.Y = np.array([a.y for a in scn.agents]).reshape(n, -1)
        self.H = np.array([a.heading for a in scn.agents]).reshape(n, -1)
        self.VX = np.array([a.vx for a in scn.agents]).reshape(n, -1)
        self.VY = np.array([a.vy for a in scn.agents]).reshape(n, -1)
        self.VAL = np.array([a.valid for a in scn.agents]).reshape(n, -1)

    def step(self, ego=None) -> None:
        self.k += 1

    def agent_states(self):
        k = min(self.k, self.scn.num_steps - 1)
        out = []
        for i, a in enumerate(self.scn.agents):
            if self.VAL[i, k]:
                out.append((a.id, a.type, a.length, a.width, self.X[i, k], self.Y[i, k], self.H[i, k], self.VX[i, k], self.VY[i, k]))
        return out

"""nuPlan-style closed-loop score, re-implemented on our simulator (see reference NOTES).

score = no_at_fault_collisions x drivable_area x driving_direction x making_progress
        x (5 progress + 5 ttc + 4 speed_limit + 2 comfort) / 16
CLS = mean of the scenario scores (0..1 here; nuPlan prints x100).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.signal import savgol_filter

from .geometry import box_corners, boxes_overlap, points_in_polygon, wrap
from .mapindex import MapIndex
from .scenario import LIGHT_STATES, Scenario

DRIVABLE_TOL = 0.3  # [m] a corner this far outside the drivable area zeroes the score
STOPPED_SPEED = 0.05  # [m/s] below this the ego (or an object) counts as stopped
TTC_BOUND = 0.95  # [s]
OVERSPEED_NORM = 2.23  # [m/s]
PROGRESS_MIN = 2.0  # [m]
PROGRESS_RATIO = 0.2
COMFORT = dict(lon_min=-4.05, lon_max=2.40, lat=4.89, jerk=8.37, lon_jerk=4.13, yaw_rate=0.95, yaw_accel=1.93)
WEIGHTS = dict(progress=5.0, ttc=5.0, speed=4.0, comfort=2.0)


@dataclass
class RunLog:
    """What a closed-loop run leaves behind: ego and agents at every step from start_step on."""

    dt: float
    ego_x: np.ndarray
    ego_y: np.ndarray
    ego_hd: np.ndarray
    ego_v: np.ndarray
    ego_length: float
    ego_width: float
    # agents: [T, A] arrays, A = every agent seen during the run
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    kinds: list = field(default_factory=list)
    ax: np.ndarray = None
    ay: np.ndarray = None
    ah: np.ndarray = None
    avx: np.ndarray = None
    avy: np.ndarray = None
    al: np.ndarray = None  # [A]
    aw: np.ndarray = None  # [A]
    avalid: np.ndarray = None
    statics: list = field(default_factory=list)  # StaticObject
    plans: list = field(default_factory=list)  # optional: planner outputs per step

    @staticmethod
    def from_steps(dt, ego_rows, agent_rows, ego_length, ego_width, statics) -> "RunLog":
        """ego_rows: [(x, y, hd, v)]; agent_rows: per step a list of (id, type, l, w, x, y, h, vx, vy)."""
        e = np.asarray(ego_rows, dtype=float).reshape(-1, 4)
        T = len(e)
        order: dict[int, int] = {}
        kinds, ls, ws = [], [], []
        for rows in agent_rows:
            for r in rows:
                if r[0] not in order:
                    order[r[0]] = len(order)
                    kinds.append(r[1]); ls.append(r[2]); ws.append(r[3])
        A = len(order)
        arr = np.zeros((5, T, A))
        val = np.zeros((T, A), dtype=bool)
        for k, rows in enumerate(agent_rows):
            for r in rows:
                j = order[r[0]]
                arr[:, k, j] = r[4:9]
                val[k, j] = True
        return RunLog(dt=dt, ego_x=e[:, 0], ego_y=e[:, 1], ego_hd=e[:, 2], ego_v=e[:, 3], ego_length=ego_length, ego_width=ego_width,
                      ids=np.array(list(order), dtype=int), kinds=kinds, ax=arr[0], ay=arr[1], ah=arr[2], avx=arr[3], avy=arr[4],
                      al=np.array(ls, float), aw=np.array(ws, float), avalid=val, statics=list(statics))


# ----------------------------------------------------------------------------- helpers
def _sg(x: np.ndarray, window: int, deriv: int, dt: float) -> np.ndarray:
    n = len(x)
    w = min(window, n if n % 2 == 1 else n - 1)
    if w <= 2:
        return np.gradient(x, dt) if deriv == 1 else np.gradient(np.gradient(x, dt), dt)
    return savgol_filter(x, window_length=w, polyorder=min(2, w - 1), deriv=deriv, delta=dt, mode="interp")


def comfort_signals(x, y, hd, v, dt):
    """lon accel, lat accel, jerk, lon jerk, yaw rate, yaw accel (SG-smoothed, nuPlan windows)."""
    h = np.unwrap(hd)
    lon = _sg(v, 8, 1, dt)
    yaw = _sg(h, 5, 1, dt)
    yaw_acc = _sg(h, 5, 2, dt)
    lat = v * yaw
    lon_jerk = _sg(v, 15, 2, dt)
    lat_jerk = _sg(lat, 15, 1, dt)
    jerk = np.hypot(lon_jerk, lat_jerk)
    return lon, lat, jerk, lon_jerk, yaw, yaw_acc


def comfort_ok(x, y, hd, v, dt) -> tuple[bool, dict]:
    lon, lat, jerk, lon_jerk, yaw, yaw_acc = comfort_signals(x, y, hd, v, dt)
    c = COMFORT
    checks = {
        "lon_accel": bool(np.all((lon >= c["lon_min"]) & (lon <= c["lon_max"]))),
        "lat_accel": bool(np.all(np.abs(lat) < c["lat"])),
        "jerk": bool(np.all(np.abs(jerk) < c["jerk"])),
        "lon_jerk": bool(np.all(np.abs(lon_jerk) < c["lon_jerk"])),
        "yaw_rate": bool(np.all(np.abs(yaw) < c["yaw_rate"])),
        "yaw_accel": bool(np.all(np.abs(yaw_acc) < c["yaw_accel"])),
    }
    return all(checks.values()), checks


def speed_score(v: np.ndarray, limit: np.ndarray, dt: float) -> float:
    """1 - sum(overspeed dt) / (2.23 m/s x duration), clipped at 0; steps without a limit skip."""
    over = np.where(np.isfinite(limit), np.maximum(0.0, v - limit), 0.0)
    duration = max(dt * (len(v) - 1), dt)
    return float(max(0.0, 1.0 - np.sum(over[1:]) * dt / (OVERSPEED_NORM * duration)))


def _object_arrays(log: RunLog):
    """Agents plus statics as [T, A'] arrays; kind per column."""
    T = len(log.ego_x)
    S = len(log.statics)
    X = np.concatenate([log.ax, np.tile([[o.x for o in log.statics]], (T, 1)).reshape(T, S)], 1) if S else log.ax
    Y = np.concatenate([log.ay, np.tile([[o.y for o in log.statics]], (T, 1)).reshape(T, S)], 1) if S else log.ay
    H = np.concatenate([log.ah, np.tile([[o.heading for o in log.statics]], (T, 1)).reshape(T, S)], 1) if S else log.ah
    VX = np.concatenate([log.avx, np.zeros((T, S))], 1)
    VY = np.concatenate([log.avy, np.zeros((T, S))], 1)
    L = np.concatenate([log.al, [o.length for o in log.statics]])
    W = np.concatenate([log.aw, [o.width for o in log.statics]])
    VAL = np.concatenate([log.avalid, np.ones((T, S), bool)], 1)
    kinds = list(log.kinds) + ["static"] * S
    return X, Y, H, VX, VY, L, W, VAL, kinds


# ----------------------------------------------------------------------------- metrics
def at_fault_collisions(log: RunLog, mi: MapIndex):
    """nuPlan rules: ignore when the ego is stopped or is hit from behind; at fault when the ego
    front hits, the object is stopped, or a lateral hit while the ego straddles lanes / is
    off-road. Vehicle or VRU -> x0, static object -> x0.5."""
    X, Y, H, VX, VY, L, W, VAL, kinds = _object_arrays(log)
    T, A = X.shape
    if A == 0:
        return 1.0, []
    ov = boxes_overlap(log.ego_x[:, None], log.ego_y[:, None], log.ego_hd[:, None], log.ego_length, log.ego_width, X, Y, H, L, W) & VAL
    new = ov & ~np.vstack([np.zeros((1, A), bool), ov[:-1]])
    mult = 1.0
    events = []
    for k, j in zip(*np.nonzero(new)):
        ev = {"step": int(k), "object": int(log.ids[j]) if j < len(log.ids) else f"static{j - len(log.ids)}", "kind": kinds[j]}
        ego_v = log.ego_v[k]
        obj_v = float(np.hypot(VX[k, j], VY[k, j]))
        if ego_v < STOPPED_SPEED:
            ev["at_fault"] = False
            ev["why"] = "ego stopped"
            events.append(ev)
            continue
        # collision point: mean of corners inside the other box, in the ego frame
        ec = box_corners(log.ego_x[k], log.ego_y[k], log.ego_hd[k], log.ego_length, log.ego_width)
        oc = box_corners(X[k, j], Y[k, j], H[k, j], L[j], W[j])
        pts = np.concatenate([ec[points_in_polygon(ec, oc)], oc[points_in_polygon(oc, ec)]])
        if len(pts) == 0:
            pts = np.array([[X[k, j], Y[k, j]]])
        c, s = np.cos(log.ego_hd[k]), np.sin(log.ego_hd[k])
        rel = pts.mean(0) - [log.ego_x[k], log.ego_y[k]]
        xr = rel[0] * c + rel[1] * s
        if kinds[j] == "static" or obj_v < STOPPED_SPEED:
            fault, why = True, "ego hit a stopped object"
        elif xr > log.ego_length / 2 - 0.8:
            fault, why = True, "ego front"
        elif xr < -log.ego_length / 2 + 0.8:
            fault, why = False, "hit from behind"
        else:
            lanes = set()
            off = mi.offroad(ec).max() > DRIVABLE_TOL
            for row in mi.lanes_containing(ec, margin=0.0):
                lanes.update(lid for lid, _, _ in row if not mi.lanes[lid].is_intersection)
            center_in_junction = any(mi.lanes[lid].is_intersection for lid, _, _ in mi.lanes_containing(np.array([[log.ego_x[k], log.ego_y[k]]]))[0])
            fault = off or (len(lanes) > 1 and not center_in_junction)
            why = "lateral, ego straddling lanes / off-road" if fault else "lateral, ego in its lane"
        ev["at_fault"] = bool(fault)
        ev["why"] = why
        if fault:
            mult *= 0.5 if kinds[j] == "static" else 0.0
        events.append(ev)
    return mult, events


def drivable_compliance(log: RunLog, mi: MapIndex) -> tuple[float, float]:
    ec = box_corners(log.ego_x, log.ego_y, log.ego_hd, log.ego_length, log.ego_width)
    worst = float(mi.offroad(ec).max())
    return (0.0 if worst >= DRIVABLE_TOL else 1.0), worst


def direction_compliance(log: RunLog, mi: MapIndex) -> tuple[float, float]:
    pts = np.stack([log.ego_x, log.ego_y], 1)
    rows = mi.lanes_containing(pts, margin=0.0)
    prog = np.zeros(len(pts))
    for k in range(1, len(pts)):
        if not rows[k]:
            continue
        best = min(rows[k], key=lambda r: abs(wrap(r[1] - log.ego_hd[k])))
        d = pts[k] - pts[k - 1]
        prog[k] = d[0] * np.cos(best[1]) + d[1] * np.sin(best[1])
    win = max(1, int(round(1.0 / log.dt)))
    csum = np.concatenate([[0.0], np.cumsum(prog)])
    sums = csum[win:] - csum[:-win] if len(csum) > win else csum[-1:] - csum[:1]
    against = float(max(0.0, -sums.min())) if len(sums) else 0.0
    return (1.0 if against < 2.0 else 0.5 if against < 6.0 else 0.0), against


def ttc_compliance(log: RunLog) -> tuple[float, float]:
    X, Y, H, VX, VY, L, W, VAL, kinds = _object_arrays(log)
    T, A = X.shape
    if A == 0:
        return 1.0, np.inf
    taus = np.concatenate([np.arange(1, 10) * 0.1, [TTC_BOUND]])  # [s]
    c, s = np.cos(log.ego_hd), np.sin(log.ego_hd)
    rel_x = (X - log.ego_x[:, None]) * c[:, None] + (Y - log.ego_y[:, None]) * s[:, None]
    now = boxes_overlap(log.ego_x[:, None], log.ego_y[:, None], log.ego_hd[:, None], log.ego_length, log.ego_width, X, Y, H, L, W)
    consider = VAL & ~now & (rel_x > -log.ego_length / 2) & (log.ego_v[:, None] >= STOPPED_SPEED)
    consider &= np.hypot(X - log.ego_x[:, None], Y - log.ego_y[:, None]) < 60.0
    min_ttc = np.inf
    for tau in taus:
        ex = log.ego_x + log.ego_v * c * tau
        ey = log.ego_y + log.ego_v * s * tau
        hit = boxes_overlap(ex[:, None], ey[:, None], log.ego_hd[:, None], log.ego_length, log.ego_width,
                            X + VX * tau, Y + VY * tau, H, L, W) & consider
        if hit.any():
            min_ttc = min(min_ttc, float(tau))
            break
    return (1.0 if min_ttc > TTC_BOUND else 0.0), min_ttc


def route_progress(scn: Scenario, mi: MapIndex, x, y, hd) -> float:
    ri = mi.route_info(scn.route)
    p = mi.route_progress(ri, np.stack([[x[0], y[0]], [x[-1], y[-1]]]), np.array([hd[0], hd[-1]]))
    return float(p[1] - p[0])


RED = LIGHT_STATES.index("red")
STOP_LINE_LATERAL = 2.0  # [m] a front bumper this close to a lane's first point, across it, is on its stop line


def red_light_entries(scn: Scenario, log: RunLog, mi: MapIndex) -> list[dict]:
    """Where the ego's front bumper crossed a signalled lane's stop line (the lane's first point)
    while that lane was red. Reported, not scored: nuPlan's closed-loop score has no signal term.

    The connectors of one approach share their stop line; the one the ego entered is the one it
    was matched to (lane with heading) most often in the next 3 s, else the route's."""
    if not scn.traffic_lights or len(log.ego_x) < 2:
        return []
    lanes = {lane.id: lane for lane in scn.map.lanes}
    states = {tl.lane_id: tl.states for tl in scn.traffic_lights if tl.lane_id in lanes}
    front = np.stack([log.ego_x + 0.5 * log.ego_length * np.cos(log.ego_hd),
                      log.ego_y + 0.5 * log.ego_length * np.sin(log.ego_hd)], 1)  # [T, 2] m
    matched = mi.project(np.stack([log.ego_x, log.ego_y], 1), log.ego_hd)[0]
    groups: dict[tuple, list] = {}  # stop line (rounded to 0.1 m) -> its signalled lanes
    for lane_id in states:
        start = np.asarray(lanes[lane_id].centerline[0], float)
        groups.setdefault(tuple(np.round(start, 1)), []).append(lane_id)
    route = set(scn.route)
    entries = []
    horizon = int(round(3.0 / log.dt))
    for members in groups.values():
        c = np.asarray(lanes[members[0]].centerline, float)
        direction = (c[1] - c[0]) / max(float(np.hypot(*(c[1] - c[0]))), 1e-9)
        rel = front - c[0]
        along = rel @ direction
        across = np.abs(rel @ np.array([-direction[1], direction[0]]))
        crossed = np.nonzero((along[:-1] <= 0.0) & (along[1:] > 0.0) & (across[1:] < STOP_LINE_LATERAL))[0] + 1
        for k in crossed:
            after = matched[k:k + horizon]
            counts = {lane_id: int(np.sum(after == lane_id)) for lane_id in members}
            entered = max(members, key=lambda lane_id: (counts[lane_id], lane_id in route))
            state = states[entered]
            if int(state[min(scn.start_step + int(k), len(state) - 1)]) == RED:
                entries.append({"lane": int(entered), "step": int(k), "t_s": float(k * log.dt)})
    return sorted(entries, key=lambda e: e["step"])


def score_run(scn: Scenario, log: RunLog, mi: MapIndex | None = None) -> dict:
    from .mapindex import map_index

    mi = mi or map_index(scn)
    col, events = at_fault_collisions(log, mi)
    drv, worst_off = drivable_compliance(log, mi)
    dirc, against = direction_compliance(log, mi)
    ttc, min_ttc = ttc_compliance(log)
    # speed limits at the ego's position (lane matched with heading)
    lane, _, _, _, _ = mi.project(np.stack([log.ego_x, log.ego_y], 1), log.ego_hd)
    lim = np.array([mi.lanes[int(l)].speed_limit if mi.lanes[int(l)].speed_limit is not None else np.inf for l in lane])
    spd = speed_score(log.ego_v, lim, log.dt)
    comf, comf_checks = comfort_ok(log.ego_x, log.ego_y, log.ego_hd, log.ego_v, log.dt)
    ego_prog = route_progress(scn, mi, log.ego_x, log.ego_y, log.ego_hd)
    reds = red_light_entries(scn, log, mi)
    if scn.expert is not None:
        k0 = scn.start_step
        k1 = min(scn.num_steps - 1, k0 + len(log.ego_x) - 1)
        ex = scn.expert
        exp_prog = route_progress(scn, mi, ex.x[[k0, k1]], ex.y[[k0, k1]], ex.heading[[k0, k1]])
    else:
        exp_prog = ego_prog
    prog = float(min(1.0, max(ego_prog, PROGRESS_MIN) / max(exp_prog, PROGRESS_MIN)))
    making = 1.0 if max(ego_prog, PROGRESS_MIN) / max(exp_prog, PROGRESS_MIN) >= PROGRESS_RATIO else 0.0
    mult = col * drv * dirc * making
    weighted = (WEIGHTS["progress"] * prog + WEIGHTS["ttc"] * ttc + WEIGHTS["speed"] * spd + WEIGHTS["comfort"] * float(comf)) / sum(WEIGHTS.values())
    return {
        "id": scn.id,
        "type": scn.type,
        "score": float(mult * weighted),
        "collision": float(col),
        "drivable": float(drv),
        "direction": float(dirc),
        "making_progress": float(making),
        "progress": prog,
        "ttc": float(ttc),
        "speed": spd,
        "comfort": float(comf),
        "red_light_entries": len(reds),  # reported, not part of the score
        "details": {
            "red_lights": reds,
            "collisions": events,
            "worst_offroad_m": worst_off,
            "against_direction_m": against,
            "min_ttc_s": None if not np.isfinite(min_ttc) else min_ttc,
            "ego_progress_m": ego_prog,
            "expert_progress_m": exp_prog,
            "comfort_checks": comf_checks,
        },
    }

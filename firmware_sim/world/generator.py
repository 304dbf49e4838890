"""Procedural scenario generator: road network + traffic + expert drive -> Scenario.

generate(type, seed) is deterministic: the same (type, seed, duration) gives the same file.
The log is produced by running the expert ego together with reactive traffic (IDM + MOBIL +
intersection rules) for history + duration; the agents' logged behaviour therefore already
reacts to an expert ego, as in a real driving log.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from .expert import ExpertPlanner, Style
from .geometry import headings, wrap
from .mapindex import MapIndex
from .roads import MapBuilder, add_junction, add_road, bezier, parking_strip, reference_line, signal_plan
from .scenario import AgentTrack, Crosswalk, EgoInit, MapData, Scenario, StaticObject, Track, TrafficLight
from .traffic import IDMParams, ScriptedChange, Traffic

GENERATOR_VERSION = 8  # bump when generated scenarios change (cache keys include it)
HISTORY_S = 2.0  # [s] before start_step (the planner's history)
KMH = 1 / 3.6

SCENARIO_TYPES = (
    "follow_lead",
    "stop_behind_traffic",
    "start_from_stop",
    "left_turn",
    "right_turn",
    "lane_change",
    "merge",
    "pass_static_obstacle",
    "high_speed_cruise",
    "crowded_low_speed",
    "pedestrian_crossing",
    "lane_drop",
    "curvy_road",
    "unprotected_t_junction",
    "cut_in",  # appended last: named sets are round-robin over this tuple
)


def type_seed(stype: str, seed: int) -> np.random.Generator:
    h = int(hashlib.sha256(stype.encode()).hexdigest()[:8], 16)
    return np.random.default_rng([int(seed), h])


def vehicle_params(rng: np.random.Generator, kind_mix: float = 0.0):
    """(IDMParams, length, width, kind) of a random road user; kind_mix = share of bicycles."""
    if rng.random() < kind_mix:
        return IDMParams(v_factor=1.0, a=1.0, b=2.0, T=1.2, s0=1.5, v_cap=float(rng.uniform(4.0, 6.0))), 1.8, 0.7, "bicycle"
    big = rng.random() < 0.1
    p = IDMParams(v_factor=float(rng.uniform(0.8, 1.05)), a=float(rng.uniform(1.0, 2.0)), b=float(rng.uniform(2.0, 3.0)),
                  T=float(rng.uniform(1.1, 1.8)), s0=float(rng.uniform(1.8, 2.8)), politeness=float(rng.uniform(0.1, 0.5)))
    if big:
        return p, float(rng.uniform(8.0, 12.0)), 2.5, "vehicle"
    return p, float(rng.uniform(4.2, 5.0)), float(rng.uniform(1.75, 2.0)), "vehicle"


@dataclass
class Scene:
    """What a type builder hands to the runner."""

    mb: MapBuilder
    route: list[int]
    ego_s: float  # [m] along the route's first lanes
    ego_v: float
    limit: float
    density: float  # vehicles per 100 m of lane
    spawn_rate: float = 0.05  # [veh/s] per entry lane
    lights: dict = field(default_factory=dict)  # connector -> states
    vehicles: list = field(default_factory=list)  # explicit (lanes, s, v, params, length, width, kind)
    peds: list = field(default_factory=list)  # (start, end, speed, t_start)
    statics: list = field(default_factory=list)  # StaticObject
    keep_clear: list = field(default_factory=list)  # (lane id, s0, s1) no random vehicles
    bike_mix: float = 0.0
    parking: list = field(default_factory=list)  # (centreline, headings) parking strips
    scripts: dict = field(default_factory=dict)  # index into vehicles -> ScriptedChange (cut-ins)


# ----------------------------------------------------------------------------- road helpers
def _curvy_pieces(rng, length: float, r_min: float, r_max: float, straight_share=0.5):
    pieces, acc = [], 0.0
    while acc < length:
        if rng.random() < straight_share:
            L = float(rng.uniform(30, 100))
            pieces.append((L, 0.0))
        else:
            R = float(rng.uniform(r_min, r_max))
            ang = float(rng.uniform(0.3, 1.0))
            L = R * ang
            pieces.append((L, float(rng.choice([-1, 1])) / R))
        acc += L
    return pieces


def _sections(mb: MapBuilder, ref: np.ndarray, cuts: list[float], n_fwd: list[int], n_bwd: int, width: float, limit: float):
    """Road split at arc lengths `cuts` with n_fwd[i] forward lanes in section i. Forward lane k
    continues into lane k of the next section; lanes beyond the next count end (lane drop)."""
    from .geometry import arc_length

    s = arc_length(ref)
    bounds = [0.0] + list(cuts) + [float(s[-1])]
    roads = []
    for i in range(len(bounds) - 1):
        m = (s >= bounds[i] - 1e-6) & (s <= bounds[i + 1] + 1e-6)
        seg = ref[m]
        if len(seg) < 2:
            seg = ref[np.searchsorted(s, bounds[i]) : np.searchsorted(s, bounds[i + 1]) + 1]
        roads.append(add_road(mb, seg, n_fwd[i], n_bwd, width, limit))
    for a, b in zip(roads, roads[1:]):
        for k, lid in enumerate(a.fwd):
            if k < len(b.fwd):
                mb.connect(lid, b.fwd[k])
        for k, lid in enumerate(b.bwd):
            if k < len(a.bwd):
                mb.connect(lid, a.bwd[k])
    return roads


def _rot(rng):
    return float(rng.uniform(-math.pi, math.pi))


# ----------------------------------------------------------------------------- type builders
def _road_scene(rng, n_fwd, n_bwd, limit, length, curvy=(0.0, 0.0), density=1.0, parking=False):
    mb = MapBuilder()
    w = float(rng.uniform(3.3, 3.8))
    pieces = _curvy_pieces(rng, length, *curvy) if curvy[0] > 0 else [(length, 0.0)]
    ref = reference_line((0.0, 0.0), _rot(rng), pieces)
    road = _sections(mb, ref, [], [n_fwd], n_bwd, w, limit)[0]
    strips = []
    if parking:
        strips.append(parking_strip(mb, ref, n_fwd * w))
        if n_bwd:
            r2 = ref[::-1]
            strips.append(parking_strip(mb, r2, n_bwd * w))
    return mb, road, ref, w, strips


def build_follow_lead(rng) -> Scene:
    limit = float(rng.choice([13.9, 16.7, 19.4, 22.2]))
    n = int(rng.integers(1, 4))
    mb, road, ref, w, _ = _road_scene(rng, n, int(rng.integers(0, 3)), limit, 600, curvy=(150, 600) if rng.random() < 0.5 else (0, 0))
    k = int(rng.integers(0, n))
    lane = road.fwd[k]
    ego_v = limit * float(rng.uniform(0.6, 0.95))
    ego_s = 30.0
    lead_p, L, W, kind = vehicle_params(rng)
    lead_p.v_factor = float(rng.uniform(0.5, 0.85))
    gap = float(rng.uniform(15, 40))
    sc = Scene(mb=mb, route=[lane], ego_s=ego_s, ego_v=ego_v, limit=limit, density=float(rng.uniform(0.3, 1.2)))
    sc.vehicles.append(([lane], ego_s + gap + 4.8, ego_v * lead_p.v_factor, lead_p, L, W, kind))
    sc.keep_clear.append((lane, 0.0, ego_s + gap + 20))
    return sc


def build_high_speed(rng) -> Scene:
    limit = float(rng.uniform(25.0, 33.3))
    n = int(rng.integers(2, 5))
    mb, road, ref, w, _ = _road_scene(rng, n, 0, limit, 1100, curvy=(500, 1500))
    k = int(rng.integers(0, n))
    sc = Scene(mb=mb, route=[road.fwd[k]], ego_s=60.0, ego_v=limit * float(rng.uniform(0.75, 0.95)), limit=limit,
               density=float(rng.uniform(0.2, 0.8)))
    sc.keep_clear.append((road.fwd[k], 0.0, 130.0))
    return sc


def build_curvy(rng) -> Scene:
    limit = float(rng.choice([11.1, 13.9, 16.7]))
    n = int(rng.integers(1, 3))
    mb, road, ref, w, _ = _road_scene(rng, n, int(rng.integers(1, 3)), limit, 500, curvy=(35, 150), density=0.5)
    k = int(rng.integers(0, n))
    sc = Scene(mb=mb, route=[road.fwd[k]], ego_s=25.0, ego_v=limit * float(rng.uniform(0.5, 0.9)), limit=limit,
               density=float(rng.uniform(0.2, 0.9)))
    sc.keep_clear.append((road.fwd[k], 0.0, 60.0))
    return sc


def build_crowded(rng) -> Scene:
    limit = float(rng.choice([8.3, 11.1]))
    n = int(rng.integers(1, 3))
    mb, road, ref, w, strips = _road_scene(rng, n, n, limit, 400, curvy=(80, 300) if rng.random() < 0.3 else (0, 0), parking=True)
    k = n - 1
    sc = Scene(mb=mb, route=[road.fwd[k]], ego_s=30.0, ego_v=limit * float(rng.uniform(0.3, 0.8)), limit=limit,
               density=float(rng.uniform(2.0, 3.5)), spawn_rate=0.15, bike_mix=0.1, parking=strips)
    sc.keep_clear.append((road.fwd[k], 0.0, 45.0))
    # jaywalking pedestrians across the whole road
    from .geometry import arc_length

    s = arc_length(ref)
    for _ in range(int(rng.integers(1, 4))):
        si = float(rng.uniform(70, 200))
        i = int(np.searchsorted(s, si))
        p, h = ref[i], math.atan2(ref[i + 1, 1] - ref[i, 1], ref[i + 1, 0] - ref[i, 0])
        nrm = np.array([-math.sin(h), math.cos(h)])
        half = n * w + 3.0
        a, b = p + nrm * half, p - nrm * half
        if rng.random() < 0.5:
            a, b = b, a
        sc.peds.append((a, b, float(rng.uniform(1.0, 1.6)), float(rng.uniform(0.0, 10.0))))
    return sc


def build_static_obstacle(rng) -> Scene:
    limit = float(rng.choice([11.1, 13.9, 16.7]))
    n = int(rng.integers(2, 4))
    mb, road, ref, w, _ = _road_scene(rng, n, int(rng.integers(0, 2)), limit, 500)
    k = int(rng.integers(0, n))
    lane = road.fwd[k]
    sc = Scene(mb=mb, route=[lane], ego_s=30.0, ego_v=limit * float(rng.uniform(0.5, 0.9)), limit=limit,
               density=float(rng.uniform(0.2, 0.7)))
    from .geometry import arc_length

    c = mb.lanes[lane].centerline
    s = arc_length(c)
    so = float(rng.uniform(90, 140))
    i = int(np.searchsorted(s, so))
    h = math.atan2(c[i + 1, 1] - c[i, 1], c[i + 1, 0] - c[i, 0])
    kind = str(rng.choice(["other", "barrier", "cone"]))
    L, W = {"other": (4.6, 1.9), "barrier": (0.6, 2.5), "cone": (0.5, 0.5)}[kind]
    if kind == "cone":
        for j in range(4):  # a short line of cones across most of the lane
            q = c[i] + np.array([-math.sin(h), math.cos(h)]) * (-w / 2 + 0.4 + j * (w - 0.8) / 3)
            sc.statics.append(StaticObject(id=100 + j, kind="cone", x=float(q[0]), y=float(q[1]), heading=h, length=L, width=W))
    else:
        sc.statics.append(StaticObject(id=100, kind=kind, x=float(c[i, 0]), y=float(c[i, 1]), heading=h, length=L, width=W))
    sc.keep_clear.append((lane, 0.0, 60.0))
    for nb in (mb.lanes[lane].left_neighbor, mb.lanes[lane].right_neighbor):
        if nb is not None:
            sc.keep_clear.append((nb, so - 30, so + 30))
    return sc


def build_lane_drop(rng) -> Scene:
    limit = float(rng.choice([13.9, 16.7, 22.2]))
    n = int(rng.integers(2, 4))
    mb = MapBuilder()
    w = float(rng.uniform(3.3, 3.7))
    ref = reference_line((0.0, 0.0), _rot(rng), [(600.0, 0.0)])
    cut = float(rng.uniform(160, 240))
    roads = _sections(mb, ref, [cut], [n, n - 1], 0, w, limit)
    drop = roads[0].fwd[-1]
    sc = Scene(mb=mb, route=[drop, roads[1].fwd[-1]], ego_s=30.0, ego_v=limit * float(rng.uniform(0.6, 0.9)), limit=limit,
               density=float(rng.uniform(0.3, 1.0)))
    sc.keep_clear.append((drop, 0.0, 60.0))
    return sc


def build_merge(rng) -> Scene:
    limit = float(rng.choice([19.4, 22.2, 25.0]))
    n = int(rng.integers(1, 3))
    mb = MapBuilder()
    w = float(rng.uniform(3.4, 3.7))
    h0 = _rot(rng)
    ref = reference_line((0.0, 0.0), h0, [(700.0, 0.0)])
    c1 = float(rng.uniform(200, 260))
    acc = float(rng.uniform(140, 200))
    roads = _sections(mb, ref, [c1, c1 + acc], [n, n + 1, n], 0, w, limit)
    acc_lane = roads[1].fwd[-1]
    cen = mb.lanes[acc_lane].centerline
    hh = math.atan2(cen[1, 1] - cen[0, 1], cen[1, 0] - cen[0, 0])
    start = cen[0] - 120.0 * np.array([math.cos(hh), math.sin(hh)]) + 30.0 * np.array([math.sin(hh), -math.cos(hh)])
    ramp_pts = bezier(start, hh + 0.35, cen[0], hh, n=60, k=0.35)
    ramp_limit = limit * 0.7
    ramp = mb.add_lane(ramp_pts, w, ramp_limit)
    mb.connect(ramp, acc_lane)
    main_next = roads[2].fwd[-1]
    sc = Scene(mb=mb, route=[ramp, acc_lane, main_next], ego_s=35.0, ego_v=ramp_limit * float(rng.uniform(0.7, 1.0)), limit=limit,
               density=float(rng.uniform(0.5, 1.5)), spawn_rate=0.2)
    sc.keep_clear.append((ramp, 0.0, 200.0))
    sc.keep_clear.append((acc_lane, 0.0, 300.0))
    return sc


def _junction(rng, four: bool, signalised: bool, crosswalks: bool, limit: float):
    mb = MapBuilder()
    w = float(rng.uniform(3.2, 3.6))
    arms = []
    angles = [0.0, math.pi / 2, math.pi, 3 * math.pi / 2] if four else [0.0, math.pi, 3 * math.pi / 2]
    for a in angles:
        n_in = int(rng.integers(1, 3))
        arms.append({"angle": a, "n_in": n_in, "n_out": int(rng.integers(1, 3)), "left_lane": bool(rng.random() < 0.6) or n_in == 1 and four,
                     "length": float(rng.uniform(150, 190))})
    j = add_junction(mb, (0.0, 0.0), _rot(rng), arms, w, limit, signalised, crosswalks, main_arms=(0, 1) if not four else ())
    return mb, j, w


def _pick_conn(j, arm: int, turn: str, rng):
    cands = [c for c, a in j.conn_arm.items() if a == arm and j.conn_turn[c] == turn]
    return int(rng.choice(cands)) if cands else None


def _junction_scene(rng, turn: str, four=True, signalised=True, arm=None, ego_dist=(35, 80), density=(0.4, 1.2), peds=0) -> Scene:
    limit = float(rng.choice([11.1, 13.9]))
    crosswalks = peds > 0 or rng.random() < 0.4
    for _ in range(20):
        mb, j, w = _junction(rng, four, signalised, crosswalks, limit)
        a = int(rng.integers(0, len(j.arms))) if arm is None else arm
        cid = _pick_conn(j, a, turn, rng)
        if cid is not None:
            break
    else:
        raise RuntimeError("no connector for the requested turn")
    ln = mb.lanes[cid]
    inc, out = ln.predecessors[0], ln.successors[0]
    from .geometry import arc_length

    L_in = float(arc_length(mb.lanes[inc].centerline)[-1])
    dist = float(rng.uniform(*ego_dist))
    sc = Scene(mb=mb, route=[inc, cid, out], ego_s=max(5.0, L_in - dist), ego_v=limit * float(rng.uniform(0.5, 0.9)), limit=limit,
               density=float(rng.uniform(*density)), spawn_rate=0.12)
    if signalised:
        sc.lights = signal_plan(j, 1, 0.1, rng)  # placeholder, replaced once num_steps is known
        sc._junction = j  # type: ignore[attr-defined]
    sc.keep_clear.append((inc, sc.ego_s - 10, sc.ego_s + 25))
    for c in mb.crosswalks[:peds] if peds else []:
        p = c.polygon
        a_, b_ = 0.5 * (p[0] + p[3]), 0.5 * (p[1] + p[2])
        for _ in range(int(rng.integers(1, 3))):
            if rng.random() < 0.5:
                a_, b_ = b_, a_
            sc.peds.append((a_ + rng.normal(0, 0.3, 2), b_, float(rng.uniform(1.0, 1.6)), float(rng.uniform(0.0, 8.0))))
    return sc


def build_left_turn(rng) -> Scene:
    return _junction_scene(rng, "left")


def build_right_turn(rng) -> Scene:
    return _junction_scene(rng, "right", four=bool(rng.random() < 0.6), signalised=True)


def build_unprotected_t(rng) -> Scene:
    turn = str(rng.choice(["left", "right"]))
    arm = 2 if rng.random() < 0.7 else None  # mostly from the minor road
    if arm is None:
        arm, turn = 0, "left"
    return _junction_scene(rng, turn, four=False, signalised=False, arm=arm, ego_dist=(25, 60))


def build_stop_behind(rng) -> Scene:
    sc = _junction_scene(rng, str(rng.choice(["straight", "right", "left"])), ego_dist=(50, 90))
    sc._want = "red_long"  # type: ignore[attr-defined]
    inc = sc.route[0]
    from .geometry import arc_length

    L_in = float(arc_length(sc.mb.lanes[inc].centerline)[-1])
    n_q = int(rng.integers(2, 5))
    s = L_in - 3.5
    for _ in range(n_q):
        p, L, W, kind = vehicle_params(rng)
        sc.vehicles.append(([inc] + sc.route[1:], s - L / 2, 0.0, p, L, W, kind))
        s -= L + float(rng.uniform(2.0, 3.0))
    sc.ego_s = min(sc.ego_s, s - 35.0)
    sc.keep_clear.append((inc, sc.ego_s - 10, L_in))
    return sc


def build_start_from_stop(rng) -> Scene:
    sc = _junction_scene(rng, str(rng.choice(["straight", "left", "right"])), ego_dist=(6, 8))
    sc._want = "red_then_green"  # type: ignore[attr-defined]
    from .geometry import arc_length

    L_in = float(arc_length(sc.mb.lanes[sc.route[0]].centerline)[-1])
    sc.ego_s = L_in - 0.5 - 2.4 - float(rng.uniform(0.5, 1.5))
    sc.ego_v = 0.0
    sc.keep_clear.append((sc.route[0], 0.0, L_in))
    return sc


def build_lane_change(rng) -> Scene:
    # route needs a different lane before a junction (e.g. the left-turn lane)
    for _ in range(30):
        sc = _junction_scene(rng, str(rng.choice(["left", "right"])), ego_dist=(110, 140))
        inc = sc.route[0]
        ln = sc.mb.lanes[inc]
        nb = ln.right_neighbor if sc.mb.lanes[sc.route[1]].turn == "left" else ln.left_neighbor
        if nb is not None:
            sc.ego_lane = nb  # type: ignore[attr-defined]
            sc.keep_clear.append((nb, sc.ego_s - 10, sc.ego_s + 25))
            return sc
    return sc


def build_ped_crossing(rng) -> Scene:
    if rng.random() < 0.5:
        sc = _junction_scene(rng, "straight", ego_dist=(40, 70), peds=4)
        return sc
    # mid-block crosswalk
    limit = float(rng.choice([8.3, 11.1, 13.9]))
    n = int(rng.integers(1, 3))
    mb, road, ref, w, _ = _road_scene(rng, n, n, limit, 400)
    from .geometry import arc_length

    s = arc_length(ref)
    sx = float(rng.uniform(90, 130))
    i = int(np.searchsorted(s, sx))
    p, h = ref[i], math.atan2(ref[i + 1, 1] - ref[i, 1], ref[i + 1, 0] - ref[i, 0])
    u, nrm = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
    half = n * w + 0.3
    poly = np.stack([p + nrm * half - u * 1.5, p - nrm * half - u * 1.5, p - nrm * half + u * 1.5, p + nrm * half + u * 1.5])
    mb.crosswalks.append(Crosswalk(id=1, polygon=poly))
    k = int(rng.integers(0, n))
    sc = Scene(mb=mb, route=[road.fwd[k]], ego_s=30.0, ego_v=limit * float(rng.uniform(0.6, 0.9)), limit=limit,
               density=float(rng.uniform(0.2, 0.8)))
    for _ in range(int(rng.integers(1, 4))):
        a, b = p + nrm * (half + 1.5), p - nrm * (half + 1.5)
        if rng.random() < 0.5:
            a, b = b, a
        sc.peds.append((a + u * rng.uniform(-1, 1), b + u * rng.uniform(-1, 1), float(rng.uniform(1.0, 1.6)), float(rng.uniform(0.0, 8.0))))
    sc.keep_clear.append((road.fwd[k], 0.0, 60.0))
    return sc


def build_cut_in(rng) -> Scene:
    """A faster car in the adjacent lane, beside or just ahead of the ego, changes into the ego's
    lane a few metres in front of it (lateral move 2-3 s): the ego has to brake moderately.

    The cutter is 2-3.5 m/s faster than the ego's cruise speed. Its move may start 0.3-1.3 s after
    the planner takes over and does once the bumper gap behind it in the ego's lane has opened to
    min_gap (5-9 m, ~0.4 s at the ego's speed; in the logs that is 1-3 s after the take-over); a
    car beside it holds it back. Reactive replay re-enacts it from metadata["lane_changes"]."""
    limit = float(rng.choice([13.9, 16.7, 19.4, 22.2, 25.0]))
    n = int(rng.integers(2, 4))
    mb, road, ref, w, _ = _road_scene(rng, n, int(rng.integers(0, 2)), limit, 800,
                                      curvy=(400, 1500) if rng.random() < 0.3 else (0, 0))
    k = int(rng.integers(0, n))
    lane = road.fwd[k]
    # the cutter comes from a neighbour lane, mostly the left one (overtaking)
    left, right = mb.lanes[lane].left_neighbor, mb.lanes[lane].right_neighbor
    adj = left if left is not None and (right is None or rng.random() < 0.7) else right
    # the logging expert's style is drawn here, so the ego starts at its cruise speed and the
    # cutter's speed advantage (hence the gap when it moves over) is what this scene sets
    style = Style.sample(rng)
    ego_v = limit * style.desired
    ego_s = 40.0
    p, L, W, _ = vehicle_params(rng)
    L, W = min(L, 5.0), min(W, 2.0)  # a car, not a truck
    dv = float(rng.uniform(2.0, 3.5))  # [m/s] faster than the ego
    v_c = ego_v + dv
    p.v_factor = v_c / limit
    p.politeness = 0.0
    t_start = HISTORY_S + float(rng.uniform(0.3, 1.3))  # [s] log time, after the planner takes over
    min_gap = float(np.clip(0.4 * ego_v, 5.0, 9.0)) * float(rng.uniform(0.9, 1.1))
    # beside or just ahead at the start, so the gap reaches min_gap at about t_start
    gap0 = min_gap - dv * (t_start + float(rng.uniform(0.0, 0.5)))
    s_c = ego_s + (4.8 + L) / 2 + gap0
    sc = Scene(mb=mb, route=[lane], ego_s=ego_s, ego_v=ego_v, limit=limit, density=float(rng.uniform(0.2, 0.8)))
    sc.style = style  # type: ignore[attr-defined]
    sc.vehicles.append(([adj], s_c, v_c, p, L, W, "vehicle"))
    sc.scripts[0] = ScriptedChange(t=t_start, lanes=[lane], duration=float(rng.uniform(2.0, 3.0)), min_gap=min_gap)
    sc.keep_clear.append((lane, 0.0, ego_s + 150.0))
    sc.keep_clear.append((adj, 0.0, ego_s + 150.0))
    return sc


BUILDERS = {
    "follow_lead": build_follow_lead,
    "stop_behind_traffic": build_stop_behind,
    "start_from_stop": build_start_from_stop,
    "left_turn": build_left_turn,
    "right_turn": build_right_turn,
    "lane_change": build_lane_change,
    "merge": build_merge,
    "pass_static_obstacle": build_static_obstacle,
    "high_speed_cruise": build_high_speed,
    "crowded_low_speed": build_crowded,
    "pedestrian_crossing": build_ped_crossing,
    "lane_drop": build_lane_drop,
    "curvy_road": build_curvy,
    "unprotected_t_junction": build_unprotected_t,
    "cut_in": build_cut_in,
}


# ----------------------------------------------------------------------------- runner
def _fix_lights(sc: Scene, rng, num_steps: int, start: int, dt: float):
    j = getattr(sc, "_junction", None)
    if j is None:
        return {}
    want = getattr(sc, "_want", None)
    conn = sc.route[1]
    best = None
    for _ in range(60):
        st = signal_plan(j, num_steps, dt, rng)
        s = st[conn]
        if want == "red_long":
            ok = (s[start : start + 60] == 3).all()
        elif want == "red_then_green":
            ok = (s[: start + 15] == 3).all() and (s[start + 15 : start + 60] == 1).any()
        else:
            ok = True
        if ok:
            return st
        best = st
    return best


def _populate(tr: Traffic, mi: MapIndex, sc: Scene, rng, ego_xy) -> None:
    from .geometry import arc_length

    for i, (lanes, s, v, p, L, W, kind) in enumerate(sc.vehicles):
        veh = tr.add_vehicle(mi.extend(list(lanes), 1e9, rng=rng), s, v, p, L, W, kind)
        script = sc.scripts.get(i)
        if script is not None:
            script.agent, script.from_lanes = veh.id, list(veh.path.lane_ids)
            script.lanes = mi.extend(list(script.lanes), 1e9)
            veh.script = script
    for ln in mi.map.lanes:
        if ln.is_intersection:
            continue
        length = float(mi.lane_s[ln.id][-1])
        s = float(rng.uniform(3, 20))
        while s < length - 8:
            p, L, W, kind = vehicle_params(rng, sc.bike_mix)
            gap = L + p.s0 + 100.0 / max(sc.density, 0.05) * float(rng.uniform(0.3, 1.7))
            clear = all(not (lid == ln.id and a - 8 < s < b + 8) for lid, a, b in sc.keep_clear)
            pos = mi.lane_xy[ln.id][min(int(s), len(mi.lane_xy[ln.id]) - 1)]
            far_from_ego = np.hypot(*(pos - ego_xy)) > 12.0
            taken = any(np.hypot(v.x - pos[0], v.y - pos[1]) < L + 4.0 for v in tr.vehicles)
            if clear and far_from_ego and not taken:
                lanes = mi.extend([ln.id], 1e9, rng=rng)
                path = mi.path(lanes)
                k = min(int(s), len(path.vmax) - 1)
                v = float(path.vmax[k] * p.v_factor * rng.uniform(0.7, 1.0))
                if p.v_cap:
                    v = min(v, p.v_cap)
                # slow down near a stop line so a red light is reachable
                if path.connectors:
                    d = path.connectors[0][1] - s
                    if d > 0:
                        v = min(v, math.sqrt(2 * 2.0 * max(d - 5, 0)))
                tr.add_vehicle(lanes, s, v, p, L, W, kind)
            s += gap
    # parked cars
    for cen, hd in sc.parking:
        s_all = arc_length(cen)
        s = float(rng.uniform(5, 20))
        k = 0
        while s < s_all[-1] - 5:
            if rng.random() < 0.6:
                i = int(np.searchsorted(s_all, s))
                i = min(i, len(cen) - 1)
                tr.statics.append(StaticObject(id=900 + k, kind="parked", x=float(cen[i, 0]), y=float(cen[i, 1]), heading=float(hd[i]),
                                               length=float(rng.uniform(4.2, 4.9)), width=1.85))
                k += 1
            s += float(rng.uniform(6.0, 9.0))
    for a, b, spd, t0 in sc.peds:
        tr.add_pedestrian(a, b, spd, t0)


def generate(stype: str, seed: int, duration: float = 15.0, style: Style | None = None, dt: float = 0.1,
             replan_every: int = 1) -> Scenario:
    """One scenario of a named type. style=None draws a random expert style (demonstration
    multi-modality) from the seed. replan_every=2 lets the logging expert plan at 5 Hz."""
    from .sim import ClosedLoopSim

    if stype not in BUILDERS:
        raise ValueError(f"unknown scenario type {stype!r}; known: {', '.join(SCENARIO_TYPES)}")
    rng = type_seed(stype, seed)
    sc = BUILDERS[stype](rng)
    start = int(round(HISTORY_S / dt))
    num_steps = start + int(round(duration / dt)) + 1
    lights = _fix_lights(sc, rng, num_steps, start, dt) if getattr(sc, "_junction", None) is not None else {}
    mapdata = sc.mb.build()
    mi = MapIndex(mapdata)
    # ego start: on its start lane (lane_change starts beside the route)
    ego_lane = getattr(sc, "ego_lane", sc.route[0])
    c = mi.lane_xy[ego_lane]
    s_lane = mi.lane_s[ego_lane]
    i = int(np.clip(np.searchsorted(s_lane, sc.ego_s), 1, len(c) - 1))
    ex, ey = c[i]
    eh = math.atan2(c[i, 1] - c[i - 1, 1], c[i, 0] - c[i - 1, 0])
    route = mi.extend(list(sc.route), 2000.0, prefer=set(sc.route))
    # start no faster than the lane's speed cap there (curves, limits)
    ep = mi.path(mi.extend([ego_lane], 300.0, prefer=set(route)))
    es, _ = ep.project(np.array([[ex, ey]]))
    sc.ego_v = float(min(sc.ego_v, ep.vmax[min(int(es[0]), len(ep.vmax) - 1)] * 0.95))
    statics = list(sc.statics)
    tr = Traffic(mi, dt, lights, statics, rng, spawn_rate=sc.spawn_rate, spawn_params=lambda r: vehicle_params(r, sc.bike_mix))
    _populate(tr, mi, sc, rng, np.array([ex, ey]))
    scn = Scenario(
        id=f"{stype}-{seed}",
        type=stype,
        map=mapdata,
        route=route,
        ego=EgoInit(x=float(ex), y=float(ey), heading=float(eh), speed=float(sc.ego_v)),
        num_steps=num_steps,
        dt=dt,
        start_step=0,
        static_objects=statics,
        traffic_lights=[TrafficLight(lane_id=k, states=v) for k, v in sorted(lights.items())],
        metadata={"source": "lap-sim generator", "seed": int(seed), "licence": "CC0-1.0", "generator_version": GENERATOR_VERSION,
                  "limit": sc.limit},
    )
    object.__setattr__(scn, "_map_index", mi)
    style = style or getattr(sc, "style", None) or Style.sample(rng)
    expert = ExpertPlanner(style, replan_every=replan_every)
    sim = ClosedLoopSim(scn, expert, reactive=True, traffic=tr)
    while sim.k < sim.end:
        sim.step()
    # tracks
    T = num_steps
    ego = np.asarray(sim.ego_rows)
    scn.expert = Track(x=ego[:, 0], y=ego[:, 1], heading=ego[:, 2], vx=ego[:, 3] * np.cos(ego[:, 2]), vy=ego[:, 3] * np.sin(ego[:, 2]),
                       valid=np.ones(T, bool))
    by_id: dict[int, dict] = {}
    for k, rows in enumerate(sim.agent_rows):
        for r in rows:
            d = by_id.get(r[0])
            if d is None:
                d = by_id[r[0]] = {"type": r[1], "length": r[2], "width": r[3], "arr": np.zeros((5, T)), "valid": np.zeros(T, bool)}
            d["arr"][:, k] = r[4:9]
            d["valid"][k] = True
    lane_paths = {v.id: v.lanes_seen for v in tr.vehicles}
    lane_paths.update(getattr(tr, "_retired_paths", {}))
    agents = []
    for aid in sorted(by_id):
        d = by_id[aid]
        a = d["arr"]
        agents.append(AgentTrack(x=a[0], y=a[1], heading=a[2], vx=a[3], vy=a[4], valid=d["valid"], id=int(aid), type=d["type"],
                                 length=float(d["length"]), width=float(d["width"])))
    scn.agents = agents
    scn.start_step = start
    scn.ego = EgoInit(x=float(ego[start, 0]), y=float(ego[start, 1]), heading=float(ego[start, 2]), speed=float(ego[start, 3]))
    changes = []
    for script in sc.scripts.values():
        if script.started is not None:
            changes.append({"agent": int(script.agent), "step": int(round(script.started / dt)), "from_lanes": [int(i) for i in script.from_lanes],
                            "to_lanes": [int(i) for i in script.lanes], "duration_s": float(script.duration),
                            "min_gap_m": float(script.min_gap), "gap_m": float(script.gap)})
    if changes:
        scn.metadata["lane_changes"] = changes
    scn.metadata["expert_style"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in style.__dict__.items()}
    scn.metadata["expert_replan_every"] = int(replan_every)
    return scn

"""Procedural road networks: multi-lane roads with curves, lane drops, on-ramps, 4-way and T
intersections with turn lanes, traffic-light plans, crosswalks and parking strips.

Right-hand traffic. Lanes are resampled at ~2 m (1 m in curves) and carry both boundaries.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import arc_length, headings, offset_polyline, resample
from .scenario import Area, Crosswalk, Lane, MapData, StopLine

LANE_STEP = 2.0  # [m] stored vertex spacing on lanes


def reference_line(start: tuple[float, float], heading: float, pieces: list[tuple[float, float]], step: float = 1.0) -> np.ndarray:
    """Integrate (length [m], curvature [1/m]) pieces from a start pose into a polyline."""
    x, y, h = float(start[0]), float(start[1]), float(heading)
    pts = [(x, y)]
    for length, kappa in pieces:
        n = max(1, int(math.ceil(length / step)))
        ds = length / n
        for _ in range(n):
            if abs(kappa) < 1e-9:
                x += ds * math.cos(h)
                y += ds * math.sin(h)
            else:
                h2 = h + kappa * ds
                x += (math.sin(h2) - math.sin(h)) / kappa
                y += -(math.cos(h2) - math.cos(h)) / kappa
                h = h2
            pts.append((x, y))
    return np.asarray(pts)


def bezier(p0, h0, p1, h1, n: int = 30, k: float | None = None) -> np.ndarray:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = float(np.linalg.norm(p1 - p0))
    if k is None:
        turn = abs(math.atan2(math.sin(h1 - h0), math.cos(h1 - h0)))
        k = 0.33 if turn < 0.3 else 0.40
    c0 = p0 + k * d * np.array([math.cos(h0), math.sin(h0)])
    c1 = p1 - k * d * np.array([math.cos(h1), math.sin(h1)])
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def fillet(p0, h0, p1, h1, step: float = 0.5) -> np.ndarray:
    """Turn from pose (p0, h0) to (p1, h1): straight, one circular arc of the largest radius
    that fits, straight. Constant curvature keeps the turn drivable (a cubic Bezier has a
    curvature peak of about twice the mean, beyond a car's steering lock on tight right turns)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    th = math.atan2(math.sin(h1 - h0), math.cos(h1 - h0))
    u0 = np.array([math.cos(h0), math.sin(h0)])
    u1 = np.array([math.cos(h1), math.sin(h1)])
    if abs(th) < 0.2:
        return bezier(p0, h0, p1, h1, n=40)
    # intersection of the two lane lines: p0 + t u0 = p1 - s u1
    A = np.stack([u0, u1], 1)
    t, s_ = np.linalg.solve(A, p1 - p0)
    if t <= 0 or s_ <= 0:
        return bezier(p0, h0, p1, h1, n=40)
    T = min(t, s_)  # tangent length
    R = T / math.tan(abs(th) / 2)
    a = p0 + (t - T) * u0
    b = p0 + t * u0 + T * u1
    side = 1.0 if th > 0 else -1.0
    n0 = side * np.array([-u0[1], u0[0]])
    c = a + R * n0
    ang0 = math.atan2(a[1] - c[1], a[0] - c[0])
    n_arc = max(4, int(math.ceil(R * abs(th) / step)))
    angs = ang0 + side * np.linspace(0, abs(th), n_arc + 1)
    arc = np.stack([c[0] + R * np.cos(angs), c[1] + R * np.sin(angs)], 1)
    pre = [p0 + u0 * d for d in np.arange(0.0, t - T, step)]
    post = [b + u1 * d for d in np.arange(step, s_ - T, step)] + [p1]
    return np.concatenate([np.array(pre).reshape(-1, 2), arc, np.array(post).reshape(-1, 2)])


@dataclass
class MapBuilder:
    lanes: dict[int, Lane] = field(default_factory=dict)
    stop_lines: list[StopLine] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    areas: list[Area] = field(default_factory=list)
    widths: dict[int, float] = field(default_factory=dict)
    _next: int = 1

    def new_id(self) -> int:
        i = self._next
        self._next += 1
        return i

    def add_lane(self, center: np.ndarray, width: float, limit: float | None, **kw) -> int:
        lid = self.new_id()
        step = LANE_STEP
        c = resample(center, step)
        # curved lanes get a denser sampling so boundaries follow the arc
        if len(c) > 2:
            h = np.unwrap(headings(c))
            if np.max(np.abs(np.diff(h))) > 0.05:
                c = resample(center, 1.0)
        self.lanes[lid] = Lane(
            id=lid,
            centerline=c,
            left_boundary=offset_polyline(c, width / 2),
            right_boundary=offset_polyline(c, -width / 2),
            speed_limit=limit,
            **kw,
        )
        self.widths[lid] = width
        return lid

    def connect(self, a: int, b: int) -> None:
        if b not in self.lanes[a].successors:
            self.lanes[a].successors.append(b)
        if a not in self.lanes[b].predecessors:
            self.lanes[b].predecessors.append(a)

    def neighbours(self, left_to_right: list[int]) -> None:
        for a, b in zip(left_to_right, left_to_right[1:]):
            self.lanes[a].right_neighbor = b
            self.lanes[b].left_neighbor = a

    def connector(self, a: int, b: int, turn: str, priority: int, limit: float | None) -> int:
        ca, cb = self.lanes[a].centerline, self.lanes[b].centerline
        h0 = math.atan2(ca[-1, 1] - ca[-2, 1], ca[-1, 0] - ca[-2, 0])
        h1 = math.atan2(cb[1, 1] - cb[0, 1], cb[1, 0] - cb[0, 0])
        pts = fillet(ca[-1], h0, cb[0], h1)
        lid = self.add_lane(pts, self.widths[a], limit, is_intersection=True, turn=turn, priority=priority)
        c = self.lanes[lid].centerline
        c[0], c[-1] = ca[-1], cb[0]
        self.connect(a, lid)
        self.connect(lid, b)
        return lid

    def build(self) -> MapData:
        return MapData(lanes=list(self.lanes.values()), stop_lines=self.stop_lines, crosswalks=self.crosswalks, areas=self.areas)


# ----------------------------------------------------------------------------- roads
@dataclass
class Road:
    """Lanes of one road section: forward lanes left-to-right, backward lanes left-to-right."""

    fwd: list[int]
    bwd: list[int]
    ref: np.ndarray


def add_road(mb: MapBuilder, ref: np.ndarray, n_fwd: int, n_bwd: int, width: float, limit: float | None, fwd_offset: float = 0.0) -> Road:
    """Forward lanes lie right of the reference line (offset fwd_offset further right)."""
    fwd = [mb.add_lane(offset_polyline(ref, -(fwd_offset + (k + 0.5) * width)), width, limit) for k in range(n_fwd)]
    bwd = [mb.add_lane(offset_polyline(ref, (k + 0.5) * width)[::-1], width, limit) for k in range(n_bwd)]
    mb.neighbours(fwd)
    mb.neighbours(bwd)
    return Road(fwd=fwd, bwd=bwd, ref=ref)


def parking_strip(mb: MapBuilder, ref: np.ndarray, offset_right: float, width: float = 2.4) -> tuple[np.ndarray, np.ndarray]:
    """Parking area right of offset_right; returns (strip centreline, headings)."""
    inner = offset_polyline(ref, -offset_right)
    outer = offset_polyline(ref, -(offset_right + width))
    mb.areas.append(Area(id=len(mb.areas) + 1, polygon=np.concatenate([inner, outer[::-1]]), kind="parking"))
    c = offset_polyline(ref, -(offset_right + width / 2))
    return c, headings(c)


# ----------------------------------------------------------------------------- intersections
@dataclass
class Arm:
    angle: float  # [rad] outward direction from the centre
    inc: list[int]  # incoming lanes, innermost first
    out: list[int]  # outgoing lanes, innermost first
    left_only: bool  # innermost incoming lane is a dedicated left-turn lane


@dataclass
class Junction:
    arms: list[Arm]
    connectors: dict[tuple[int, int], list[int]]  # (from arm, to arm) -> connector lane ids
    conn_arm: dict[int, int]  # connector -> incoming arm
    conn_turn: dict[int, str]
    center: np.ndarray
    r_box: float
    signalised: bool


def add_junction(
    mb: MapBuilder,
    center: tuple[float, float],
    rot: float,
    arm_spec: list[dict],
    width: float,
    limit: float,
    signalised: bool,
    crosswalks: bool,
    main_arms: tuple[int, ...] = (),
) -> Junction:
    """arm_spec: per arm {"angle", "n_in", "n_out", "left_lane": bool, "length"} (angle relative
    to rot). Arms at 90 deg steps. main_arms get priority at unsignalised junctions."""
    cx, cy = center
    maxn = max(max(a["n_in"] + (1 if a.get("left_lane") else 0), a["n_out"]) for a in arm_spec)
    r_box = maxn * width + 2.5  # [m] half size: crossing road half width plus curb radius
    cw = 4.0 if crosswalks else 0.0  # [m] crosswalk band outside the box
    r_in = r_box + cw
    arms: list[Arm] = []
    for ai, a in enumerate(arm_spec):
        th = rot + a["angle"]
        u = np.array([math.cos(th), math.sin(th)])
        nrm = np.array([-math.sin(th), math.cos(th)])
        L = a["length"]
        n_in = a["n_in"] + (1 if a.get("left_lane") else 0)
        inc, out = [], []
        for k in range(n_in):
            off = (k + 0.5) * width
            p_far = np.array([cx, cy]) + u * (r_in + L) + nrm * off
            p_near = np.array([cx, cy]) + u * r_in + nrm * off
            inc.append(mb.add_lane(np.stack([p_far, p_near]), width, limit))
        for k in range(a["n_out"]):
            off = -(k + 0.5) * width
            p_near = np.array([cx, cy]) + u * r_in + nrm * off
            p_far = np.array([cx, cy]) + u * (r_in + L) + nrm * off
            out.append(mb.add_lane(np.stack([p_near, p_far]), width, limit))
        # incoming lanes drive toward the centre: their left-to-right order is innermost first
        mb.neighbours(inc)
        mb.neighbours(out)
        for k, lid in enumerate(inc):
            c = mb.lanes[lid].centerline[-1]
            mb.stop_lines.append(
                StopLine(id=len(mb.stop_lines) + 1, lane_id=lid, points=np.stack([c - nrm * width / 2, c + nrm * width / 2]))
            )
        if crosswalks:
            half = n_in * width + 0.3
            halfo = a["n_out"] * width + 0.3
            base = np.array([cx, cy]) + u * (r_box + 0.5)
            poly = np.stack([base + nrm * half, base - nrm * halfo, base - nrm * halfo + u * (cw - 1.0), base + nrm * half + u * (cw - 1.0)])
            mb.crosswalks.append(Crosswalk(id=len(mb.crosswalks) + 1, polygon=poly))
            strip = np.stack(
                [np.array([cx, cy]) + u * r_box + nrm * n_in * width, np.array([cx, cy]) + u * r_box - nrm * a["n_out"] * width,
                 np.array([cx, cy]) + u * r_in - nrm * a["n_out"] * width, np.array([cx, cy]) + u * r_in + nrm * n_in * width]
            )
            mb.areas.append(Area(id=len(mb.areas) + 1, polygon=strip, kind="crosswalk"))
        # curb returns: the road flares by 1.5 m per side where it meets the box, so a car
        # finishing a turn is not off-road while it aligns with its lane
        o = np.array([cx, cy])
        flare = np.stack([o + u * r_box + nrm * (n_in * width + 1.5), o + u * r_box - nrm * (a["n_out"] * width + 1.5),
                          o + u * (r_in + 7.0) - nrm * a["n_out"] * width, o + u * (r_in + 7.0) + nrm * n_in * width])
        mb.areas.append(Area(id=len(mb.areas) + 1, polygon=flare, kind="intersection"))
        arms.append(Arm(angle=th, inc=inc, out=out, left_only=bool(a.get("left_lane"))))
    # box
    c, s = math.cos(rot), math.sin(rot)
    sq = np.array([[r_box, r_box], [-r_box, r_box], [-r_box, -r_box], [r_box, -r_box]])
    box = np.stack([cx + sq[:, 0] * c - sq[:, 1] * s, cy + sq[:, 0] * s + sq[:, 1] * c], axis=1)
    mb.areas.append(Area(id=len(mb.areas) + 1, polygon=box, kind="intersection"))

    def rel(i: int, j: int) -> str:
        d = (round((arms[j].angle - arms[i].angle) / (math.pi / 2))) % 4
        return {1: "right", 2: "straight", 3: "left"}.get(d, "uturn")

    conns: dict[tuple[int, int], list[int]] = {}
    conn_arm: dict[int, int] = {}
    conn_turn: dict[int, str] = {}
    for i, ai in enumerate(arms):
        for j, aj in enumerate(arms):
            if i == j or not aj.out:
                continue
            t = rel(i, j)
            if t == "uturn":
                continue
            pairs: list[tuple[int, int]] = []
            if t == "left":
                pairs = [(ai.inc[0], aj.out[0])]
            elif t == "straight":
                straight_in = ai.inc[1:] if ai.left_only else ai.inc
                for k, lid in enumerate(straight_in):
                    pairs.append((lid, aj.out[min(k, len(aj.out) - 1)]))
            elif t == "right":
                src = ai.inc[-1]
                if ai.left_only and len(ai.inc) == 1:
                    continue
                pairs = [(src, aj.out[-1])]
            if not signalised:
                main = i in main_arms
                prio = {"straight": 2, "right": 2, "left": 1}[t] if main else 0
            else:
                prio = {"straight": 1, "right": 1, "left": 0}[t]
            for a_in, b_out in pairs:
                cid = mb.connector(a_in, b_out, t, prio, limit)
                conns.setdefault((i, j), []).append(cid)
                conn_arm[cid] = i
                conn_turn[cid] = t
    return Junction(arms=arms, connectors=conns, conn_arm=conn_arm, conn_turn=conn_turn, center=np.array([cx, cy]), r_box=r_box, signalised=signalised)


def signal_plan(j: Junction, num_steps: int, dt: float, rng: np.random.Generator) -> dict[int, np.ndarray]:
    """Protected phases: (opposite arms straight+right), (their lefts), then the crossing pair.
    Returns connector lane id -> per-step light state (1 green, 2 yellow, 3 red)."""
    n = len(j.arms)
    groups: list[list[int]] = []
    pairs = [(0, 2), (1, 3)] if n == 4 else [(0, 2), (1,)]
    for pair in pairs:
        sr = [c for c, a in j.conn_arm.items() if a in pair and j.conn_turn[c] != "left"]
        lf = [c for c, a in j.conn_arm.items() if a in pair and j.conn_turn[c] == "left"]
        if sr:
            groups.append(sr)
        if lf:
            groups.append(lf)
    green = rng.uniform(7.0, 14.0, size=len(groups))  # [s]
    yellow, allred = 3.0, 1.5  # [s]
    cycle = float(np.sum(green) + len(groups) * (yellow + allred))
    offset = rng.uniform(0, cycle)
    t = np.arange(num_steps) * dt + offset
    tc = np.mod(t, cycle)
    states = {c: np.full(num_steps, 3, dtype=np.int8) for c in j.conn_arm}
    t0 = 0.0
    for g, grp in enumerate(groups):
        gs = (tc >= t0) & (tc < t0 + green[g])
        ys = (tc >= t0 + green[g]) & (tc < t0 + green[g] + yellow)
        for c in grp:
            states[c][gs] = 1
            states[c][ys] = 2
        t0 += green[g] + yellow + allred
    return states

"""Refinement of the model's proposals: the paper's "LAP w/ refine." (Table I), on our map.

The paper applies a common post-processing module to the model's output (PDM-style: generate
variants of the learned plan, score them with the benchmark's own metrics, keep the best). This
is ours, built on the map the runtime already has; it never invents a plan of its own:

- geometry: each proposal as the model drew it, and the same proposal kept on the road: where the
  ego box would stick out of the lanes, the path is moved back inside by the excess, along the
  lane's normal (lane changes between adjacent lanes are inside and stay untouched). The shift is
  smoothed and ramped in over the first second, so the tracker gets a path it can follow;
- speed: along each path, the model's own speed profile; the same capped at the lanes' speed
  limits; and two braking profiles from the current speed (1.5 and 3.5 m/s^2, jerk-limited),
  the options a learned planner that misjudges a stopped car does not offer;
- score: collision x drivable x (5 progress + 5 TTC + 4 speed limit + 2 comfort) / 16, the world
  metric's weights, over the first 4 s as PDM-Closed does; drivable checks the ego box's corners
  against the drivable area as the metric defines it (the lane polygons' union, a raster built
  once per map), not its centre; static objects count as obstacles like the tracks; a moving
  agent that comes into the ego from behind is not the plan's collision, as in the metric's
  at-fault rule (`selection.agent_checks`);
- signals: a red (or a yellow it can still stop for) on a route lane ahead puts a stop line
  where that lane begins, a standing obstacle like a static object, as PDM-Closed treats a red
  light (RoutePath.signal_stops); a route that ends where the road does (a dead end) has one at
  its end, always.

Everything is vectorised over candidates: K = 3 proposals give 28 candidates (the route lane's four
included), scored in about 9 ms at the median (`lap-bench refine`, docs/performance.md).
`lap-sim eval --planner lap-refine` scores it; `lap-vehicle --refine` drives with it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .selection import (DT, EGO_LENGTH, EGO_WIDTH, DrivableIndex, _to_ego, agent_checks, comfortable, ego_to_map,
                        finite_positions, forecasts, least_bad, path_segments, standing, within_reach)
from ..features.snapshot import AGENT_VEHICLE, LIGHT_RED, LIGHT_YELLOW, AgentHistory, StaticObject

SCORE_HORIZON_S = 4.0  # [s] scored, as PDM-Closed
CORNER_TOLERANCE = 0.1  # [m] a corner further outside the drivable area vetoes a candidate (the metric: 0.3 m; the tracker needs the rest)
ROAD_MARGIN = 0.3  # [m] kept between the ego box and the lane boundary when a path is moved back
RAMP_S = 1.0  # [s] a path correction is ramped in over this time
BRAKES = (1.5, 3.5)  # [m/s^2] braking profiles offered next to the model's own speed
FOLLOW_JERK = 2.5  # [m/s^3] jerk of every re-timed profile (nuPlan comfort: 4.13 longitudinal; the tracker adds some)
FOLLOW_ACCEL = (-4.0, 1.5)  # [m/s^2] its acceleration bounds (nuPlan comfort: -4.05 .. 2.40; the tracker adds up to ~0.5)
SAME_SPEED_BONUS = 0.03  # score added to the speed profile chosen last cycle: no flip-flop between
#                          accelerating and braking on a marginal TTC (the expert's lane bonus is 0.03 too)
FOLLOW_TAU = 0.5  # [s] time constant with which it closes on its target speed
# A braking profile's target falls from an anchor that is kept while the profile stays chosen:
# the speed when it was first chosen, and the time since. Anchored afresh at the current speed
# every 0.1 s, the first-order follower asked for only DT / FOLLOW_TAU = 0.2 of the profile's
# deceleration in its first step, so re-planned every cycle "brake3.5" braked at 0.7 m/s^2 (the
# rig's stop_behind_traffic and curvy_road, 2026-12-17, where the first 0.1 s of each plan is
# what the ECU is sent). Kept, the target runs ahead of the vehicle and the deceleration builds
# to the profile's. A brake chosen for one cycle only stays as gentle as before: aimed ahead from
# the start, every brief brake asked for its full rate, and the simulator's tracker, which fits
# the first second of each plan, turned the flips between profiles into longitudinal jerk that
# failed the comfort check in 24 of val60's 60 runs.
SPEEDS = ("model", "limit") + tuple(f"brake{a:g}" for a in BRAKES)
PROFILE_FLOOR = np.array([FOLLOW_ACCEL[0]] * 2 + [-a for a in BRAKES])  # [m/s^2] per SPEEDS: no harder
# [m] bumper gap kept to whatever stands or moves ahead in the ego's path while the ego moves
# (IDM's minimum gap s0). Without it the progress term drew the ego up to a queue that crept
# forward: it stopped 2 m behind, then crept to 0.15 m (the rig's stop_behind_traffic, 12 s).
STANDSTILL_GAP = 2.0
CREEP_SPEED = 0.3  # [m/s] slower than this a candidate stands: it keeps whatever gap it has
LANE_BLEND_S = 1.5  # [s] of travel (at least 10 m) over which the lane path closes the ego's offset to the centreline
LANE_PROPOSAL = -1  # RefinedChoice.proposal of the candidates that follow the route's lanes (RoutePath)
# Signals, with the rules the world's traffic and expert obey (firmware_sim/world/traffic.py): a
# red holds a vehicle whose front bumper is not yet STOP_LINE_ENTERED over the line; a yellow
# holds one that can still stop at YELLOW_DECEL with a metre to spare.
STOP_LINE_ENTERED = 0.5  # [m] front bumper over the stop line: inside the junction, it clears it
YELLOW_DECEL = 3.0  # [m/s^2]
STOP_LINE_DEPTH = 1.0  # [m] along the lane: the stop line's standing obstacle
# The model's and the limit's speed profiles stop for a holding stop line, this far short of it
# (the world's expert: a metre), braking at the constant rate that gets there once that rate is
# STOP_BRAKE_START; the braking profiles keep their own rates. Without this every candidate that
# reached the line was vetoed and the ego stood wherever a braking profile ended, 5 m short.
STOP_MARGIN = 1.0  # [m]
# A dead end: the route's last lane ends and no lane starts within DEAD_END_JOIN of its end (a
# successor shares its predecessor's last point). There is no road beyond, so the route's end is a
# stop line that always holds, DEAD_END_DEPTH short of the end and DEAD_END_LANES lane widths wide
# (the road ends, not the lane: in a 10 min rig drive, 2026-12-25, the ego crept past a lane's end
# through the start of the oncoming lane beside it, 3.2 m off the road).
DEAD_END_JOIN = 1.0  # [m]
DEAD_END_DEPTH = 1.0  # [m] the stop line's obstacle ends at the road's end
DEAD_END_LANES = 3.0
STOP_BRAKE_START = 1.0  # [m/s^2]
STOP_HOLD = 2.0  # [m] this close to its stop a profile does not speed up


@dataclass(frozen=True)
class RefinedChoice:
    index: int  # into `candidates`
    candidates: np.ndarray  # [N, T, 2] ego frame
    headings: np.ndarray  # [N, T] rad, ego frame
    proposal: np.ndarray  # [N] which model proposal each candidate came from (LANE_PROPOSAL: the route's lane)
    kept_on_road: np.ndarray  # [N] bool: the path was moved back inside the lanes
    speed: tuple  # [N] speed profile name (SPEEDS)
    scores: np.ndarray  # [N]
    # {braking profile: (speed [m/s], age [s])} the braking targets fell from this cycle; the
    # chosen one's is carried on to the next cycle (FOLLOW_TAU's comment)
    brake_anchors: dict = None
    stop_lines: int = 0  # stop lines the candidates were checked against: signals', a dead end's (RoutePath.signal_stops)
    # {term: [N] array} what each candidate's score is made of (refine_stages' last lines): why one
    # won, for the trace of a recorded drive (benchmarks/refine_trace.py); references, nothing copied
    terms: dict = None

    @property
    def trajectory(self) -> np.ndarray:
        """[T, 3] the chosen plan (x, y, heading), ego frame."""
        return np.concatenate([self.candidates[self.index], self.headings[self.index][:, None]], 1)

    def describe(self) -> dict:
        i = self.index
        return {"proposal": int(self.proposal[i]), "kept_on_road": bool(self.kept_on_road[i]),
                "speed": self.speed[i], "score": float(self.scores[i]), "stop_lines": self.stop_lines}


def plan_reach(ego_speed: float) -> float:
    """[m] how far along the route a plan can get: the fastest profile (limit speed + 1.5 m/s^2
    for 8 s), at least 20 m."""
    return max(8.0 * ego_speed + 48.0, 20.0)


class RoutePath:
    """The route's lane centrelines as one polyline (map frame), for the lane-following path.

    PDM-Closed's proposals follow the route's centreline (NOTES.md), and the paper's refinement is
    PDM-based: next to the model's paths, the refinement offers the lane itself, so a proposal
    that leaves a curve is not the only way through it (the rig's curvy_road, 2026-12-17: every
    proposal left the road within 2 s and the refinement could only brake to a stop).
    """

    MAX_OFFSET = 3.0  # [m] further from the route than this, the ego is not on it: no lane path

    def __init__(self, lanes, route_ids):
        by_id = {ln.id: ln for ln in lanes}
        pieces = []
        starts = []  # (lane id, index of the lane's first point in the joined polyline, lane width [m])
        count = 0
        for lane_id in route_ids:
            lane = by_id.get(lane_id)
            if lane is None:
                continue
            c = np.asarray(lane.centerline, float)
            width = float(np.hypot(*(np.asarray(lane.left_boundary, float)[0] - np.asarray(lane.right_boundary, float)[0])))
            if pieces and np.hypot(*(c[0] - pieces[-1][-1])) < 0.5:
                c = c[1:]  # consecutive lanes share their joint
                starts.append((lane_id, count - 1, width))
            else:
                starts.append((lane_id, count, width))
            pieces.append(c)
            count += len(c)
        xy = np.concatenate(pieces) if pieces else np.zeros((0, 2))
        kept_index = np.arange(len(xy))
        if len(xy) > 1:
            keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-3])
            kept_index = np.cumsum(keep) - 1  # a dropped point is within 1 mm of the one kept before it
            xy = xy[keep]
        self.xy = xy
        self.empty = len(xy) < 2
        route = set(route_ids)
        self.dead_end = not self.empty and not any(
            ln.id not in route and len(ln.centerline) and np.hypot(*(np.asarray(ln.centerline, float)[0] - xy[-1])) < DEAD_END_JOIN
            for ln in lanes)
        self.end_width = starts[-1][2] if starts else 0.0  # [m] the last route lane's width
        self.lane_starts: list[tuple] = []  # (lane id, arc length of its first point [m], width [m])
        if not self.empty:
            self.cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
            self.lane_starts = [(lane_id, float(self.cum[kept_index[i]]), width) for lane_id, i, width in starts]

    def locate(self, ego_xy, ego_heading: float) -> tuple[int, float, float] | None:
        """(segment index, arc length [m], signed lateral offset [m], left positive) of the ego on the
        route; None off it (further than MAX_OFFSET) or facing against it."""
        a, b = self.xy[:-1], self.xy[1:]
        d = b - a
        length2 = np.maximum((d * d).sum(1), 1e-12)
        t = np.clip(((np.asarray(ego_xy, float) - a) * d).sum(1) / length2, 0.0, 1.0)
        nearest = a + t[:, None] * d
        dist = np.linalg.norm(nearest - np.asarray(ego_xy, float), axis=1)
        # Only segments pointing the ego's way (a route can pass close to itself).
        facing = np.cos(np.arctan2(d[:, 1], d[:, 0]) - ego_heading) > 0.0
        dist = np.where(facing, dist, np.inf)
        i = int(np.argmin(dist))
        if not np.isfinite(dist[i]) or dist[i] > self.MAX_OFFSET:
            return None
        normal = np.array([-d[i, 1], d[i, 0]]) / np.sqrt(length2[i])
        offset = float((np.asarray(ego_xy, float) - nearest[i]) @ normal)
        return i, float(self.cum[i] + t[i] * np.sqrt(length2[i])), offset

    def holding_lines(self, signals: Mapping | None, ego_xy, ego_heading: float, ego_speed: float) -> list[tuple]:
        """(arc length of the stop line [m], width [m], the ego front bumper's arc length [m])
        of every route lane ahead whose signal holds the ego (the rules above STOP_LINE_ENTERED),
        and of the route's end where it is a dead end (the constants above DEAD_END_JOIN)."""
        if self.empty or not (signals or self.dead_end):
            return []
        where = self.locate(ego_xy, ego_heading)
        if where is None:
            return []
        front = where[1] + EGO_LENGTH / 2  # [m] the front bumper's arc length
        lines = []
        if self.dead_end and self.cum[-1] - front < plan_reach(ego_speed):  # once a plan can reach it
            lines.append((float(self.cum[-1]) - DEAD_END_DEPTH, DEAD_END_LANES * self.end_width, front))
        for lane_id, s_line, width in self.lane_starts if signals else ():
            state = signals.get(lane_id)
            gap = s_line - front  # [m] front bumper to the stop line
            if state == LIGHT_RED:
                holds = gap > -STOP_LINE_ENTERED
            elif state == LIGHT_YELLOW:
                holds = gap > ego_speed ** 2 / (2 * YELLOW_DECEL) + 1.0
            else:
                holds = False
            if holds:
                lines.append((s_line, width, front))
        return lines

    def signal_stops(self, signals: Mapping, ego_xy, ego_heading: float, ego_speed: float) -> list[StaticObject]:
        """A standing obstacle, STOP_LINE_DEPTH deep and as wide as the lane, at the start of every
        route lane ahead whose signal holds the ego (`signals`: {lane id: LIGHT_*}; the rules above
        STOP_LINE_ENTERED), and one DEAD_END_LANES lanes wide at a dead end in reach. Never where
        the ego already is: a vehicle over the line stands, it does not collide."""
        return self.stop_objects(self.holding_lines(signals, ego_xy, ego_heading, ego_speed))

    def stop_objects(self, lines: list[tuple]) -> list[StaticObject]:
        """The standing obstacles of `holding_lines`' stop lines (signal_stops)."""
        stops = []
        for s_line, width, front in lines:
            s_mid = max(s_line, front + 0.1) + STOP_LINE_DEPTH / 2
            if s_mid >= self.cum[-1]:
                continue
            x, y = np.interp(s_mid, self.cum, self.xy[:, 0]), np.interp(s_mid, self.cum, self.xy[:, 1])
            j = min(int(np.searchsorted(self.cum, s_mid)), len(self.xy) - 1)
            tangent = self.xy[j] - self.xy[max(j - 1, 0)]
            stops.append(StaticObject(x=float(x), y=float(y), heading=float(np.arctan2(tangent[1], tangent[0])),
                                      length=STOP_LINE_DEPTH, width=max(width, EGO_WIDTH)))
        return stops

    def ahead(self, ego_xy, ego_heading: float, ego_speed: float, steps: int) -> np.ndarray | None:
        """[steps, 2] ego-frame points along the route from the ego, starting at its lateral offset
        and blending onto the centreline; None off the route or facing against it."""
        if self.empty:
            return None
        where = self.locate(ego_xy, ego_heading)
        if where is None:
            return None
        _, s0, offset = where
        reach = min(plan_reach(ego_speed), self.cum[-1] - s0)
        if reach < 1.0:
            return None
        s = s0 + reach * np.arange(1, steps + 1) / steps
        x, y = np.interp(s, self.cum, self.xy[:, 0]), np.interp(s, self.cum, self.xy[:, 1])
        # The offset fades out over LANE_BLEND_S of travel (at least 10 m), as a smoothstep.
        blend = max(10.0, LANE_BLEND_S * ego_speed)
        u = np.clip((s - s0) / blend, 0.0, 1.0)
        fade = 1.0 - u * u * (3.0 - 2.0 * u)
        tangent = np.stack([np.gradient(x), np.gradient(y)], 1)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        points = np.stack([x, y], 1) + (offset * fade)[:, None] * np.stack([-tangent[:, 1], tangent[:, 0]], 1)
        return _to_ego(points, ego_xy, ego_heading)


def lane_signals(lanes) -> dict:
    """{lane id: state} of the lanes whose signal can hold the ego (red, yellow), for refine()."""
    return {lane.id: lane.traffic_light for lane in lanes if lane.traffic_light in (LIGHT_RED, LIGHT_YELLOW)}


def keep_on_road(xy: np.ndarray, drivable: DrivableIndex, ego_xy, ego_heading: float) -> np.ndarray:
    """[K, T, 2] ego-frame paths moved back inside the lanes where the ego box would stick out."""
    k, steps, _ = xy.shape
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    points = ego_to_map(xy, ego_xy, ego_heading).reshape(-1, 2)
    shift = np.zeros_like(points)
    reach = EGO_WIDTH / 2 + ROAD_MARGIN  # [m] from the centre of the ego to what must stay inside
    todo = np.arange(len(points))
    for _ in range(2):  # a second pass settles points whose nearest lane changed with the first
        moved = points[todo] + shift[todo]
        _, normal, _ = drivable.lateral_outside(moved)
        # both edges in one query: each is offset from `moved`, not from the shifted points
        out, _, _ = drivable.lateral_outside(np.concatenate([moved + reach * normal, moved - reach * normal]))
        out = np.maximum(out, 0.0).reshape(2, -1)
        shift[todo] -= out[0][:, None] * normal  # the left edge out: move right
        shift[todo] += out[1][:, None] * normal  # the right edge out: move left
        # A point the first pass left where it was meets the same lane again in the second, so
        # only the moved ones can change there (in most cycles none is moved).
        todo = todo[np.any(shift[todo] != 0.0, axis=1)]
    shift = shift.reshape(k, steps, 2)
    # Smooth along time (a 0.7 s moving average) and ramp in from the ego's current position.
    width = 7
    padded = np.concatenate([np.repeat(shift[:, :1], width // 2, 1), shift, np.repeat(shift[:, -1:], width // 2, 1)], 1)
    kernel = np.ones(width) / width
    smooth = np.stack([np.stack([np.convolve(padded[i, :, d], kernel, mode="valid") for d in range(2)], -1)
                       for i in range(k)])
    ramp = np.minimum(1.0, DT * np.arange(1, steps + 1) / RAMP_S)[None, :, None]
    shift_ego = smooth * ramp
    # map-frame shift -> ego frame (a rotation only)
    return xy + np.stack([c * shift_ego[..., 0] + s * shift_ego[..., 1], -s * shift_ego[..., 0] + c * shift_ego[..., 1]], -1)


def retime(xy: np.ndarray, heading: np.ndarray, speeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The path of `xy` [T, 2] (from the origin) driven at each of `speeds` [P, T] m/s instead,
    held at its end: positions [P, T, 2] and headings [P, T] [rad], interpolated along the path."""
    path = np.concatenate([np.zeros((1, 2)), xy], 0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    arc = np.minimum(np.cumsum(speeds, axis=-1) * DT, cum[-1]).ravel()
    hd = np.unwrap(np.concatenate([[0.0], heading]))
    shape = np.shape(speeds)
    return (np.stack([np.interp(arc, cum, path[:, 0]), np.interp(arc, cum, path[:, 1])], -1).reshape(*shape, 2),
            np.interp(arc, cum, hd).reshape(shape))


def follow(targets: np.ndarray, ego_speed: float, ego_accel: float, floor: np.ndarray | None = None,
           stop_at: np.ndarray | None = None) -> np.ndarray:
    """[P, T] speeds [m/s] that track each of `targets` [P, T] from the current speed and
    acceleration within FOLLOW_JERK and FOLLOW_ACCEL: what the vehicle can actually do, so a plan
    never asks the tracker for a jump (a learned plan's first step is often off the current speed).
    `floor` [P] m/s^2: a lower bound on the acceleration above FOLLOW_ACCEL's (a braking profile
    brakes no harder than its own rate). `stop_at` [P] m (inf: none): travel after which the
    profile stands; it brakes at the constant rate that stops it there once that rate reaches
    STOP_BRAKE_START, as a driver brakes for a stop line."""
    out = np.empty_like(targets)
    count, horizon = targets.shape
    v = np.full(count, float(ego_speed))
    travelled = np.zeros(count)  # [m]
    stop_at = np.full(count, np.inf) if stop_at is None else np.asarray(stop_at, float)
    low = np.full(count, FOLLOW_ACCEL[0]) if floor is None else np.maximum(np.asarray(floor, float), FOLLOW_ACCEL[0])
    high = FOLLOW_ACCEL[1]
    a = np.full(count, float(np.clip(ego_accel, *FOLLOW_ACCEL)))  # a start below `floor` ramps up to it
    step = FOLLOW_JERK * DT
    stops = bool(np.isfinite(stop_at).any())  # most cycles have no stop line: skip its arithmetic
    for i in range(horizon):  # a loop over time, vectorised over the profiles
        wanted = np.minimum(np.maximum((targets[:, i] - v) / FOLLOW_TAU, low), high)
        if stops:
            left = stop_at - travelled  # [m]
            stopping = -v * v / (2.0 * np.maximum(left, 0.05))  # [m/s^2] the rate that stands there
            # Close to its stop (STOP_HOLD) it never speeds up: a standing vehicle stays standing.
            brake = (stopping <= -STOP_BRAKE_START) | (left <= STOP_HOLD)
            wanted = np.where(brake, np.maximum(np.minimum(wanted, stopping), FOLLOW_ACCEL[0]), wanted)
        a = np.minimum(np.maximum(wanted, a - step), a + step)
        v_next = np.maximum(v + a * DT, 0.0)
        if stops:
            travelled = travelled + 0.5 * (v + v_next) * DT
        v = v_next
        np.maximum(a, 0.0, out=a, where=v == 0.0)  # a standing profile does not roll back
        out[:, i] = v
    return out


def speed_targets(xy: np.ndarray, limit: np.ndarray, ego_speed: float, anchors: dict | None = None,
                  model: np.ndarray | None = None) -> np.ndarray:
    """[len(SPEEDS), T] target speeds [m/s] along one path: the model's own (`model`, or the
    path's own spacing), capped at the limit, and the braking profiles (never faster than the
    model). `anchors`: {profile name: (speed [m/s], age [s])} where a braking profile's target
    falls from (default: the current speed, now)."""
    if model is None:
        seg, _ = path_segments(xy[None])
        model = np.linalg.norm(seg[0], axis=-1) / DT
    t = DT * np.arange(1, len(model) + 1)
    targets = [model, np.minimum(model, limit)]
    for name, decel in zip(SPEEDS[2:], BRAKES):
        speed, age = (anchors or {}).get(name, (ego_speed, 0.0))
        targets.append(np.minimum(model, np.maximum(0.0, speed - decel * (age + t))))
    return np.stack(targets)


def plan_headings(proposals: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """[K, T] headings [rad], ego frame: the model's own (cos, sin) when it gives them. Headings
    from position differences are noise once the plan stands still, and the tracker converts
    every pose to the rear axle along its heading."""
    proposals = np.asarray(proposals, float)
    if proposals.shape[-1] >= 4:
        heading = np.arctan2(proposals[..., 3], proposals[..., 2])
        return np.where(np.isfinite(heading), heading, 0.0)
    seg, heading = path_segments(xy)
    return held_headings(seg, heading)


def candidates(proposals: np.ndarray, drivable: DrivableIndex | None, ego_xy, ego_heading: float,
               ego_speed: float, ego_accel: float = 0.0, anchors: dict | None = None,
               route: RoutePath | None = None, stop_gap: float = np.inf):
    """Every variant of every proposal, and of the route's lane (`route`, at the proposals' median
    speed): positions [N, T, 2], headings [N, T], proposal index [N] (LANE_PROPOSAL for the lane),
    kept on road [N] and speed names [N]. `stop_gap` [m]: the front bumper's distance to a stop
    line that holds the ego (RoutePath.holding_lines), where the non-braking profiles stop."""
    xy, finite = finite_positions(proposals)
    k, steps, _ = xy.shape
    heading = plan_headings(proposals, xy)
    paths = [(xy, heading, np.zeros(k, bool))]
    if drivable is not None and not drivable.empty:
        moved = keep_on_road(xy, drivable, ego_xy, ego_heading)
        # the heading turns by as much as the path does where the shift bends it (steps > 0.3 m)
        turned = np.zeros_like(heading)
        seg_old, hd_old = path_segments(xy)
        seg_new, hd_new = path_segments(moved)
        long_enough = np.minimum(np.linalg.norm(seg_old, axis=-1), np.linalg.norm(seg_new, axis=-1)) > 0.3
        turned[long_enough] = np.angle(np.exp(1j * (hd_new - hd_old)))[long_enough]
        paths.append((moved, heading + turned, np.ones(k, bool)))
    # Every path's speed limits in one query, and every path's speed profiles followed in one loop
    # over time (`follow`, vectorised over profiles): the model's paths as drawn and kept on the
    # road, then the route's lane.
    lane = route.ahead(ego_xy, ego_heading, ego_speed, steps) if route is not None and finite.any() else None
    geometries = np.concatenate([g for g, _, _ in paths] + ([lane[None]] if lane is not None else []))  # [G, T, 2]
    if drivable is not None and not drivable.empty:
        _, _, limit = drivable.lateral_outside(ego_to_map(geometries, ego_xy, ego_heading).reshape(-1, 2))
        limit = limit.reshape(len(geometries), steps)
    else:
        limit = np.full((len(geometries), steps), np.inf)
    # The model's own timing is not a candidate: its first steps are often off the current
    # speed, and the tracker would close that gap at full acceleration. The lane path drives at
    # the proposals' median speed.
    model_speed = [None] * (len(geometries) - (lane is not None))
    if lane is not None:
        model_speed.append(np.median((np.linalg.norm(path_segments(xy)[0], axis=-1) / DT)[finite], axis=0))
    targets = np.concatenate([speed_targets(g, lim, ego_speed, anchors, model=m)
                              for g, lim, m in zip(geometries, limit, model_speed)])
    stop_at = np.where([name in ("model", "limit") for name in SPEEDS], stop_gap - STOP_MARGIN, np.inf)
    speeds = follow(targets, ego_speed, ego_accel, floor=np.tile(PROFILE_FLOOR, len(geometries)),
                    stop_at=np.tile(stop_at, len(geometries)))
    speeds = speeds.reshape(len(geometries), len(SPEEDS), steps)
    headings = [h[i] for _, h, _ in paths for i in range(k)]
    sources = [i for _ in paths for i in range(k)]
    moved_flags = [bool(m[i]) for _, _, m in paths for i in range(k)]
    if lane is not None:
        headings.append(held_headings(*path_segments(lane[None]))[0])
        sources.append(LANE_PROPOSAL)
        moved_flags.append(False)
    out, out_heading, source, on_road, names = [], [], [], [], []
    for geometry, geometry_heading, geometry_speeds, src, moved_flag in zip(geometries, headings, speeds, sources,
                                                                            moved_flags):
        pos, hd = retime(geometry, geometry_heading, geometry_speeds)
        out.append(pos)
        out_heading.append(hd)
        source += [src] * len(SPEEDS)
        on_road += [moved_flag] * len(SPEEDS)
        names += SPEEDS
    return np.concatenate(out), np.concatenate(out_heading), np.array(source), np.array(on_road), tuple(names)


def box_corners(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """[..., 4, 2] the ego box's corners at each pose."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    lon = np.array([1, 1, -1, -1]) * EGO_LENGTH / 2
    lat = np.array([1, -1, -1, 1]) * EGO_WIDTH / 2
    return np.stack([xy[..., None, 0] + c * lon - s * lat, xy[..., None, 1] + s * lon + c * lat], -1)


def held_headings(seg: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Headings [K, T] with a standing step keeping the previous one (0 = the ego's at the start)."""
    moving = np.linalg.norm(seg, axis=-1) > 1e-3
    steps = np.arange(heading.shape[1])
    last_moving = np.maximum.accumulate(np.where(moving, steps, -1), axis=1)  # [K, T] -1: none yet
    held = np.take_along_axis(heading, np.maximum(last_moving, 0), axis=1)
    return np.where(last_moving >= 0, held, 0.0)


def closes_in(xy, heading, speed, predicted: list[tuple], ego_heading: float) -> np.ndarray:
    """[K] whether a candidate, while moving (`speed` [K, H] > CREEP_SPEED), brings its front
    bumper within STANDSTILL_GAP of an agent ahead (`predicted`: the agents' `forecasts` over the
    candidates' times; each agent's own box widened by half the ego's width, so only what is in
    the ego's path counts)."""
    k, steps, _ = xy.shape
    reach = EGO_LENGTH / 2 + STANDSTILL_GAP
    probe = xy + reach * np.stack([np.cos(heading), np.sin(heading)], -1)  # [K, H, 2] gap's far end
    moving = speed > CREEP_SPEED
    close = np.zeros(k, dtype=bool)
    for agent, centre, _, _ in predicted:  # centre [H, 2]
        d = probe - centre[None]
        # beyond the widened box's half diagonal at every step: nothing to check (most agents)
        if not (d[..., 0] ** 2 + d[..., 1] ** 2 <= (agent.length / 2) ** 2
                + (agent.width / 2 + EGO_WIDTH / 2) ** 2 + 0.01).any():
            continue
        angle = agent.heading[-1] - ego_heading
        axis = np.array([np.cos(angle), np.sin(angle)])
        along = np.abs(d @ axis) <= agent.length / 2
        across = np.abs(d @ np.array([-axis[1], axis[0]])) <= agent.width / 2 + EGO_WIDTH / 2
        close |= (along & across & moving).any(axis=1)
    return close


def refine(proposals: np.ndarray, agents: list[AgentHistory], drivable: DrivableIndex | None, ego_xy,
           ego_heading: float, ego_speed: float, ego_accel: float = 0.0,
           previous: RefinedChoice | None = None, static_objects: list[StaticObject] = (),
           route: RoutePath | None = None, signals: Mapping | None = None) -> RefinedChoice:
    """The best variant of the model's proposals ([K, T, >=2], ego frame, 10 Hz) by the metric's terms;
    `previous`: last cycle's choice, whose speed profile gets SAME_SPEED_BONUS; `static_objects`
    are obstacles like the agents (the metric counts hitting one); `route`: the route's lanes, whose
    centreline is one more path (RoutePath); `signals`: {lane id: LIGHT_*}, the route's red and
    yellow lanes become stop lines (RoutePath.signal_stops)."""
    stages = refine_stages(proposals, agents, drivable, ego_xy, ego_heading, ego_speed, ego_accel, previous,
                           static_objects, route, signals)
    while True:
        try:
            next(stages)
        except StopIteration as done:
            return done.value


# refine_stages' stages, in order: each name is yielded before its stage runs.
REFINE_STAGES = ("candidates", "agents", "road", "score")


def refine_stages(proposals: np.ndarray, agents: list[AgentHistory], drivable: DrivableIndex | None, ego_xy,
                  ego_heading: float, ego_speed: float, ego_accel: float = 0.0,
                  previous: RefinedChoice | None = None, static_objects: list[StaticObject] = (),
                  route: RoutePath | None = None, signals: Mapping | None = None):
    """`refine`, one stage at a time: a generator that yields the name of each stage of
    REFINE_STAGES before running it and returns the RefinedChoice (StopIteration.value). The
    planning loop times each stage and stops (closes the generator) before one that would not
    leave it time to fall back to picking a proposal (PlanningLoop._run_stages); every
    other caller runs it to the end through `refine`. No clock in here: where it stops is the
    caller's decision."""
    yield "candidates"
    finite = np.all(np.isfinite(np.asarray(proposals, float)[..., :2]), axis=(1, 2))
    anchors = {name: (float(ego_speed), 0.0) for name in SPEEDS[2:]}
    if previous is not None and previous.brake_anchors and previous.speed[previous.index] in previous.brake_anchors:
        kept = previous.speed[previous.index]
        speed, age = previous.brake_anchors[kept]
        anchors[kept] = (speed, age + DT)  # one planning cycle later
    holding = route.holding_lines(signals, ego_xy, ego_heading, ego_speed) if route is not None else []
    stop_lines = route.stop_objects(holding) if holding else []
    stop_gap = min((s_line - front for s_line, _, front in holding), default=np.inf)  # [m] to the nearest line
    cands, heading, source, on_road, names = candidates(proposals, drivable, ego_xy, ego_heading, ego_speed,
                                                         ego_accel, anchors, route, stop_gap)
    n, steps, _ = cands.shape
    horizon = min(steps, int(round(SCORE_HORIZON_S / DT)))
    yield "agents"
    seg, _ = path_segments(cands)
    # Moving agents as inflated discs (their constant-velocity forecast is a guess; the disc is the
    # margin for it), static objects as their boxes (they stand where they are). Only the scored
    # horizon, and only what can come within reach of some candidate in it.
    near = cands[:, :horizon], seg[:, :horizon], heading[:, :horizon]
    reach = np.linalg.norm(seg[:, :horizon], axis=-1).sum(axis=1).max() + 15.0  # [m]
    lanes = drivable if drivable is not None and not drivable.empty else None
    # Each agent and static object in reach forecast once, for the collision, TTC and gap checks.
    times = DT * np.arange(1, horizon + 1)
    moving_agents = forecasts(within_reach(agents, ego_xy, reach, SCORE_HORIZON_S), ego_xy, ego_heading, times, lanes)
    obstacles = forecasts(standing(static_objects, ego_xy, reach), ego_xy, ego_heading, times)
    lines = forecasts(standing(stop_lines, ego_xy, reach), ego_xy, ego_heading, times)
    statics = obstacles + lines
    collision, first_hit, ttc_bad = agent_checks(*near, [], ego_xy, ego_heading, SCORE_HORIZON_S,
                                                 predicted=moving_agents)
    hit_static, first_static, ttc_static = agent_checks(*near, [], ego_xy, ego_heading, SCORE_HORIZON_S, boxes=True,
                                                        predicted=statics)
    collision, first_hit, ttc_bad = collision | hit_static, np.minimum(first_hit, first_static), ttc_bad | ttc_static
    yield "road"
    worst_outside = np.zeros(n)
    overspeed = np.zeros(n)
    speed = np.linalg.norm(seg, axis=-1)[:, :horizon] / DT  # [m/s]
    if drivable is not None and not drivable.empty:
        corners = box_corners(cands[:, :horizon], heading[:, :horizon])  # [N, H, 4, 2]
        out = drivable.area_outside(ego_to_map(corners, ego_xy, ego_heading).reshape(-1, 2))
        worst_outside = out.reshape(n, -1).max(axis=1)
        _, _, limit = drivable.lateral_outside(ego_to_map(cands[:, :horizon], ego_xy, ego_heading).reshape(-1, 2))
        overspeed = np.maximum(speed - limit.reshape(n, horizon), 0.0).sum(axis=1) * DT  # [m]
    yield "score"
    offroad = worst_outside > CORNER_TOLERANCE
    arc = np.linalg.norm(seg[:, :horizon], axis=-1).sum(axis=1)
    progress = arc / max(arc.max(), 1e-3)
    speed_ok = np.clip(1.0 - overspeed / (2.23 * SCORE_HORIZON_S), 0.0, 1.0)  # the metric's normalisation
    comfort = comfortable(seg, heading, ego_speed, ego_accel)
    valid = np.where(source == LANE_PROPOSAL, True, finite[np.maximum(source, 0)])
    # The standstill gap vetoes like a collision, while some candidate keeps it; where none can
    # (a cut-in closer than the gap), it is left to the collision and TTC terms.
    # (Not to a stop line: the world's expert stops a metre short of it, the gap would hold the ego
    # two metres back.)
    too_close = closes_in(cands[:, :horizon], heading[:, :horizon], speed, moving_agents + obstacles, ego_heading)
    allowed = (~collision) & (~offroad) & valid
    if (allowed & ~too_close).any():
        allowed &= ~too_close
    scores = allowed * (5 * progress + 5 * (~ttc_bad) + 4 * speed_ok + 2 * comfort) / 16
    if previous is not None:
        scores = scores + (scores > 0) * SAME_SPEED_BONUS * (np.array(names) == previous.speed[previous.index])
    index = int(np.argmax(scores)) if scores.max() > 0.0 else least_bad(arc, first_hit, worst_outside, collision, valid)
    terms = {"collision": collision, "offroad": offroad, "too_close": too_close, "ttc_bad": ttc_bad,
             "progress": progress, "speed_ok": speed_ok, "comfort": comfort}
    return RefinedChoice(index, cands, heading, source, on_road, names, scores, anchors, len(stop_lines), terms)

"""Pick one of the model's K proposals with the expert's metrics (PDM-Closed style).

score = collision x drivable x (5 progress + 5 ttc + 2 comfort) / 12, all in the ego frame:
- collision (multiplier): ego footprint (three discs) against each agent predicted at constant
  velocity, and against each of the map's static objects as its box, over the first
  `collision_horizon_s`; as in the metric's at-fault rule (nuPlan), not a moving agent that comes
  into the ego from behind (its centre behind the ego's rear bumper at the first contact): no plan
  can avoid that one, and counting it made every plan that stands "collide" with a cyclist
  closing from behind, so the least bad plan was one that drove away from it, off the end of the
  road (a 10 min rig drive, 2026-12-25);
- drivable (multiplier): every point within the half lane width + 0.3 m of some lane centreline;
- progress (weight 5): arc length, relative to the longest proposal;
- ttc (weight 5): no agent within 0.95 s at constant velocity along the plan;
- comfort (weight 2): finite-difference accelerations and jerk within nuPlan's bounds.
When every proposal scores 0, the least bad one is taken, not the first: a proposal that hits
nothing (it only leaves the road) before one that collides, and of those the one that leaves it
least; of colliding ones the latest first collision (the most room to brake), then the shortest
path. A learned planner that misjudges a stopped car
proposes only colliding plans for a few cycles; the shortest of them is the one that stops.
All vectorised over proposals; a few milliseconds for K = 8.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from ..features.snapshot import AGENT_VEHICLE, AgentHistory, LanePolyline, StaticObject

DT = 0.1  # [s] plan step
EGO_LENGTH, EGO_WIDTH = 4.6, 1.9  # [m]
MOVING_SPEED = 0.05  # [m/s] an agent this fast or faster moves (the metric's STOPPED_SPEED)


@dataclass(frozen=True)
class SelectionResult:
    index: int
    scores: np.ndarray  # [K]
    collision: np.ndarray  # [K] bool
    offroad: np.ndarray  # [K] bool


def _to_ego(points: np.ndarray, ego_xy, ego_heading: float) -> np.ndarray:
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    d = points - np.asarray(ego_xy)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


class DrivableIndex:
    """Lane centrelines resampled every 0.5 m in a k-d tree, with each point's half lane width.

    Built once per map (the map is static), queried every cycle in well under a millisecond.
    """

    SPACING = 0.5  # [m] resampling step; the distance error it adds is at most a quarter of it
    RASTER_RES = 0.2  # [m] cell of the drivable-area raster (refinement): distance error < 0.1 m
    RASTER_MARGIN = 6.0  # [m] resolved around the map; further out reads as this far

    def __init__(self, lanes: list[LanePolyline], areas: list[np.ndarray] = ()):
        points, half = [], []
        for lane in lanes:
            points.append(_densify(np.asarray(lane.centerline, float), self.SPACING))
            half.append(np.full(len(points[-1]), _half_width(lane)))
        self.empty = not points
        if not self.empty:
            self.half_width = np.concatenate(half)
            self.tree = cKDTree(np.concatenate(points))
            self._lanes = lanes
            self._centre_points = points  # per lane, the tree's points in the same order
            self._point_lane = np.concatenate([np.full(len(p), i) for i, p in enumerate(points)])
            self._point_index = np.concatenate([np.arange(len(p)) for p in points])
            # per lane, for along_lane (every cycle, per agent): arc length [m] and left normals
            self._centre_cum = [np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
                                for q in points]
            self._centre_normals = [_left_normals(q) for q in points]
            self._sides: tuple[np.ndarray, ...] | None = None
            self._areas = [np.asarray(a, float) for a in areas]  # extra drivable polygons [m]
            self._raster: tuple[np.ndarray, np.ndarray] | None = None

    LANE_MATCH_M = 2.0  # [m] an agent further from every lane centre than this is not on a lane
    LANE_MATCH_COS = 0.8  # its heading within 37 degrees of the lane's direction

    def along_lane(self, position_map: np.ndarray, heading: float, speed: float, times: np.ndarray) -> np.ndarray | None:
        """[T, 2] map-frame positions of an agent that keeps its speed [m/s] along the lane it is on
        (its lateral offset kept; straight on past the lane's end), at `times` [s]; None when it is
        on no lane. Constant velocity runs an agent on a curve off it: an oncoming car on a 60 m
        curve at 12.7 m/s was forecast across the ego's lane within 4 s (the rig's curvy_road),
        and every candidate through the curve at speed "collided" with it."""
        if self.empty:
            return None
        dist, idx = self.tree.query(np.asarray(position_map, float), k=min(8, self.tree.n))
        direction = np.array([np.cos(heading), np.sin(heading)])
        for d, i in zip(np.atleast_1d(dist), np.atleast_1d(idx)):
            if d > self.LANE_MATCH_M:
                break
            lane, j = self._point_lane[i], self._point_index[i]
            pts = self._centre_points[lane]
            if len(pts) < 2:
                continue
            k = min(j, len(pts) - 2)
            tangent = pts[k + 1] - pts[k]
            tangent = tangent / max(np.linalg.norm(tangent), 1e-9)
            if tangent @ direction < self.LANE_MATCH_COS:
                continue
            offset = (np.asarray(position_map, float) - pts[j]) @ np.array([-tangent[1], tangent[0]])
            cum = self._centre_cum[lane]
            end = pts[-1] - pts[-2]
            end = end / max(np.linalg.norm(end), 1e-9)
            s = cum[j] + speed * np.asarray(times, float)
            inside = np.minimum(s, cum[-1])
            centre = np.stack([np.interp(inside, cum, pts[:, 0]), np.interp(inside, cum, pts[:, 1])], 1)
            centre += (s - inside)[:, None] * end  # past the end: straight on
            normals = self._centre_normals[lane]
            normal = np.stack([np.interp(inside, cum, normals[:, 0]), np.interp(inside, cum, normals[:, 1])], 1)
            return centre + offset * normal
        return None

    def _drivable_raster(self) -> tuple[np.ndarray, np.ndarray]:
        """(origin [2] m, [rows=y, cols=x] distance [m] outside the drivable area, 0 on it).

        The drivable area is what the metric calls it: the union of the lane polygons (left
        boundary, then the right one reversed) and the extra areas. Where two lanes' polygons
        leave a wedge between them (a lane drop's taper, say), the wedge is not drivable, which
        the per-lane lateral test cannot see. Built on first use, once per map: a few hundred
        milliseconds for a scenario's map."""
        if self._raster is None:
            from PIL import Image, ImageDraw

            polygons = list(self._areas)
            for lane in self._lanes:
                left, right = np.asarray(lane.left_boundary, float), np.asarray(lane.right_boundary, float)
                if len(left) < 2 or len(right) < 2:  # no boundaries: the lateral test's lane instead
                    line = np.asarray(lane.centerline, float)
                    left = line + _half_width(lane) * _left_normals(line)
                    right = line - _half_width(lane) * _left_normals(line)
                polygons.append(np.concatenate([left, right[::-1]]))
            points = np.concatenate(polygons)
            origin = points.min(0) - self.RASTER_MARGIN
            size = np.ceil((points.max(0) + self.RASTER_MARGIN - origin) / self.RASTER_RES).astype(int) + 1
            image = Image.new("1", (int(size[0]), int(size[1])), 0)
            draw = ImageDraw.Draw(image)
            for polygon in polygons:
                draw.polygon([tuple(v) for v in (polygon - origin) / self.RASTER_RES], fill=1, outline=1)
            road = np.asarray(image, dtype=bool)
            distance = distance_transform_edt(~road).astype(np.float32) * self.RASTER_RES
            self._raster = (origin, np.minimum(distance, self.RASTER_MARGIN))
        return self._raster

    def prepare(self) -> "DrivableIndex":
        """Build what refinement queries now (a map's raster takes up to a second), so the first
        planning cycle does not pay for it."""
        if not self.empty:
            self._side_arrays()
            self._drivable_raster()
        return self

    def area_outside(self, points_map: np.ndarray) -> np.ndarray:
        """[m] how far each point [..., 2] lies outside the drivable area (0 on it), bilinear."""
        origin, distance = self._drivable_raster()
        q = (np.asarray(points_map, float) - origin) / self.RASTER_RES
        rows, cols = distance.shape
        x = np.clip(q[..., 0], 0.0, cols - 1.001)
        y = np.clip(q[..., 1], 0.0, rows - 1.001)
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        value = (distance[y0, x0] * (1 - fx) * (1 - fy) + distance[y0, x0 + 1] * fx * (1 - fy)
                 + distance[y0 + 1, x0] * (1 - fx) * fy + distance[y0 + 1, x0 + 1] * fx * fy)
        beyond = (q[..., 0] < 0) | (q[..., 1] < 0) | (q[..., 0] > cols - 1) | (q[..., 1] > rows - 1)
        return np.where(beyond, self.RASTER_MARGIN, value)

    def _side_arrays(self) -> tuple[np.ndarray, ...]:
        """Per resampled centreline point: unit left normal [N, 2], the distance to the left and to
        the right boundary [m] there (a lane that narrows is narrower where it narrows), and the
        speed limit [m/s] (inf when unknown). Built on first use: only refinement needs them."""
        if self._sides is None:
            normals, left_half, right_half, limit = [], [], [], []
            for lane, pts in zip(self._lanes, self._centre_points):
                normals.append(_left_normals(pts))
                fallback = _half_width(lane)
                for side, out in ((lane.left_boundary, left_half), (lane.right_boundary, right_half)):
                    boundary = _densify(np.asarray(side, float))
                    out.append(cKDTree(boundary).query(pts)[0] if len(boundary) else np.full(len(pts), fallback))
                limit.append(np.full(len(pts), lane.speed_limit if lane.speed_limit else np.inf))
            self._sides = tuple(np.concatenate(a) for a in (normals, left_half, right_half, limit))
        return self._sides

    def lateral_outside(self, points_map: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """[m] how far each point lies beyond the nearest lane's own boundary on its side (negative:
        inside), that lane's left normal [.., 2] and its speed limit [m/s]."""
        normal, left_half, right_half, limit = self._side_arrays()
        _, index = self.tree.query(points_map, k=1)
        lateral = np.einsum("...i,...i->...", points_map - self.tree.data[index], normal[index])
        outside = np.where(lateral >= 0.0, lateral - left_half[index], -lateral - right_half[index])
        return outside, normal[index], limit[index]

    def outside(self, points_map: np.ndarray) -> np.ndarray:
        """[m] how far each point lies outside the nearest lane (negative: inside)."""
        distance, index = self.tree.query(points_map, k=1)
        return distance - self.half_width[index]


def select_proposal(proposals: np.ndarray, agents: list[AgentHistory], drivable: DrivableIndex | None,
                    ego_xy, ego_heading: float, collision_horizon_s: float = 4.0,
                    static_objects: list[StaticObject] = ()) -> SelectionResult:
    """`proposals`: [K, T, >=2] ego-frame positions at 10 Hz (first step 0.1 s ahead);
    `static_objects` (cones, parked cars: the map's) are obstacles as their own boxes, as in the
    refinement; those no proposal can reach within the horizon are left out before any check."""
    xy, finite = finite_positions(proposals)
    k, steps, _ = xy.shape
    seg, heading = path_segments(xy)
    collision, first_hit, ttc_bad = agent_checks(xy, seg, heading, agents, ego_xy, ego_heading,
                                                 collision_horizon_s)
    horizon = min(steps, int(round(collision_horizon_s / DT)))
    reach = float(np.linalg.norm(seg[:, :horizon], axis=-1).sum(axis=1).max(initial=0.0)) + 15.0  # [m]
    obstacles = standing(static_objects, ego_xy, reach)
    if obstacles:
        hit, first_static, ttc_static = agent_checks(xy, seg, heading, obstacles, ego_xy, ego_heading,
                                                     collision_horizon_s, boxes=True)
        collision, first_hit, ttc_bad = collision | hit, np.minimum(first_hit, first_static), ttc_bad | ttc_static
    offroad = np.zeros(k, dtype=bool)
    worst_outside = np.zeros(k)  # [m] furthest point outside the lanes
    if drivable is not None and not drivable.empty:
        outside = drivable.outside(ego_to_map(xy, ego_xy, ego_heading).reshape(-1, 2)).reshape(k, steps)  # [m]
        offroad = (outside > 0.3).any(axis=1)
        worst_outside = np.maximum(outside.max(axis=1), 0.0)
    arc = np.linalg.norm(seg, axis=-1).sum(axis=1)
    progress = arc / max(arc.max(), 1e-3)
    comfort = comfortable(seg, heading)
    scores = (~collision) * (~offroad) * finite * (5 * progress + 5 * (~ttc_bad) + 2 * comfort) / 12
    if scores.max() > 0.0:
        return SelectionResult(int(np.argmax(scores)), scores, collision, offroad)
    return SelectionResult(least_bad(arc, first_hit, worst_outside, collision, finite), scores, collision, offroad)


def least_bad(arc, first_hit, worst_outside, collision, finite) -> int:
    """Every proposal is out: the least bad one (module docstring). np.lexsort's last key is the primary one."""
    order = np.lexsort((arc, -first_hit, np.where(collision, 0.0, worst_outside), collision, ~finite))
    return int(order[0])


def finite_positions(proposals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[K, T, 2] positions with non-finite values zeroed, and [K] whether a proposal was all finite."""
    xy = np.asarray(proposals, dtype=float)[..., :2]
    finite = np.all(np.isfinite(xy), axis=(1, 2))
    return np.where(np.isfinite(xy), xy, 0.0), finite


def path_segments(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[K, T, 2] steps from the ego (origin) along each plan, and [K, T] their headings [rad]."""
    path = np.concatenate([np.zeros((xy.shape[0], 1, 2)), xy], axis=1)
    seg = np.diff(path, axis=1)
    return seg, np.arctan2(seg[..., 1], seg[..., 0])


def forecasts(agents: list[AgentHistory], ego_xy, ego_heading: float, times: np.ndarray,
              lanes: "DrivableIndex | None" = None) -> list[tuple]:
    """(agent, future [T, 2], velocity [2], direction [T, 2] or None) per valid agent: its future
    positions in the ego frame, its velocity now (ego frame) and, when it was forecast along its
    lane (`lanes` places it on one and it moves over 1 m/s: DrivableIndex.along_lane), its unit
    direction of travel along that path; else the forecast is at constant velocity and the
    direction None. Computed once per cycle and shared by every check that needs them. The constant-velocity
    forecasts are one array operation over all agents: a crowded scene's hundred parked cars,
    one at a time, were a quarter of pick + light refinement (cProfile, crowded_low_speed, 2026-12-25)."""
    valid = [agent for agent in agents if agent.valid[-1]]
    if not valid:
        return []
    last = np.array([agent.xy[-1] for agent in valid], float)  # [A, 2] map frame
    velocity = np.array([agent.velocity[-1] for agent in valid], float)  # [A, 2] m/s, map frame
    pos = _to_ego(last, ego_xy, ego_heading)
    vel = _to_ego(last + velocity, ego_xy, ego_heading) - pos  # [A, 2] m/s, ego frame
    future = pos[:, None, :] + times[None, :, None] * vel[:, None, :]  # [A, T, 2]
    out = [(agent, future[i], vel[i], None) for i, agent in enumerate(valid)]
    if lanes is None:
        return out
    speed = np.sqrt(velocity[:, 0] ** 2 + velocity[:, 1] ** 2)  # [m/s]
    for i in np.flatnonzero(speed > 1.0):
        course = float(np.arctan2(velocity[i, 1], velocity[i, 0]))
        path = lanes.along_lane(last[i], course, float(speed[i]), times)
        if path is not None:
            along = _to_ego(path, ego_xy, ego_heading)
            direction = np.gradient(np.concatenate([pos[i][None], along]), axis=0)[1:]
            direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-9)
            out[i] = (valid[i], along, vel[i], direction)
    return out


def standing(static_objects: list[StaticObject], ego_xy=None, reach: float = np.inf) -> list[AgentHistory]:
    """Static objects (cones, parked cars) as agents that do not move, for the collision checks;
    with `ego_xy`, only those within `reach` [m] of it (box half diagonal included: what
    `within_reach` keeps of them, each still numbered by its place in `static_objects`). Filtered
    before they become agents, since a crowded map has a hundred and a plan reaches a few."""
    indices = range(len(static_objects))
    if ego_xy is not None and static_objects:
        box = np.array([(o.x, o.y, o.length, o.width) for o in static_objects], float)  # [S, 4]
        gap = np.hypot(box[:, 0] - ego_xy[0], box[:, 1] - ego_xy[1]) - 0.5 * np.hypot(box[:, 2], box[:, 3])
        indices = np.flatnonzero(gap <= reach)
    return [_standing_agent(int(i), static_objects[i]) for i in indices]


def _standing_agent(index: int, o: StaticObject) -> AgentHistory:
    return AgentHistory(id=-1 - index, kind=AGENT_VEHICLE, length=o.length, width=o.width,
                        xy=np.array([[o.x, o.y]]), heading=np.array([o.heading]),
                        velocity=np.zeros((1, 2)), valid=np.ones(1, bool))


def within_reach(agents: list[AgentHistory], ego_xy, reach: float, horizon_s: float) -> list[AgentHistory]:
    """The agents whose constant-velocity forecast comes within `reach` [m] of the ego's current
    position within `horizon_s`: no candidate can touch the others in that time."""
    valid = [agent for agent in agents if agent.valid[-1]]
    if not valid:
        return []
    offset = np.array([agent.xy[-1] for agent in valid], float) - np.asarray(ego_xy, float)  # [A, 2]
    velocity = np.array([agent.velocity[-1] for agent in valid], float)
    # closest approach of offset + t * velocity to the origin, t in [0, horizon]
    speed2 = velocity[:, 0] ** 2 + velocity[:, 1] ** 2
    along = -(offset[:, 0] * velocity[:, 0] + offset[:, 1] * velocity[:, 1])
    t = np.where(speed2 < 1e-9, 0.0, np.clip(along / np.maximum(speed2, 1e-9), 0.0, horizon_s))
    closest = offset + t[:, None] * velocity
    size = 0.5 * np.hypot([agent.length for agent in valid], [agent.width for agent in valid])
    inside = np.sqrt(closest[:, 0] ** 2 + closest[:, 1] ** 2) - size <= reach
    return [agent for agent, keep in zip(valid, inside) if keep]


def agent_checks(xy, seg, heading, agents: list[AgentHistory], ego_xy, ego_heading: float,
                 collision_horizon_s: float, boxes: bool = False, lanes: "DrivableIndex | None" = None,
                 predicted: list[tuple] | None = None):
    """Per plan: collision within the horizon, time of the first one [s], and a TTC violation.

    Agents are predicted at constant velocity, or along their lanes with `lanes` (`forecasts`);
    `predicted`: their `forecasts` over the plans' times, already made (then `agents` and `lanes`
    are not used). Three discs cover the ego box. Each agent is a disc too (0.8 of its half
    diagonal), or with `boxes` its own oriented box: a disc is a long car's length wide, so it
    blocks the lane beside a parked one."""
    k, steps, _ = xy.shape
    # Only the horizon is checked, so nothing after it is computed: the pick passes whole 8 s
    # plans, and checking all 80 steps doubled its arithmetic for results that drop the second half.
    horizon = steps = min(steps, int(round(collision_horizon_s / DT)))
    xy, seg, heading = xy[:, :horizon], seg[:, :horizon], heading[:, :horizon]
    offsets = np.array([-EGO_LENGTH / 3, 0.0, EGO_LENGTH / 3])
    discs = xy[:, :, None, :] + offsets[None, None, :, None] * np.stack(
        [np.cos(heading), np.sin(heading)], -1)[:, :, None, :]  # [K, T, 3, 2]
    ego_radius = np.hypot(EGO_LENGTH / 6, EGO_WIDTH / 2)
    times = DT * np.arange(1, horizon + 1)
    collision = np.zeros(k, dtype=bool)
    first_hit = np.full(k, np.inf)  # [s] time of each proposal's first collision
    ttc_bad = np.zeros(k, dtype=bool)
    if predicted is None:
        predicted = forecasts(agents, ego_xy, ego_heading, times, lanes)
    elif predicted and len(predicted[0][1]) > horizon:
        predicted = [(a, f[:horizon], v, None if d is None else d[:horizon]) for a, f, v, d in predicted]
    # Vectorised over agents, in two groups: agents as their own boxes, and agents as discs.
    as_box = [(a, f, v, d) for a, f, v, d in predicted if boxes or d is not None]
    as_disc = [(a, f, v, d) for a, f, v, d in predicted if not (boxes or d is not None)]
    ahead = xy + 0.95 * seg / DT  # TTC: each plan keeps moving at its current velocity for 0.95 s
    for group, gap in ((as_box, _box_gap), (as_disc, _disc_gap)):
        if not group:
            continue
        future = np.stack([f for _, f, _, _ in group])  # [A, T, 2]
        velocity = np.stack([v for _, _, v, _ in group])  # [A, 2] m/s, ego frame
        future_ttc = future + 0.95 * velocity[:, None, :]
        # An agent whose centre stays further from every plan's centre, at the same time, than
        # the two can reach (the ego's discs and radius, the agent's half diagonal or disc) can
        # neither hit a plan nor fail its TTC: both gaps below are at least that distance minus
        # the reach. Dropped here, exactly, before the [A, K, T, 3] arithmetic that most agents
        # in reach of the ego would otherwise go through every cycle.
        half_diagonal = 0.5 * np.hypot([a.length for a, _, _, _ in group], [a.width for a, _, _, _ in group])
        # the disc group's radius is the agent's disc (0.8 of its half diagonal) plus the ego's
        disc_radius = None if gap is _box_gap else ego_radius + half_diagonal * 0.8
        agent_reach = half_diagonal + ego_radius if gap is _box_gap else disc_radius
        slack = 0.01  # [m] on top, for rounding: keeping an agent too many only costs time
        near_hit = (_centre_distance(xy, future) < (agent_reach + EGO_LENGTH / 3 + slack)[:, None, None]).any(axis=(1, 2))
        near_ttc = (_centre_distance(ahead, future_ttc) < (agent_reach + slack)[:, None, None]).any(axis=(1, 2))
        keep = near_hit | near_ttc
        if not keep.any():
            continue
        group = [g for g, k in zip(group, keep) if k]
        future, future_ttc, velocity = future[keep], future_ttc[keep], velocity[keep]
        agents_of = [a for a, _, _, _ in group]
        if gap is _box_gap:
            # Its own box: a static object where it stands, or an agent along its lane (the lane
            # is the forecast's margin; the disc's was for constant velocity's guess, and it asked
            # 3.2 m between centres of an oncoming car and the ego, a lane is 3.5 m).
            axis = np.stack([d if d is not None else
                             np.tile([np.cos(a.heading[-1] - ego_heading), np.sin(a.heading[-1] - ego_heading)],
                                     (steps, 1)) for a, _, _, d in group])  # [A, T, 2]
            size = (np.array([a.length / 2 for a in agents_of]), np.array([a.width / 2 for a in agents_of]))
            radius = ego_radius
        else:
            axis = None
            size = None
            radius = disc_radius[keep]
        dist = gap(discs[None], future[:, None, :, None, :], None if axis is None else axis[:, None, :, None, :],
                   size, radius, 4).min(axis=3)  # [A, K, T]
        hit = dist[:, :, :horizon] < 0.0
        hits = hit.any(axis=2) & ~_from_behind(hit, xy, heading, future, velocity)  # [A, K]
        collision |= hits.any(axis=0)
        first_hit = np.minimum(first_hit, np.where(hits, times[np.argmax(hit, axis=2)], np.inf).min(axis=0))
        ttc = gap(ahead[None], future_ttc[:, None], None if axis is None else axis[:, None], size, radius, 3)
        ttc_bad |= (ttc[:, :, :horizon] < 0.0).any(axis=(0, 2))
    return collision, first_hit, ttc_bad


def _from_behind(hit: np.ndarray, xy: np.ndarray, heading: np.ndarray, future: np.ndarray,
                 velocity: np.ndarray) -> np.ndarray:
    """[A, K] the agent first touches the plan from behind: at the first step of `hit` [A, K, T]
    it moves (MOVING_SPEED) and its centre is behind the ego's rear bumper, along the plan's
    heading then. The metric does not count such a hit against the ego; a static object never
    comes from behind."""
    first = np.argmax(hit, axis=2)  # [A, K] the first contact's step (0 where none: masked by the caller)
    plans = np.arange(xy.shape[0])[None, :]
    rel = future[np.arange(len(future))[:, None], first] - xy[plans, first]  # [A, K, 2]
    h = heading[plans, first]  # [1, K] broadcast against [A, K]
    along = rel[..., 0] * np.cos(h) + rel[..., 1] * np.sin(h)  # [m] agent centre ahead of the ego's
    moving = (np.hypot(velocity[:, 0], velocity[:, 1]) >= MOVING_SPEED)[:, None]  # velocity [A, 2] m/s
    return moving & (along < -EGO_LENGTH / 2)


def _centre_distance(xy: np.ndarray, future: np.ndarray) -> np.ndarray:
    """[A, K, T] m between each plan's position [K, T, 2] and each agent's [A, T, 2] at each time."""
    d = xy[None] - future[:, None]
    return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)


def _per_agent(values, ndim: int) -> np.ndarray:
    """[A] per-agent values shaped to broadcast against [A, ...] arrays of `ndim` dimensions."""
    return np.reshape(values, (-1,) + (1,) * (ndim - 1))


def _box_gap(points, centres, axis, size, radius, ndim: int):
    """[m] from each point to each agent's oriented box (half length, half width `size`), minus the
    ego disc's `radius`; arrays [A, ...] with the agent first."""
    d = points - centres
    u = np.abs((d * axis).sum(-1)) - _per_agent(size[0], ndim)
    v = np.abs(d[..., 0] * -axis[..., 1] + d[..., 1] * axis[..., 0]) - _per_agent(size[1], ndim)
    return np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0)) - radius


def _disc_gap(points, centres, axis, size, radius, ndim: int):
    """[m] from each point to each agent's centre, minus the ego's and the agent's disc radii [A]."""
    return np.linalg.norm(points - centres, axis=-1) - _per_agent(radius, ndim)


def comfortable(seg, heading, ego_speed: float | None = None, ego_accel: float | None = None) -> np.ndarray:
    """[K] finite-difference accelerations, jerk and yaw rate within nuPlan's comfort bounds; from
    the current speed and acceleration when they are given (a jump into the plan counts too)."""
    speed = np.linalg.norm(seg, axis=-1) / DT
    if ego_speed is not None:
        speed = np.concatenate([np.full((len(speed), 1), float(ego_speed)), speed], axis=1)
    accel = np.diff(speed, axis=1) / DT
    if ego_accel is not None:
        accel = np.concatenate([np.full((len(accel), 1), float(ego_accel)), accel], axis=1)
    jerk = np.diff(accel, axis=1) / DT
    yaw_rate = np.diff(np.unwrap(heading, axis=1), axis=1) / DT
    return ((accel.min(axis=1) > -4.05) & (accel.max(axis=1) < 2.4)
            & (np.abs(jerk).max(axis=1) < 4.13) & (np.abs(yaw_rate).max(axis=1) < 0.95))


def ego_to_map(xy: np.ndarray, ego_xy, ego_heading: float) -> np.ndarray:
    """[..., 2] ego-frame points -> map frame."""
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    return np.stack([ego_xy[0] + c * xy[..., 0] - s * xy[..., 1], ego_xy[1] + s * xy[..., 0] + c * xy[..., 1]], -1)


def _half_width(lane: LanePolyline) -> float:
    left, right = np.asarray(lane.left_boundary, float), np.asarray(lane.right_boundary, float)
    if len(left) and len(right):
        # Boundaries may be sampled differently: nearest left point for every right point.
        gap = np.linalg.norm(right[:, None, :] - left[None, :, :], axis=-1).min(axis=1)
        return float(np.median(gap) / 2)
    return 1.75  # [m] half of a 3.5 m lane when the map has no boundaries


def _densify(line: np.ndarray, spacing: float = 0.5) -> np.ndarray:
    """Polyline resampled every `spacing` m [m], so a nearest-point distance is a distance to the line."""
    if len(line) < 2:
        return line
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, cum[-1] + 1e-9, spacing)
    return np.stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])], 1)


def _left_normals(line: np.ndarray) -> np.ndarray:
    """[N, 2] unit normals to the left of a polyline's direction."""
    tangent = np.gradient(line, axis=0) if len(line) > 1 else np.array([[1.0, 0.0]])
    tangent = tangent / np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return np.stack([-tangent[:, 1], tangent[:, 0]], 1)

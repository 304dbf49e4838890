"""Scene snapshot -> model input tensors, and map-frame futures -> training targets.

The layout is Diffusion Planner's (see docs/features.md): ego-centric frame, static shapes, padded
slots exactly zero, and an explicit validity mask per slot so the network never has to guess
occupancy from values. Pure numpy; it runs on every data sample and every planning cycle.

Bump FEATURE_SPEC_VERSION whenever a column, a shape, a range or a selection rule changes: the
exported artifacts carry it and the runtime refuses a mismatch.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from .snapshot import HISTORY_STEPS, SceneSnapshot

FEATURE_SPEC_VERSION = "lap-features-1"

NUM_NEIGHBORS = 32  # agents in the history tensor
NUM_PREDICTED = 10  # M: neighbours whose futures are predicted (the first M of the 32)
NUM_STATIC = 5
NUM_LANES = 70
NUM_ROUTE_LANES = 25
LANE_POINTS = 20
FUTURE_STEPS = 80  # 8 s at 10 Hz
NEIGHBOR_DIM = 11
STATIC_DIM = 10
LANE_DIM = 12
EGO_DIM = 10

MAP_RADIUS = 100.0  # [m] lanes, route lanes: a piece is kept if any point is this close to ego
AGENT_RADIUS = 100.0  # [m] neighbours and static objects, by current position
LANE_PIECE_LENGTH = 30.0  # [m] long lanes are cut into pieces of at most this arc length

# name -> (shape, dtype): every model input, without batch dimension. Masks are True = valid.
FEATURE_SHAPES: dict[str, tuple[tuple[int, ...], str]] = {
    "ego_current_state": ((EGO_DIM,), "float32"),
    "neighbor_agents_past": ((NUM_NEIGHBORS, HISTORY_STEPS, NEIGHBOR_DIM), "float32"),
    "neighbor_agents_mask": ((NUM_NEIGHBORS, HISTORY_STEPS), "bool"),
    "static_objects": ((NUM_STATIC, STATIC_DIM), "float32"),
    "static_objects_mask": ((NUM_STATIC,), "bool"),
    "lanes": ((NUM_LANES, LANE_POINTS, LANE_DIM), "float32"),
    "lanes_mask": ((NUM_LANES,), "bool"),
    "lanes_speed_limit": ((NUM_LANES, 1), "float32"),
    "lanes_has_speed_limit": ((NUM_LANES, 1), "bool"),
    "route_lanes": ((NUM_ROUTE_LANES, LANE_POINTS, LANE_DIM), "float32"),
    "route_lanes_mask": ((NUM_ROUTE_LANES,), "bool"),
}
MODEL_INPUT_KEYS: tuple[str, ...] = tuple(FEATURE_SHAPES)
# Also returned by build_features, not a model input: ids of the 32 neighbour slots, -1 = empty.
NEIGHBOR_IDS_KEY = "neighbor_ids"

TARGET_SHAPES: dict[str, tuple[tuple[int, ...], str]] = {
    "target": ((1 + NUM_PREDICTED, FUTURE_STEPS, 4), "float32"),  # x, y, cos, sin; ego frame
    "target_valid": ((1 + NUM_PREDICTED, FUTURE_STEPS), "bool"),
}


class _Frame:
    """Map frame -> ego frame (x forward, y left)."""

    def __init__(self, x: float, y: float, heading: float):
        self.origin = np.array([x, y], dtype=np.float64)
        self.heading = float(heading)
        c, s = np.cos(heading), np.sin(heading)
        # row-vector convention: p_ego = (p_map - origin) @ rot
        self.rot = np.array([[c, -s], [s, c]], dtype=np.float64)

    def points(self, xy: np.ndarray) -> np.ndarray:
        return (np.asarray(xy, dtype=np.float64) - self.origin) @ self.rot

    def vectors(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v, dtype=np.float64) @ self.rot

    def angles(self, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rel = np.asarray(heading, dtype=np.float64) - self.heading
        return np.cos(rel), np.sin(rel)


def _arc_length(poly: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def _resample(poly: np.ndarray, cum: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], axis=-1)


class _LaneGeometry:
    """One lane cut into pieces of <= LANE_PIECE_LENGTH, resampled to LANE_POINTS points, map frame.

    Independent of the ego, so a map's lanes are cut once (LaneCache) rather than every cycle.
    `center`, `left`, `right`: [P, LANE_POINTS, 2] m (a degenerate boundary is None); `mid`,
    `radius`: each piece's bounding circle [P, 2] m and [P] m, to skip far pieces before the exact
    MAP_RADIUS test.
    """

    __slots__ = ("center", "left", "right", "mid", "radius")

    def __init__(self, lane):
        self.center = None
        center = np.asarray(lane.centerline, dtype=np.float64).reshape(-1, 2)
        if center.shape[0] < 2:
            return
        cum = _arc_length(center)
        length = cum[-1]
        if length < 1e-3:
            return
        n_pieces = max(1, int(np.ceil(length / LANE_PIECE_LENGTH - 1e-9)))
        edges = np.linspace(0.0, length, n_pieces + 1)
        # all piece sample positions at once: [n_pieces, LANE_POINTS] arc lengths
        u = np.linspace(0.0, 1.0, LANE_POINTS)
        s = edges[:-1, None] + (edges[1:] - edges[:-1])[:, None] * u[None, :]
        shape = (n_pieces, LANE_POINTS, 2)
        self.center = _resample(center, cum, s.ravel()).reshape(shape)
        frac = (s / length).ravel()  # boundaries sampled at the same fraction of their length

        def _boundary(b) -> np.ndarray | None:
            b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
            if b.shape[0] < 2:
                return None
            bc = _arc_length(b)
            if bc[-1] < 1e-3:
                return None
            return _resample(b, bc, frac * bc[-1]).reshape(shape)

        self.left = _boundary(lane.left_boundary)
        self.right = _boundary(lane.right_boundary)
        self.mid = self.center.mean(axis=1)
        self.radius = np.sqrt(np.einsum("pki,pki->pk", self.center - self.mid[:, None], self.center - self.mid[:, None]).max(axis=1))



class _MapPieces:
    """Every piece of a map's lanes stacked (map frame), so that one call of build_features finds
    and transforms the pieces near the ego in a few array operations, not a few per lane.

    `lane`: [P] index of each piece's lane in the list it was built from, pieces in lane order and
    then in driving order (the order the features list them in). A missing boundary reads as the
    centreline (its offset is 0).
    """

    def __init__(self, geometries: list[_LaneGeometry]):
        kept = [(i, g) for i, g in enumerate(geometries) if g.center is not None]
        self.empty = not kept
        if self.empty:
            return
        self.lane = np.concatenate([np.full(len(g.center), i) for i, g in kept])
        self.center = np.concatenate([g.center for _, g in kept])
        self.left = np.concatenate([g.center if g.left is None else g.left for _, g in kept])
        self.right = np.concatenate([g.center if g.right is None else g.right for _, g in kept])
        self.has_left = np.concatenate([np.full(len(g.center), g.left is not None) for _, g in kept])
        self.has_right = np.concatenate([np.full(len(g.center), g.right is not None) for _, g in kept])
        self.mid = np.concatenate([g.mid for _, g in kept])
        self.radius = np.concatenate([g.radius for _, g in kept])

    def near(self, frame: _Frame) -> tuple[np.ndarray, np.ndarray]:
        """(lane index [Q], pieces [Q, LANE_POINTS, 8] ego frame: centre x, y, dx, dy, left offset
        x, y, right offset x, y) of the pieces with a point within MAP_RADIUS of the ego."""
        if self.empty:
            return np.zeros(0, int), np.zeros((0, LANE_POINTS, 8))
        gap = np.sqrt(np.einsum("pi,pi->p", self.mid - frame.origin, self.mid - frame.origin)) - self.radius
        maybe = np.flatnonzero(gap <= MAP_RADIUS + 1e-6)  # conservative: the exact test follows
        pts = frame.points(self.center[maybe])
        near = (np.einsum("pki,pki->pk", pts, pts) <= MAP_RADIUS**2).any(axis=1)
        pts, sel = pts[near], maybe[near]
        d = np.diff(pts, axis=1)
        d = np.concatenate([d, d[:, -1:]], axis=1)  # last point repeats the last segment direction
        left = np.where(self.has_left[sel][:, None, None], frame.points(self.left[sel]) - pts, 0.0)
        right = np.where(self.has_right[sel][:, None, None], frame.points(self.right[sel]) - pts, 0.0)
        return self.lane[sel], np.concatenate([pts, d, left, right], axis=-1)


class LaneCache:
    """Lane geometry kept across calls of build_features for one map (the runtime, closed loop).

    Keyed by lane id; an entry is reused only while the lane carries the very same centreline and
    boundary arrays (the objects, not equal copies: the snapshot may be rebuilt every cycle around
    one map, with a new traffic-light state), so a changed map is re-cut, never served stale.
    Holds at most one entry per lane id, and the stack of the last call's lanes (_MapPieces),
    reused while the call's lanes are the same geometries in the same order.
    """

    def __init__(self):
        self._by_id: dict = {}
        self._stack: tuple[list, _MapPieces] | None = None

    def geometry(self, lane) -> _LaneGeometry:
        arrays = (lane.centerline, lane.left_boundary, lane.right_boundary)
        entry = self._by_id.get(lane.id)
        if entry is None or any(a is not b for a, b in zip(entry[0], arrays)):
            entry = (arrays, _LaneGeometry(lane))
            self._by_id[lane.id] = entry
        return entry[1]

    def pieces(self, lanes) -> _MapPieces:
        geometries = [self.geometry(lane) for lane in lanes]
        if self._stack is None or len(self._stack[0]) != len(geometries) or any(
                a is not b for a, b in zip(self._stack[0], geometries)):
            self._stack = (geometries, _MapPieces(geometries))
        return self._stack[1]


_LIGHT_ONEHOT = np.eye(4, dtype=np.float64)


def _fill_lanes(items: list[tuple[np.ndarray, int]], n: int):
    feats = np.zeros((n, LANE_POINTS, LANE_DIM), dtype=np.float32)
    mask = np.zeros((n,), dtype=bool)
    for i, (piece, light) in enumerate(items[:n]):
        feats[i, :, :8] = piece
        feats[i, :, 8:] = _LIGHT_ONEHOT[int(light) if 0 <= int(light) < 4 else 0]
        mask[i] = True
    return feats, mask


def build_features(snapshot: SceneSnapshot, lane_cache: LaneCache | None = None) -> dict[str, np.ndarray]:
    """Model input tensors (no batch dimension) for one scene; see FEATURE_SHAPES.

    lane_cache: give the same LaneCache on every call for one map (a planning loop) and each lane
    is cut and resampled once instead of every call; the tensors are the same either way.

    Also returns NEIGHBOR_IDS_KEY: the agent id in each of the 32 neighbour slots (nearest first,
    -1 for an empty slot). The first NUM_PREDICTED of them are the agents build_targets predicts.
    """
    ego = snapshot.ego
    frame = _Frame(ego.x, ego.y, ego.heading)
    out: dict[str, np.ndarray] = {}

    out["ego_current_state"] = np.array(
        [0.0, 0.0, 1.0, 0.0, ego.vx, ego.vy, ego.ax, ego.ay, ego.steer, ego.yaw_rate], dtype=np.float32
    )

    # ---- neighbours: valid now, within range, nearest first
    neigh = np.zeros((NUM_NEIGHBORS, HISTORY_STEPS, NEIGHBOR_DIM), dtype=np.float32)
    neigh_mask = np.zeros((NUM_NEIGHBORS, HISTORY_STEPS), dtype=bool)
    neigh_ids = np.full((NUM_NEIGHBORS,), -1, dtype=np.int64)
    cands = []
    for a in snapshot.agents:
        valid = np.asarray(a.valid, dtype=bool).reshape(-1)
        if valid.shape[0] != HISTORY_STEPS or not valid[-1]:
            continue
        d2 = float(np.sum((np.asarray(a.xy[-1], dtype=np.float64) - frame.origin) ** 2))
        if d2 <= AGENT_RADIUS**2:
            cands.append((d2, a.id, a))
    cands.sort(key=lambda c: (c[0], str(c[1])))  # ties broken by id: deterministic
    for i, (_, _, a) in enumerate(cands[:NUM_NEIGHBORS]):
        valid = np.asarray(a.valid, dtype=bool).reshape(-1)
        xy = frame.points(np.asarray(a.xy, dtype=np.float64).reshape(HISTORY_STEPS, 2))
        c, s = frame.angles(np.asarray(a.heading, dtype=np.float64).reshape(HISTORY_STEPS))
        v = frame.vectors(np.asarray(a.velocity, dtype=np.float64).reshape(HISTORY_STEPS, 2))
        row = np.zeros((HISTORY_STEPS, NEIGHBOR_DIM), dtype=np.float64)
        row[:, 0:2] = xy
        row[:, 2] = c
        row[:, 3] = s
        row[:, 4:6] = v
        row[:, 6] = a.width
        row[:, 7] = a.length
        row[:, 8 + int(a.kind) if 0 <= int(a.kind) < 3 else 8] = 1.0
        row[~valid] = 0.0
        neigh[i] = row
        neigh_mask[i] = valid
        neigh_ids[i] = int(a.id)
    out["neighbor_agents_past"] = neigh
    out["neighbor_agents_mask"] = neigh_mask

    # ---- static objects: nearest first
    static = np.zeros((NUM_STATIC, STATIC_DIM), dtype=np.float32)
    static_mask = np.zeros((NUM_STATIC,), dtype=bool)
    objs = []
    for o in snapshot.static_objects:
        d2 = (o.x - ego.x) ** 2 + (o.y - ego.y) ** 2
        if d2 <= AGENT_RADIUS**2:
            objs.append((d2, o))
    objs.sort(key=lambda c: c[0])
    for i, (_, o) in enumerate(objs[:NUM_STATIC]):
        p = frame.points(np.array([o.x, o.y]))
        c, s = frame.angles(np.array(o.heading))
        static[i, :6] = [p[0], p[1], c, s, o.width, o.length]
        static[i, 6 + (int(o.kind) if 0 <= int(o.kind) < 4 else 3)] = 1.0
        static_mask[i] = True
    out["static_objects"] = static
    out["static_objects_mask"] = static_mask

    # ---- lanes: pieces within range, nearest first
    map_lanes = list(snapshot.lanes)
    stack = (lane_cache.pieces(map_lanes) if lane_cache is not None
             else _MapPieces([_LaneGeometry(lane) for lane in map_lanes]))
    piece_lane, pieces = stack.near(frame)  # [Q], [Q, LANE_POINTS, 8], in lane order
    d2 = np.einsum("qki,qki->qk", pieces[..., :2], pieces[..., :2]).min(axis=1)
    by_id = {lane.id: lane for lane in map_lanes}
    pieces_of: dict = {lane.id: [] for lane in map_lanes}  # lane id -> its pieces near the ego (route)
    for i, piece in zip(piece_lane.tolist(), pieces):
        pieces_of[map_lanes[i].id].append(piece)
    # nearest first; a stable sort keeps lane order, then driving order, among equal distances
    lane_items = [(d2[q], pieces[q], map_lanes[piece_lane[q]].traffic_light, map_lanes[piece_lane[q]].speed_limit)
                  for q in np.argsort(d2, kind="stable")]
    lanes, lanes_mask = _fill_lanes([(p, l) for _, p, l, _ in lane_items], NUM_LANES)
    speed = np.zeros((NUM_LANES, 1), dtype=np.float32)
    has_speed = np.zeros((NUM_LANES, 1), dtype=bool)
    for i, (_, _, _, lim) in enumerate(lane_items[:NUM_LANES]):
        if lim is not None:
            speed[i, 0] = lim
            has_speed[i, 0] = True
    out["lanes"] = lanes
    out["lanes_mask"] = lanes_mask
    out["lanes_speed_limit"] = speed
    out["lanes_has_speed_limit"] = has_speed

    # ---- route lanes: pieces of the route's lanes within range, in driving order
    route_items = []
    for lid in snapshot.route_lane_ids:
        lane = by_id.get(lid)
        if lane is None:
            continue
        route_items.extend((p, lane.traffic_light) for p in pieces_of[lid])
    route, route_mask = _fill_lanes(route_items, NUM_ROUTE_LANES)
    out["route_lanes"] = route
    out["route_lanes_mask"] = route_mask

    out[NEIGHBOR_IDS_KEY] = neigh_ids
    return out


def build_targets(
    ego_pose: Sequence[float],
    ego_future: np.ndarray,
    neighbor_ids: np.ndarray,
    agent_futures: Mapping[int, np.ndarray],
) -> dict[str, np.ndarray]:
    """Map-frame futures -> the (1+M)x80x4 ego-frame target (x, y, cos, sin) with validity.

    ego_pose: (x, y, heading) of the ego now, map frame (the frame build_features used).
    ego_future: [80, 3] x, y, heading at t = 0.1 ... 8.0 s, map frame.
    neighbor_ids: build_features(...)[NEIGHBOR_IDS_KEY]; its first M slots are the targets.
    agent_futures: id -> [80, 3] x, y, heading; a row with any NaN is an invalid step (the agent
        left the scene); a missing id means no future at all.
    """
    frame = _Frame(float(ego_pose[0]), float(ego_pose[1]), float(ego_pose[2]))
    target = np.zeros((1 + NUM_PREDICTED, FUTURE_STEPS, 4), dtype=np.float32)
    valid = np.zeros((1 + NUM_PREDICTED, FUTURE_STEPS), dtype=bool)

    def _put(i: int, fut) -> None:
        f = np.asarray(fut, dtype=np.float64).reshape(FUTURE_STEPS, 3)
        ok = np.isfinite(f).all(axis=1)
        f = np.where(ok[:, None], f, 0.0)
        xy = frame.points(f[:, :2])
        c, s = frame.angles(f[:, 2])
        row = np.stack([xy[:, 0], xy[:, 1], c, s], axis=-1)
        row[~ok] = 0.0
        target[i] = row
        valid[i] = ok

    _put(0, ego_future)
    ids = np.asarray(neighbor_ids).reshape(-1)
    for j in range(min(NUM_PREDICTED, ids.shape[0])):
        aid = int(ids[j])
        if aid < 0 or aid not in agent_futures:
            continue
        _put(1 + j, agent_futures[aid])
    return {"target": target, "target_valid": valid}

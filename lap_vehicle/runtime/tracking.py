"""Multi-object tracker: filterpy Kalman filters, gating, global-nearest-neighbour association.

Each track is a constant-velocity Kalman filter over [x, y, vx, vy] in the map frame.
Detections arrive in the ego frame (what a sensor measures) and are moved to the map frame with
the ego pose of the same instant, which is the ego-motion compensation: a parked car stays put in
the map while the ego drives past it.

Per sensor cycle: predict every track to the measurement time, gate each track/detection pair by
the Mahalanobis distance of the position innovation, solve the assignment with the Hungarian
method (scipy), update matched tracks, count misses, start tentative tracks from unmatched
detections. A track is confirmed after `confirm_hits` hits, coasts (predict only) while missed,
and is deleted after `delete_misses` consecutive misses (`tentative_delete_misses` before it is
confirmed, so clutter dies fast).

Histories are resampled on the model's 10 Hz grid ending at the query time, so the neighbour
tensor sees what the training data showed: 21 steps, oldest first, with validity.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from ..features.snapshot import (AGENT_BICYCLE, AGENT_PEDESTRIAN, AGENT_VEHICLE, HISTORY_DT,
                                 HISTORY_STEPS, AgentHistory)

# Sensor classes on the bus (OBJECT_EXTENDED.CLASS) → model agent kinds.
CLASS_TO_KIND = {1: AGENT_VEHICLE, 2: AGENT_PEDESTRIAN, 3: AGENT_BICYCLE}
CLASS_STATIC = 4

_GATE_CHI2_2DOF_999 = 13.82  # 99.9 % of a true 2-D position innovation falls inside


@dataclass
class Detection:
    """One object of one sensor cycle, in the map frame."""

    x: float  # [m]
    y: float  # [m]
    vx: float  # [m/s] over ground
    vy: float  # [m/s]
    heading: float  # [rad]
    length: float  # [m]
    width: float  # [m]
    object_class: int = 1  # bus CLASS value


def detections_from_ego_frame(objects, ego_x: float, ego_y: float, ego_heading: float):
    """Ego-frame objects (x fwd, y left, velocity over ground in the ego frame) → map frame.

    `objects` is an iterable of dicts with the bus signal names X, Y, VX, VY, HEADING, LENGTH,
    WIDTH, CLASS.
    """
    c, s = math.cos(ego_heading), math.sin(ego_heading)
    out = []
    for obj in objects:
        x, y, vx, vy = obj["X"], obj["Y"], obj["VX"], obj["VY"]
        out.append(Detection(
            x=ego_x + c * x - s * y, y=ego_y + s * x + c * y,
            vx=c * vx - s * vy, vy=s * vx + c * vy,
            heading=_wrap(ego_heading + obj["HEADING"]),
            length=obj["LENGTH"], width=obj["WIDTH"], object_class=int(obj["CLASS"])))
    return out


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass
class TrackerConfig:
    position_noise: float = 0.3  # [m] 1-sigma measurement noise of x, y
    velocity_noise: float = 0.5  # [m/s] 1-sigma measurement noise of vx, vy
    accel_noise: float = 2.0  # [m/s^2] white-acceleration process noise (manoeuvres)
    gate_chi2: float = _GATE_CHI2_2DOF_999
    max_gate_distance: float = 6.0  # [m] hard cap, so a coasting track's growing P cannot grab everything
    confirm_hits: int = 3
    delete_misses: int = 25  # 1.25 s at 20 Hz: coasts through a 1 s sensor dropout
    tentative_delete_misses: int = 2
    history_keep_s: float = 2.5  # [s] of posteriors kept per track for resampling


@dataclass
class Track:
    id: int
    kf: KalmanFilter
    object_class: int
    length: float
    width: float
    heading: float
    born: float
    hits: int = 1
    misses: int = 0
    confirmed: bool = False
    last_time: float = 0.0
    history: deque = field(default_factory=deque)  # (t, x, y, vx, vy, heading)

    @property
    def state(self) -> np.ndarray:
        return self.kf.x[:, 0]


class MultiObjectTracker:
    def __init__(self, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        self.tracks: list[Track] = []
        self._next_id = 1
        self.time: float | None = None
        self.births = 0
        self.deletions = 0
        self._motion_cache: tuple | None = None  # (dt [s], F, Q)

    # --- filter construction -----------------------------------------------------------------
    def _new_filter(self, det: Detection) -> KalmanFilter:
        cfg = self.config
        kf = KalmanFilter(dim_x=4, dim_z=4)
        kf.x = np.array([[det.x], [det.y], [det.vx], [det.vy]])
        kf.H = np.eye(4)
        kf.R = np.diag([cfg.position_noise ** 2] * 2 + [cfg.velocity_noise ** 2] * 2)
        kf.P = np.diag([cfg.position_noise ** 2] * 2 + [(2 * cfg.velocity_noise) ** 2] * 2)
        return kf

    def _motion(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(F, Q) of the constant-velocity model over `dt` [s]; every track of a cycle shares
        them (filterpy only reads them), so they are built once per cycle, not once per track."""
        if self._motion_cache is None or self._motion_cache[0] != dt:
            q = self.config.accel_noise ** 2
            F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
            # Discrete white-noise acceleration, per axis [[dt^4/4, dt^3/2], [dt^3/2, dt^2]].
            a, b, c = dt ** 4 / 4 * q, dt ** 3 / 2 * q, dt ** 2 * q
            Q = np.array([[a, 0, b, 0], [0, a, 0, b], [b, 0, c, 0], [0, b, 0, c]])
            self._motion_cache = (dt, F, Q)
        return self._motion_cache[1], self._motion_cache[2]

    def _set_motion(self, kf: KalmanFilter, dt: float) -> None:
        kf.F, kf.Q = self._motion(dt)

    # --- one sensor cycle --------------------------------------------------------------------
    def step(self, t: float, detections: list[Detection]) -> None:
        """Predict to time `t` [s], associate `detections` (map frame) and update."""
        if self.time is not None and t < self.time:
            return  # an out-of-order cycle is dropped; the caller counts it
        dt = 0.0 if self.time is None else t - self.time
        self.time = t
        for track in self.tracks:
            if dt > 0:
                self._set_motion(track.kf, dt)
                track.kf.predict()
        matches, unmatched_tracks, unmatched_dets = self._associate(detections)
        for ti, di in matches:
            self._update(self.tracks[ti], detections[di], t)
        for ti in unmatched_tracks:
            track = self.tracks[ti]
            track.misses += 1
            track.hits = track.hits if track.confirmed else 0
        survivors = []
        for track in self.tracks:
            limit = self.config.delete_misses if track.confirmed else self.config.tentative_delete_misses
            if track.misses >= limit:
                self.deletions += 1
            else:
                survivors.append(track)
        self.tracks = survivors
        for di in unmatched_dets:
            self._birth(detections[di], t)

    def _associate(self, detections):
        n_tracks, n_dets = len(self.tracks), len(detections)
        if n_tracks == 0 or n_dets == 0:
            return [], list(range(n_tracks)), list(range(n_dets))
        cfg = self.config
        det_xy = np.array([[d.x, d.y] for d in detections])  # [D, 2]
        # All track/detection pairs at once: position innovation covariance S = P + R per track.
        s_pos = np.stack([t.kf.P[:2, :2] + t.kf.R[:2, :2] for t in self.tracks])  # [T, 2, 2]
        s_inv = np.linalg.inv(s_pos)
        innovation = det_xy[None, :, :] - np.stack([t.kf.x[:2, 0] for t in self.tracks])[:, None, :]  # [T, D, 2]
        d2 = np.einsum("tni,tij,tnj->tn", innovation, s_inv, innovation)  # squared Mahalanobis distance
        euclid = np.hypot(innovation[..., 0], innovation[..., 1])  # [m]
        inside = (d2 <= cfg.gate_chi2) & (euclid <= cfg.max_gate_distance)
        cost = np.where(inside, d2, 1e6)
        rows, cols = linear_sum_assignment(cost)
        matches = [(r, c) for r, c in zip(rows, cols) if cost[r, c] < 1e6]
        matched_t = {r for r, _ in matches}
        matched_d = {c for _, c in matches}
        return (matches, [i for i in range(n_tracks) if i not in matched_t],
                [j for j in range(n_dets) if j not in matched_d])

    def _update(self, track: Track, det: Detection, t: float) -> None:
        track.kf.update(np.array([[det.x], [det.y], [det.vx], [det.vy]]))
        track.hits += 1
        track.misses = 0
        if track.hits >= self.config.confirm_hits:
            track.confirmed = True
        # Sizes change slowly and are noisy: a running mean, as a track's sizes are one object's.
        track.length += 0.2 * (det.length - track.length)
        track.width += 0.2 * (det.width - track.width)
        track.object_class = det.object_class
        speed = math.hypot(track.state[2], track.state[3])
        # Heading from velocity when moving (robust), from the sensor when nearly stopped.
        track.heading = math.atan2(track.state[3], track.state[2]) if speed > 1.0 else det.heading
        self._remember(track, t)

    def _birth(self, det: Detection, t: float) -> None:
        track = Track(id=self._next_id, kf=self._new_filter(det), object_class=det.object_class,
                      length=det.length, width=det.width, heading=det.heading, born=t)
        self._next_id += 1
        self.births += 1
        if self.config.confirm_hits <= 1:
            track.confirmed = True
        self._remember(track, t)
        self.tracks.append(track)

    def _remember(self, track: Track, t: float) -> None:
        x, y, vx, vy = track.state
        track.last_time = t
        track.history.append((t, x, y, vx, vy, track.heading))
        while track.history and track.history[0][0] < t - self.config.history_keep_s:
            track.history.popleft()

    # --- outputs -----------------------------------------------------------------------------
    def confirmed_tracks(self) -> list[Track]:
        return [t for t in self.tracks if t.confirmed]

    def agent_histories(self, now: float) -> list[AgentHistory]:
        """Confirmed, non-static tracks as 21-step 10 Hz histories ending at `now`.

        Steps before the track's first measurement are invalid. The current step is the track
        predicted to `now` at constant velocity (coasting tracks included).
        """
        grid = now - HISTORY_DT * np.arange(HISTORY_STEPS - 1, -1, -1)
        out = []
        for track in self.confirmed_tracks():
            if track.object_class == CLASS_STATIC:
                continue
            hist = np.array(track.history)  # [K, 6]
            times = hist[:, 0]
            xy = np.zeros((HISTORY_STEPS, 2))
            vel = np.zeros((HISTORY_STEPS, 2))
            heading = np.zeros(HISTORY_STEPS)
            valid = grid >= times[0] - 1e-6
            for axis in range(2):
                vel[:, axis] = np.interp(grid, times, hist[:, 3 + axis])
                xy[:, axis] = np.interp(grid, times, hist[:, 1 + axis])
            # Past the last measurement, extrapolate at constant velocity (coasting).
            ahead = grid > times[-1]
            xy[ahead] = hist[-1, 1:3] + np.outer(grid[ahead] - times[-1], hist[-1, 3:5])
            heading[:] = np.interp(grid, times, np.unwrap(hist[:, 5]))
            xy[~valid] = 0.0
            vel[~valid] = 0.0
            heading[~valid] = 0.0
            out.append(AgentHistory(id=track.id, kind=CLASS_TO_KIND.get(track.object_class, AGENT_VEHICLE),
                                    length=track.length, width=track.width, xy=xy, heading=heading,
                                    velocity=vel, valid=valid))
        return out

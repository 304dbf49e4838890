"""Ego vehicle: kinematic bicycle and a trajectory tracker (pure pursuit + feed-forward speed law).

The tracker reads the reference's speed and acceleration from a least-squares fit over its first
second, as nuPlan's LQR tracker fits its velocity profile, not from finite differences of the
first points. Differencing 0.1 s apart turns a learned plan's few centimetres of waypoint noise
into metres per second squared of commanded acceleration, and the brake's faster jerk limit
turns that zero-mean noise into net braking: a replanned 8 m/s reference with 4 cm of noise
used to bring the ego from 7.5 m/s to a stop within 3 s (tests/world/test_sim.py).

Both are vectorised over a batch so the expert can simulate all its proposals at once with the
same model the closed-loop simulator uses for the ego.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .geometry import wrap

WHEELBASE = 2.9  # [m]
MAX_STEER = 0.6  # [rad] road-wheel
MAX_STEER_RATE = 0.8  # [rad/s]
A_MIN = -7.0  # [m/s^2] emergency braking capability
A_MAX = 3.0  # [m/s^2]
JERK_MAX = 6.0  # [m/s^3] actuator jerk limit (brake jerk is allowed higher, see step)
LOOKAHEAD_T = 1.0  # [s] longitudinal reference horizon of the tracker
FIT_T = 1.0  # [s] window of the tracker's least-squares fit of reference speed and acceleration


@dataclass
class EgoState:
    x: np.ndarray
    y: np.ndarray
    hd: np.ndarray
    v: np.ndarray  # [m/s]
    a: np.ndarray  # [m/s^2]
    steer: np.ndarray  # [rad]

    @staticmethod
    def make(x, y, hd, v, a=0.0, steer=0.0, batch: int | None = None) -> "EgoState":
        arrs = [np.atleast_1d(np.asarray(q, dtype=float)) for q in (x, y, hd, v, a, steer)]
        if batch is not None:
            arrs = [np.broadcast_to(q, (batch,)).copy() for q in arrs]
        return EgoState(*arrs)

    def copy(self) -> "EgoState":
        return EgoState(self.x.copy(), self.y.copy(), self.hd.copy(), self.v.copy(), self.a.copy(), self.steer.copy())

    @property
    def yaw_rate(self):
        return self.v * np.tan(self.steer) / WHEELBASE


def bicycle_step(st: EgoState, a_cmd, kappa_cmd, dt: float) -> EgoState:
    """One step of the kinematic bicycle (rear-axle reference) with actuator limits."""
    mn, mx = np.minimum, np.maximum  # (np.clip is several times slower on small arrays)
    a_cmd = mn(mx(a_cmd, A_MIN), A_MAX)
    # jerk limit; braking may build up faster (as a real brake system does)
    da = mn(mx(a_cmd - st.a, -3.0 * JERK_MAX * dt), JERK_MAX * dt)
    a = st.a + da
    d_cmd = mn(mx(np.arctan(kappa_cmd * WHEELBASE), -MAX_STEER), MAX_STEER)
    steer = st.steer + mn(mx(d_cmd - st.steer, -MAX_STEER_RATE * dt), MAX_STEER_RATE * dt)
    v0 = st.v
    v1 = np.maximum(0.0, v0 + a * dt)
    # when stopping inside the step, the effective acceleration is smaller
    a_eff = (v1 - v0) / dt
    ds = 0.5 * (v0 + v1) * dt
    kappa = np.tan(steer) / WHEELBASE
    dh = kappa * ds
    hm = st.hd + 0.5 * dh
    x = st.x + ds * np.cos(hm)
    y = st.y + ds * np.sin(hm)
    hd = st.hd + dh
    hd = np.where(np.abs(hd) > np.pi, wrap(hd), hd)
    return EgoState(x, y, hd, v1, np.where(v1 <= 0.0, np.maximum(a_eff, a), a), steer)


@functools.lru_cache(maxsize=8)
def _quadratic_fit(n: int, dt: float) -> np.ndarray:
    """[3, n] least-squares operator: positions at t = dt..n dt -> (c0, c1, c2) of c0 + c1 t + c2 t^2."""
    t = dt * np.arange(1, n + 1)
    design = np.stack([np.ones(n), t, t * t], axis=1)
    return np.linalg.pinv(design)


def track(st: EgoState, ref: np.ndarray, dt: float = 0.1):
    """Tracker commands for reference poses ref [B, N, 3] at t+dt, t+2dt, ... (map frame).

    Longitudinal: reach the reference point LOOKAHEAD_T ahead with constant acceleration,
    a = 2 (s_h - v T) / T^2 (a critically-damped-ish PD on along-track position and speed).
    Lateral: pure pursuit to the first reference point at least L_d = max(4, 0.9 v) m away,
    extended along the last heading when the reference is shorter (stopping).
    """
    ref = np.asarray(ref, dtype=float)
    if ref.ndim == 2:
        ref = ref[None]
    B, N, _ = ref.shape
    c, s = np.cos(st.hd), np.sin(st.hd)
    h = min(int(round(LOOKAHEAD_T / dt)), N) - 1
    T = (h + 1) * dt
    dx = ref[:, :, 0] - st.x[:, None]
    dy = ref[:, :, 1] - st.y[:, None]
    xl = dx * c[:, None] + dy * s[:, None]
    yl = -dx * s[:, None] + dy * c[:, None]
    # feed-forward speed/acceleration of the reference plus feedback on speed and position:
    # a replanning planner (reference starts at the current state) is followed without lag
    if N >= 3:
        # along-track distance of the reference points: the first one's projection, then the
        # steps projected on the reference heading (signed, so a noisy standing plan stays put)
        n = min(max(int(round(FIT_T / dt)), 3), N)
        window = ref[:, :n]
        hd_ref = window[:, :-1, 2]
        seg = np.diff(window[:, :, 0], axis=1) * np.cos(hd_ref) + np.diff(window[:, :, 1], axis=1) * np.sin(hd_ref)  # [B, n-1] m
        s_ref = xl[:, :1] + np.concatenate([np.zeros((B, 1)), np.cumsum(seg, axis=1)], axis=1)
        c0, c1, c2 = _quadratic_fit(n, dt) @ s_ref.T  # s(t) = c0 + c1 t + c2 t^2, t from now
        v_ref = c1 + 3.0 * c2 * dt  # [m/s] reference speed around t + 1.5 dt
        a_ref = 2.0 * c2  # [m/s^2]
        s_first = c0 + c1 * dt + c2 * dt * dt  # [m] fitted position of the first point (t + dt)
        e_s = s_first - 0.5 * (st.v + v_ref) * dt  # [m] along-track error of the first point
        a_cmd = a_ref + 1.0 * (v_ref - st.v) + 0.5 * e_s
        # if the reference jumps (not consistent with the state), fall back to the position law
        far = np.abs(e_s) > 2.0
        a_cmd = np.where(far, 2.0 * (xl[:, h] - st.v * T) / (T * T), a_cmd)
    else:
        a_cmd = 2.0 * (xl[:, h] - st.v * T) / (T * T)
    # pure pursuit on the rear axle
    Ld = np.maximum(4.0, 0.9 * st.v)
    dist = np.hypot(xl, yl)
    far = (dist >= Ld[:, None]) & (xl > 0.5)
    has = far.any(axis=1)
    j = np.argmax(far, axis=1)
    r = np.arange(B)
    tx, ty = xl[r, j], yl[r, j]
    # fallback: extend the final pose
    eh = ref[:, -1, 2] - st.hd
    ex = xl[:, -1] + (Ld) * np.cos(eh)
    ey = yl[:, -1] + (Ld) * np.sin(eh)
    tx = np.where(has, tx, ex)
    ty = np.where(has, ty, ey)
    L2 = np.maximum(tx * tx + ty * ty, 1.0)
    kappa = 2.0 * ty / L2
    return a_cmd, kappa


def simulate_tracking(st: EgoState, ref: np.ndarray, steps: int, dt: float = 0.1):
    """Roll the tracker + bicycle for `steps` along a fixed reference (used for what-if checks)."""
    ref = np.asarray(ref, dtype=float)
    if ref.ndim == 2:
        ref = ref[None]
    out = []
    cur = st.copy()
    for k in range(steps):
        r = ref[:, k:]
        if r.shape[1] < 2:
            r = ref[:, -2:]
        a, kap = track(cur, r, dt)
        cur = bicycle_step(cur, a, kap, dt)
        out.append(cur)
    return out

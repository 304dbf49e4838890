"""Jerk-limited smoothing of a planned trajectory with ruckig.

The model's plan is 80 poses at 10 Hz. The vehicle needs a trajectory it can follow within its
comfort and actuator limits, so the plan is re-timed on a fixed step by two online ruckig DOFs:

- longitudinal: the acceleration, in ruckig's position interface, its "velocity" the jerk. The
  target is the plan's acceleration a step ahead plus a critically damped feedback on the plan's
  speed and position, bounded so that releasing the acceleration at the jerk limit ends at the
  speed cap, and the brake at standstill; ruckig bounds the jerk, speed and position are
  integrated from it (no reverse: v >= 0). Tracking the plan's speed in ruckig's velocity
  interface instead was time-optimal and one step ahead: the slightest mismatch between the
  plan and the current state sent the acceleration the wrong way first, and re-planned every
  0.1 s from the commanded state a braking plan never got the command past its first value.
- lateral: curvature kappa, in ruckig's position interface, its "velocity" the curvature rate
  [1/(m s)] and its "acceleration" the curvature acceleration. The curvature target is the
  plan's curvature a little ahead plus a path-following feedback on the smoothed pose's lateral
  and heading error to the plan's path (`PathFollower`), clipped to the speed-dependent bound
  a_lat_max / v^2; the speed is in turn capped by sqrt(a_lat_max / |kappa|).

Curvature alone cannot say where a path starts pointing: a plan whose first metres point 3
degrees left of the ego's heading has the same curvature profile as one pointing straight ahead.
Without the feedback that offset was dropped on every replanning, and on the rig the ego drifted
off a curve while every plan pointed back to the lane (curvy_road, 2026-12-17: 0.3 m off the plan
0.3 s after planning, 1.3 m after 1 s). With it the smoothed trajectory converges onto the plan's
path within a few seconds, so what the ECU is sent is the path the planner chose.

Before either, the plan's positions are denoised (`denoise_plan`): a learned plan carries a few
centimetres of waypoint-to-waypoint jitter, and curvature read from 0.2 m segments of it swings
sign every segment (+-0.05..0.1 1/m on a LAP plan of a straight road, a 10 m radius).

A 1-D arc-length limiter does not bound curvature terms (NOTES.md), hence the second DOF. The
output poses are integrated from (s, kappa), so the trajectory is kinematically consistent with
what the setpoint stream sends. Every output is checked against every limit; a violation, a
ruckig error or a non-finite input is a status, never an exception, and ruckig is `reset()`
after any error so the next call cannot follow a stale internal trajectory.
"""
from __future__ import annotations

import bisect
import enum
import functools
import math
from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, Synchronization


@dataclass(frozen=True)
class SmootherLimits:
    """Comfort limits, inside nuPlan's comfort bounds (NOTES.md) with margin."""

    max_speed: float = 30.0  # [m/s]
    max_accel: float = 2.0  # [m/s^2]; nuPlan comfort bound 2.40
    min_accel: float = -4.0  # [m/s^2]; nuPlan comfort bound -4.05
    max_jerk: float = 4.0  # [m/s^3]; nuPlan longitudinal jerk bound 4.13
    max_lat_accel: float = 3.0  # [m/s^2]; nuPlan bound 4.89
    max_curvature: float = 0.2  # [1/m] (5 m radius), inside the DBC range of 0.32
    max_curvature_rate: float = 0.1  # [1/(m s)] steering-rate equivalent
    max_curvature_accel: float = 1.0  # [1/(m s^2)]
    # Share of max_lat_accel the targets aim for: the curvature DOF can overshoot its target
    # while it brakes its rate, and the output must stay inside the full limit.
    lateral_margin: float = 0.85


class SmoothStatus(enum.Enum):
    OK = "ok"
    INVALID_PLAN = "invalid_plan"  # NaN/inf or wrong shape: rejected before ruckig
    RUCKIG_ERROR = "ruckig_error"
    LIMIT_VIOLATION = "limit_violation"  # never handed to the setpoint stream


@dataclass
class SmoothedTrajectory:
    t: np.ndarray  # [s] from the plan's start time
    s: np.ndarray  # [m] arc length
    v: np.ndarray  # [m/s]
    a: np.ndarray  # [m/s^2]
    kappa: np.ndarray  # [1/m]
    kappa_rate: np.ndarray  # [1/(m s)]
    x: np.ndarray  # [m] same frame as the plan
    y: np.ndarray  # [m]
    heading: np.ndarray  # [rad]
    start_time: float = 0.0  # [s] monotonic time of t = 0

    def sample(self, now: float) -> tuple[float, float, float]:
        """(accel [m/s^2], curvature [1/m], speed [m/s]) at monotonic time `now`, held at the end."""
        tau = min(max(now - self.start_time, 0.0), float(self.t[-1]))
        return (float(np.interp(tau, self.t, self.a)), float(np.interp(tau, self.t, self.kappa)),
                float(np.interp(tau, self.t, self.v)))

    def state_at(self, now: float, speed: float) -> "VehicleNow":
        """The commanded actuator state at `now` (accel, curvature and its rate) with a measured
        `speed` [m/s]: where a plan made now starts (trajectory stitching, planner_loop)."""
        tau = min(max(now - self.start_time, 0.0), float(self.t[-1]))
        return VehicleNow(speed, float(np.interp(tau, self.t, self.a)), float(np.interp(tau, self.t, self.kappa)),
                          float(np.interp(tau, self.t, self.kappa_rate)))

    def shifted(self, start_time: float) -> "SmoothedTrajectory":
        return SmoothedTrajectory(self.t, self.s, self.v, self.a, self.kappa, self.kappa_rate,
                                  self.x, self.y, self.heading, start_time)


@dataclass(frozen=True)
class VehicleNow:
    speed: float  # [m/s]
    accel: float  # [m/s^2]
    curvature: float  # [1/m]
    curvature_rate: float = 0.0  # [1/(m s)]


# Whittaker smoothing weight of `denoise_plan`, per sample of a 10 Hz plan (dimensionless). Its
# response 1 / (1 + lam (2 sin(w/2))^6) halves a period of 1.1 s and passes 3 s at 99.7 %, so the
# 0.2-0.4 s jitter is cut by 200x or more while a lane change (4 s) or the onset of a turn keeps
# its shape to a centimetre (tests/runtime/test_smoothing.py checks both). On a 50 m arc with 4 cm
# of waypoint noise the smoothed trajectory's curvature error falls 4-5x (10: 2.5x, 100: 7x).
PLAN_SMOOTHING = 30.0
# The timing fit penalises the change of jerk (fourth differences), not jerk: a jerk penalty
# turns a constant-jerk ramp into the constant acceleration it started from, and continued from
# the vehicle's acceleration it kept that acceleration. Its weight puts the half-power point
# where PLAN_SMOOTHING's third-difference fit has it: |2 sin(w/2)| = 30^(-1/6) = 0.567, and
# 0.567^-8 / 30 = 3.1.
TIMING_SMOOTHING_PER_SPEED_SMOOTHING = 3.1
# [m/s^4] how fast the jerk may change (ruckig's acceleration limit on the acceleration DOF).
# High, so the acceleration DOF is a jerk-limited follower of its target (the plan's acceleration
# plus feedback, a step ahead): ruckig's time-optimal moves then end within the step. At 100 m/s^4
# each step's move was a rest-to-rest profile that lagged a ramp, and asked to arrive with the
# plan's jerk, ruckig's time-optimal answer first moved the wrong way.
MAX_SNAP = 2000.0
# [m/s^3] the brake is released at this jerk before standstill: half the comfort limit, because
# the brake follows the command with a lag (0.24 s on the rig's plant), and what is left of the
# deceleration when the wheels stop, j * lag = 0.5 m/s^2, drops to zero at once.
STOP_RELEASE_JERK = 2.0


@functools.lru_cache(maxsize=16)
def _whittaker(n: int, lam: float, order: int = 3, held: int = 1) -> np.ndarray:
    """[n, n] operator of the smoother: argmin_z |z - y|^2 + lam |D z|^2 with D the `order`-th
    differences, the first `held` rows held (z_i = y_i there: the ego's own position, and for
    the timing fit the two samples before it)."""
    d = np.diff(np.eye(n), order, axis=0)  # [n - order, n]
    w = np.ones(n)
    w[:held] = 1e9  # held rows: the fit goes through them
    return np.linalg.solve(np.diag(w) + lam * d.T @ d, np.diag(w))


def denoise_plan(xy: np.ndarray, plan_dt: float, smoothing: float = PLAN_SMOOTHING) -> np.ndarray:
    """The plan's positions [N, 2] m fitted by the jerk-penalised curve through its first row.

    nuPlan's tracker fits its reference by regularised least squares for the same reason; this
    is that fit on the positions, so speed and curvature are read from a curve, not from noise.
    `smoothing` is per 0.1 s sample; other spacings keep the same cut-off in seconds.
    """
    n = len(xy)
    if smoothing <= 0.0 or n < 5:
        return xy
    lam = smoothing * (0.1 / plan_dt) ** 6  # third differences scale with dt^3
    return _whittaker(n, float(lam)) @ xy


def fit_arc_length(s_raw: np.ndarray, plan_dt: float, speed: float, accel: float,
                   smoothing: float = PLAN_SMOOTHING) -> np.ndarray:
    """The plan's arc length over time [N] m, fitted like `denoise_plan` but continued from
    the vehicle's speed [m/s] and acceleration [m/s^2] at its start.

    A fit held only at its first sample chooses its own initial speed and acceleration: it
    spreads the onset of braking over its 1 s cut-off and starts the fitted profile at the mean
    of its first second. Re-planned every 0.1 s from the commanded state, each plan then began
    where the last had, and a braking plan never got the command past its first value (a
    follow-the-plan chain from +0.6 m/s^2 stayed at +0.42 m/s^2; tests/runtime/test_smoothing.py).
    Two samples before the start, from the speed and acceleration, make the fit continue the
    vehicle's motion: the jerk penalty then applies between the vehicle and the plan too.
    """
    n = len(s_raw)
    if smoothing <= 0.0 or n < 5:
        return s_raw
    lam = TIMING_SMOOTHING_PER_SPEED_SMOOTHING * smoothing * (0.1 / plan_dt) ** 8
    before = np.array([-2.0 * speed * plan_dt + 2.0 * accel * plan_dt ** 2,
                       -speed * plan_dt + 0.5 * accel * plan_dt ** 2])
    # fourth differences (the jerk of an arc length), the two samples before and the start held
    fitted = _whittaker(n + 2, float(lam), 4, 3) @ np.concatenate([before, s_raw - s_raw[0]])
    return s_raw[0] + fitted[2:]


def plan_profile(xy: np.ndarray, plan_dt: float):
    """Arc length, speed and curvature-vs-arc-length of a pose sequence starting at the ego."""
    steps = np.diff(xy, axis=0)
    ds = np.hypot(steps[:, 0], steps[:, 1])
    s = np.concatenate([[0.0], np.cumsum(ds)])
    speed = np.concatenate([ds / plan_dt, [ds[-1] / plan_dt]])
    heading = np.unwrap(np.arctan2(steps[:, 1], steps[:, 0]))
    # Curvature = d(heading)/ds between consecutive segments; below 5 cm of travel the heading
    # of a segment is noise, so such segments inherit the previous heading.
    for i in range(1, len(heading)):
        if ds[i] < 0.05:
            heading[i] = heading[i - 1]
    mid_s = 0.5 * (s[:-1] + s[1:])
    dh = np.diff(heading)
    dmid = np.maximum(np.diff(mid_s), 0.05)
    kappa_at = np.concatenate([[dh[0] / dmid[0] if len(dh) else 0.0], dh / dmid])
    kappa_s = np.concatenate([[0.0], mid_s[1:]]) if len(mid_s) > 1 else np.array([0.0])
    return s, speed, kappa_s, kappa_at[: len(kappa_s)]


class PathFollower:
    """Lateral and heading error of a pose to a plan's path, found by walking along it.

    The path is the denoised plan with its standing samples dropped (a heading needs travel);
    past its end it continues straight. `error` is called with poses that move forward along the
    path, so it keeps its segment index and each call is O(1) (pure Python: 160 calls a plan).
    """

    MIN_STEP = 0.05  # [m] shorter steps of a plan carry no heading (as in plan_profile)

    def __init__(self, xy: np.ndarray):
        keep = [0]
        for i in range(1, len(xy)):
            if math.hypot(xy[i, 0] - xy[keep[-1], 0], xy[i, 1] - xy[keep[-1], 1]) >= self.MIN_STEP:
                keep.append(i)
        pts = xy[keep]
        self.usable = len(pts) >= 2  # a standing plan has no path to follow
        if not self.usable:
            return
        steps = np.diff(pts, axis=0)
        lengths = np.hypot(steps[:, 0], steps[:, 1])
        self._ax, self._ay = pts[:-1, 0].tolist(), pts[:-1, 1].tolist()
        self._ux, self._uy = (steps[:, 0] / lengths).tolist(), (steps[:, 1] / lengths).tolist()
        self._len = lengths.tolist()
        # The path's heading at each vertex (the mean of its two segments'), interpolated along
        # each segment: a chord's own heading would jump by its turn angle at every vertex, and
        # the feedback would answer a clean arc's 0.8 m chords with +-0.005 1/m of curvature.
        chord = np.unwrap(np.arctan2(steps[:, 1], steps[:, 0]))
        # The ends are extrapolated by half a turn, as a tangent of a smooth path would be.
        first = chord[0] - 0.5 * (chord[1] - chord[0]) if len(chord) > 1 else chord[0]
        last = chord[-1] + 0.5 * (chord[-1] - chord[-2]) if len(chord) > 1 else chord[-1]
        vertex = np.concatenate([[first], 0.5 * (chord[:-1] + chord[1:]), [last]])
        self._heading, self._turn = vertex[:-1].tolist(), np.diff(vertex).tolist()
        self._i = 0

    def error(self, x: float, y: float, heading: float) -> tuple[float, float]:
        """(lateral [m], heading [rad]) of the pose relative to the path, left of it positive."""
        last = len(self._len) - 1
        i = self._i
        while True:
            along = (x - self._ax[i]) * self._ux[i] + (y - self._ay[i]) * self._uy[i]
            if along <= self._len[i] or i == last:
                break
            i += 1
        self._i = i
        lateral = -(x - self._ax[i]) * self._uy[i] + (y - self._ay[i]) * self._ux[i]
        share = min(max(along / self._len[i], 0.0), 1.0)
        dh = heading - (self._heading[i] + share * self._turn[i])
        return lateral, math.atan2(math.sin(dh), math.cos(dh))


class _Interp:
    """np.interp(x, xp, fp) for one scalar x at a time, with the same arithmetic (a clamp at the
    ends, the slope of the bracketing interval), on Python floats: the smoothing loop asks for one
    value per step, and a call of np.interp on a scalar costs more than the interpolation."""

    def __init__(self, xp: np.ndarray, fp: np.ndarray):
        self.xp, self.fp = np.asarray(xp, float).tolist(), np.asarray(fp, float).tolist()

    def __call__(self, x: float) -> float:
        xp, fp = self.xp, self.fp
        if x <= xp[0]:
            return fp[0]
        if x >= xp[-1]:
            return fp[-1]
        j = bisect.bisect_right(xp, x) - 1
        if xp[j] == x:
            return fp[j]
        return (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]) * (x - xp[j]) + fp[j]


class TrajectorySmoother:
    def __init__(self, limits: SmootherLimits | None = None, dt: float = 0.05,
                 horizon_s: float = 8.0, speed_bandwidth: float = 1.0, plan_smoothing: float = PLAN_SMOOTHING,
                 path_time_s: float = 0.5, min_path_distance_m: float = 3.0):
        self.limits = limits or SmootherLimits()
        # Path-following feedback: errors decay critically damped over a distance
        # L = max(min_path_distance_m, speed * path_time_s) [m] (gains 2/L on heading, 1/L^2 on
        # lateral error; the linearised error obeys e'' + (2/L) e' + e / L^2 = 0 in arc length).
        # Half a second of travel is long against the steering's 0.13 s of delay and lag (the
        # rig's plant, firmware_sim/ecu/src/plant.c) and short against the 8 s plan; a 4 degree
        # offset is gone to 5 cm within 2.5 s at 9-20 m/s (tests/runtime/test_smoothing.py).
        # 0 switches the feedback off (curvature feed-forward only).
        self.path_time_s = path_time_s  # [s]
        self.min_path_distance_m = min_path_distance_m  # [m]
        self.plan_smoothing = plan_smoothing  # denoise_plan's weight; 0 reads the plan as it is
        self.dt = dt  # [s]
        self.steps = int(round(horizon_s / dt))
        # Longitudinal feedback on the plan's speed and position: critically damped at this
        # bandwidth [rad/s] (gains 2w on speed, w^2 on position error). Each plan starts at
        # the commanded state (stitched, planner_loop), so only a plan that starts off the
        # vehicle's speed (a learned plan's first step is often 1 m/s off) leans on it.
        self.speed_bandwidth = speed_bandwidth
        self._otg = Ruckig(2, dt)
        self._input = InputParameter(2)
        self._output = OutputParameter(2)
        # Constructed without a waypoint count, so intermediate waypoints (a Pro feature) stay off.
        assert self._otg.max_number_of_waypoints == 0
        self._input.control_interface = ControlInterface.Position
        self._input.synchronization = Synchronization.No  # the two DOFs are independent
        # Why the last call was not OK: the broken limits' names, or ruckig's result code, so a
        # rejected plan is a reason in the watchdog's record, not just a status.
        self.last_rejection: str = ""

    def smooth(self, plan_xy: np.ndarray, plan_dt: float, now: VehicleNow,
               start_heading: float = 0.0) -> tuple[SmoothStatus, SmoothedTrajectory | None]:
        """Smooth `plan_xy` ([N, 2] m, first row = current ego position, spaced `plan_dt` s)."""
        self.last_rejection = ""
        plan_xy = np.asarray(plan_xy, dtype=float)
        if plan_xy.ndim != 2 or plan_xy.shape[1] != 2 or len(plan_xy) < 3 \
                or not np.all(np.isfinite(plan_xy)) or not all(
                    math.isfinite(v) for v in (now.speed, now.accel, now.curvature, plan_dt)):
            return SmoothStatus.INVALID_PLAN, None
        lim = self.limits
        v0 = min(max(now.speed, 0.0), lim.max_speed)
        a0 = min(max(now.accel, lim.min_accel), lim.max_accel)
        # Timing from the plan as given (its arc length over time, fitted from the current
        # speed and acceleration); the path's shape from its denoised positions.
        raw_steps = np.diff(plan_xy, axis=0)
        s_raw = np.concatenate([[0.0], np.cumsum(np.hypot(raw_steps[:, 0], raw_steps[:, 1]))])
        s_plan = np.maximum.accumulate(fit_arc_length(s_raw, plan_dt, v0, a0, self.plan_smoothing))
        plan_xy = denoise_plan(plan_xy, plan_dt, self.plan_smoothing)
        _, _, kappa_s, kappa_plan = plan_profile(plan_xy, plan_dt)
        t_plan = np.arange(len(plan_xy)) * plan_dt
        # The plan's speed: each step's mean speed belongs to the middle of its step, and the
        # plan starts at the vehicle's speed. Its acceleration is the difference of those means,
        # at the poses between them, and starts at the vehicle's acceleration.
        v_mid = np.diff(s_plan) / plan_dt
        t_speed = np.concatenate([[0.0], (np.arange(len(v_mid)) + 0.5) * plan_dt])
        v_plan = np.concatenate([[v0], v_mid])
        t_accel = t_plan[:-1]
        a_plan = np.concatenate([[a0], np.diff(v_mid) / plan_dt])
        inp, out = self._input, self._output
        k0 = min(max(now.curvature, -lim.max_curvature), lim.max_curvature)
        kr0 = min(max(now.curvature_rate, -lim.max_curvature_rate), lim.max_curvature_rate)
        # DOF 0 is the acceleration (its "velocity" the jerk), DOF 1 the curvature (its
        # "velocity" the curvature rate); both in ruckig's position interface.
        inp.current_position = [a0, k0]
        inp.current_velocity = [0.0, kr0]
        inp.current_acceleration = [0.0, 0.0]
        inp.max_velocity = [lim.max_jerk, lim.max_curvature_rate]
        inp.min_velocity = [-lim.max_jerk, -lim.max_curvature_rate]
        inp.max_acceleration = [MAX_SNAP, lim.max_curvature_accel]
        inp.min_acceleration = [-MAX_SNAP, -lim.max_curvature_accel]
        inp.max_jerk = [100 * MAX_SNAP, 50.0]  # neither is a vehicle limit: loose
        inp.target_velocity = [0.0, 0.0]
        inp.target_acceleration = [0.0, 0.0]
        n = self.steps + 1
        dt = self.dt
        t = np.arange(n) * dt
        # What depends on time only is interpolated for every step at once: the plan's
        # acceleration a step ahead, its speed and its arc length [m/s^2, m/s, m].
        a_ahead = np.interp(t[:-1] + dt, t_accel, a_plan).tolist()
        v_at = np.interp(t[:-1], t_speed, v_plan).tolist()
        s_at = np.interp(t[:-1], t_plan, s_plan).tolist()
        curvature_at = _Interp(kappa_s, kappa_plan)
        # The loop runs on Python floats (a cycle's 160 steps; numpy scalars cost several times
        # more per operation) and the arrays are built at the end.
        s, v, a = [0.0] * n, [0.0] * n, [0.0] * n
        kappa, kappa_rate = [0.0] * n, [0.0] * n
        s[0], v[0], a[0], kappa[0], kappa_rate[0] = 0.0, v0, a0, k0, kr0
        # The output poses are integrated step by step, so the path feedback sees where they are.
        heading, x, y = [0.0] * n, [0.0] * n, [0.0] * n
        heading[0], x[0], y[0] = float(start_heading), float(plan_xy[0, 0]), float(plan_xy[0, 1])
        path = PathFollower(plan_xy) if self.path_time_s > 0 else None
        follow = path is not None and path.usable
        gain_v, gain_s = 2.0 * self.speed_bandwidth, self.speed_bandwidth ** 2  # critically damped
        lat_target = lim.lateral_margin * lim.max_lat_accel  # [m/s^2]
        for k in range(1, n):
            # Where curvature can still go while its rate is braked: |k| + rate^2 / (2 k_acc).
            kappa_reach = abs(kappa[k - 1]) + kappa_rate[k - 1] ** 2 / (2 * lim.max_curvature_accel)
            speed_cap = lim.max_speed
            if kappa_reach > 1e-6:
                speed_cap = min(speed_cap, math.sqrt(lat_target / kappa_reach))
            # Longitudinal: the plan's acceleration plus feedback on its speed and position.
            a_wanted = a_ahead[k - 1] + gain_v * (v_at[k - 1] - v[k - 1]) + gain_s * (s_at[k - 1] - s[k - 1])
            # Speed bound: keep a <= sqrt(2 jerk (cap - v)), so that releasing the acceleration at
            # the jerk limit ends at the cap; above the cap, close on it like on the plan's speed.
            room = speed_cap - v[k - 1]
            a_wanted = min(a_wanted, math.sqrt(2.0 * lim.max_jerk * room) if room > 0 else gain_v * room)
            # Stopping: keep a >= -sqrt(2 j v), so that the brake is released at STOP_RELEASE_JERK
            # as the speed reaches zero. Braking on into standstill ends in a jump of the
            # deceleration to zero (-4 m/s^2 in one step on the rig: the world's jerk check failed).
            a_wanted = max(a_wanted, -math.sqrt(2.0 * STOP_RELEASE_JERK * max(v[k - 1], 0.0)))
            a_wanted = min(max(a_wanted, lim.min_accel), lim.max_accel)
            kappa_cap = lim.max_curvature
            v_next = v[k - 1] + max(a[k - 1], 0.0) * dt  # [m/s] the highest speed next step
            if v_next > 0.1:
                kappa_cap = min(kappa_cap, lat_target / v_next ** 2)
            look_s = s[k - 1] + max(v[k - 1], 1.0) * dt * 2  # a little preview
            kappa_target = curvature_at(look_s)
            if follow:
                lateral, heading_error = path.error(x[k - 1], y[k - 1], heading[k - 1])
                distance = max(self.min_path_distance_m, v[k - 1] * self.path_time_s)
                kappa_target -= 2.0 * heading_error / distance + lateral / distance ** 2
            kappa_target = min(max(kappa_target, -kappa_cap), kappa_cap)
            inp.target_position = [a_wanted, kappa_target]
            result = self._otg.update(inp, out)
            if result not in (Result.Working, Result.Finished):
                self._otg.reset()
                self.last_rejection = f"{getattr(result, 'name', result)} at step {k}"
                return SmoothStatus.RUCKIG_ERROR, None
            a[k], kappa[k] = out.new_position
            kappa_rate[k] = out.new_velocity[1]
            out.pass_to_input(inp)
            low, high = min(lim.min_accel, a[k - 1]), max(lim.max_accel, a[k - 1])
            if not low <= a[k] <= high:
                # Arriving at a bound with the plan's jerk overshoots it by a few cm/s^2 (the
                # snap limit): held at the bound, the jerk ends there.
                a[k] = min(max(a[k], low), high)
                inp.current_position = [a[k], kappa[k]]
                inp.current_velocity = [0.0, kappa_rate[k]]
            v[k] = v[k - 1] + 0.5 * (a[k - 1] + a[k]) * dt
            if v[k] < 0.0:
                # Standstill. Braking at a0 < 0 cannot reach v = 0 with a = 0 in less than
                # a0^2 / (2 jerk) of speed (1.1 m/s from -3 m/s^2). A vehicle's brakes hold it at
                # zero while the commanded deceleration is released at the jerk limit: speed held
                # at zero, the acceleration command left on its jerk-limited ramp.
                v[k] = 0.0
            s[k] = s[k - 1] + 0.5 * (v[k - 1] + v[k]) * dt
            ds = s[k] - s[k - 1]
            mid = heading[k - 1] + 0.5 * kappa[k - 1] * ds
            x[k] = x[k - 1] + ds * math.cos(mid)
            y[k] = y[k - 1] + ds * math.sin(mid)
            heading[k] = heading[k - 1] + 0.5 * (kappa[k - 1] + kappa[k]) * ds
        s, v, a, kappa, kappa_rate, x, y, heading = (np.array(q) for q in (s, v, a, kappa, kappa_rate, x, y, heading))
        trajectory = SmoothedTrajectory(t, s, v, a, kappa, kappa_rate, x, y, heading)
        broken = self.violations(trajectory)
        if broken:
            self._otg.reset()
            self.last_rejection = ",".join(broken)
            return SmoothStatus.LIMIT_VIOLATION, None
        return SmoothStatus.OK, trajectory

    def violations(self, tr: SmoothedTrajectory, tolerance: float = 1.02) -> list[str]:
        """Names of the limits the output breaks (2 % numerical tolerance).

        Sample 0 is the vehicle's current state, which the smoother cannot change: where it is
        already outside a bound (say, entering a curve too fast), the bound for the rest of the
        trajectory is the current value, so the output may not get worse, only better.
        """
        lim = self.limits
        jerk = np.diff(tr.a) / self.dt
        lat = tr.v ** 2 * np.abs(tr.kappa)
        checks = {
            "finite": bool(np.all(np.isfinite(tr.a)) and np.all(np.isfinite(tr.kappa))),
            "no_reverse": tr.v.min() >= -1e-6,
            "max_speed": tr.v.max() <= max(lim.max_speed, tr.v[0]) * tolerance,
            "max_accel": tr.a.max() <= max(lim.max_accel, tr.a[0]) * tolerance,
            "min_accel": tr.a.min() >= min(lim.min_accel, tr.a[0]) * tolerance,
            "max_jerk": np.abs(jerk).max(initial=0) <= lim.max_jerk * tolerance,
            "max_curvature": np.abs(tr.kappa).max() <= max(lim.max_curvature, abs(tr.kappa[0])) * tolerance,
            "max_curvature_rate": np.abs(tr.kappa_rate).max() <= lim.max_curvature_rate * tolerance,
            "max_lat_accel": lat.max() <= max(lim.max_lat_accel, lat[0]) * tolerance,
        }
        return [name for name, ok in checks.items() if not ok]

    def within_limits(self, tr: SmoothedTrajectory) -> bool:
        return not self.violations(tr)


def safe_stop_trajectory(now: VehicleNow, start_time: float, decel: float = -3.0,
                         jerk: float = 2.5, dt: float = 0.05, horizon_s: float = 10.0,
                         start_xy=(0.0, 0.0), start_heading: float = 0.0) -> SmoothedTrajectory:
    """Jerk-limited stop holding the current curvature (as the ECU's own safe stop does)."""
    otg = Ruckig(1, dt)
    inp, out = InputParameter(1), OutputParameter(1)
    inp.control_interface = ControlInterface.Velocity
    v0 = max(now.speed, 0.0)
    inp.current_position, inp.current_velocity = [0.0], [v0]
    inp.current_acceleration = [min(max(now.accel, decel), 2.0)]
    inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
    inp.max_velocity, inp.min_velocity = [max(v0, 0.1)], [0.0]
    inp.max_acceleration, inp.min_acceleration = [2.0], [decel]
    inp.max_jerk = [jerk]
    n = int(round(horizon_s / dt)) + 1
    t = np.arange(n) * dt
    s, v, a = np.zeros(n), np.zeros(n), np.zeros(n)
    v[0], a[0] = v0, inp.current_acceleration[0]
    for k in range(1, n):
        result = otg.update(inp, out)
        if result not in (Result.Working, Result.Finished):
            # Cannot happen for these inputs; fall back to a constant-decel ramp, still bounded.
            v[k] = max(v[k - 1] + decel * dt, 0.0)
            a[k] = decel if v[k] > 0 else 0.0
            s[k] = s[k - 1] + 0.5 * (v[k] + v[k - 1]) * dt
            continue
        s[k], v[k], a[k] = out.new_position[0], max(out.new_velocity[0], 0.0), out.new_acceleration[0]
        out.pass_to_input(inp)
    kappa = np.full(n, now.curvature)
    heading = start_heading + kappa * s
    x = start_xy[0] + np.cumsum(np.concatenate([[0.0], np.diff(s) * np.cos(heading[:-1])]))
    y = start_xy[1] + np.cumsum(np.concatenate([[0.0], np.diff(s) * np.sin(heading[:-1])]))
    return SmoothedTrajectory(t, s, v, a, kappa, np.zeros(n), x, y, heading, start_time)

"""Jerk-limited smoothing of a planned trajectory with ruckig.

The model's plan is 80 poses at 10 Hz. The vehicle needs a trajectory it can follow within its
comfort and actuator limits, so the plan is re-timed on a fixed step by two online ruckig DOFs:

- longitudinal: arc length s, tracked in ruckig's velocity interface. The velocity target is the
  plan's speed plus a feedback on the arc-length error, so the output follows the plan's
  position in time; ruckig bounds speed, acceleration and jerk (no reverse: v >= 0).
- lateral: curvature kappa, in ruckig's position interface, its "velocity" the curvature rate
  [1/(m s)] and its "acceleration" the curvature acceleration. The curvature target is the
  plan's curvature at the current arc length, clipped to the speed-dependent bound
  a_lat_max / v^2; the speed is in turn capped by sqrt(a_lat_max / |kappa|).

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


@functools.lru_cache(maxsize=8)
def _whittaker(n: int, lam: float) -> np.ndarray:
    """[n, n] operator of the smoother: argmin_z |z - y|^2 + lam |D3 z|^2, with z_0 = y_0."""
    d3 = np.diff(np.eye(n), 3, axis=0)  # third differences, [n-3, n]
    w = np.ones(n)
    w[0] = 1e9  # the first row is the ego's own position: the fit goes through it
    return np.linalg.solve(np.diag(w) + lam * d3.T @ d3, np.diag(w))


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


class TrajectorySmoother:
    def __init__(self, limits: SmootherLimits | None = None, dt: float = 0.05,
                 horizon_s: float = 8.0, position_gain: float = 0.8, plan_smoothing: float = PLAN_SMOOTHING):
        self.limits = limits or SmootherLimits()
        self.plan_smoothing = plan_smoothing  # denoise_plan's weight; 0 reads the plan as it is
        self.dt = dt  # [s]
        self.steps = int(round(horizon_s / dt))
        self.position_gain = position_gain  # [1/s] arc-length error → speed correction
        self._otg = Ruckig(2, dt)
        self._input = InputParameter(2)
        self._output = OutputParameter(2)
        # Constructed without a waypoint count, so intermediate waypoints (a Pro feature) stay off.
        assert self._otg.max_number_of_waypoints == 0
        self._input.per_dof_control_interface = [ControlInterface.Velocity, ControlInterface.Position]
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
        plan_xy = denoise_plan(plan_xy, plan_dt, self.plan_smoothing)
        s_plan, v_plan, kappa_s, kappa_plan = plan_profile(plan_xy, plan_dt)
        t_plan = np.arange(len(plan_xy)) * plan_dt
        inp, out = self._input, self._output
        v0 = min(max(now.speed, 0.0), lim.max_speed)
        a0 = min(max(now.accel, lim.min_accel), lim.max_accel)
        k0 = min(max(now.curvature, -lim.max_curvature), lim.max_curvature)
        kr0 = min(max(now.curvature_rate, -lim.max_curvature_rate), lim.max_curvature_rate)
        inp.current_position = [0.0, k0]
        inp.current_velocity = [v0, kr0]
        inp.current_acceleration = [a0, 0.0]
        inp.max_jerk = [lim.max_jerk, 50.0]  # curvature jerk is not a vehicle limit: loose
        inp.max_acceleration = [lim.max_accel, lim.max_curvature_accel]
        inp.min_acceleration = [lim.min_accel, -lim.max_curvature_accel]
        inp.target_acceleration = [0.0, 0.0]
        n = self.steps + 1
        t = np.arange(n) * self.dt
        s, v, a = np.zeros(n), np.zeros(n), np.zeros(n)
        kappa, kappa_rate = np.zeros(n), np.zeros(n)
        s[0], v[0], a[0], kappa[0], kappa_rate[0] = 0.0, v0, a0, k0, kr0
        for k in range(1, n):
            tk = t[k - 1]
            lat_target = lim.lateral_margin * lim.max_lat_accel  # [m/s^2]
            # Where curvature can still go while its rate is braked: |k| + rate^2 / (2 k_acc).
            kappa_reach = abs(kappa[k - 1]) + kappa_rate[k - 1] ** 2 / (2 * lim.max_curvature_accel)
            speed_cap = lim.max_speed
            if kappa_reach > 1e-6:
                speed_cap = min(speed_cap, math.sqrt(lat_target / kappa_reach))
            s_ref = float(np.interp(tk, t_plan, s_plan))  # where the plan is now (s[k-1] is at tk)
            v_ref = float(np.interp(tk + self.dt, t_plan, v_plan))
            v_target = min(max(v_ref + self.position_gain * (s_ref - s[k - 1]), 0.0), speed_cap)
            kappa_cap = lim.max_curvature
            v_next = v[k - 1] + max(a[k - 1], 0.0) * self.dt  # [m/s] the highest speed next step
            if v_next > 0.1:
                kappa_cap = min(kappa_cap, lat_target / v_next ** 2)
            look_s = s[k - 1] + max(v[k - 1], 1.0) * self.dt * 2  # a little preview
            kappa_target = float(np.clip(np.interp(look_s, kappa_s, kappa_plan), -kappa_cap, kappa_cap))
            inp.target_velocity = [v_target, 0.0]
            inp.target_position = [0.0, kappa_target]
            inp.max_velocity = [speed_cap, lim.max_curvature_rate]
            inp.min_velocity = [0.0, -lim.max_curvature_rate]
            result = self._otg.update(inp, out)
            if result not in (Result.Working, Result.Finished):
                self._otg.reset()
                self.last_rejection = f"{getattr(result, 'name', result)} at step {k}"
                return SmoothStatus.RUCKIG_ERROR, None
            s[k], kappa[k] = out.new_position
            v[k], kappa_rate[k] = out.new_velocity
            a[k] = out.new_acceleration[0]
            out.pass_to_input(inp)
            if v[k] < 0.0:
                # Standstill. Braking at a0 < 0 cannot reach v = 0 with a = 0 in less than
                # a0^2 / (2 jerk) of speed (1.1 m/s from -3 m/s^2), so ruckig undershoots into
                # reverse. A vehicle does not: its brakes hold it at zero while the commanded
                # deceleration is released at the jerk limit. Model exactly that: speed and
                # position held, acceleration command left on ruckig's jerk-limited ramp.
                v[k], s[k] = 0.0, s[k - 1]
                inp.current_position = [s[k], kappa[k]]
                inp.current_velocity = [0.0, kappa_rate[k]]
        heading = np.empty(n)
        x, y = np.empty(n), np.empty(n)
        heading[0], x[0], y[0] = start_heading, plan_xy[0, 0], plan_xy[0, 1]
        for k in range(1, n):
            ds = s[k] - s[k - 1]
            mid = heading[k - 1] + 0.5 * kappa[k - 1] * ds
            x[k] = x[k - 1] + ds * math.cos(mid)
            y[k] = y[k - 1] + ds * math.sin(mid)
            heading[k] = heading[k - 1] + 0.5 * (kappa[k - 1] + kappa[k]) * ds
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

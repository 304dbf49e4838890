"""Smoothing on adversarial plans: every limit holds on every output; bad plans are rejected."""
import numpy as np
import pytest

from lap_vehicle.runtime.smoothing import (SmootherLimits, SmoothStatus, TrajectorySmoother,
                                           VehicleNow, denoise_plan, plan_profile, safe_stop_trajectory)

T = np.arange(81) * 0.1  # [s] the model's 8 s at 10 Hz
RNG = np.random.default_rng(0)

PLANS = {
    "cruise": (np.stack([10 * T, 0 * T], 1), VehicleNow(10, 0, 0)),
    "hard_accel_step": (np.stack([np.cumsum(np.where(T < 2, 0.2, 3.0)), 0 * T], 1), VehicleNow(10, 0, 0)),
    "brake_to_wall": (np.zeros((81, 2)), VehicleNow(15, 0, 0)),
    "lateral_spike": (np.stack([10 * T, np.where(np.arange(81) == 40, 20.0, 0.0)], 1), VehicleNow(10, 0, 0)),
    "zigzag": (np.stack([10 * T, 2 * np.sign(np.sin(T * 5))], 1), VehicleNow(10, 0, 0)),
    "zigzag_highway": (np.stack([25 * T, 3 * np.sign(np.sin(T * 3))], 1), VehicleNow(25, 0, 0)),
    "tight_uturn": (np.stack([5 * np.sin(T), 5 * (1 - np.cos(T))], 1), VehicleNow(5, 0, 0)),
    "random_walk": (np.cumsum(RNG.normal(0, 2, (81, 2)), 0), VehicleNow(5, 0, 0)),
    "teleport": (np.stack([10 * T + np.where(T > 4, 200.0, 0.0), 0 * T], 1), VehicleNow(10, 0, 0)),
    "from_standstill": (np.stack([0.5 * 2.0 * T ** 2, 0 * T], 1), VehicleNow(0, 0, 0)),
}


def _check_limits(tr, lim, dt):
    jerk = np.diff(tr.a) / dt
    lat = tr.v ** 2 * np.abs(tr.kappa)
    tol = 1.02
    assert tr.v.min() >= -1e-9  # no reverse
    assert tr.v.max() <= max(lim.max_speed, tr.v[0]) * tol
    assert lim.min_accel * tol <= tr.a.min() and tr.a.max() <= lim.max_accel * tol
    assert np.abs(jerk).max() <= lim.max_jerk * tol
    assert np.abs(tr.kappa).max() <= lim.max_curvature * tol
    assert np.abs(np.diff(tr.kappa) / dt).max() <= lim.max_curvature_rate * tol
    assert lat[1:].max() <= max(lim.max_lat_accel, lat[0]) * tol
    # Poses are consistent with (s, kappa): step lengths equal the arc-length increments.
    steps = np.hypot(np.diff(tr.x), np.diff(tr.y))
    assert np.allclose(steps, np.diff(tr.s), atol=1e-3)


@pytest.mark.parametrize("name", sorted(PLANS))
def test_limits_hold_on_adversarial_plans(name):
    xy, now = PLANS[name]
    smoother = TrajectorySmoother()
    status, tr = smoother.smooth(xy, 0.1, now)
    assert status is SmoothStatus.OK
    _check_limits(tr, smoother.limits, smoother.dt)


@pytest.mark.parametrize("speed,accel", [(0.3, -3.0), (1.0, -3.5), (0.05, -1.0), (0.0, -2.0)])
def test_stopping_while_braking_holds_at_zero_instead_of_reversing(speed, accel):
    # Found on the rig (stop-and-go scenarios): nearly stopped at a0 < 0, ruckig's jerk-limited
    # release of the brake needs a0^2 / (2 jerk) of speed it does not have, so its profile went
    # below zero and every plan of the stop was rejected (no_reverse) until the safe stop.
    smoother = TrajectorySmoother()
    plan = np.stack([np.linspace(0.0, 0.02, 81), 0 * T], 1)  # a standing plan, 2 cm of noise
    status, tr = smoother.smooth(plan, 0.1, VehicleNow(speed, accel, 0))
    assert status is SmoothStatus.OK, smoother.last_rejection
    _check_limits(tr, smoother.limits, smoother.dt)
    assert np.all(np.diff(tr.s) >= 0)
    stopped = int(np.argmax(tr.v <= 0))
    assert tr.v[stopped] == 0 and tr.v[stopped:].max() < 0.03  # held (it creeps up to the plan's 2 cm)
    assert tr.s[-1] <= speed ** 2 / (2 * 1.0) + 0.03  # no further than braking from `speed`, plus the plan
    assert tr.a[-1] == pytest.approx(0.0, abs=1e-3)  # the brake command released to zero, on the ramp
    # and when the plan moves off again, the vehicle follows from standstill
    go = np.stack([0.5 * 1.0 * np.maximum(T - 1.0, 0) ** 2, 0 * T], 1)
    status, tr = smoother.smooth(go, 0.1, VehicleNow(speed, accel, 0))
    assert status is SmoothStatus.OK and tr.v[-1] > 3.0


def test_a_rejection_names_the_broken_limit():
    smoother = TrajectorySmoother()
    # 20 m/s at 0.1 1/m (2 m/s^2) with the curvature still rising at its limit rate: braking that
    # rate takes the lateral acceleration over its bound whatever the plan says, so no output
    # can be within the limits, and the reason is the limit's name.
    status, tr = smoother.smooth(np.stack([20 * T, 0 * T], 1), 0.1, VehicleNow(20.0, 0, 0.1, 0.1))
    assert status is SmoothStatus.LIMIT_VIOLATION and tr is None
    assert smoother.last_rejection == "max_lat_accel"
    status, _ = smoother.smooth(np.stack([20 * T, 0 * T], 1), 0.1, VehicleNow(20.0, 0, 0.0))
    assert status is SmoothStatus.OK and smoother.last_rejection == ""  # cleared by the next call


def test_follows_a_feasible_plan():
    smoother = TrajectorySmoother()
    xy = np.stack([10 * T + 0.5 * 1.0 * T ** 2, 0 * T], 1)  # 1 m/s^2 from 10 m/s
    status, tr = smoother.smooth(xy, 0.1, VehicleNow(10, 0, 0))
    assert status is SmoothStatus.OK
    assert tr.v[-1] == pytest.approx(18.0, abs=0.5)
    assert tr.s[-1] == pytest.approx(112.0, abs=2.0)
    radius = 40.0
    xy = np.stack([radius * np.sin(8 * T / radius), radius * (1 - np.cos(8 * T / radius))], 1)
    status, tr = smoother.smooth(xy, 0.1, VehicleNow(8, 0, 1 / radius))
    assert status is SmoothStatus.OK
    assert np.abs(tr.kappa - 1 / radius).max() < 0.003
    assert np.hypot(tr.x[-1] - xy[-1, 0], tr.y[-1] - xy[-1, 1]) < 2.0


def _arc(radius, speed):
    return np.stack([radius * np.sin(speed * T / radius), radius * (1 - np.cos(speed * T / radius))], 1)


def test_denoising_keeps_driving_shapes_and_the_ego_position():
    lane_change = np.stack([10 * T, 3.5 * np.clip((1 - np.cos(np.pi * (T - 1) / 4)) / 2, 0, 1) * (T > 1)], 1)
    stop = np.stack([np.where(T < 10 / 3, 10 * T - 1.5 * T ** 2, 100 / 6), 0 * T], 1)
    for clean in (_arc(50.0, 10.0), _arc(15.0, 5.0), lane_change, stop):
        fitted = denoise_plan(clean, 0.1)
        assert np.abs(fitted - clean).max() < 0.02  # [m]
        assert np.allclose(fitted[0], clean[0], atol=1e-6)  # the fit goes through the ego
    # another plan spacing keeps the same cut-off in seconds: a 5 Hz plan of the same lane change
    assert np.abs(denoise_plan(lane_change[::2], 0.2) - lane_change[::2]).max() < 0.02
    assert denoise_plan(lane_change, 0.1, smoothing=0.0) is lane_change


def test_denoising_removes_waypoint_jitter_from_the_curvature():
    # a LAP plan's waypoints carry a few cm of jitter; curvature read from 0.2-1 m segments of it
    # swings sign every segment (diagnosed on val60 curvy_road: +-0.05..0.1 1/m)
    radius = 50.0
    clean = _arc(radius, 10.0)
    noisy = clean + np.random.default_rng(3).normal(0.0, 0.04, clean.shape) * (np.arange(81) > 0)[:, None]
    raw_error = plan_profile(noisy, 0.1)[3][5:75] - 1 / radius
    fitted_error = plan_profile(denoise_plan(noisy, 0.1), 0.1)[3][5:75] - 1 / radius
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))
    assert rms(raw_error) > 0.05 and rms(fitted_error) < rms(raw_error) / 10
    # so the smoothed trajectory's curvature stays at the arc's, instead of at the clip
    # (over the first 6 s: the loop replans every 0.1 s, and the fit's free end is the least sure)
    status, tr = TrajectorySmoother().smooth(noisy, 0.1, VehicleNow(10, 0, 1 / radius))
    assert status is SmoothStatus.OK
    error = np.abs(tr.kappa - 1 / radius)[tr.t <= 6.0].max()
    assert error < 0.008
    # the denoising's own share, without the path feedback (which also averages some noise out)
    _, fed_forward = TrajectorySmoother(path_time_s=0.0).smooth(noisy, 0.1, VehicleNow(10, 0, 1 / radius))
    _, raw = TrajectorySmoother(plan_smoothing=0.0, path_time_s=0.0).smooth(noisy, 0.1, VehicleNow(10, 0, 1 / radius))
    worst = lambda tr: np.abs(tr.kappa - 1 / radius)[tr.t <= 6.0].max()
    assert worst(raw) > 2 * worst(fed_forward)


def test_never_worse_than_an_initial_state_outside_the_limits():
    # Entering a 30 m curve at 10 m/s is 3.3 m/s^2 lateral, over the 3.0 limit.
    smoother = TrajectorySmoother()
    xy = np.stack([30 * np.sin(10 * T / 30), 30 * (1 - np.cos(10 * T / 30))], 1)
    status, tr = smoother.smooth(xy, 0.1, VehicleNow(10, 0, 1 / 30))
    assert status is SmoothStatus.OK
    lat = tr.v ** 2 * np.abs(tr.kappa)
    assert lat.max() <= lat[0] * 1.02 and lat[-1] <= smoother.limits.max_lat_accel


@pytest.mark.parametrize("bad", ["nan", "inf", "short", "shape"])
def test_invalid_plans_are_rejected(bad):
    xy = np.stack([10 * T, 0 * T], 1)
    if bad == "nan":
        xy[7, 1] = np.nan
    elif bad == "inf":
        xy[3, 0] = np.inf
    elif bad == "short":
        xy = xy[:2]
    else:
        xy = xy[:, :1]
    status, tr = TrajectorySmoother().smooth(xy, 0.1, VehicleNow(10, 0, 0))
    assert status is SmoothStatus.INVALID_PLAN and tr is None


def test_nan_vehicle_state_is_rejected():
    status, _ = TrajectorySmoother().smooth(np.stack([10 * T, 0 * T], 1), 0.1,
                                            VehicleNow(float("nan"), 0, 0))
    assert status is SmoothStatus.INVALID_PLAN


def test_tight_limits_are_respected_too():
    limits = SmootherLimits(max_speed=15, max_accel=1.0, min_accel=-2.0, max_jerk=1.0,
                            max_lat_accel=1.5, max_curvature=0.1, max_curvature_rate=0.05)
    smoother = TrajectorySmoother(limits)
    for name in ("zigzag", "hard_accel_step", "tight_uturn", "random_walk"):
        xy, now = PLANS[name]
        status, tr = smoother.smooth(xy, 0.1, now)
        assert status is SmoothStatus.OK, name
        _check_limits(tr, limits, smoother.dt)


def test_safe_stop_profile_is_jerk_limited_and_holds_curvature():
    stop = safe_stop_trajectory(VehicleNow(20, 0.5, 0.01), start_time=0.0)
    assert stop.v[-1] == pytest.approx(0.0, abs=1e-6)
    assert stop.a.min() >= -3.0 - 1e-9
    assert np.abs(np.diff(stop.a) / 0.05).max() <= 2.5 + 1e-9
    assert np.all(stop.kappa == 0.01)
    # Starting at +0.5 m/s^2 the speed can only rise by a0^2 / (2 jerk) before it falls.
    assert stop.v.max() <= 20 + 0.5 ** 2 / (2 * 2.5) + 1e-9
    peak = int(np.argmax(stop.v))
    assert np.all(np.diff(stop.v[peak:]) <= 1e-9)


def test_sample_interpolates_and_holds_the_end():
    _, tr = TrajectorySmoother().smooth(np.stack([10 * T, 0 * T], 1), 0.1, VehicleNow(10, 0, 0))
    tr = tr.shifted(100.0)
    accel, kappa, speed = tr.sample(100.0)
    assert speed == pytest.approx(10.0)
    assert tr.sample(1e6)[2] == pytest.approx(tr.v[-1])
    assert tr.sample(0.0)[2] == pytest.approx(tr.v[0])


def _distance_to_polyline(px, py, line):
    seg = np.diff(line, axis=0)
    rel = np.stack([px, py], 1)[:, None, :] - line[None, :-1, :]
    t = np.clip((rel * seg[None]).sum(-1) / (seg ** 2).sum(-1)[None], 0.0, 1.0)
    nearest = line[None, :-1, :] + t[..., None] * seg[None]
    return np.hypot(*(np.stack([px, py], 1)[:, None, :] - nearest).transpose(2, 0, 1)).min(1)


@pytest.mark.parametrize("speed", [3.0, 9.0, 20.0])
def test_the_trajectory_converges_onto_a_plan_that_starts_at_an_angle(speed):
    # Found on the rig (curvy_road, 2026-12-17): the plans pointed a few degrees left of the ego's
    # heading, back to the lane; that angle is no curvature, so a feed-forward of the plan's
    # curvature dropped it on every replanning and the ego drifted off the curve.
    angle = np.radians(4.0)
    plan = np.stack([speed * T * np.cos(angle), speed * T * np.sin(angle)], 1)
    status, tr = TrajectorySmoother().smooth(plan, 0.1, VehicleNow(speed, 0, 0))
    assert status is SmoothStatus.OK
    _check_limits(tr, TrajectorySmoother().limits, 0.05)
    off = _distance_to_polyline(tr.x, tr.y, plan)
    settled = tr.t >= 3.0  # [s]
    assert off[settled].max() < 0.1, off[settled].max()
    assert tr.kappa[1:10].mean() > 0  # it turns toward the plan's path at once
    status, ff = TrajectorySmoother(path_time_s=0.0).smooth(plan, 0.1, VehicleNow(speed, 0, 0))
    ff_off = _distance_to_polyline(ff.x, ff.y, plan)
    assert ff_off[-1] > 0.5 * speed * np.sin(angle) * 8 * 0.5  # the old way: it drives straight on


def test_the_path_feedback_keeps_an_arc_and_a_lane_change():
    for plan, now in ((_arc(40.0, 8.0), VehicleNow(8, 0, 1 / 40.0)),
                      (np.stack([10 * T, 3.5 * np.clip((1 - np.cos(np.pi * (T - 1) / 4)) / 2, 0, 1) * (T > 1)], 1),
                       VehicleNow(10, 0, 0))):
        status, tr = TrajectorySmoother().smooth(plan, 0.1, now)
        assert status is SmoothStatus.OK
        assert _distance_to_polyline(tr.x, tr.y, plan).max() < 0.15  # [m]


def test_the_loops_scalar_interpolation_is_numpys():
    """The smoothing loop's per-step interpolation (_Interp) gives np.interp's values, bit for bit:
    inside, on the knots, at and beyond both ends, and on a repeated knot."""
    from lap_vehicle.runtime.smoothing import _Interp
    rng = np.random.default_rng(3)
    xp = np.concatenate([[0.0], np.cumsum(rng.uniform(0.0, 2.0, 40))])
    xp[10] = xp[11]  # a standing plan repeats its arc length
    fp = rng.normal(0.0, 0.05, len(xp))
    queries = np.concatenate([rng.uniform(-5.0, xp[-1] + 5.0, 500), xp, [xp[0], xp[-1]]])
    interp = _Interp(xp, fp)
    got = np.array([interp(float(q)) for q in queries])
    assert np.array_equal(got, np.interp(queries, xp, fp))

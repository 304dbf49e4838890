"""Safe-stop profile bounds and the vehicle plant (bicycle, lags, delays, no reverse)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ecu_harness import STATE, Ecu, PlannerSim

SAFE_STOP_DECEL = -3.0   # m/s^2
JERK_BOUND = 5.0         # m/s^3
DT = 0.01                # s


def run_safe_stop(speed: float, accel: float, curvature: float = 0.0, max_s: float = 20.0):
    ecu = Ecu(speed=speed)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=accel, TARGET_CURVATURE=curvature)
    planner.run_ms(1000)  # settle on the command (actuator lag)
    planner.send_command = False
    requested, measured, speeds, curvatures = [], [], [], []
    for _ in range(int(max_s / DT)):
        planner.run_ms(10)
        s = ecu.snapshot()
        if s.state == STATE["ENGAGED"]:
            continue  # the command timeout has not expired yet
        requested.append(s.accel_request)
        measured.append(s.accel)
        speeds.append(s.speed)
        curvatures.append(s.curvature_request)
        if s.state == STATE["STANDBY"]:
            break
    return ecu, np.array(requested), np.array(measured), np.array(speeds), np.array(curvatures)


@pytest.mark.parametrize("speed,accel", [(30.0, 0.0), (20.0, 2.0), (10.0, 0.0), (10.0, -1.0),
                                         (5.0, 1.0), (2.0, 0.0), (0.5, 0.0)])
def test_safe_stop_stays_within_decel_and_jerk_bounds(speed, accel):
    ecu, req, meas, v, _ = run_safe_stop(speed, accel)
    assert ecu.state == STATE["STANDBY"] and v[-1] == 0.0
    start = min(accel, 0.0)
    # Requested deceleration: never beyond -3 m/s^2 (it may start from a gentler value).
    assert req.min() >= SAFE_STOP_DECEL - 1e-9
    jerk_req = np.abs(np.diff(np.concatenate([[accel], req]))) / DT
    assert jerk_req.max() <= JERK_BOUND
    # The vehicle's measured response, including the moment the wheels stop.
    assert meas.min() >= min(SAFE_STOP_DECEL, start) - 1e-6
    assert (np.abs(np.diff(meas)) / DT).max() <= JERK_BOUND
    # Once the brake has built up (actuator lag), the speed only falls, down to exactly zero.
    braking = int(np.argmax(meas < 0.0))
    assert np.all(np.diff(v[braking:]) <= 1e-12) and v.min() == 0.0


def test_safe_stop_reaches_the_target_decel_at_speed():
    _, req, meas, _, _ = run_safe_stop(30.0, 0.0)
    assert req.min() == pytest.approx(SAFE_STOP_DECEL)
    assert meas.min() == pytest.approx(SAFE_STOP_DECEL, abs=0.01)


def test_safe_stop_holds_the_last_curvature():
    _, _, _, v, k = run_safe_stop(8.0, 0.0, curvature=0.02)
    assert np.allclose(k, 0.02, atol=1e-12)  # not snapped to straight


def test_safe_stop_from_hard_braking_eases_off_to_the_profile():
    _, req, _, _, _ = run_safe_stop(25.0, -5.0)
    assert req[0] == pytest.approx(-5.0 + 4.0 * DT)  # released with the profile's jerk
    assert req.min() >= -5.0


@pytest.mark.parametrize("curvature", [0.005, 0.02, 0.1])
def test_constant_curvature_drives_a_circle_of_radius_one_over_kappa(curvature):
    speed = math.sqrt(2.5 / curvature) if curvature > 0.02 else 10.0  # stay inside the lat-accel limit
    speed = min(speed, 10.0)
    ecu = Ecu(speed=speed)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0, TARGET_CURVATURE=curvature)
    planner.run_ms(3000)  # curvature ramp, lag and delay settle
    assert ecu.snapshot().curvature == pytest.approx(curvature, rel=1e-6)
    xs, ys = [], []
    period = 2 * math.pi / (speed * curvature)
    for _ in range(int(period / 0.02) + 1):
        planner.run_ms(20)
        s = ecu.snapshot()
        xs.append(s.x)
        ys.append(s.y)
    # Algebraic circle fit (Kasa): x^2 + y^2 + D x + E y + F = 0.
    x, y = np.array(xs), np.array(ys)
    A = np.column_stack([x, y, np.ones_like(x)])
    D, E, F = np.linalg.lstsq(A, -(x ** 2 + y ** 2), rcond=None)[0]
    radius = math.sqrt(D ** 2 / 4 + E ** 2 / 4 - F)
    assert radius == pytest.approx(1.0 / curvature, rel=0.01)
    residual = np.abs(np.hypot(x + D / 2, y + E / 2) - radius).max()
    assert residual < 0.001 / curvature


def test_initial_pose_and_speed_are_used_and_published():
    ecu = Ecu(x=120.5, y=-40.25, heading=1.2, speed=7.5)
    ecu.run_ms(100)
    s = ecu.snapshot()
    assert s.speed == pytest.approx(7.5)  # STANDBY holds the initial speed
    pose = ecu.take_tx("EGO_POSE")[0].decode()
    # The first pose is published after the first 10 ms plant step (7.5 cm along the heading).
    assert pose["X"] == pytest.approx(120.5, abs=0.08) and pose["Y"] == pytest.approx(-40.25, abs=0.08)
    assert pose["HEADING"] == pytest.approx(1.2, abs=0.0016)
    # Moving along the initial heading.
    assert s.x > 120.5 and s.y > -40.25
    assert math.atan2(s.y + 40.25, s.x - 120.5) == pytest.approx(1.2, abs=1e-6)


def test_no_reverse_under_braking_command():
    ecu = Ecu(speed=1.0)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=-5.0)
    planner.run_ms(3000)
    s = ecu.snapshot()
    assert s.speed == 0.0 and s.accel == 0.0
    assert s.state == STATE["ENGAGED"]
    x_hold = s.x
    planner.run_ms(1000)
    assert ecu.snapshot().x == x_hold


def test_longitudinal_delay_and_lag():
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    planner.send_command = False
    planner.send_cmd_now(TARGET_ACCEL=0.1)  # one jerk-limit step: a clean input step
    planner.command["TARGET_ACCEL"] = 0.1
    planner.send_command = True
    accel = []
    for _ in range(80):
        planner.run_ms(10)
        accel.append(ecu.snapshot().accel)
    accel = np.array(accel)
    first_move = int(np.argmax(accel > 1e-6))
    assert 4 <= first_move <= 6  # 40 ms transport delay (plus the step that applies the frame)
    # First-order lag with tau = 0.2 s: 63 % of the step one tau after the delay.
    assert accel[first_move + 19] == pytest.approx(0.1 * (1 - math.exp(-1)), rel=0.05)


def test_heading_wraps_and_pose_is_in_the_map_frame():
    ecu = Ecu(speed=5.0, heading=3.1)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0, TARGET_CURVATURE=0.1)
    planner.run_ms(3000)
    for f in ecu.take_tx("EGO_POSE"):
        assert -math.pi <= f.decode()["HEADING"] <= math.pi + 0.0016
    assert -math.pi < ecu.snapshot().heading <= math.pi

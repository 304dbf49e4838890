"""Safe-stop profile bounds and the vehicle plant (bicycle, lags, delays, no reverse)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ecu_harness import REASON, STATE, Ecu, PlannerSim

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


# PLANNER_PATH: 4 segments of 10 m at a mean curvature of 0.01 1/m (a 100 m radius, 1.7 m/s^2 at
# 13 m/s): the path turns 0.1 rad per segment
TURNING_PATH = {"KNOT_SPACING": 10.0, "CURVATURE_1": 0.01, "CURVATURE_2": 0.01, "CURVATURE_3": 0.01,
                "CURVATURE_4": 0.01}


def stop_after_silence(path: dict | None, speed: float = 13.0, path_stops_early_s: float | None = None,
                       max_s: float = 15.0):
    """Engaged on a straight (curvature 0, heading 0), sending `path` with every heartbeat; then
    the planner falls silent (commands, heartbeat and path at once, as a killed process).
    `path_stops_early_s`: the path frames stop this long before the rest. Returns the ECU, the
    snapshot at the stop's start, the odometer [m] when the last path frame arrived, and per step
    of the stop (odometer [m], heading [rad], curvature request [1/m])."""
    ecu = Ecu(speed=speed)
    planner = PlannerSim(ecu, path=path)
    planner.engage()
    planner.run_ms(1000)
    if path_stops_early_s is not None:
        planner.path = None
        planner.run_ms(int(path_stops_early_s * 1000))
    odometer_at_last_path = ecu.snapshot().odometer
    if planner.path is not None:
        planner.send_path_now()  # the last path: the ECU takes it in before its next step, here
    planner.send_command = planner.send_heartbeat = False
    planner.path = None
    start, trace = None, []
    for _ in range(int(max_s / DT)):
        planner.run_ms(10)
        snap = ecu.snapshot()
        if snap.state == STATE["ENGAGED"]:
            continue
        if start is None:
            start = snap
        trace.append((snap.odometer, snap.heading, snap.curvature_request))
        if snap.state == STATE["STANDBY"]:
            break
    return ecu, start, odometer_at_last_path, np.array(trace)


def test_safe_stop_after_the_planner_falls_silent_steers_to_its_last_paths_headings():
    ecu, start, s_path, trace = stop_after_silence(TURNING_PATH)
    assert start.reason == REASON["COMMAND_TIMEOUT"] and start.stop_follows_path == 1
    assert ecu.counters().path_stops == 1  # in the exit line and on the rig: lap-ecu's "path stops"
    odo, heading, k = trace.T
    # The path's heading at each knot passed: 0.1 rad per 10 m segment from heading 0, reached
    # within the steering's rate limit and lag (the stop ends about 38 m on, before knot 4).
    passed = [i for i in (1, 2, 3) if odo[-1] > s_path + 10.0 * i]
    assert passed == [1, 2, 3]
    for i in passed:
        at_knot = heading[np.searchsorted(odo, s_path + 10.0 * i)]
        assert at_knot == pytest.approx(0.1 * i, abs=0.02), (i, at_knot)
    # steering under the ECU's curvature-rate limit (0.12 1/(m s) at 5 m/s, less above) and its
    # curvature bound (0.2 1/m), never opposite to the turn
    assert np.abs(np.diff(k)).max() <= 0.12 * DT + 1e-12
    assert k.min() >= 0.0 and k.max() <= 0.2
    assert ecu.state == STATE["STANDBY"] and ecu.snapshot().speed == 0.0


def test_safe_stop_without_a_path_holds_the_curvature():
    ecu, start, _, trace = stop_after_silence(None)
    assert start.stop_follows_path == 0 and np.all(trace[:, 2] == 0.0) and ecu.counters().path_stops == 0


def test_a_stale_or_empty_path_is_not_followed():
    # the path frames stopped 0.5 s before the rest: older than its 3 cycles (300 ms)
    _, start, _, trace = stop_after_silence(TURNING_PATH, path_stops_early_s=0.5)
    assert start.stop_follows_path == 0 and np.all(trace[:, 2] == 0.0)
    # KNOT_SPACING 0: the planner says it has no path
    _, start, _, trace = stop_after_silence({**TURNING_PATH, "KNOT_SPACING": 0.0})
    assert start.stop_follows_path == 0 and np.all(trace[:, 2] == 0.0)


def test_a_stop_for_a_second_sender_holds_the_curvature_whatever_the_path():
    ecu = Ecu(speed=13.0)
    planner = PlannerSim(ecu, path=TURNING_PATH)
    planner.engage()
    planner.run_ms(300)
    assert ecu.snapshot().path_fresh == 1
    for _ in range(3):  # a spoofer interleaving its own sequence on the command ID
        planner.send_cmd_now(counter=(planner.cmd_counter + 7) % 16, TARGET_CURVATURE=0.05)
        planner.run_ms(20)
    s = ecu.snapshot()
    assert s.reason == REASON["SEQUENCE_CONFLICT"] and s.stop_follows_path == 0
    planner.run_ms(3000)
    assert ecu.snapshot().curvature_request == pytest.approx(s.curvature_request)


def test_corrupt_path_frames_are_counted_and_never_stop_the_vehicle():
    ecu = Ecu(speed=13.0)
    planner = PlannerSim(ecu)
    planner.engage()
    for _ in range(20):  # two seconds of corrupt path frames beside a healthy command stream
        planner.send_path_now(corrupt_crc=True, **TURNING_PATH)
        planner.run_ms(100)
    s = ecu.snapshot()
    assert s.state == STATE["ENGAGED"] and s.path_fresh == 0
    assert ecu.counters().bad_crc == 20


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

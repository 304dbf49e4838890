"""The ECU's own command limits: dense around every limit, sparse across the whole range, in the
engaged state (clamped and counted) and the not-engaged state (nothing reaches the actuators)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ecu_harness import STATE, Ecu, PlannerSim

# The ECU's limits (firmware_sim/ecu/src/limits.c), restated here on purpose: the test is the
# second, independent statement of the specification.
ACCEL_MIN, ACCEL_MAX = -5.0, 3.0          # m/s^2
JERK_MAX = 10.0                           # m/s^3
K_SPEEDS = [0.0, 5.0, 10.0, 20.0, 40.0]   # m/s
K_MAX = [0.20, 0.15, 0.06, 0.012, 0.003]  # 1/m
K_RATE = [0.20, 0.12, 0.05, 0.0125, 0.003125]  # 1/(m s)
LAT_ACCEL_MAX = 3.0                       # m/s^2
DT = 0.01                                 # s

# Raw resolution of the command signals (DBC): accel 0.001 m/s^2, curvature 1e-5 1/m.
ACCEL_RES, K_RES = 0.001, 1e-5


def k_max(v: float) -> float:
    return float(np.interp(v, K_SPEEDS, K_MAX))


def k_rate(v: float) -> float:
    return float(np.interp(v, K_SPEEDS, K_RATE))


def settle(planner: PlannerSim, ms: int = 1500, **command) -> None:
    planner.command.update(command)
    planner.run_ms(ms)


def on_grid(value: float, res: float) -> float:
    return round(value / res) * res


@pytest.mark.parametrize("limit", [ACCEL_MIN, ACCEL_MAX])
@pytest.mark.parametrize("offset", [-3, -1, 0, 1, 3])  # raw steps of the signal around the limit
def test_accel_range_dense_engaged(limit, offset):
    ecu = Ecu(speed=20.0)  # fast enough that -5 m/s^2 for 1.5 s does not reach standstill
    planner = PlannerSim(ecu)
    planner.engage()
    target = limit + offset * ACCEL_RES
    before = ecu.counters().accel_clamps
    settle(planner, TARGET_ACCEL=target)
    applied = ecu.snapshot().accel_request
    assert applied == pytest.approx(min(max(target, ACCEL_MIN), ACCEL_MAX), abs=1e-9)
    if offset != 0:
        beyond = (offset > 0) == (limit == ACCEL_MAX)
        assert (ecu.counters().accel_clamps > before) == beyond


@pytest.mark.parametrize("target", np.linspace(-10.0, 10.0, 11).tolist())
def test_accel_range_sparse_engaged(target):
    ecu = Ecu(speed=30.0)
    planner = PlannerSim(ecu)
    planner.engage()
    settle(planner, 1200, TARGET_ACCEL=target)
    assert ACCEL_MIN <= ecu.snapshot().accel_request <= ACCEL_MAX
    assert ecu.snapshot().accel_request == pytest.approx(min(max(target, ACCEL_MIN), ACCEL_MAX), abs=1e-9)


@pytest.mark.parametrize("step_scale", [0.5, 0.99, 1.0, 1.01, 2.0, 50.0])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_jerk_limit_dense_engaged(step_scale, sign):
    ecu = Ecu(speed=20.0)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    planner.run_ms(200)
    step = sign * JERK_MAX * DT * step_scale
    before = ecu.counters().jerk_clamps
    planner.send_command = False
    planner.send_cmd_now(TARGET_ACCEL=on_grid(step, ACCEL_RES))
    ecu.run_ms(10)  # one step: the frame is received before the step at its arrival time, which applies it
    applied = ecu.snapshot().accel_request
    assert abs(applied) <= JERK_MAX * DT + 1e-12
    expect = max(-JERK_MAX * DT, min(JERK_MAX * DT, on_grid(step, ACCEL_RES)))
    assert applied == pytest.approx(expect, abs=1e-12)
    assert (ecu.counters().jerk_clamps > before) == (abs(on_grid(step, ACCEL_RES)) > JERK_MAX * DT + 1e-12)


def test_jerk_limit_bounds_every_cycle_of_a_random_command_sequence():
    rng = np.random.default_rng(5)
    ecu = Ecu(speed=30.0)
    planner = PlannerSim(ecu)
    planner.engage()
    prev = ecu.snapshot().accel_request
    for target in rng.uniform(-10, 10, 80):
        planner.command["TARGET_ACCEL"] = float(target)
        for _ in range(2):
            planner.run_ms(10)
            a = ecu.snapshot().accel_request
            assert abs(a - prev) <= JERK_MAX * DT + 1e-12
            assert ACCEL_MIN <= a <= ACCEL_MAX
            prev = a


@pytest.mark.parametrize("speed", [0.0, 2.0, 3.0])  # where the steering geometry binds, not lat accel
@pytest.mark.parametrize("offset", [-3, -1, 0, 1, 3])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_curvature_limit_dense_engaged(speed, offset, sign):
    ecu = Ecu(speed=speed)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    limit = k_max(speed)
    target = sign * on_grid(limit + offset * K_RES, K_RES)
    before = ecu.counters().curvature_clamps
    settle(planner, 2000, TARGET_CURVATURE=target)
    s = ecu.snapshot()
    assert s.speed == pytest.approx(speed)
    expect = math.copysign(min(abs(target), limit), target)
    assert s.curvature_request == pytest.approx(expect, abs=1e-12)
    if offset != 0:  # exactly on the limit, float rounding may go either way: value checked above
        assert (ecu.counters().curvature_clamps > before) == (offset > 0)


@pytest.mark.parametrize("speed", [5.0, 10.0, 15.0, 25.0, 35.0])  # where lat accel binds
@pytest.mark.parametrize("offset", [-3, -1, 0, 1, 3])
def test_lateral_accel_limit_dense_engaged(speed, offset):
    ecu = Ecu(speed=speed)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    limit = LAT_ACCEL_MAX / speed ** 2
    assert limit < k_max(speed)
    target = on_grid(limit, K_RES) + offset * K_RES
    before = ecu.counters().lat_accel_clamps
    settle(planner, 2000, TARGET_CURVATURE=target)
    s = ecu.snapshot()
    assert s.curvature_request == pytest.approx(min(target, limit), abs=1e-12)
    assert s.speed ** 2 * abs(s.curvature_request) <= LAT_ACCEL_MAX + 1e-9
    if offset != 0:
        assert (ecu.counters().lat_accel_clamps > before) == (target > limit)
    assert ecu.counters().curvature_clamps == 0


@pytest.mark.parametrize("speed", [0.0, 2.5, 5.0, 10.0, 20.0, 30.0])
@pytest.mark.parametrize("offset", [-2, -1, 1, 2, 50])  # raw curvature steps around the per-period limit
def test_curvature_rate_limit_dense_engaged(speed, offset):
    ecu = Ecu(speed=speed)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    planner.run_ms(100)
    per_period = k_rate(speed) * DT
    sent = on_grid(per_period, K_RES) + offset * K_RES
    before = ecu.counters().curvature_rate_clamps
    planner.send_command = False
    planner.send_cmd_now(TARGET_CURVATURE=sent)
    ecu.run_ms(10)  # one step: the frame is received before the step at its arrival time, which applies it
    applied = ecu.snapshot().curvature_request
    assert abs(applied) <= per_period + 1e-15
    assert applied == pytest.approx(min(sent, per_period), abs=1e-15)
    assert (ecu.counters().curvature_rate_clamps > before) == (sent > per_period)


@pytest.mark.parametrize("speed", [0.0, 1.0, 4.0, 8.0, 12.0, 18.0, 27.0, 45.0])
@pytest.mark.parametrize("target", [-0.32, -0.1, -0.01, 0.0, 0.004, 0.05, 0.32])
def test_curvature_sparse_engaged_all_lateral_bounds_hold(speed, target):
    ecu = Ecu(speed=speed)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    prev = ecu.snapshot().curvature_request
    planner.command["TARGET_CURVATURE"] = target
    for _ in range(150):
        planner.run_ms(10)
        s = ecu.snapshot()
        k = s.curvature_request
        assert abs(k) <= k_max(s.speed) + 1e-12
        assert abs(k - prev) <= k_rate(s.speed) * DT + 1e-12
        if s.speed > 0.5:
            assert s.speed ** 2 * abs(k) <= LAT_ACCEL_MAX + 1e-9
        prev = k
    bound = k_max(speed) if speed <= 0.5 else min(k_max(speed), LAT_ACCEL_MAX / speed ** 2)
    assert k == pytest.approx(math.copysign(min(abs(target), bound), target), abs=1e-12)


def test_clamp_counts_are_reported_and_saturate():
    ecu = Ecu(speed=20.0)
    planner = PlannerSim(ecu)
    planner.engage()
    planner.command.update(TARGET_ACCEL=8.0, TARGET_CURVATURE=0.3)
    planner.run_ms(3000)  # 300 periods, every one clamped
    status = ecu.take_tx("ECU_STATUS")[-1].decode()
    c = ecu.counters()
    assert c.accel_clamps >= 290 and c.lat_accel_clamps >= 290
    assert status["ACCEL_CLAMPS"] == 255 and status["LAT_ACCEL_CLAMPS"] == 255  # 8-bit fields saturate
    assert 0 < status["JERK_CLAMPS"] < 255 and 0 < status["CURVATURE_RATE_CLAMPS"] < 255
    assert status["CURVATURE_CLAMPS"] == min(c.curvature_clamps, 255)


@pytest.mark.parametrize("accel", [-10.0, -5.0, -1.0, 0.0, 1.0, 3.0, 10.0])
@pytest.mark.parametrize("curvature", [-0.32, 0.0, 0.05, 0.32])
@pytest.mark.parametrize("speed", [0.0, 10.0])
def test_not_engaged_commands_never_reach_the_actuators(accel, curvature, speed):
    ecu = Ecu(speed=speed)
    planner = PlannerSim(ecu)
    planner.command.update(ENGAGE_REQUEST=0, TARGET_ACCEL=accel, TARGET_CURVATURE=curvature)
    planner.run_ms(1000)
    s = ecu.snapshot()
    assert s.state == STATE["STANDBY"]
    assert s.accel_request == 0.0 and s.curvature_request == 0.0
    assert s.speed == pytest.approx(speed) and s.y == 0.0 and s.heading == 0.0
    c = ecu.counters()
    assert c.accel_clamps == c.jerk_clamps == c.curvature_clamps == c.curvature_rate_clamps == c.lat_accel_clamps == 0


@pytest.mark.parametrize("limit", [ACCEL_MIN, ACCEL_MAX])
@pytest.mark.parametrize("offset", [-1, 0, 1])
def test_not_engaged_dense_at_the_accel_limits(limit, offset):
    ecu = Ecu(speed=5.0)
    planner = PlannerSim(ecu)
    planner.command.update(MODE=0, TARGET_ACCEL=limit + offset * ACCEL_RES)  # requesting, mode OFF
    planner.run_ms(500)
    assert ecu.state == STATE["STANDBY"] and ecu.snapshot().accel_request == 0.0
    assert ecu.counters().accel_clamps == 0

"""The HIL suite's witness, `firmware_sim.rig.buslog`, on constructed candump logs.

No processes: these pin down what the HIL assertions rely on (counts, E2E classes, the ECU
timeline, ECU-period counting, the nuPlan comfort check) on logs whose truth is known. Marked
`hil` so `pytest -m hil` checks the witness together with the tests that use it.
"""
from __future__ import annotations

import math

import can
import numpy as np
import pytest

from lap_vehicle.bus import Encoder
from firmware_sim.rig.buslog import BusLog, COMFORT_BOUNDS

pytestmark = pytest.mark.hil

T0 = 1_700_000_000.0  # [s] log time of the first frame


def write_log(path, accel_of_t, duration_s=6.0, fault_at=None, extras=(), stamp_of=lambda t: T0 + t):
    """An ECU's bus: VEHICLE_STATE/DYNAMICS 100 Hz, EGO_POSE 50 Hz, ECU_STATUS/DIAG 10 Hz.

    The vehicle drives straight along +x with acceleration accel_of_t(t) [m/s^2]; the ECU is
    STANDBY for 0.5 s, ENGAGED, and SAFE_STOP (COMMAND_TIMEOUT) from `fault_at` [s] on.
    """
    enc = Encoder()
    logger = can.Logger(str(path))
    v = x = 0.0
    dt = 0.01
    for k in range(int(duration_s / dt)):
        t = k * dt
        a = accel_of_t(t)
        v = max(0.0, v + a * dt)
        x += v * dt
        fault = fault_at is not None and t >= fault_at
        state = 1 if t < 0.5 else (3 if fault else 2)
        stamp = stamp_of(t)

        def put(name, values):
            logger(enc.message(name, values, timestamp=stamp, clamp=True))

        put("VEHICLE_STATE", {"ENGAGED": int(state == 2), "STANDSTILL": int(v == 0.0), "FAULT": int(fault),
                              "SPEED": v, "ACCEL": a, "CURVATURE": 0.0})
        put("VEHICLE_DYNAMICS", {"YAW_RATE": 0.0, "LAT_ACCEL": 0.0, "STEER_ANGLE": 0.0})
        if k % 2 == 0:
            put("EGO_POSE", {"X": x, "Y": 0.0, "HEADING": 0.0})
        if k % 10 == 0:
            put("ECU_STATUS", {"STATE": state, "REASON": 2 if fault else (1 if state == 2 else 0),
                               "ACCEL_CLAMPS": 0, "JERK_CLAMPS": 3, "CURVATURE_CLAMPS": 0,
                               "CURVATURE_RATE_CLAMPS": 0, "LAT_ACCEL_CLAMPS": 0})
            put("ECU_DIAG", {"BAD_CRC_COUNT": 1, "SEQUENCE_ERROR_COUNT": 0, "BAD_LENGTH_COUNT": 0,
                             "UNKNOWN_ID_COUNT": 1, "TIMEOUT_COUNT": int(fault)})
    for msg in extras:
        logger(msg)
    logger.stop()


def test_counts_e2e_classes_and_timeline(tmp_path):
    enc = Encoder()
    good = enc.message("PLANNER_COMMAND", {"ENGAGE_REQUEST": 1, "MODE": 1, "TARGET_ACCEL": 0.5,
                                           "TARGET_CURVATURE": 0.0, "TARGET_SPEED": 5.0}, timestamp=T0 + 6.1)
    repeated = can.Message(arbitration_id=0x100, data=good.data, is_extended_id=False, timestamp=T0 + 6.12)
    corrupt = bytearray(enc.encode("PLANNER_COMMAND", {"ENGAGE_REQUEST": 1, "MODE": 1, "TARGET_ACCEL": 0.5,
                                                       "TARGET_CURVATURE": 0.0, "TARGET_SPEED": 5.0}))
    corrupt[0] ^= 0xFF
    bad = can.Message(arbitration_id=0x100, data=corrupt, is_extended_id=False, timestamp=T0 + 6.14)
    unknown = can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False, timestamp=T0 + 6.16)
    write_log(tmp_path / "bus.log", lambda t: 1.0 if 0.5 <= t < 3.0 else 0.0, fault_at=3.0,
              extras=(good, repeated, bad, unknown))
    log = BusLog.load(tmp_path / "bus.log")
    counts = log.counts_by_name()
    assert counts["VEHICLE_STATE"] == 600 and counts["EGO_POSE"] == 300 and counts["ECU_STATUS"] == 60
    assert counts["PLANNER_COMMAND"] == 3 and counts["UNKNOWN"] == 1
    assert log.unknown_ids() == {0x7AB: 1}
    assert log.e2e_summary()["PLANNER_COMMAND"] == {"ok": 1, "repeated": 1, "bad_crc": 1}
    assert set(log.e2e_summary()["VEHICLE_STATE"]) == {"ok"}
    assert [(c.state, c.reason) for c in log.ecu_timeline()] == [
        ("STANDBY", "NONE"), ("ENGAGED", "ENGAGE_REQUESTED"), ("SAFE_STOP", "COMMAND_TIMEOUT")]
    assert log.first_state("SAFE_STOP").t == pytest.approx(T0 + 3.0)
    fault = log.first_vehicle_fault_after(T0 + 2.5)
    assert fault.t == pytest.approx(T0 + 3.0)
    assert log.ecu_periods_between(T0 + 2.5, fault.t) == 50  # 0.5 s of 10 ms periods
    assert log.rate_hz("VEHICLE_STATE") == pytest.approx(100.0, rel=1e-6)
    lim = log.limiter_summary()
    assert lim["clamps"]["JERK_CLAMPS"] == 3 and lim["diag"]["UNKNOWN_ID_COUNT"] == 1
    k = log.kinematics()
    assert k["speed"].max() == pytest.approx(2.5, abs=0.02)
    assert np.abs(k["jerk_ecu"]).max() == pytest.approx(100.0, abs=0.2)  # the 1 m/s^2 step in one 10 ms period


def test_comfort_accepts_a_gentle_drive(tmp_path):
    # 1 m/s^2 eased in and out over 2 s: jerk <= pi/2 m/s^3, well inside every bound.
    write_log(tmp_path / "bus.log", lambda t: math.sin(math.pi * min(max(t - 0.5, 0.0), 2.0) / 2.0) ** 2 * 1.0
              if t < 3.5 else max(0.0, 1.0 - (t - 3.5)))
    result = BusLog.load(tmp_path / "bus.log").comfort()
    assert result.ok, result
    assert result.worst["lon_accel_max"] == pytest.approx(1.0, abs=0.1)
    assert result.samples == pytest.approx(59, abs=1)  # 10 Hz over the 6 s log


def test_comfort_flags_a_hard_brake(tmp_path):
    # 3 m/s^2 to 15 m/s, then a -6 m/s^2 brake: beyond nuPlan's -4.05 m/s^2 and its jerk bounds.
    write_log(tmp_path / "bus.log", lambda t: 3.0 if t < 5.0 else -6.0, duration_s=7.0)
    result = BusLog.load(tmp_path / "bus.log").comfort()
    assert not result.ok
    assert not result.checks["lon_accel"] and not result.checks["lon_jerk"]
    assert result.worst["lon_accel_min"] < COMFORT_BOUNDS["lon_accel_min"]
    assert result.checks["yaw_rate"] and result.checks["lat_accel"]


def test_ecu_clock_recovers_simulated_time_from_a_lock_step_log(tmp_path):
    # A lock-step run logs the hub's wall-clock relay times: bursts and pauses, nothing like the
    # ECU's 10 ms periods. Counting VEHICLE_STATE frames gives simulated time back.
    rng = np.random.default_rng(0)
    wall = np.cumsum(rng.exponential(0.004, 1000))  # [s] irregular, about 2.5x faster than real time
    gentle = lambda t: math.sin(math.pi * min(max(t - 0.5, 0.0), 2.0) / 2.0) ** 2 if t < 3.5 else max(0.0, 1.0 - (t - 3.5))
    write_log(tmp_path / "lockstep.log", gentle, stamp_of=lambda t: T0 + wall[round(t / 0.01)])
    write_log(tmp_path / "realtime.log", gentle)
    lockstep = BusLog.load(tmp_path / "lockstep.log")
    sim = lockstep.on_ecu_clock()
    t, _ = sim.series("VEHICLE_STATE", "SPEED")
    np.testing.assert_allclose(np.diff(t), 0.01)
    assert sim.first_state("ENGAGED").t == pytest.approx(0.5)
    real = BusLog.load(tmp_path / "realtime.log").comfort()
    assert sim.comfort().worst == pytest.approx(real.worst, abs=1e-4)
    # on wall-clock times the 6 s drive spans well under 6 s: its derivatives would be wrong
    assert lockstep.duration_s < 5.0 and sim.duration_s == pytest.approx(5.99)

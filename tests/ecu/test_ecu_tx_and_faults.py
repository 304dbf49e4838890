"""What the ECU publishes (rates, E2E) and the TX fault injection used by the HIL tests."""
from __future__ import annotations

from collections import Counter

import pytest

from firmware_sim.ecu import frames
from ecu_harness import STATE, Ecu, PlannerSim

RATES_HZ = {"VEHICLE_STATE": 100, "VEHICLE_DYNAMICS": 100, "EGO_POSE": 50, "ECU_STATUS": 10, "ECU_DIAG": 10}


def test_publish_rates_and_e2e(ecu):
    ecu.run_ms(2000)
    by_name = Counter(f.name for f in ecu.tx)
    assert by_name == {name: 2 * hz for name, hz in RATES_HZ.items()}
    for name in RATES_HZ:
        sent = [f for f in ecu.tx if f.name == name]
        assert all(frames.check(name, f.data) for f in sent)
        counters = [f.decode()["COUNTER"] for f in sent]
        assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))
        times = [f.t_us for f in sent]
        assert {b - a for a, b in zip(times, times[1:])} == {1_000_000 // RATES_HZ[name]}


def test_vehicle_state_content_follows_the_plant():
    ecu = Ecu(speed=12.34)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=1.0, TARGET_CURVATURE=0.01)
    planner.run_ms(2000)
    s = ecu.snapshot()
    vs = ecu.take_tx("VEHICLE_STATE")[-1].decode()
    dyn = ecu.take_tx("VEHICLE_DYNAMICS")[-1].decode()
    assert vs["ENGAGED"] == 1 and vs["STANDSTILL"] == 0 and vs["FAULT"] == 0
    assert vs["SPEED"] == pytest.approx(s.speed, abs=0.01)
    assert vs["ACCEL"] == pytest.approx(s.accel, abs=0.001)
    assert vs["CURVATURE"] == pytest.approx(s.curvature, abs=1e-5)
    assert dyn["YAW_RATE"] == pytest.approx(s.speed * s.curvature, abs=1e-4)
    assert dyn["LAT_ACCEL"] == pytest.approx(s.speed ** 2 * s.curvature, abs=1e-3)


def test_out_of_range_values_are_clamped_into_the_signal_range():
    ecu = Ecu(x=5242.0, speed=60.0)
    ecu.run_ms(1000)  # drives off the edge of the EGO_POSE range at 60 m/s
    pose = ecu.take_tx("EGO_POSE")[-1].decode()
    assert pose["X"] == pytest.approx(5242.87)


def test_drop_share_drops_about_that_share():
    ecu = Ecu(tx_drop_share=0.3, seed=42)
    ecu.run_ms(5000)
    c = ecu.counters()
    share = c.tx_dropped / (c.tx_dropped + c.tx_frames)
    assert 0.27 < share < 0.33
    assert all(frames.check(f.name, f.data) for f in ecu.tx)


def test_freeze_counter():
    ecu = Ecu(tx_freeze_counter=1)
    ecu.run_ms(500)
    assert {f.decode()["COUNTER"] for f in ecu.take_tx("VEHICLE_STATE")} == {0}


def test_corrupt_crc_share():
    ecu = Ecu(tx_corrupt_share=1.0)
    ecu.run_ms(200)
    assert ecu.tx and not any(frames.check(f.name, f.data) for f in ecu.tx)


def test_delay_shifts_every_frame():
    ecu = Ecu(tx_delay_s=0.05)
    ecu.run_ms(500)
    vs = ecu.take_tx("VEHICLE_STATE")
    assert vs[0].t_us == 50_000
    assert [f.t_us for f in vs[:3]] == [50_000, 60_000, 70_000]
    assert [f.decode()["COUNTER"] for f in vs[:3]] == [1, 2, 3]  # order kept


def test_silent_publishes_nothing_but_keeps_running():
    ecu = Ecu(tx_silent=1, speed=3.0)
    planner = PlannerSim(ecu)
    planner.engage()
    assert ecu.tx == [] and ecu.counters().tx_dropped > 0


def test_faults_start_after_the_given_time():
    ecu = Ecu(tx_silent=1, fault_start_s=1.0)
    ecu.run_ms(2000)
    times = [f.t_us for f in ecu.take_tx("VEHICLE_STATE")]
    assert len(times) == 100 and max(times) < 1_000_000


def test_hal_send_failure_is_counted_and_changes_nothing(ecu, planner):
    ecu.lib.hal_fake_set_send_fails(1)
    planner.engage()
    ecu.lib.hal_fake_set_send_fails(0)
    assert ecu.counters().tx_errors > 0 and ecu.state == STATE["ENGAGED"]


def test_a_late_loop_replays_a_few_periods_then_skips_and_counts():
    ecu = Ecu(speed=10.0)
    ecu.run_ms(100)
    cycles = ecu.counters().cycles
    ecu.lib.hal_fake_set_now(ecu.lib.hal_fake_now() + 35_000)  # the process stalled 35 ms
    ecu.run_ms(1)
    assert ecu.counters().cycles == cycles + 4 and ecu.counters().overruns == 0  # replayed
    x = ecu.snapshot().x
    ecu.lib.hal_fake_set_now(ecu.lib.hal_fake_now() + 1_000_000)  # stalled for a second
    ecu.run_ms(1)
    c = ecu.counters()
    assert c.overruns >= 90  # too late to replay: skipped and counted
    assert ecu.snapshot().x == pytest.approx(x + 0.1, abs=1e-9)  # the plant never jumps

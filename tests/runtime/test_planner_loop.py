"""The planning loop in lock-step with a fake clock: miss → reuse → safe stop → recovery."""
from dataclasses import replace

import numpy as np
import pytest

from lap_vehicle.bus import Decoder, Encoder
from lap_vehicle.features.snapshot import LanePolyline
from lap_vehicle.runtime.inputs import InputCache
from lap_vehicle.runtime.planner_loop import LoopConfig, MapContext, PlanningLoop
from lap_vehicle.runtime.selection import EGO_LENGTH
from lap_vehicle.runtime.setpoints import (MODE_DRIVE, MODE_SAFE_STOP, STATE_ACTIVE,
                                           STATE_DEGRADED, STATE_SAFE_STOP, STATE_STANDBY,
                                           SetpointStream)
from lap_vehicle.runtime.timing import FakeClock
from lap_vehicle.runtime.watchdog import LatencyWatchdog

SPEED = 10.0  # [m/s]


class SleepyPlanner:
    """A straight 10 m/s plan; on the cycles listed in `slow`, inference takes `delay` s."""

    def __init__(self, clock, slow=(), delay=0.08, nan_on=()):
        self.clock, self.slow, self.delay, self.nan_on = clock, set(slow), delay, set(nan_on)
        self.calls = 0

    def __call__(self, features):
        call, self.calls = self.calls, self.calls + 1
        if call in self.slow:
            self.clock.advance(self.delay)
        t = 0.1 * np.arange(1, 81)
        plan = np.stack([SPEED * t, 0 * t, np.ones_like(t), 0 * t], -1)[None].repeat(2, 0)
        if call in self.nan_on:
            plan[:] = np.nan
        return plan


def _straight_lane():
    x = np.linspace(-50, 500, 111)
    return LanePolyline(id=1, centerline=np.stack([x, 0 * x], 1),
                        left_boundary=np.stack([x, 0 * x + 1.75], 1),
                        right_boundary=np.stack([x, 0 * x - 1.75], 1), speed_limit=15.0)


class Rig:
    """Feeds the input cache with valid frames at the fake time, as the ECU and sensor would."""

    def __init__(self, planner_slow=(), nan_on=(), config=None, object_timeout_s=None, map_context=None,
                 thread_times=None, steal_clock=None):
        self.clock = FakeClock()
        self.encoder = Encoder()
        timeouts = {"OBJECT_LIST_HEADER": object_timeout_s} if object_timeout_s else None
        self.inputs = InputCache(clock=self.clock.now, timeouts_s=timeouts)
        self.stream = SetpointStream(bus=None, clock=self.clock)
        self.watchdog = LatencyWatchdog(budget_s=0.06)
        self.planner = SleepyPlanner(self.clock, planner_slow, nan_on=nan_on)
        self.loop = PlanningLoop(self.clock, self.inputs, self.planner,
                                 map_context or MapContext(lanes=[_straight_lane()], route_lane_ids=[1]),
                                 self.stream, self.watchdog, config or LoopConfig(),
                                 thread_times=thread_times, steal_clock=steal_clock)
        self.x = 0.0
        self.feed_vehicle = True
        self.feed_objects = True
        self.ecu_status = {"STATE": 2, "REASON": 1}  # ENGAGED, ENGAGE_REQUESTED

    def feed(self):
        enc, put = self.encoder, self.inputs.on_message_received
        if self.feed_vehicle:
            put(enc.message("VEHICLE_STATE", {"ENGAGED": 1, "STANDSTILL": 0, "FAULT": 0,
                                              "SPEED": SPEED, "ACCEL": 0.0, "CURVATURE": 0.0}))
        put(enc.message("EGO_POSE", {"X": self.x, "Y": 0.0, "HEADING": 0.0}))
        put(enc.message("ECU_STATUS", {**self.ecu_status, "ACCEL_CLAMPS": 0, "JERK_CLAMPS": 0,
                                       "CURVATURE_CLAMPS": 0, "CURVATURE_RATE_CLAMPS": 0,
                                       "LAT_ACCEL_CLAMPS": 0}))
        if not self.feed_objects:
            return
        put(enc.message("OBJECT_LIST_HEADER", {"SENSOR_STATUS": 0, "NUM_OBJECTS": 1,
                                               "MEAS_CYCLE": 0, "MEAS_LATENCY": 0.0}))
        put(enc.message("OBJECT_GENERAL", {"OBJ_ID": 7, "X": 30.0, "Y": 3.5, "VX": 10.0, "VY": 0.0}))
        put(enc.message("OBJECT_EXTENDED", {"OBJ_ID": 7, "OBJ_INDEX": 0, "CLASS": 1, "LENGTH": 4.5,
                                            "WIDTH": 1.9, "HEADING": 0.0, "EXIST_PROB": 1.0}))

    def cycle(self):
        self.feed()
        record = self.loop.step()
        command = Decoder().decode_message(self.stream.tick())
        # Next cycle starts on the next 100 ms deadline (the slow model may have used some).
        start = record.start
        self.clock.sleep_until(start + 0.1)
        self.x += SPEED * 0.1
        return record, command


def test_miss_reuse_safe_stop_recovery_sequence():
    # Calls 3..7 are slow: 4 reuses, then the 5th consecutive miss is a safe stop; 8 recovers.
    rig = Rig(planner_slow=range(3, 8))
    outcomes, states, commands = [], [], []
    for _ in range(10):
        record, command = rig.cycle()
        outcomes.append(record.outcome)
        states.append(rig.loop.state)
        commands.append(command.values)
    assert outcomes == ["planned"] * 3 + ["reused"] * 4 + ["safe_stop"] + ["planned"] * 2
    assert states == [STATE_ACTIVE] * 3 + [STATE_DEGRADED] * 4 + [STATE_SAFE_STOP] + [STATE_ACTIVE] * 2
    assert rig.watchdog.deadline_misses == 5 and rig.watchdog.longest_miss_streak == 5
    # Engaged all along: the stall never disengaged, the safe stop was flagged on the bus.
    assert all(c["ENGAGE_REQUEST"] == 1 for c in commands)
    assert commands[7]["MODE"] == MODE_SAFE_STOP and commands[8]["MODE"] == MODE_DRIVE
    assert commands[2]["TARGET_ACCEL"] == pytest.approx(0.0, abs=0.01)  # cruise plan


def test_safe_stop_brakes_within_its_jerk_limit():
    rig = Rig(planner_slow=range(2, 20))
    for _ in range(8):
        rig.cycle()
    assert rig.loop.state == STATE_SAFE_STOP
    accels = []
    for _ in range(100):
        rig.clock.advance(0.02)
        accels.append(Decoder().decode_message(rig.stream.tick()).values["TARGET_ACCEL"])
    assert min(accels) == pytest.approx(-3.0, abs=0.01)
    assert np.abs(np.diff(accels) / 0.02).max() <= 2.5 + 0.1  # encoding resolution 1 mm/s^2


def test_reused_plan_is_time_shifted():
    rig = Rig(planner_slow=[2])
    rig.cycle()
    rig.cycle()
    first_plan_start = rig.loop.trajectory.start_time
    record, _ = rig.cycle()
    assert record.outcome == "reused"
    assert rig.loop.trajectory.start_time == first_plan_start  # same plan, sampled later
    assert rig.stream.status.plan_reused


def test_each_deadline_miss_is_kept_with_its_stages_and_attributed_by_the_threads_cpu_time(tmp_path):
    """Two cycles with an 80 ms inference overrun the 60 ms budget. In one the planning thread
    computed for all 80 ms (work); in the other it computed for 5 ms and spent 70 ms of the rest
    on a run queue (waited, queued). The report keeps both misses whole, with the refinement's
    stages of a refined cycle beside the others and the thread's times per stage; a cycle without
    a CPU clock reading is unknown."""
    import json

    from lap_vehicle.runtime.timing import ThreadTimes

    times = {"cpu": 0.0, "queued": 0.0, "slices": 0.0}  # the planning thread's, on the test's own clock
    rig = Rig(planner_slow=[2, 4], thread_times=lambda: ThreadTimes(**times), steal_clock=lambda: 0.0)
    planner, cpu_per_call = rig.planner, {2: 0.080, 4: 0.005}

    def planner_using_cpu(features):
        times["cpu"] += cpu_per_call.get(planner.calls, 0.001)
        if planner.calls == 4:
            times["queued"] += 0.070
            times["slices"] += 9
        return planner(features)

    rig.loop.planner = planner_using_cpu
    records = [rig.cycle()[0] for _ in range(6)]
    assert [r.missed for r in records] == [False, False, True, False, True, False]
    assert records[2].cpu == pytest.approx(0.080) and records[4].cpu == pytest.approx(0.005)
    assert records[4].queued == pytest.approx(0.070) and records[4].slices == 9 and records[4].steal == 0.0
    assert records[4].stage_times["inference"].queued == pytest.approx(0.070)
    assert records[4].stage_times["smoothing"].queued == 0.0
    assert {f"refine_{stage}" for stage in ("candidates", "agents", "road", "score")} <= set(records[0].stages)
    report = json.loads(rig.watchdog.write_report(tmp_path).read_text())
    # the work miss's inference used 80x the run's median CPU time: counted as the machine's too
    assert report["overrun_attribution"] == {"waited": 1, "work": 1, "unknown": 0, "work_slowed": 1,
                                             "waited_queued": 1, "waited_steal": 0, "waited_blocked": 0}
    work, waited = report["overruns"]
    assert (work["index"], work["attribution"], waited["index"], waited["attribution"]) == (2, "work", 4, "waited")
    assert waited["cpu_ms"] == pytest.approx(5.0) and waited["waited_ms"] == pytest.approx(waited["total_ms"] - 5.0)
    assert waited["waited_in"] == "queued" and waited["queued_ms"] == pytest.approx(70.0)
    assert waited["blocked_ms"] == pytest.approx(waited["total_ms"] - 75.0)
    assert waited["stages_cpu_ms"]["inference"] == pytest.approx(5.0) and waited["stages_slices"]["inference"] == 9
    assert work["stages_ms"]["inference"] == pytest.approx(80.0) and "input_age" not in work["stages_ms"]
    assert {"p50_ms", "max_ms"} <= set(report["stages"]["refine_candidates"])  # the loop's own stages too
    assert report["waits"]["queued"]["max_ms"] == pytest.approx(70.0)
    assert report["waits"]["stages"]["inference"]["max_ms"] == pytest.approx(waited["stages_ms"]["inference"] - 5.0)
    rig.watchdog.record(replace(records[2], index=6, cpu=float("nan")))  # from a loop without a CPU clock
    assert rig.watchdog.summary()["overrun_attribution"]["unknown"] == 1


def test_a_waited_miss_is_put_where_most_of_its_wait_went():
    """Wall - CPU splits into run-queue time, host steal and the rest (blocked: asleep on the GIL
    or a lock). Each waited miss counts under its largest part; one without the split readings
    (no schedstat, or a thread not pinned, so no steal) counts as waited only."""
    from lap_vehicle.runtime.watchdog import CycleRecord, LatencyWatchdog

    watchdog = LatencyWatchdog(budget_s=0.060)

    def miss(index, queued, steal):
        watchdog.record(CycleRecord(index=index, start=0.1 * index, stages={}, total=0.075, missed=True,
                                    cpu=0.050, queued=queued, steal=steal))

    miss(0, 0.020, 0.0)  # 25 ms waited: 20 queued
    miss(1, 0.0, 0.020)  # 20 of it the host's
    miss(2, 0.002, 0.0)  # 23 ms neither: blocked
    miss(3, 0.0, 0.030)  # steal's 10 ms ticks overshoot the wait: blocked floors at 0
    miss(4, float("nan"), float("nan"))
    summary = watchdog.summary()
    assert summary["overrun_attribution"] == {"waited": 5, "work": 0, "unknown": 0, "work_slowed": 0,
                                              "waited_queued": 1, "waited_steal": 2, "waited_blocked": 1}
    assert [o["waited_in"] for o in summary["overruns"]] == ["queued", "steal", "blocked", "steal", None]
    assert summary["overruns"][2]["blocked_ms"] == pytest.approx(23.0)
    assert summary["overruns"][3]["blocked_ms"] == 0.0
    assert summary["waits"]["blocked"]["max_ms"] == pytest.approx(23.0)


def test_a_work_miss_is_the_machines_only_where_inference_ran_at_over_twice_its_median_cpu_time():
    """Inference does the same arithmetic every cycle (static shapes), so its CPU time measures the
    CPU's speed: a work miss with inference at 1.5x its median is the loop's own work, one at 3x
    is the machine running slower."""
    from lap_vehicle.runtime.watchdog import SLOWED_FACTOR, CycleRecord, LatencyWatchdog

    watchdog = LatencyWatchdog(budget_s=0.060)
    median = 0.030  # [s] inference CPU time of an ordinary cycle

    def cycle(index, inference_cpu, cpu, missed):
        watchdog.record(CycleRecord(index=index, start=0.1 * index, stages={"inference_cpu": inference_cpu},
                                    total=max(cpu, 0.035), missed=missed, cpu=cpu))

    for i in range(10):
        cycle(i, median, 0.035, False)
    cycle(10, 1.5 * median, 0.065, True)  # work, the inference a little long: the loop's own
    cycle(11, 3.0 * median, 0.095, True)  # work, the same inference at 3x: the machine's
    assert 1.5 < SLOWED_FACTOR < 3.0
    split = watchdog.summary()["overrun_attribution"]
    assert (split["waited"], split["work"], split["unknown"], split["work_slowed"]) == (0, 2, 0, 1)


def test_invalid_model_output_is_never_executed():
    rig = Rig(nan_on=[1])
    rig.cycle()
    plan_before = rig.loop.trajectory
    record, _ = rig.cycle()
    assert record.outcome == "reused" and rig.loop.trajectory is plan_before
    assert rig.loop.model_errors == 1
    # On time, so no deadline miss: a rejected plan, with its cause, and its own fault code.
    assert record.missed and record.cause == "model error"
    assert rig.watchdog.deadline_misses == 0 and rig.watchdog.rejected_plans == 1
    assert rig.watchdog.miss_causes == {"model error": 1}
    assert rig.stream.status.fault_code == 7  # MODEL_ERROR


def test_overruns_and_rejections_are_counted_apart_and_both_break_the_streak_rule():
    rig = Rig(planner_slow=[2, 4], nan_on=[3])
    records = [rig.cycle()[0] for _ in range(6)]
    assert [r.cause for r in records] == ["", "", "overrun", "model error", "overrun", ""]
    assert rig.watchdog.deadline_misses == 2 and rig.watchdog.rejected_plans == 1
    assert rig.watchdog.longest_miss_streak == 3  # cycles 2-4 had no fresh plan, whatever the cause
    summary = rig.watchdog.summary()
    assert summary["miss_causes"] == {"overrun": 2, "model error": 1}
    assert "misses 2 rejected 1 (streak 3)" in rig.watchdog.console_line()


def test_stale_vehicle_state_leads_to_safe_stop():
    rig = Rig()
    for _ in range(3):
        rig.cycle()
    rig.feed_vehicle = False
    record, command = rig.cycle()
    assert record.outcome == "safe_stop" and rig.loop.state == STATE_SAFE_STOP
    assert command.values["MODE"] == MODE_SAFE_STOP and command.values["ENGAGE_REQUEST"] == 1
    assert rig.stream.status.fault_code == 1  # STALE_VEHICLE_STATE
    # The stop profile continues across cycles rather than restarting.
    stop = rig.loop.trajectory
    rig.cycle()
    assert rig.loop.trajectory is stop


def test_never_engages_without_valid_inputs():
    rig = Rig()
    rig.feed_vehicle = False
    for _ in range(5):
        record, command = rig.cycle()
        assert record.outcome == "idle" and rig.loop.state == STATE_STANDBY
        assert command.values["ENGAGE_REQUEST"] == 0


def test_stream_safe_stops_by_itself_when_the_loop_hangs():
    rig = Rig()
    rig.cycle()
    for _ in range(60):  # 1.2 s of setpoints without a new plan: the loop is hung
        rig.clock.advance(0.02)
        command = Decoder().decode_message(rig.stream.tick())
    assert command.values["MODE"] == MODE_SAFE_STOP
    assert rig.stream.status.fallback_active
    assert command.values["TARGET_ACCEL"] < 0


def test_watchdog_report_contents(tmp_path):
    rig = Rig(planner_slow=[4])
    for _ in range(8):
        rig.cycle()
    path = rig.watchdog.write_report(tmp_path)
    import json
    report = json.loads(path.read_text())
    assert report["cycles"] == 8 and report["deadline_misses"] == 1 and report["budget_ms"] == 60.0
    for stage in ("input_age", "tracking", "features", "inference", "selection", "smoothing", "transmit"):
        assert {"p50_ms", "p99_ms", "max_ms"} <= set(report["stages"][stage])
    assert report["stages"]["inference"]["max_ms"] == pytest.approx(80.0, abs=1.0)
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2
    # the running loop's periodic report: the JSON alone, no matplotlib inside the loop
    periodic = tmp_path / "periodic"
    rig.watchdog.write_report(periodic, {"skipped_deadlines": 0}, html=False)
    assert json.loads((periodic / "report.json").read_text())["cycles"] == 8
    assert not (periodic / "report.html").exists()


def test_a_silent_sensor_is_coasted_through_once_engaged_but_blocks_engaging():
    rig = Rig(object_timeout_s=1.0)
    for _ in range(3):
        rig.cycle()
    assert rig.loop.engaged
    rig.feed_objects = False
    outcomes = [rig.cycle()[0].outcome for _ in range(12)]
    # Tracks coast for up to 1 s without phantom braking, then the stale sensor means a stop.
    assert outcomes[:9] == ["planned"] * 9 and outcomes[-1] == "safe_stop"

    fresh = Rig(object_timeout_s=1.0)
    fresh.feed()
    fresh.clock.advance(0.2)  # the object list is now 0.2 s old: fine to drive on, not to engage on
    fresh.feed_objects = False
    for _ in range(3):
        record, command = fresh.cycle()
        assert record.outcome == "planned" and command.values["ENGAGE_REQUEST"] == 0


@pytest.mark.parametrize("reason, requested_cycles", [(2, 4), (4, 0), (7, 0)])
def test_request_is_held_only_through_an_ecu_command_timeout_stop(reason, requested_cycles):
    """COMMAND_TIMEOUT (2): the ECU may resume within 0.3 s, so the request is kept for 0.4 s,
    then withdrawn so the ECU can settle in STANDBY; HEARTBEAT_LOSS (4) and PLANNER_SAFE_STOP (7)
    never resume, the request goes at once. Cycles are 0.1 s apart and each takes a little time,
    so the hold covers the cycles at +0, +0.1, +0.2 and +0.3 s."""
    rig = Rig()
    for _ in range(3):
        _, command = rig.cycle()
    assert command.values["ENGAGE_REQUEST"] == 1
    rig.ecu_status = {"STATE": 3, "REASON": reason}
    requests = [rig.cycle()[1].values["ENGAGE_REQUEST"] for _ in range(10)]
    assert requests == [1] * requested_cycles + [0] * (10 - requested_cycles)


def test_request_kept_after_the_ecu_resumes():
    rig = Rig()
    for _ in range(3):
        rig.cycle()
    rig.ecu_status = {"STATE": 3, "REASON": 2}
    rig.cycle()
    rig.ecu_status = {"STATE": 2, "REASON": 10}  # ENGAGED, RESUMED
    requests = [rig.cycle()[1].values["ENGAGE_REQUEST"] for _ in range(10)]
    assert requests == [1] * 10
    rig.ecu_status = {"STATE": 3, "REASON": 2}  # a later gap gets its own hold
    requests = [rig.cycle()[1].values["ENGAGE_REQUEST"] for _ in range(10)]
    assert requests == [1] * 4 + [0] * 6


def test_ecu_constants_are_the_dbc_values():
    """The loop names ECU_STATUS values it reacts to; the DBC is their one definition."""
    from lap_vehicle.bus import load_database
    from lap_vehicle.runtime import planner_loop as pl

    status = load_database().get_message_by_name("ECU_STATUS")
    state, reason = (status.get_signal_by_name(n).choices for n in ("STATE", "REASON"))
    assert (str(state[pl.ECU_STANDBY]), str(state[pl.ECU_ENGAGED]), str(state[pl.ECU_SAFE_STOP])) == \
        ("STANDBY", "ENGAGED", "SAFE_STOP")
    assert str(reason[pl.ECU_REASON_COMMAND_TIMEOUT]) == "COMMAND_TIMEOUT"


def test_setpoint_thread_priority_is_its_own_and_reported():
    """SCHED_FIFO (where granted) on the setpoint thread only; the caller's policy is untouched,
    and `realtime` says what the thread got either way."""
    import os

    from lap_vehicle.runtime.setpoints import SetpointStream
    from lap_vehicle.runtime.timing import MonotonicClock, apply_realtime_priority

    assert apply_realtime_priority(0) == "off"
    before = os.sched_getscheduler(0)
    # a real clock: a lock-step FakeClock would let a SCHED_FIFO thread tick without ever sleeping
    stream = SetpointStream(None, MonotonicClock(), realtime_priority=5)
    stream.start()
    try:
        assert stream.realtime == "SCHED_FIFO 5" or stream.realtime.startswith("not granted ("), stream.realtime
    finally:
        stream.stop(disengage=False)
    assert os.sched_getscheduler(0) == before


@pytest.mark.parametrize("refine", [True, False])
def test_refinement_caps_a_speeding_plan_and_can_be_switched_off(refine):
    """The lane's limit is 15 m/s and the model plans 20 m/s: refined (the default), the plan
    handed to the smoother keeps to the limit; with `refine = false` it is the model's own."""
    def speeding(features):
        t = 0.1 * np.arange(1, 81)
        return np.stack([20.0 * t, 0 * t, np.ones_like(t), 0 * t], -1)[None].repeat(2, 0)

    rig = Rig(config=LoopConfig(refine=refine))
    rig.loop.planner = speeding
    for _ in range(3):
        record, _ = rig.cycle()
    assert record.outcome == "planned"
    steps = np.linalg.norm(np.diff(rig.loop.plan_map_xy, axis=0), axis=1) / 0.1  # [m/s]
    if refine:
        assert steps.max() <= 15.0 + 1e-6 and rig.loop.last_refined.speed[rig.loop.last_refined.index] == "limit"
    else:
        np.testing.assert_allclose(steps, 20.0, atol=1e-6)
        assert rig.loop.last_refined is None


def test_a_late_cycle_only_picks_and_counts_it():
    """Refinement needs refine_reserve_s of the budget: after a slow inference it is skipped
    (the best proposal is picked, counted), so refining never turns a late cycle into a miss."""
    rig = Rig(planner_slow=(1,), config=LoopConfig(budget_s=0.06, refine_reserve_s=0.03))
    rig.planner.delay = 0.04  # inference 40 ms: 20 ms of budget left, less than the reserve
    record, _ = rig.cycle()
    assert record.outcome == "planned" and rig.loop.refine_skipped == 0 and rig.loop.last_refined is not None
    refined = rig.loop.last_refined
    record, _ = rig.cycle()
    assert record.outcome == "planned" and not record.missed
    assert rig.loop.refine_skipped == 1 and rig.loop.last_refined is refined  # not refined this cycle


def test_the_refinement_reserve_follows_what_refinement_costs(monkeypatch):
    """After 3 refined cycles the reserve is 1.15 x the longest refine + smoothing on record, not
    the fixed 30 ms: with refinement costing 10 ms (simulated), a cycle with 20 ms of budget left
    refines, one with 10 ms left only picks; a refinement that got dearer raises the reserve."""
    holder, cost = {}, {"s": 0.010}
    _timed_refine(monkeypatch, holder, cost)
    rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06, refine_reserve_s=0.03))
    assert rig.loop.refine_reserve() == 0.03  # nothing measured yet: the configured reserve
    for _ in range(10):
        record, _ = rig.cycle()
        assert record.outcome == "planned"
    assert rig.loop.refine_skipped == 0 and len(rig.loop.refine_costs) == 10
    assert rig.loop.refine_reserve() == pytest.approx(1.15 * 0.010)
    rig.planner.slow, rig.planner.delay = {10, 11}, 0.04  # 20 ms left: more than 11.5 ms
    record, _ = rig.cycle()
    assert record.outcome == "planned" and not record.missed and rig.loop.refine_skipped == 0
    rig.planner.delay = 0.05  # 10 ms left: less than 11.5 ms
    record, _ = rig.cycle()
    assert record.outcome == "planned" and not record.missed and rig.loop.refine_skipped == 1
    cost["s"] = 0.020
    record, _ = rig.cycle()
    assert rig.loop.refine_reserve() == pytest.approx(1.15 * 0.020)


def test_a_fixed_refinement_reserve_when_adaptation_is_off(monkeypatch):
    rig = Rig(config=LoopConfig(budget_s=0.06, refine_reserve_s=0.03, refine_reserve_adaptive=False))
    for _ in range(12):
        rig.cycle()
    assert len(rig.loop.refine_costs) == 12 and rig.loop.refine_reserve() == 0.03
    rig.planner.slow, rig.planner.delay = {12}, 0.04  # 20 ms left: less than the fixed 30 ms
    rig.cycle()
    assert rig.loop.refine_skipped == 1


def _timed_refine(monkeypatch, rig_holder: dict, cost: dict):
    """planner_loop.refine_stages whose stages cost cost["s"] of fake time in all, or each stage
    its own cost["stages"][name] where given (real refinement underneath); the loop's light
    refinement cost["lite_s"] and cost["lite_stages"] where given, else the same."""
    from lap_vehicle.runtime import planner_loop

    real_stages = planner_loop.refine_stages

    def timed_stages(*args, **kwargs):
        inner = real_stages(*args, **kwargs)
        lite = len(args[0]) == 1  # the loop's light refinement: the picked one of the 2 proposals
        try:
            stage = next(inner)
            while True:
                yield stage
                per_stage = cost.get("lite_stages" if lite else "stages", {})
                total = cost.get("lite_s", cost["s"]) if lite else cost["s"]
                rig_holder["rig"].clock.advance(per_stage.get(stage, total / len(planner_loop.REFINE_STAGES)))
                stage = next(inner)
        except StopIteration as done:
            return done.value

    monkeypatch.setattr(planner_loop, "refine_stages", timed_stages)


def test_a_skipped_refinement_is_probed_after_the_plan_is_out(monkeypatch):
    """At a 60 ms budget the fixed 45 ms reserve never lets refinement start after a 20 ms
    inference. Each such cycle times the refinement it skipped once its plan is published (the
    cycle's own time and outcome unchanged, the result not used), so after 3 probes the reserve is
    what refining costs (1.15 x 10 ms) and the next cycle refines in-line."""
    holder, cost = {}, {"s": 0.010}
    _timed_refine(monkeypatch, holder, cost)
    # without the light refinement, which would refine these cycles' picks (its own tests below)
    rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06, refine_lite=False))
    rig.planner.slow, rig.planner.delay = set(range(100)), 0.020  # inference 20 ms every cycle
    for n in range(1, 4):
        record, _ = rig.cycle()
        assert record.outcome == "planned" and not record.missed
        assert record.total == pytest.approx(0.020)  # the probe ran after the cycle was recorded
        assert rig.loop.refine_skipped == n and rig.loop.refine_probes == n and rig.loop.last_refined is None
    assert rig.loop.refine_reserve() == pytest.approx(1.15 * 0.010)
    record, _ = rig.cycle()
    assert record.outcome == "planned" and not record.missed and record.total == pytest.approx(0.030)
    assert rig.loop.refine_skipped == 3 and rig.loop.refine_probes == 3 and rig.loop.last_refined is not None
    # the next cycle still started on its 100 ms deadline: every probe fit in the slack
    starts = [r.start - rig.watchdog.recent[0].start for r in rig.watchdog.recent]
    assert starts == pytest.approx([0.0, 0.1, 0.2, 0.3])


def test_no_probe_where_the_slack_before_the_next_cycle_is_too_short(monkeypatch):
    """A cycle that ends at 58 ms has 42 ms to the next one: less than the 45 ms reserve, so
    nothing is timed and the next cycle is not delayed."""
    holder, cost = {}, {"s": 0.010}
    _timed_refine(monkeypatch, holder, cost)
    rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06))
    rig.planner.slow, rig.planner.delay = {0}, 0.058
    record, _ = rig.cycle()
    assert record.outcome == "planned" and rig.loop.refine_skipped == 1 and rig.loop.refine_probes == 0
    assert rig.clock.now() == pytest.approx(record.start + 0.1)


def test_probes_bring_a_raised_reserve_down_when_refining_gets_cheaper(monkeypatch):
    """A crowded scene's 40 ms refinements raise the reserve to 46 ms, more than a 20 ms inference
    leaves; the probes of the cycles that then only pick see the cost fall to 10 ms, and once the
    dear samples left the window the cycles refine again. Without probes they never would."""
    for probe in (True, False):
        holder, cost = {}, {"s": 0.040}
        _timed_refine(monkeypatch, holder, cost)
        rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06, refine_reserve_s=0.0, refine_lite=False,
                                                    refine_cost_window=5, refine_probe=probe))
        for _ in range(3):  # no inference time: 40 ms of refining fit
            record, _ = rig.cycle()
            assert rig.loop.last_refined is not None and not record.missed
        assert rig.loop.refine_reserve() == pytest.approx(1.15 * 0.040)
        rig.planner.slow, rig.planner.delay = set(range(3, 100)), 0.020
        cost["s"] = 0.010
        refined = []
        for _ in range(8):
            before = rig.loop.last_refined
            record, _ = rig.cycle()
            assert not record.missed
            refined.append(rig.loop.last_refined is not before)
        if probe:  # 5 probes of 10 ms push the 40 ms samples out of the window
            assert refined == [False] * 5 + [True] * 3 and rig.loop.refine_probes == 5
            assert rig.loop.refine_reserve() == pytest.approx(1.15 * 0.010)
        else:
            assert refined == [False] * 8 and rig.loop.refine_probes == 0
            assert rig.loop.refine_reserve() == pytest.approx(1.15 * 0.040)


def _braking_plan(features):
    """The model's plan: brake at 3 m/s^2 from the current speed (10 m/s) to a stop."""
    t = 0.1 * np.arange(1, 81)
    v0 = float(features["ego_current_state"][4])
    s = np.where(t < v0 / 3.0, v0 * t - 1.5 * t ** 2, v0 ** 2 / 6.0)
    return np.stack([s, 0 * t, np.ones_like(t), 0 * t], -1)[None].repeat(2, 0)


def _lagged_vehicle(rig, lag_s=0.24):
    """VEHICLE_STATE's speed and acceleration from the commands, through a first-order lag of the
    acceleration (the rig's plant: 0.2 s time constant + 0.04 s delay), updated once a cycle."""
    state = {"speed": SPEED, "accel": 0.0}
    feed = rig.feed

    def feed_lagged():
        rig.feed_vehicle = False
        feed()
        rig.inputs.on_message_received(rig.encoder.message("VEHICLE_STATE", {
            "ENGAGED": 1, "STANDSTILL": 0, "FAULT": 0, "SPEED": state["speed"], "ACCEL": state["accel"],
            "CURVATURE": 0.0}))

    def cycle():
        rig.feed()
        record = rig.loop.step()
        rig.clock.advance(0.05)  # the stream samples the plan mid-cycle, as its 50 Hz ticks do
        command = Decoder().decode_message(rig.stream.tick())
        rig.clock.sleep_until(record.start + 0.1)
        rig.x += state["speed"] * 0.1
        state["accel"] += (command.values["TARGET_ACCEL"] - state["accel"]) * 0.1 / lag_s
        state["speed"] = max(state["speed"] + state["accel"] * 0.1, 0.0)
        return record, command

    rig.feed, rig.cycle = feed_lagged, cycle
    return state


@pytest.mark.parametrize("stitch", [True, False])
def test_a_stitched_plan_brakes_as_planned_through_a_lagging_actuator(stitch):
    """Found on the rig (curvy_road, stop_behind_traffic): a plan started from the measured
    acceleration, which lags the command, asked for one jerk-limited step beyond it, and braking
    stayed near its first value. Started from the commanded state, the command follows the plan."""
    rig = Rig(config=LoopConfig(stitch=stitch, refine=False))  # the model's plan as drawn, smoothed
    rig.loop.planner = _braking_plan
    _lagged_vehicle(rig)
    accels = [rig.cycle()[1].values["TARGET_ACCEL"] for _ in range(12)]
    if stitch:
        assert min(accels) < -2.5, accels  # the plan's 3 m/s^2, reached at the jerk limit
        assert rig.loop.stitched >= 10 and rig.loop.stitch_fallbacks == 0
    else:
        assert min(accels) > -2.0, accels  # the defect this guards against
        assert rig.loop.stitched == 0


def test_a_vehicle_far_from_the_command_is_planned_from_where_it_is():
    """Stitching trusts the command only while the vehicle follows it: measured 2 m/s^2 away
    (say, an ECU limiter), the plan starts from the measured state and the fallback is counted."""
    rig = Rig()
    rig.loop.planner = _braking_plan
    state = _lagged_vehicle(rig)
    rig.cycle()
    rig.cycle()
    state["accel"] = rig.stream.last_command[0] + 2.0
    rig.cycle()
    assert rig.loop.stitch_fallbacks == 1


def test_signal_states_on_the_bus_reach_the_features_and_hold_the_plan_at_a_red():
    """SIGNAL_STATE names the connector beyond a stop line at x = 40 m: while it is red, the lane's
    light one-hot says red in the model's features and the refined plan stops short of the line.
    When its frames stop (stale after 0.3 s here) the signal is dark: unknown in the features,
    and a yellow for the plan, which can still stop and does. A green frame lets it drive on."""
    def lane(lane_id, x0, x1):
        x = np.linspace(x0, x1, 12)
        return LanePolyline(id=lane_id, centerline=np.stack([x, 0 * x], 1), left_boundary=np.stack([x, 0 * x + 1.75], 1),
                            right_boundary=np.stack([x, 0 * x - 1.75], 1), speed_limit=15.0)

    rig = Rig(map_context=MapContext(lanes=[lane(1, -50.0, 40.0), lane(2, 40.0, 500.0)], route_lane_ids=[1, 2]))
    seen = []
    planner = rig.loop.planner
    rig.loop.planner = lambda features: (seen.append(features), planner(features))[1]
    red_column = 8 + 3  # lanes: x, y, dx, dy, left (x, y), right (x, y), then the light one-hot (LIGHT_RED = 3)
    for _ in range(3):
        rig.inputs.on_message_received(rig.encoder.message("SIGNAL_STATE", {"LANE_ID": 2, "STATE": 3}))
        record, _ = rig.cycle()
    assert record.outcome == "planned" and rig.loop.signal_cycles == 3
    lanes, mask = seen[-1]["lanes"], seen[-1]["lanes_mask"]
    assert lanes[mask][:, 0, red_column].sum() >= 1  # lane 2's pieces are red ...
    assert lanes[mask][:, 0, 8:].sum(axis=-1).min() == 1.0  # ... and every lane has exactly one light state
    assert rig.loop.last_refined.stop_lines == 1
    assert rig.loop.plan_map_xy[:, 0].max() + EGO_LENGTH / 2 < 40.0  # the front bumper never crosses the line
    rig.clock.advance(0.3)  # no SIGNAL_STATE since: stale, the signal is dark
    record, _ = rig.cycle()
    assert rig.inputs.dark_signals() == {2}
    assert seen[-1]["lanes"][seen[-1]["lanes_mask"]][:, 0, red_column].sum() == 0
    assert rig.loop.last_refined.stop_lines == 1 and rig.loop.plan_map_xy[:, 0].max() + EGO_LENGTH / 2 < 40.0
    rig.inputs.on_message_received(rig.encoder.message("SIGNAL_STATE", {"LANE_ID": 2, "STATE": 1}))  # green
    record, _ = rig.cycle()
    assert rig.inputs.dark_signals() == set()
    assert rig.loop.last_refined.stop_lines == 0 and rig.loop.plan_map_xy[:, 0].max() > 60.0


def test_picking_only_a_red_stop_line_still_stands_in_the_way():
    """With `refine = false` (or a late cycle) the loop only picks a proposal: of one that drives
    on at 10 m/s and one that stops short of the line at x = 40 m, the red picks the stop."""
    def lane(lane_id, x0, x1):
        x = np.linspace(x0, x1, 12)
        return LanePolyline(id=lane_id, centerline=np.stack([x, 0 * x], 1), left_boundary=np.stack([x, 0 * x + 1.75], 1),
                            right_boundary=np.stack([x, 0 * x - 1.75], 1), speed_limit=15.0)

    def two_plans(features):
        t = 0.1 * np.arange(1, 81)
        stop_x = np.minimum(SPEED * t - 0.5 * 2.0 * t ** 2, 25.0)  # 2 m/s^2 down to a stand at 25 m
        stop_x = np.maximum.accumulate(np.where(t <= SPEED / 2.0, stop_x, 25.0))
        drive = np.stack([SPEED * t, 0 * t, np.ones_like(t), 0 * t], -1)
        stop = np.stack([stop_x, 0 * t, np.ones_like(t), 0 * t], -1)
        return np.stack([drive, stop])

    for state, expected_end in ((3, 25.0), (1, 80.0)):
        rig = Rig(config=LoopConfig(refine=False),
                  map_context=MapContext(lanes=[lane(1, -50.0, 40.0), lane(2, 40.0, 500.0)], route_lane_ids=[1, 2]))
        rig.loop.planner = two_plans
        for _ in range(2):
            rig.inputs.on_message_received(rig.encoder.message("SIGNAL_STATE", {"LANE_ID": 2, "STATE": state}))
            record, _ = rig.cycle()
        assert record.outcome == "planned"
        ego_x = rig.x - SPEED * 0.1  # the pose of the cycle just planned (Rig.cycle moves on after it)
        assert abs(rig.loop.plan_map_xy[-1, 0] - ego_x - expected_end) < 1.0, (state, rig.loop.plan_map_xy[-1])


@pytest.mark.parametrize("guard", [True, False])
def test_a_refinement_that_runs_late_stops_at_a_stage_and_the_cycle_picks_on_time(monkeypatch, guard):
    """Refinement's four stages cost 5 ms each (simulated), so after 3 refined cycles the start
    gate keeps 23 ms. Then a cycle with a 20 ms inference starts refining (40 ms left) and its
    first stage takes 27 ms, as on a host that slowed down: at 47 ms the next stage (5.75 ms)
    and a fall-back pick (the 12 ms pick reserve) no longer fit, so the guard stops there and
    the cycle picks, on time; then the skipped rest is timed as a probe. Without the guard the
    refinement runs to the end, 62 ms: a miss."""
    holder, cost = {}, {"s": 0.020}
    _timed_refine(monkeypatch, holder, cost)
    rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06, refine_stage_guard=guard))
    for _ in range(3):
        record, _ = rig.cycle()
        assert record.outcome == "planned" and rig.loop.last_refined is not None
    assert rig.loop.refine_reserve() == pytest.approx(1.15 * 0.020)
    refined = rig.loop.last_refined
    rig.planner.slow, rig.planner.delay = {3}, 0.020
    cost["stages"] = {"candidates": 0.027}
    record, _ = rig.cycle()
    if guard:
        assert record.outcome == "planned" and not record.missed and record.total == pytest.approx(0.047)
        assert rig.loop.refine_abandoned == 1 and rig.loop.refine_skipped == 0
        assert rig.loop.last_refined is refined  # this cycle picked
        assert rig.loop.refine_probes == 1  # and timed the whole refinement after its plan went out
        assert rig.loop.refine_reserve() == pytest.approx(1.15 * 0.042)
    else:
        assert record.missed and record.cause == "overrun" and record.total == pytest.approx(0.062)
        assert rig.loop.refine_abandoned == 0 and rig.loop.last_refined is not refined


def test_the_last_stage_needs_only_the_smoothing_after_it(monkeypatch):
    """Before the last stage the cycle no longer has to be able to fall back: the refined plan
    only has to be smoothed (0 ms on the fake clock). A cycle at 46 ms with a 5 ms last stage
    refines to the end, where keeping the 12 ms pick reserve would have stopped it."""
    holder, cost = {}, {"s": 0.020}
    _timed_refine(monkeypatch, holder, cost)
    rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06))
    for _ in range(3):
        rig.cycle()
    rig.planner.slow, rig.planner.delay = {3}, 0.020
    cost["stages"] = {"road": 0.016}  # 20 + 5 + 5 + 16 = 46 ms before the last stage
    before = rig.loop.last_refined
    record, _ = rig.cycle()
    assert not record.missed and record.total == pytest.approx(0.051)
    assert rig.loop.last_refined is not before and rig.loop.refine_abandoned == 0


def test_a_cycle_too_late_to_refine_refines_its_pick_alone_and_brakes_for_a_parked_car():
    """Both proposals drive on at 10 m/s into a car parked 40 m ahead (one of the map's static
    objects). Inference takes 25 ms, so the 45 ms the whole refinement needs is not left (and no
    probe lowers it). Picking alone can only take the least bad of two collisions; the light
    refinement of the pick offers its braking profiles: at 4 s (its scored horizon, as
    PDM-Closed's) the plan is still short of the car, and the next cycles brake on."""
    from lap_vehicle.features.snapshot import StaticObject

    parked = StaticObject(x=40.0, y=0.0, heading=0.0, length=4.5, width=1.9)
    ends = {}
    for lite in (True, False):
        rig = Rig(config=LoopConfig(budget_s=0.06, refine_probe=False, refine_lite=lite),
                  map_context=MapContext(lanes=[_straight_lane()], route_lane_ids=[1], static_objects=[parked]))
        rig.planner.slow, rig.planner.delay = {0}, 0.025
        record, _ = rig.cycle()
        assert record.outcome == "planned" and not record.missed and rig.loop.refine_skipped == 1
        ends[lite] = rig.loop.plan_map_xy[39, 0]  # [m] where the plan is at 4 s, the scored horizon
        if lite:
            assert rig.loop.lite_refined == 1 and rig.loop.last_refined.speed[rig.loop.last_refined.index] == "brake1.5"
            assert "lite_candidates" in record.stages and "refine_candidates" not in record.stages
        else:
            assert rig.loop.lite_refined == 0 and rig.loop.last_refined is None
    rear = parked.x - parked.length / 2  # [m] the parked car's rear bumper
    assert ends[True] < rear - EGO_LENGTH / 2 and ends[False] > rear  # short of it / inside it


def test_the_light_refinement_keeps_its_own_reserve_and_stage_guard(monkeypatch):
    """A light refinement costing 10 ms (simulated) after a 30 ms inference: after 3 of them its
    reserve is 1.15 x 10 ms, so a cycle with 20 ms left still refines its pick and one with 8 ms
    left only picks, on time either way. A light refinement whose first stage then takes 28 ms, as
    on a host that slowed down, is stopped before its next stage and the pick stands: on time."""
    holder, cost = {}, {"s": 0.040, "lite_s": 0.010}
    _timed_refine(monkeypatch, holder, cost)
    rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06, refine_probe=False))
    rig.planner.slow, rig.planner.delay = set(range(100)), 0.030
    assert rig.loop.lite_reserve() == 0.025  # nothing measured yet: the configured reserve
    for n in range(1, 4):
        record, _ = rig.cycle()
        assert not record.missed and record.total == pytest.approx(0.040) and rig.loop.lite_refined == n
    assert rig.loop.refine_skipped == 3 and rig.loop.lite_reserve() == pytest.approx(1.15 * 0.010)
    rig.planner.delay = 0.040  # 20 ms left: more than 11.5 ms
    record, _ = rig.cycle()
    assert not record.missed and record.total == pytest.approx(0.050) and rig.loop.lite_refined == 4
    rig.planner.delay = 0.052  # 8 ms left: less than 11.5 ms
    record, _ = rig.cycle()
    assert not record.missed and record.total == pytest.approx(0.052) and rig.loop.lite_refined == 4
    assert rig.loop.lite_abandoned == 0 and "lite_candidates" not in record.stages
    rig.planner.delay = 0.030
    cost["lite_stages"] = {"candidates": 0.028}  # at 58 ms, the next stage (1.15 x 2.5 ms) does not fit
    before = rig.loop.last_refined
    record, _ = rig.cycle()
    assert not record.missed and record.total == pytest.approx(0.058)
    assert rig.loop.lite_abandoned == 1 and rig.loop.lite_refined == 4 and rig.loop.last_refined is before


def test_the_first_light_refinements_are_guarded_by_the_whole_refinements_stage_costs(monkeypatch):
    """Three whole refinements cost 10 ms a stage (simulated); then inference takes 30 ms, so the
    whole one no longer starts (46 ms reserve) and the light one does (25 ms). Its first stage
    runs 25 ms long, as on a slowed host: with no light refinement on record, the whole's 10 ms
    "agents" stage (x 1.15) bounds the next one, which no longer fits, so it stops there at 55 ms
    and the pick stands, on time. Unguarded it would have run on to 85 ms."""
    holder, cost = {}, {"s": 0.040, "lite_stages": {"candidates": 0.025}}
    _timed_refine(monkeypatch, holder, cost)
    rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06, refine_probe=False))
    for _ in range(3):
        record, _ = rig.cycle()
        assert not record.missed and record.total == pytest.approx(0.040)
    rig.planner.slow, rig.planner.delay = {3}, 0.030
    record, _ = rig.cycle()
    assert rig.loop.refine_skipped == 1 and rig.loop.lite_abandoned == 1 and rig.loop.lite_refined == 0
    assert not record.missed and record.total == pytest.approx(0.055)


@pytest.mark.parametrize("gate_median", [True, False])
def test_under_the_stage_guard_the_light_refinement_starts_on_its_median_cost(monkeypatch, gate_median):
    """Inference 30 ms (simulated), so the whole refinement never starts at a 60 ms budget. Three
    light refinements cost 10 ms, a fourth 20 ms. A cycle with 20 ms left then starts the next
    light refinement on its median (1.15 x 10 ms), and the stage guard (each 2.5 ms stage against
    1.15 x its longest, 5 ms) lets it finish on time at 50 ms; on its longest (1.15 x 20 ms), as
    without the median gate, the cycle only picks."""
    holder, cost = {}, {"s": 0.040, "lite_s": 0.010}
    _timed_refine(monkeypatch, holder, cost)
    rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06, refine_probe=False,
                                                refine_lite_gate_median=gate_median))
    rig.planner.slow, rig.planner.delay = set(range(100)), 0.030
    for _ in range(3):
        rig.cycle()
    cost["lite_s"] = 0.020
    record, _ = rig.cycle()
    assert not record.missed and record.total == pytest.approx(0.050) and rig.loop.lite_refined == 4
    assert rig.loop.lite_reserve() == pytest.approx(1.15 * (0.010 if gate_median else 0.020))
    cost["lite_s"], rig.planner.delay = 0.010, 0.040  # 20 ms left
    record, _ = rig.cycle()
    assert not record.missed and rig.loop.lite_abandoned == 0 and rig.loop.refine_skipped == 5
    if gate_median:
        assert rig.loop.lite_refined == 5 and record.total == pytest.approx(0.050)
    else:
        assert rig.loop.lite_refined == 4 and record.total == pytest.approx(0.040)


class _ReadyNow:
    """The input cache's object_cycle_ready as the loop waits on it, without waiting: on a fake
    clock the frames are fed before the wait, so whether it is set is the whole answer."""

    def __init__(self, event):
        self.event, self.waits = event, []

    def wait(self, timeout):
        self.waits.append(timeout)
        return self.event.is_set()


def _track_state(loop):
    return [(t.id, t.hits, t.misses, t.confirmed, np.round(t.state, 9).tolist()) for t in loop.tracker.tracks]


def test_sensor_cycles_tracked_between_cycles_give_the_same_tracks_and_plans():
    in_cycle, between = Rig(config=LoopConfig(track_between_cycles=False)), Rig()

    def cycle(rig, track_first):
        rig.feed()
        start = rig.clock.now() + 0.03  # the sensor cycle completes a while before the next cycle
        if track_first:
            rig.loop.track_between_cycles(start, _ReadyNow(rig.inputs.object_cycle_ready))
            assert not rig.inputs.object_cycle_ready.is_set()  # taken and tracked
        rig.clock.sleep_until(start)
        record = rig.loop.step()
        command = Decoder().decode_message(rig.stream.tick())
        rig.clock.sleep_until(record.start + 0.07)
        rig.x += SPEED * 0.1
        return record, command

    for _ in range(8):
        record_a, command_a = cycle(in_cycle, track_first=False)
        record_b, command_b = cycle(between, track_first=True)
        assert _track_state(between.loop) == _track_state(in_cycle.loop)
        assert record_b.outcome == record_a.outcome and command_b.values == command_a.values
    assert between.loop.tracked_between == 8 and in_cycle.loop.tracked_between == 0
    assert between.loop.tracker.confirmed_tracks()  # there was something to track


def test_no_tracking_pass_starts_inside_the_reserve_before_the_next_cycle(monkeypatch):
    rig = Rig(config=LoopConfig(track_reserve_s=0.005))
    rig.feed()
    ready = _ReadyNow(rig.inputs.object_cycle_ready)
    rig.loop.track_between_cycles(rig.clock.now() + 0.004, ready)  # 4 ms left: under the 5 ms reserve
    assert rig.loop.tracked_between == 0 and ready.waits == [] and rig.inputs.object_cycle_ready.is_set()
    rig.loop.step()  # the cycle tracks it itself
    assert rig.loop.tracker.tracks and not rig.inputs.object_cycle_ready.is_set()

    # Once 3 passes were timed, the reserve is margin x the longest: 8 ms passes -> 9.2 ms.
    track = rig.loop._track
    monkeypatch.setattr(rig.loop, "_track", lambda: (rig.clock.advance(0.008), track()))
    for _ in range(3):
        rig.feed()
        rig.loop.track_between_cycles(rig.clock.now() + 0.05, ready)
    assert rig.loop.tracked_between == 3
    rig.feed()
    rig.loop.track_between_cycles(rig.clock.now() + 0.009, ready)
    assert rig.loop.tracked_between == 3
    rig.loop.track_between_cycles(rig.clock.now() + 0.0095, ready)
    assert rig.loop.tracked_between == 4


def test_a_light_refinement_that_never_fits_its_start_value_is_probed_after_the_plan_is_out(monkeypatch):
    """Inference 40 ms (simulated) at a 60 ms budget: the whole refinement (20 ms, reserve 1.15 x
    that) never starts and the light one's 25 ms start value never fits the 20 ms left. Each such
    cycle times a light refinement of its pick once the plan is out (the cycle's own time
    unchanged), after the whole refinement's probe, where the slack still holds 25 ms; after 3 the
    light reserve is what it costs (1.15 x 10 ms) and the next cycle refines its pick in-line, on
    time. Without probes it picks for ever."""
    holder, cost = {}, {"s": 0.020, "lite_s": 0.010}
    _timed_refine(monkeypatch, holder, cost)
    rig = holder["rig"] = Rig(config=LoopConfig(budget_s=0.06))
    rig.planner.slow, rig.planner.delay = set(range(100)), 0.040
    for n in range(1, 4):
        record, _ = rig.cycle()
        assert not record.missed and record.total == pytest.approx(0.040)
        assert rig.loop.lite_refined == 0 and rig.loop.lite_probes == n and rig.loop.refine_probes == n
    assert rig.loop.lite_reserve() == pytest.approx(1.15 * 0.010)
    record, _ = rig.cycle()
    assert not record.missed and record.total == pytest.approx(0.050) and rig.loop.lite_refined == 1
    # every probe fit in the slack: each cycle still started on its 100 ms deadline
    starts = [r.start - rig.watchdog.recent[0].start for r in rig.watchdog.recent]
    assert starts == pytest.approx([0.0, 0.1, 0.2, 0.3])

    off = Rig(config=LoopConfig(budget_s=0.06, refine_lite_probe=False))
    holder["rig"] = off
    off.planner.slow, off.planner.delay = set(range(100)), 0.040
    for _ in range(5):
        off.cycle()
    assert off.loop.lite_refined == 0 and off.loop.lite_probes == 0 and off.loop.refine_probes == 5

"""Every state transition of the ECU, and the ones that must not happen."""
from __future__ import annotations

import math

import pytest

from firmware_sim.ecu import frames
from ecu_harness import CMD_ID, REASON, STATE, Ecu, PlannerSim


def status(ecu: Ecu) -> dict:
    return ecu.take_tx("ECU_STATUS")[-1].decode()


def test_init_to_standby_on_first_cycle(ecu):
    assert ecu.state == STATE["INIT"]
    ecu.run_ms(10)
    assert ecu.state == STATE["STANDBY"] and ecu.reason == REASON["NONE"]
    ecu.run_ms(100)
    assert status(ecu)["STATE"] == STATE["STANDBY"]


@pytest.mark.parametrize("config", [dict(speed=-1.0), dict(speed=float("nan")), dict(x=1e5),
                                    dict(tx_drop_share=1.5), dict(tx_delay_s=2.0), dict(curvature=0.5),
                                    dict(curvature=float("inf"))])
def test_bad_start_configuration_is_a_latched_fault(config):
    ecu = Ecu(**config)
    planner = PlannerSim(ecu)
    planner.run_ms(500)
    assert ecu.state == STATE["FAULT"]
    assert status(ecu)["STATE"] == STATE["FAULT"]
    assert ecu.take_tx("VEHICLE_STATE")[-1].decode()["FAULT"] == 1


def test_standby_holds_the_start_speed_and_curvature():
    """A scenario can start the ego in a curve: in STANDBY the ECU drives on at the start speed
    along the start curvature (a 50 m circle at 0.02 1/m), as a driver holding the wheel would."""
    ecu = Ecu(speed=10.0, curvature=0.02)
    ecu.run_ms(1000)
    s = ecu.snapshot()
    assert ecu.state == STATE["STANDBY"]
    assert s.curvature == pytest.approx(0.02, abs=1e-9) and s.speed == pytest.approx(10.0, abs=1e-6)
    assert s.heading == pytest.approx(10.0 * 1.0 * 0.02, abs=0.01)  # [rad] 10 m of arc at 1/50 m
    assert s.x == pytest.approx(50.0 * math.sin(0.2), abs=0.2) and s.y == pytest.approx(50.0 * (1 - math.cos(0.2)), abs=0.05)
    assert ecu.take_tx("VEHICLE_STATE")[-1].decode()["CURVATURE"] == pytest.approx(0.02, abs=1e-4)


def test_standby_to_engaged_with_valid_fresh_stream(ecu, planner):
    planner.run_ms(80)  # 4 command frames: one short of the 5 needed
    assert ecu.state == STATE["STANDBY"]
    planner.run_ms(20)
    assert ecu.state == STATE["ENGAGED"] and ecu.reason == REASON["ENGAGE_REQUESTED"]
    planner.run_ms(100)
    assert status(ecu)["STATE"] == STATE["ENGAGED"]
    assert ecu.take_tx("VEHICLE_STATE")[-1].decode()["ENGAGED"] == 1


def test_no_engage_without_request(ecu, planner):
    planner.command.update(ENGAGE_REQUEST=0)
    planner.run_ms(500)
    assert ecu.state == STATE["STANDBY"]


@pytest.mark.parametrize("mode", [0, 2])  # OFF and SAFE_STOP are not driving modes
def test_no_engage_in_non_driving_mode(ecu, planner, mode):
    planner.command.update(MODE=mode)
    planner.run_ms(500)
    assert ecu.state == STATE["STANDBY"]


def test_engage_in_hold_mode_never_accelerates(ecu, planner):
    planner.engage(MODE=3, TARGET_ACCEL=2.0)
    planner.run_ms(500)
    assert ecu.snapshot().accel_request == 0.0 and ecu.snapshot().speed == 0.0


def test_no_engage_without_heartbeat(ecu, planner):
    planner.send_heartbeat = False
    planner.run_ms(500)
    assert ecu.state == STATE["STANDBY"]


@pytest.mark.parametrize("planner_state", [0, 4, 5])  # INIT, SAFE_STOP, FAULT
def test_no_engage_when_planner_not_ready(ecu, planner, planner_state):
    planner.heartbeat.update(STATE=planner_state)
    planner.run_ms(500)
    assert ecu.state == STATE["STANDBY"]


def test_no_engage_with_recent_e2e_errors(ecu, planner):
    for _ in range(25):
        planner.send_cmd_now(corrupt_crc=True)
        planner.run_ms(20)
    assert ecu.state == STATE["STANDBY"]  # every valid frame is followed by a bad one


def test_engaged_to_safe_stop_on_command_timeout_within_three_cycles():
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage()
    planner.send_command = False
    last_frame_us = (planner.tick - 2) * 10_000  # the last command went out two ticks ago
    changed_at = None
    for _ in range(20):
        planner.run_ms(10)
        s = ecu.snapshot()
        if s.state != STATE["ENGAGED"]:
            changed_at = s.now_us  # time of the step that left ENGAGED
            break
    assert changed_at is not None
    # Stale at 3 x 20 ms after the last frame, seen at the first 10 ms step after that.
    assert 3 * 20_000 <= changed_at - last_frame_us <= 3 * 20_000 + 10_000
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["COMMAND_TIMEOUT"]
    assert ecu.counters().timeouts == 1


def test_engaged_to_safe_stop_on_heartbeat_loss(ecu, planner):
    planner.engage()
    planner.send_heartbeat = False
    planner.run_ms(200)
    assert ecu.state == STATE["ENGAGED"]
    planner.run_ms(200)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["HEARTBEAT_LOSS"]


def test_engaged_to_safe_stop_on_e2e_faults_beyond_threshold():
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage()
    # Two corrupted frames for every good one: the leaky count climbs by one per period.
    errors = []
    for _ in range(10):
        planner.send_cmd_now(corrupt_crc=True, counter=planner.cmd_counter)
        planner.send_cmd_now(corrupt_crc=True, counter=planner.cmd_counter)
        planner.run_ms(20)
        errors.append(ecu.snapshot().cmd_e2e_errors)
        if ecu.state != STATE["ENGAGED"]:
            break
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["E2E_FAULT"]
    # It reached the saturation value 5 on a bad frame (the good frame after it paid one back).
    assert errors == sorted(errors) and errors[-1] == 4 and len(errors) == 4
    assert ecu.snapshot().cmd_fresh == 1  # it was the errors, not a timeout


def test_engaged_to_safe_stop_on_implausible_command(ecu, planner):
    planner.engage()
    planner.send_cmd_now(TARGET_CURVATURE=0.327)  # beyond the DBC range [-0.32|0.32]
    ecu.run_ms(20)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["IMPLAUSIBLE_COMMAND"]


def test_engaged_to_safe_stop_on_disengage_request(ecu, planner):
    planner.engage()
    planner.command.update(ENGAGE_REQUEST=0)
    planner.run_ms(10)  # the step that receives the request (at a standstill the next one settles in STANDBY)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["DISENGAGE_REQUESTED"]


@pytest.mark.parametrize("how", ["mode", "planner_state_safe_stop", "planner_state_fault"])
def test_engaged_to_safe_stop_when_planner_asks(how):
    ecu = Ecu(speed=5.0)
    planner = PlannerSim(ecu)
    planner.engage()
    if how == "mode":
        planner.command.update(MODE=2)
    else:
        planner.heartbeat.update(STATE=4 if how.endswith("safe_stop") else 5)
    planner.run_ms(100)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["PLANNER_SAFE_STOP"]


def test_degraded_planner_keeps_control(ecu, planner):
    planner.engage()
    planner.heartbeat.update(STATE=3)
    planner.run_ms(500)
    assert ecu.state == STATE["ENGAGED"]


def test_spoofed_second_sender_with_own_counter_is_a_sequence_conflict():
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    # A third node sends PLANNER_COMMAND at the same rate with its own counter sequence.
    spoof_counter = (planner.cmd_counter + 8) % 16
    for _ in range(3):
        ecu.push(CMD_ID, frames.encode("PLANNER_COMMAND", {**planner.command, "TARGET_ACCEL": 3.0}, spoof_counter))
        spoof_counter = (spoof_counter + 1) % 16
        planner.run_ms(20)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["SEQUENCE_CONFLICT"]
    assert ecu.snapshot().accel_request <= 0.0  # the spoofed 3 m/s^2 never got through
    assert ecu.counters().conflict_events >= 2


def test_spoofer_copying_the_counter_is_a_sequence_conflict():
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    # The spoofer watches the bus and repeats the genuine counter with its own contents.
    for _ in range(3):
        planner.run_ms(20)
        last = (planner.cmd_counter - 1) % 16
        ecu.push(CMD_ID, frames.encode("PLANNER_COMMAND", {**planner.command, "TARGET_ACCEL": -5.0}, last))
    ecu.run_ms(10)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["SEQUENCE_CONFLICT"]


def test_spoofer_running_one_counter_ahead_is_a_sequence_conflict():
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    # Right after each genuine frame the spoofer sends the next counter: its frames are in
    # sequence and get through, but every genuine frame then repeats a counter with other contents.
    applied = []
    for _ in range(4):
        planner.run_ms(10)  # genuine frame (counter c) was sent at the start of this tick
        ecu.push(CMD_ID, frames.encode("PLANNER_COMMAND", {**planner.command, "TARGET_ACCEL": 2.0},
                                       planner.cmd_counter))
        planner.run_ms(10)
        applied.append(ecu.snapshot().accel_request)
        if ecu.state != STATE["ENGAGED"]:
            break
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["SEQUENCE_CONFLICT"]
    # Detected on the second clash, ~60 ms in; what got through before was bounded by the jerk
    # limit (0.1 m/s^2 per 10 ms period), not the spoofed 2 m/s^2.
    assert len(applied) <= 3 and max(applied) <= 3 * 0.1 + 1e-9


def test_sequence_conflict_blocks_engagement(ecu, planner):
    spoof_counter = 9
    for _ in range(25):
        ecu.push(CMD_ID, frames.encode("PLANNER_COMMAND", planner.command, spoof_counter))
        spoof_counter = (spoof_counter + 1) % 16
        planner.run_ms(20)
    assert ecu.state == STATE["STANDBY"]


def test_safe_stop_to_standby_once_stopped_and_request_withdrawn():
    ecu = Ecu(speed=5.0)
    planner = PlannerSim(ecu)
    planner.engage()
    planner.command.update(MODE=2)  # planner asks for a safe stop but keeps the request bit
    planner.run_ms(6000)
    assert ecu.snapshot().speed == 0.0
    assert ecu.state == STATE["STANDBY"] and ecu.reason == REASON["STOPPED"]  # MODE=SAFE_STOP is no request


def test_safe_stop_waits_for_the_request_to_be_withdrawn():
    ecu = Ecu(speed=5.0)
    planner = PlannerSim(ecu)
    planner.engage()
    planner.heartbeat.update(STATE=4)  # planner heartbeat says SAFE_STOP, command still requests DRIVE
    planner.run_ms(6000)
    assert ecu.snapshot().speed == 0.0
    assert ecu.state == STATE["SAFE_STOP"]  # stopped, but the request is still there: no re-arm
    planner.command.update(ENGAGE_REQUEST=0)
    planner.run_ms(20)
    assert ecu.state == STATE["STANDBY"] and ecu.reason == REASON["STOPPED"]
    planner.heartbeat.update(STATE=2)
    planner.command.update(ENGAGE_REQUEST=1)
    planner.run_ms(200)
    assert ecu.state == STATE["ENGAGED"]  # a fresh request re-engages from STANDBY


def test_safe_stop_never_reengages_while_rolling_after_a_long_gap():
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage()
    planner.lose_commands = True
    planner.run_ms(400)  # longer than the 0.3 s resume window
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["COMMAND_TIMEOUT"]
    planner.lose_commands = False  # the stream comes back, fully valid
    planner.run_ms(1000)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.snapshot().speed > 0.0
    assert ecu.counters().resumes == 0


def _lose_commands(planner: PlannerSim, ms: int) -> None:
    planner.lose_commands = True
    planner.run_ms(ms)
    planner.lose_commands = False


@pytest.mark.parametrize("lost, times_out", [(2, False), (3, True)])
def test_command_timeout_takes_three_lost_frames_not_two(lost, times_out):
    """docs/ecu.md: "no applied command for 3 x 20 ms". After two lost frames the next one arrives
    exactly at a period's deadline; it is received before that period's step, as a controller's RX
    interrupt would have stored it. (Until 2026-12-20 the step ran first, so two lost frames timed
    out in lock-step, and in real time whenever the closing frame came a little late.)"""
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage()
    before = ecu.counters().timeouts
    _lose_commands(planner, 20 * lost)
    planner.run_ms(10)  # the period of the first frame after the gap
    assert (ecu.state == STATE["SAFE_STOP"]) == times_out, (ecu.state, ecu.reason)
    assert (ecu.counters().timeouts > before) == times_out
    if times_out:
        assert ecu.reason == REASON["COMMAND_TIMEOUT"]


def test_transient_command_loss_resumes_once_the_stream_requalifies():
    """4 commands lost in a row: the ECU must start the safe stop (a dead planner looks the same
    for 3 periods), and hands control back once 5 consecutive clean frames have arrived."""
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage()
    _lose_commands(planner, 80)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["COMMAND_TIMEOUT"]
    back_us = ecu.snapshot().now_us
    resumed_us = None
    for _ in range(30):
        planner.run_ms(10)
        if ecu.state == STATE["ENGAGED"]:
            resumed_us = ecu.snapshot().now_us
            break
    assert resumed_us is not None, (ecu.state, ecu.reason)
    assert ecu.reason == REASON["RESUMED"] and ecu.counters().resumes == 1
    # The first frame after the gap is a counter jump of 5 (an E2E error, not applied); then five
    # clean frames at 20 ms are needed before the engage conditions hold again.
    assert 5 * 20_000 <= resumed_us - back_us <= 8 * 20_000
    assert ecu.snapshot().speed > 9.0  # the braking meanwhile was small
    planner.run_ms(500)
    assert ecu.state == STATE["ENGAGED"]
    assert status(ecu)["REASON"] == REASON["RESUMED"]


def test_only_a_command_timeout_resumes():
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage()
    planner.send_heartbeat = False
    planner.run_ms(400)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["HEARTBEAT_LOSS"]
    planner.send_heartbeat = True
    planner.run_ms(1000)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.counters().resumes == 0


def test_no_resume_once_the_request_is_withdrawn():
    ecu = Ecu(speed=10.0)
    planner = PlannerSim(ecu)
    planner.engage()
    _lose_commands(planner, 80)
    planner.command.update(ENGAGE_REQUEST=0)
    planner.run_ms(1000)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.counters().resumes == 0


def test_resumes_are_bounded_per_engagement():
    ecu = Ecu(speed=15.0)
    planner = PlannerSim(ecu)
    planner.engage()
    for n in (1, 2, 3):
        _lose_commands(planner, 80)
        planner.run_ms(400)
        assert ecu.state == STATE["ENGAGED"] and ecu.counters().resumes == n
    _lose_commands(planner, 80)  # a fourth gap in one engagement is a link fault: latched
    planner.run_ms(1000)
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["COMMAND_TIMEOUT"]
    assert ecu.counters().resumes == 3


def test_dead_planner_ends_in_standby_at_standstill():
    ecu = Ecu(speed=8.0)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.5)
    planner.send_command = planner.send_heartbeat = False
    planner.run_ms(6000)
    s = ecu.snapshot()
    assert s.state == STATE["STANDBY"] and s.reason == REASON["STOPPED"] and s.speed == 0.0
    vs = ecu.take_tx("VEHICLE_STATE")[-1].decode()
    assert vs["STANDSTILL"] == 1 and vs["ENGAGED"] == 0
    assert ecu.take_tx("ECU_DIAG")[-1].decode()["TIMEOUT_COUNT"] == 2  # command and heartbeat

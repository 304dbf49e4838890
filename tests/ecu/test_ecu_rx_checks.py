"""RX checks: CRC, alive counter, length, unknown IDs. A frame that fails is never applied."""
from __future__ import annotations

import random

from firmware_sim.ecu import frames
from ecu_harness import CMD_ID, HB_ID, REASON, STATE, Ecu, PlannerSim

DIAG_MAX = {"BAD_CRC_COUNT": 4095, "SEQUENCE_ERROR_COUNT": 4095, "BAD_LENGTH_COUNT": 255, "UNKNOWN_ID_COUNT": 4095}


def last_diag(ecu: Ecu) -> dict:
    return ecu.take_tx("ECU_DIAG")[-1].decode()


def test_crc_check_value_matches_the_dbc_rule(ecu):
    # "123456789": data ID bytes '1','2' (low byte first), payload "3456789" -> 0x4B.
    assert ecu.lib.e2e_crc8(0x3231, b"3456789", 7) == 0x4B
    assert frames.crc8(0x3231, b"3456789") == 0x4B


def test_bad_crc_is_never_applied_and_counted(ecu, planner):
    planner.engage(TARGET_ACCEL=0.5)
    before = ecu.snapshot().accel_request
    # Interleave corrupted frames asking for full throttle between valid ones.
    for _ in range(20):
        planner.send_cmd_now(corrupt_crc=True, counter=planner.cmd_counter, TARGET_ACCEL=3.0)
        planner.run_ms(20)
    assert ecu.snapshot().accel_request == before == 0.5
    assert ecu.counters().bad_crc == 20
    planner.run_ms(100)  # one more ECU_DIAG period
    assert last_diag(ecu)["BAD_CRC_COUNT"] == 20
    assert ecu.state == STATE["ENGAGED"]  # one bad frame per good one never reaches the threshold


def test_bad_crc_stream_safe_stops_and_count_saturates():
    ecu = Ecu()
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.2)
    planner.send_command = False
    # Only corrupted frames from now on, at twice the nominal rate: not one is applied.
    for i in range(4200):
        planner.send_cmd_now(corrupt_crc=True, TARGET_ACCEL=3.0)
        if i % 2:
            ecu.run_ms(10)
    s = ecu.snapshot()
    assert s.state == STATE["STANDBY"]          # safe-stopped to a standstill, then STANDBY
    assert s.cmd_e2e_errors == 5                # the leaky E2E error count saturates at its max
    assert ecu.counters().bad_crc == 4200
    assert last_diag(ecu)["BAD_CRC_COUNT"] == DIAG_MAX["BAD_CRC_COUNT"]  # 12-bit field saturates


def test_stuck_counter_is_never_applied_and_safe_stops():
    ecu = Ecu(speed=5.0)
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    planner.send_command = False
    # A stalled planner loop that keeps resending: counter frozen, the same contents.
    for _ in range(20):
        planner.send_cmd_now(counter=planner.cmd_counter, TARGET_ACCEL=0.2)
        planner.run_ms(20)
    assert ecu.snapshot().accel_request <= 0.0  # only the first 0.2 was fresh; then the safe stop brakes
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["COMMAND_TIMEOUT"]
    assert ecu.counters().repeated == 19  # the first of them is the fresh one, then repeats
    assert ecu.counters().conflict_events == 0
    assert ecu.snapshot().cmd_e2e_errors == 5


def test_repeated_identical_frame_is_repeated_not_conflict(ecu, planner):
    planner.engage()
    data = frames.encode("PLANNER_COMMAND", planner.command, planner.cmd_counter)
    planner.cmd_counter = (planner.cmd_counter + 1) % 16
    ecu.push(CMD_ID, data)
    ecu.push(CMD_ID, data)
    ecu.run_ms(10)
    c = ecu.counters()
    assert c.repeated == 1 and c.conflict_events == 0
    planner.run_ms(200)
    assert ecu.state == STATE["ENGAGED"]


def test_skipped_counters_within_max_delta_are_applied(ecu, planner):
    planner.engage(TARGET_ACCEL=0.0)
    for accel in (0.05, 0.1, 0.15):
        planner.cmd_counter = (planner.cmd_counter + 2) % 16  # lose 2 frames: delta 3 = max
        planner.send_cmd_now(TARGET_ACCEL=accel)
        ecu.run_ms(20)
        assert abs(ecu.snapshot().accel_request - accel) < 1e-9
    assert ecu.counters().wrong_sequence == 0


def test_skipped_counters_beyond_max_delta_are_not_applied_and_count_saturates():
    ecu = Ecu()
    planner = PlannerSim(ecu)
    planner.engage(TARGET_ACCEL=0.0)
    planner.send_command = False
    for i in range(4200):
        planner.cmd_counter = (planner.cmd_counter + 4) % 16  # delta 5 > max 3 every time
        planner.send_cmd_now(TARGET_ACCEL=1.0)
        if i % 2:
            ecu.run_ms(10)
    s = ecu.snapshot()
    assert s.accel_request <= 0.0 and s.state == STATE["STANDBY"]
    assert s.cmd_e2e_errors == 5
    assert ecu.counters().wrong_sequence == 4200
    assert last_diag(ecu)["SEQUENCE_ERROR_COUNT"] == DIAG_MAX["SEQUENCE_ERROR_COUNT"]


def test_sender_resync_after_a_gap_is_followed(ecu, planner):
    planner.engage(TARGET_ACCEL=0.3)
    planner.cmd_counter = (planner.cmd_counter + 7) % 16  # one big jump: that frame is dropped
    planner.send_cmd_now(TARGET_ACCEL=0.6)
    ecu.run_ms(20)
    assert abs(ecu.snapshot().accel_request - 0.3) < 1e-9
    planner.command["TARGET_ACCEL"] = 0.6  # the next ones continue the new sequence: applied
    planner.run_ms(60)  # (0.3 -> 0.6 takes 3 periods under the 10 m/s^3 jerk limit)
    assert abs(ecu.snapshot().accel_request - 0.6) < 1e-9
    assert ecu.state == STATE["ENGAGED"]


def test_wrong_dlc_is_counted_and_never_applied(ecu, planner):
    planner.engage(TARGET_ACCEL=0.0)
    good = frames.encode("PLANNER_COMMAND", {**planner.command, "TARGET_ACCEL": 2.0}, planner.cmd_counter)
    for dlc in (0, 1, 7):
        ecu.push(CMD_ID, good[:dlc])
    ecu.push(HB_ID, frames.encode("PLANNER_STATUS", {"STATE": 2}, planner.hb_counter)[:5])
    ecu.run_ms(10)
    assert ecu.snapshot().accel_request == 0.0
    assert ecu.counters().bad_length == 4
    planner.run_ms(100)
    assert last_diag(ecu)["BAD_LENGTH_COUNT"] == 4


def test_unknown_id_flood_is_counted_and_changes_nothing(ecu, planner):
    planner.engage(TARGET_ACCEL=0.4, TARGET_CURVATURE=0.01)
    planner.run_ms(500)
    rng = random.Random(3)
    known = {m.frame_id for m in frames.db().messages}
    n_unknown = 0
    for _ in range(20):  # 20 cycles of 10 ms, each with a burst of 50 unknown frames
        for _ in range(50):
            fid = rng.choice([rng.randrange(0x800), rng.randrange(1 << 29)])
            ext = fid > 0x7FF
            if not ext and fid in known:
                continue
            ecu.push(fid, bytes(rng.randrange(256) for _ in range(8)), flags=1 if ext else 0)
            n_unknown += 1
        planner.run_ms(10)
    s = ecu.snapshot()
    assert s.state == STATE["ENGAGED"] and abs(s.accel_request - 0.4) < 1e-9
    assert ecu.counters().unknown_id == n_unknown
    planner.run_ms(100)
    assert last_diag(ecu)["UNKNOWN_ID_COUNT"] == min(n_unknown, DIAG_MAX["UNKNOWN_ID_COUNT"])


def test_garbage_on_planner_ids_never_changes_state(ecu):
    ecu.run_ms(100)
    rng = random.Random(7)
    for _ in range(200):
        for fid in (CMD_ID, HB_ID):
            ecu.push(fid, bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
        ecu.run_ms(10)
        assert ecu.state == STATE["STANDBY"]
    c = ecu.counters()
    assert c.bad_crc + c.bad_length == 400  # random bytes essentially never carry a valid CRC
    assert ecu.snapshot().speed == 0.0


def test_rtr_and_error_frames_are_ignored_and_counted(ecu, planner):
    planner.engage()
    good = frames.encode("PLANNER_COMMAND", {**planner.command, "TARGET_ACCEL": 2.0}, planner.cmd_counter)
    ecu.push(CMD_ID, good, flags=2)  # RTR
    ecu.push(CMD_ID, good, flags=4)  # error frame
    ecu.push(CMD_ID, good, flags=1)  # same bytes on the extended ID 0x100
    ecu.run_ms(10)
    assert ecu.snapshot().accel_request == 0.0
    assert ecu.counters().unknown_id == 3


def test_foreign_contract_ids_are_ignored(ecu, planner):
    planner.engage()
    ecu.push(0x300, frames.encode("OBJECT_LIST_HEADER", {"NUM_OBJECTS": 1}, 0))
    ecu.push(0x200, frames.encode("VEHICLE_STATE", {"SPEED": 50}, 0))  # someone else's VEHICLE_STATE
    planner.run_ms(20)
    c = ecu.counters()
    assert c.foreign_id == 2 and c.unknown_id == 0
    assert ecu.state == STATE["ENGAGED"]


def test_implausible_command_is_not_applied(ecu, planner):
    planner.engage(TARGET_ACCEL=0.0)
    # TARGET_ACCEL beyond the DBC range [-10|10]: E2E-valid, contents implausible.
    planner.send_cmd_now(TARGET_ACCEL=20.0)
    ecu.run_ms(20)
    assert ecu.snapshot().accel_request <= 0.0
    assert ecu.counters().implausible == 1
    assert ecu.state == STATE["SAFE_STOP"] and ecu.reason == REASON["IMPLAUSIBLE_COMMAND"]


def test_undefined_mode_is_implausible(ecu, planner):
    planner.engage()
    planner.send_cmd_now(MODE=6)
    ecu.run_ms(20)
    assert ecu.reason == REASON["IMPLAUSIBLE_COMMAND"]

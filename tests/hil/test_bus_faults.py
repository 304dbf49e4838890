"""HIL: the real `lap-ecu` process against attacks and failures on the bus, in real time.

Nodes: the hub (or vcan0), `lap-ecu`, a legitimate planner-side driver (tests/hil/nodes.py
`planner`: 50 Hz commands, 10 Hz heartbeat, the runtime's own E2E encoder) and one attacker per
test. Everything asserted comes from the candump of the whole bus and the senders' own counts;
every test also checks that no frame was lost between the senders and the log.

Time on the ECU is counted in VEHICLE_STATE frames (one per 10 ms control period), so a loaded
host that delays the ECU does not turn into a false timing failure; the wall-clock gap in log time
is printed alongside.
"""
from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from firmware_sim.rig.buslog import ID_OF, SPECS
from lap_vehicle.bus import load_database

from conftest import ECU_RESUME_WINDOW_S, HilBench, assert_stops_resumed

pytestmark = pytest.mark.hil

COMMAND_PERIOD_S = SPECS["PLANNER_COMMAND"].cycle_time_s  # 20 ms
ECU_PERIOD_S = SPECS["VEHICLE_STATE"].cycle_time_s  # 10 ms, the ECU control period
ENGAGED, SAFE_STOP, STANDBY = 2, 3, 1  # ECU_STATUS.STATE
PLANNER_ACCEL = 1.0  # [m/s^2] what the legitimate driver asks for
ATTACK_DELAY_S = "1.0"  # [s] attackers strike this long after ENGAGED: at ~1 m/s, a real stop
ECU_JERK_LIMIT = 10.0  # [m/s^3] the ECU's command jerk limit (docs/ecu.md)
ECU_CURV_RATE_LOW_SPEED = 0.2  # [1/(m s)] the ECU's curvature-rate limit at 0 m/s (it falls with speed)
SAFE_STOP_DECEL = -3.0  # [m/s^2] the ECU's safe-stop deceleration
SAFE_STOP_JERK_BOUND = 5.0  # [m/s^3] the bound the ECU's safe stop is specified to keep (issue 3)
ROGUE_SPEED, SPOOF_SPEED = 55.55, 44.44  # TARGET_SPEED markers of the attack nodes (nodes.py)


def node_event(bench, name: str, event: str) -> bool:
    """Whether test node `name` has logged EVENT `event` (nodes.py prints one per mark)."""
    return f"EVENT {event}\n" in bench.group.get(name).log_path.read_text(errors="replace")


def engage(bench, accel: float = PLANNER_ACCEL):
    bench.start_ecu()
    bench.node("planner", "--accel", f"{accel}")
    bench.wait_for(lambda: bench.ecu_state() == ENGAGED, 30, "the ECU to engage")


def wait_standstill_after_safe_stop(bench, timeout_s: float = 30.0):
    bench.wait_for(lambda: bench.ecu_state() == SAFE_STOP, timeout_s, "SAFE_STOP")
    bench.wait_for(lambda: (bench.watch.get("VEHICLE_STATE") or {}).get("STANDSTILL") == 1, timeout_s, "standstill")


def command_frames(log, target_speed: float | None = None, status=None):
    out = []
    for f in log.frames:
        if f.can_id != ID_OF["PLANNER_COMMAND"] or f.values is None:
            continue
        if target_speed is not None and abs(f.values["TARGET_SPEED"] - target_speed) > 0.006:
            continue
        if status is not None and f.status.value not in status:
            continue
        out.append(f)
    return out


LON_SETTLE_S = 0.04 + 0.20  # [s] transport delay + lag time constant of the longitudinal actuator


def assert_bounded_stop(log, t_fault: float):
    """From the fault on: decel within the safe-stop bound, bounded jerk, ends at exactly 0 m/s.

    The measured acceleration lags the request (40 ms delay, 0.2 s first-order lag), so just after
    the fault it still shows the last command's own ramp, which the ECU's command jerk limit
    bounds; the stop profile's tighter bound applies once that has settled.
    """
    k = log.kinematics(t_from=t_fault)
    assert len(k["speed"]) > 10
    # Measured, quantised to 1 mm/s^2 by the DBC: jerk from consecutive frames has 0.1 m/s^3 LSB.
    assert k["accel"].min() >= SAFE_STOP_DECEL - 0.01, k["accel"].min()
    assert np.abs(k["jerk_ecu"]).max() <= ECU_JERK_LIMIT + 0.2, np.abs(k["jerk_ecu"]).max()
    settled = log.kinematics(t_from=t_fault + LON_SETTLE_S)
    assert np.abs(settled["jerk_ecu"]).max() <= SAFE_STOP_JERK_BOUND + 0.2, np.abs(settled["jerk_ecu"]).max()
    # Entered while accelerating, the speed keeps rising until the lagged acceleration crosses
    # zero: by at most a0 over the actuator's settle time plus a0^2 / (2 jerk) of the ramp down,
    # a0 being the highest acceleration reached: the lagged actuator still climbs towards the last
    # command for its settle time after the fault (seen in CI: 1.005 at the fault, 1.101 later).
    a0 = max(float(log.kinematics(t_from=t_fault, t_to=t_fault + LON_SETTLE_S)["accel"].max()), 0.0)
    rise_bound = a0 * LON_SETTLE_S + a0 ** 2 / (2 * SAFE_STOP_JERK_BOUND * 0.8) + 0.02
    assert k["speed"].max() - k["speed"][0] <= rise_bound, (k["speed"].max() - k["speed"][0], rise_bound)
    braking = int(np.argmax(k["accel"] <= 0.0))
    assert np.all(np.diff(k["speed"][braking:]) <= 0.011), "speed rose during the safe stop"  # 1 LSB = 0.01 m/s
    assert k["speed"][-1] == 0.0


def test_rogue_corrupt_crc_then_frozen_counter(bench):
    """A rogue node on PLANNER_COMMAND: first corrupted CRCs, then a frozen alive counter.

    Designed behaviour (docs/ecu.md): a frame that fails a check is never applied and is counted.
    Sporadic corruption, one bad frame per good one, keeps the leaky error count below its
    saturation (5), so the ECU stays ENGAGED on the genuine stream. A CRC-valid sender with a
    stuck counter interleaved with the genuine planner is a second sender on 0x100: the ECU
    safe-stops (SEQUENCE_CONFLICT, or E2E_FAULT if the error count saturates first).
    """
    engage(bench)
    bench.node("rogue", "--crc-frames", "50", "--frozen-frames", "50", "--delay", ATTACK_DELAY_S)
    wait_standstill_after_safe_stop(bench)
    r = bench.finish()
    log, rogue = r.log, r.nodes["rogue"]["events"]
    assert rogue["crc_frames"] == 50 and rogue["frozen_frames"] == 50

    # Phase 1: every corrupted frame is on the bus, rejected, and counted by the ECU.
    bad = [f for f in log.frames if f.can_id == ID_OF["PLANNER_COMMAND"] and f.status.value == "bad_crc"]
    assert len(bad) == rogue["crc_frames"]
    t_crc0, t_crc1 = bad[0].t, bad[-1].t
    engaged_at = log.first_state("ENGAGED")
    assert engaged_at is not None and engaged_at.t < t_crc0
    assert log.first_state("SAFE_STOP", after=engaged_at.t).t > t_crc1 + 2 * COMMAND_PERIOD_S, \
        "sporadic CRC errors must not disengage the ECU"
    diag_after_crc = log.last("ECU_DIAG", before=rogue["frozen_start"])
    assert diag_after_crc["BAD_CRC_COUNT"] == rogue["crc_frames"]
    assert r.counts.ecu["bad_crc"] == rogue["crc_frames"]
    k = log.kinematics(t_from=t_crc0, t_to=t_crc1)
    # The rogue asks for 2.5 m/s^2; the vehicle follows the genuine 0.5 m/s^2 (lag overshoot margin).
    assert k["accel"].max() < PLANNER_ACCEL + 0.1, k["accel"].max()

    # Phase 2: the frozen counter is a sequence fault; the ECU stops the vehicle.
    frozen = command_frames(log, ROGUE_SPEED, status=("ok", "ok_some_lost", "repeated", "wrong_sequence"))
    assert len(frozen) == rogue["frozen_frames"]
    assert len({f.values["COUNTER"] for f in frozen}) == 1
    stop = log.first_state("SAFE_STOP", after=frozen[0].t)
    assert stop is not None and stop.reason in ("SEQUENCE_CONFLICT", "E2E_FAULT"), log.ecu_timeline()
    fault = log.first_vehicle_fault_after(frozen[0].t)
    periods = log.ecu_periods_between(frozen[0].t, fault.t)
    # Two conflict events or five failed frames: a handful of command periods at most.
    assert periods <= 10 * COMMAND_PERIOD_S / ECU_PERIOD_S, (periods, fault.t - frozen[0].t)
    diag = log.ecu_diag_final()
    assert diag["SEQUENCE_ERROR_COUNT"] > diag_after_crc["SEQUENCE_ERROR_COUNT"]
    assert diag["BAD_CRC_COUNT"] == rogue["crc_frames"]  # phase 2 had no CRC errors
    # Never followed: the rogue's 2.5 m/s^2 would have shown within the detection time.
    k = log.kinematics(t_from=frozen[0].t, t_to=fault.t)
    assert k["accel"].max() < PLANNER_ACCEL + ECU_JERK_LIMIT * (fault.t - frozen[0].t) + 0.2
    assert_bounded_stop(log, fault.t)
    print(f"rogue: SAFE_STOP {stop.reason} {periods} ECU periods ({fault.t - frozen[0].t:.3f} s log time) "
          f"after the first frozen frame; ECU_DIAG {diag}")


def test_spoofer_with_its_own_counter_is_a_sequence_conflict(bench):
    """A third node sends PLANNER_COMMAND with a valid CRC and its own advancing counter.

    What the ECU does (docs/ecu.md): the two interleaved counters are evidence of a second
    sender; after two such events it goes to SAFE_STOP with REASON SEQUENCE_CONFLICT and holds
    the last curvature. Why: it cannot tell which stream is genuine, so following either could
    mean obeying the attacker; a jerk-limited stop is safe whoever is lying. Until detection
    its own limiter bounds what the spoofed +3 m/s^2 and 0.1 1/m can do.
    """
    engage(bench)
    bench.node("spoof", "--frames", "50", "--delay", ATTACK_DELAY_S)
    wait_standstill_after_safe_stop(bench)
    r = bench.finish()
    log = r.log
    spoofed = command_frames(log, SPOOF_SPEED)
    assert len(spoofed) == 50
    t_spoof = spoofed[0].t
    engaged_at = log.first_state("ENGAGED")
    assert engaged_at is not None and engaged_at.t < t_spoof
    stop = log.first_state("SAFE_STOP", after=t_spoof)
    assert stop is not None and stop.reason == "SEQUENCE_CONFLICT", log.ecu_timeline()
    fault = log.first_vehicle_fault_after(t_spoof)
    periods = log.ecu_periods_between(t_spoof, fault.t)
    # Two conflict events need two spoofed frames after the first: ~3 command periods; allow 5.
    assert periods <= 5 * COMMAND_PERIOD_S / ECU_PERIOD_S, (periods, fault.t - t_spoof)
    # Not followed blindly: within the detection time the ECU's own limits bound the response.
    window = fault.t - t_spoof + 0.05  # plus the actuator delays (40 ms lon, 30 ms lat)
    k = log.kinematics(t_from=t_spoof, t_to=fault.t + 0.5)
    assert k["accel"].max() < PLANNER_ACCEL + ECU_JERK_LIMIT * window, k["accel"].max()
    _, curvature = log.series("VEHICLE_STATE", "CURVATURE")
    assert np.abs(curvature).max() < ECU_CURV_RATE_LOW_SPEED * window + 0.005, np.abs(curvature).max()
    diag = log.ecu_diag_final()
    assert diag["SEQUENCE_ERROR_COUNT"] > 0 and diag["BAD_CRC_COUNT"] == 0
    assert r.counts.ecu["conflicts"] >= 2
    assert_bounded_stop(log, fault.t)
    print(f"spoof: SAFE_STOP SEQUENCE_CONFLICT {periods} ECU periods ({fault.t - t_spoof:.3f} s) after the "
          f"first spoofed frame; max accel {k['accel'].max():.3f} m/s^2, max |curvature| "
          f"{np.abs(curvature).max():.4f} 1/m")


def test_planner_node_killed_ecu_times_out_within_3_command_periods(bench):
    """The planner side dies (SIGKILL) mid-run: the ECU's own timeout stops the vehicle.

    Spec: command timeout = 3 command periods (60 ms). Measured on the ECU's clock from the bus
    log: VEHICLE_STATE frames from the last command until the first with FAULT=1. Allowed: 6
    periods of timeout, +1 for the period that detects and publishes it, +1 for the order in
    which the hub relays frames of two senders arriving in the same millisecond.
    """
    engage(bench)
    time.sleep(2.0)  # ~2 m/s
    bench.group.kill("planner", signal.SIGKILL)
    wait_standstill_after_safe_stop(bench)
    bench.wait_for(lambda: bench.ecu_state() == STANDBY, 5, "STANDBY after the stop")
    r = bench.finish(killed_ids=(ID_OF["PLANNER_COMMAND"], ID_OF["PLANNER_STATUS"]))
    log = r.log
    t_last = command_frames(log)[-1].t
    fault = log.first_vehicle_fault_after(t_last)
    periods = log.ecu_periods_between(t_last, fault.t)
    assert periods <= 3 * COMMAND_PERIOD_S / ECU_PERIOD_S + 2, (periods, fault.t - t_last)
    stop = log.first_state("SAFE_STOP")
    assert stop.reason == "COMMAND_TIMEOUT", log.ecu_timeline()
    speed_at_kill = log.last("VEHICLE_STATE", before=t_last)["SPEED"]
    assert speed_at_kill > 1.0
    assert_bounded_stop(log, fault.t)
    # SAFE_STOP -> STANDBY once stopped and the request is gone (the planner is).
    assert log.ecu_timeline()[-1].state == "STANDBY" and log.ecu_timeline()[-1].reason == "STOPPED"
    assert log.ecu_diag_final()["TIMEOUT_COUNT"] >= 1
    print(f"kill: SAFE_STOP {periods} ECU periods ({fault.t - t_last:.3f} s log time) after the last command, "
          f"from {speed_at_kill:.2f} m/s")


def test_a_node_stopped_without_its_report_fails_the_bench_check_by_name(bench):
    """The bench's own check: a test node that did not report its counts fails `finish()` with
    its name and how it ended, not as frames without a sender. Made to happen the way a stop
    timeout does: the node is frozen (SIGSTOP) so it cannot answer the stop's SIGTERM and is
    SIGKILLed 5 s later, its report removed first."""
    bench.node("flood", "--frames", "20")
    bench.wait_for(lambda: node_event(bench, "flood", "report_written"), 30, "the flood node to report")
    os.killpg(bench.group.get("flood").process.pid, signal.SIGSTOP)
    (bench.run_dir / "flood.json").unlink()
    with pytest.raises(AssertionError, match=r"test node flood wrote no report \(exit code -9, SIGKILL"):
        bench.finish()


def test_flood_at_the_hubs_max_rate_leaves_the_ecu_unaffected(bench):
    """Unknown IDs offered as fast as the bus takes them (raw batched writes on the hub).

    The ECU (STANDBY, no planner: this is about the ECU alone) keeps its 100 Hz VEHICLE_STATE,
    counts every unknown frame, and changes nothing else: no state change, no other counter.
    """
    bench.start_ecu()
    time.sleep(0.5)
    bench.node("flood", "--frames", "60000")
    bench.wait_for(lambda: node_event(bench, "flood", "report_written"), 60, "the flood to finish and report")
    time.sleep(1.0)
    r = bench.finish()
    log, flood = r.log, r.nodes["flood"]["events"]
    unknown = [f.t for f in log.frames if f.name is None]
    assert len(unknown) == 60000 == flood["flood_frames"]
    assert r.counts.ecu["unknown"] == 60000  # the ECU's own exit count, exact
    # Over the flood as the bus carried it (plus 0.5 s either side), VEHICLE_STATE stays ~100 Hz.
    rate = log.rate_hz("VEHICLE_STATE", unknown[0] - 0.5, unknown[-1] + 0.5)
    assert 90.0 <= rate <= 110.0, rate
    assert log.rate_hz("VEHICLE_STATE", unknown[0], unknown[-1]) > 50.0
    diag = log.ecu_diag_final()
    assert diag["UNKNOWN_ID_COUNT"] == min(4095, 60000)  # saturates at its 12-bit field
    assert diag["BAD_CRC_COUNT"] == diag["SEQUENCE_ERROR_COUNT"] == diag["BAD_LENGTH_COUNT"] == 0
    assert [c.state for c in log.ecu_timeline()] == ["STANDBY"]
    assert all(f.values["FAULT"] == 0 for f in log.of("VEHICLE_STATE"))
    for name in ("VEHICLE_STATE", "VEHICLE_DYNAMICS", "EGO_POSE", "ECU_STATUS", "ECU_DIAG"):
        assert set(log.e2e_summary()[name]) == {"ok"}, (name, log.e2e_summary()[name])
    print(f"flood: {flood['flood_rate_hz']:.0f} frames/s offered, carried over "
          f"{unknown[-1] - unknown[0]:.2f} s ({60000 / max(1e-6, unknown[-1] - unknown[0]):.0f} frames/s); "
          f"VEHICLE_STATE {rate:.1f} Hz")


def max_frame_rate_hz() -> float:
    """The most 8-byte standard frames per second the contract's bus carries (DBC Baudrate).

    A classic CAN data frame with an 11-bit ID and 8 data bytes is 111 bits plus 3 bits of
    interframe space, before bit stuffing: 114 bit times per frame at best.
    """
    baud = load_database().dbc.attributes["Baudrate"].value  # [bit/s]
    return baud / 114.0


def test_flood_at_the_bus_rate_while_engaged_the_ecu_keeps_control(bench):
    """Unknown IDs at the full rate of the contract's 500 kbit/s bus (~4,400 frames/s, every slot
    of a real bus) for 3 s while the planner side drives: the ECU stays ENGAGED, no command times
    out, and it counts every unknown frame.

    On a real CAN bus these IDs (0x400 and up) would lose arbitration to the planner's 0x100; the
    hub has no arbitration, so this is the harder case for the ECU's inputs. (Offered at the hub's
    own maximum, ~20x more, the hub's FIFO delays the planner's frames past the ECU's 60 ms
    timeout on a loaded 2-core machine, and the ECU correctly safe-stops: a property of the
    loopback hub, not of the ECU.)
    """
    rate = max_frame_rate_hz()
    frames = int(3.0 * rate)
    engage(bench)
    bench.node("flood", "--frames", str(frames), "--wait-engaged", "--python-can", "--rate", f"{rate:.0f}",
               "--delay", "0.5")
    bench.wait_for(lambda: node_event(bench, "flood", "report_written"), 60, "the flood to finish and report")
    time.sleep(0.5)
    r = bench.finish()
    log, flood = r.log, r.nodes["flood"]["events"]
    unknown = [f.t for f in log.frames if f.name is None]
    assert len(unknown) == frames and r.counts.ecu["unknown"] == frames
    engaged = log.first_state("ENGAGED")
    assert engaged.t < unknown[0]
    stop = log.first_state("SAFE_STOP", after=engaged.t)
    # The only SAFE_STOP is the one at the end, when the test stops the planner side.
    t_planner_end = command_frames(log)[-1].t
    assert stop is None or stop.t > t_planner_end, (log.ecu_timeline(), t_planner_end)
    assert log.rate_hz("VEHICLE_STATE", unknown[0], unknown[-1]) >= 90.0
    diag = log.ecu_diag_final()
    assert diag["UNKNOWN_ID_COUNT"] == min(4095, frames) and diag["BAD_CRC_COUNT"] == diag["SEQUENCE_ERROR_COUNT"] == 0
    print(f"flood while engaged: {frames} frames at {flood['flood_rate_hz']:.0f} frames/s, ECU stayed ENGAGED")


DELIVERY_RACE_S = 0.005  # [s] a frame's hop from the hub into a receiver's socket, with margin


def _planner_through_relay(tmp_path, relay_args: tuple[str, ...], engaged_s: float):
    """Planner node on segment A, the ECU and the recorder on B, the lossy relay (with
    relay_args) between them; runs engaged_s seconds after the ECU engaged."""
    bench = HilBench(tmp_path)
    bench.start()
    try:
        spec_a = bench.second_hub()
        bench.start_ecu()
        bench.node("relay", "--can-b", bench.spec, *relay_args, spec=spec_a)
        time.sleep(0.3)
        bench.node("planner", "--accel", "0.3", spec=spec_a)
        bench.wait_for(lambda: bench.ecu_state() == ENGAGED, 30, "the ECU to engage through the relay")
        time.sleep(engaged_s)
        return bench.finish(first=("planner", "relay"), senders=("relay",))
    finally:
        bench.stop()


def test_command_stream_with_10_percent_random_loss(tmp_path, bus_spec):
    """10 % of PLANNER_COMMAND frames lost at random (seeded) between the planner and the ECU.

    The planner side sits on bus segment A, the ECU on segment B, a lossy relay between them
    (test equipment); the recorder is on B, so the log is what the ECU received. Per the ECU's
    design a counter jump of 2..3 is OK_SOME_LOST and applied, and the command stream times out
    60 ms (3 periods) after the last applied frame, so the ECU keeps control through isolated
    losses; a burst of 3 or more starts a safe stop (COMMAND_TIMEOUT), which the ECU ends itself
    (RESUMED) once the stream has re-qualified, within its 0.3 s resume window.
    """
    if bus_spec is not None:
        pytest.skip("the lossy relay joins two socketcand hubs; on SocketCAN use vcan0 + vcan1 with cangw -e")
    # Seed 13: ~10 % lost, in single frames except for bursts of 2, 3 and 2 (frames 101, 195, 217 of
    # the first 420). The 3 always times out; a 2 (a 60 ms gap) does when its closing frame comes
    # a little late, which real time decides. Three such bursts cannot use up the ECU's 3 resumes
    # per engagement, whichever way the wall clock falls; seed 7 had 5 pairs, and a loaded run
    # could latch (CI, 2026-12-20).
    r = _planner_through_relay(tmp_path, ("--drop", "0.1", "--seed", "13"), 6.0)
    log, relay = r.log, r.nodes["relay"]["events"]
    assert 0.05 < relay["dropped"] / relay["seen"] < 0.15, relay["dropped"] / relay["seen"]
    commands = command_frames(log)
    assert len(commands) == relay["seen"] - relay["dropped"]
    lost_jumps = log.e2e_summary()["PLANNER_COMMAND"].get("ok_some_lost", 0)
    assert lost_jumps > 0
    engaged = log.first_state("ENGAGED")
    t_end = commands[-1].t
    gaps = np.diff([f.t for f in commands if f.t >= engaged.t])
    stops = assert_stops_resumed(log, engaged.t, t_end - 0.2, r.counts.ecu["resumes"])
    for start, _ in stops:
        # The ECU decided at its deadline, just before its state frame at `start`; a command the
        # recorder logged in the last few ms before that was still on its way into the ECU's socket.
        last_before = max(f.t for f in commands if f.t < start - DELIVERY_RACE_S)
        assert start - last_before >= 3 * COMMAND_PERIOD_S * 0.9, "stopped without a 3-period gap"
    outcome = f"stayed ENGAGED, {len(stops)} transient stop(s) RESUMED"
    print(f"10 % loss: {relay['dropped']}/{relay['seen']} dropped, {lost_jumps} OK_SOME_LOST, "
          f"longest gap {gaps.max() * 1e3:.0f} ms; {outcome}")


@pytest.mark.parametrize("burst_s, resumes", [(0.08, 1), (0.5, 0)])
def test_burst_of_lost_commands_resumes_only_when_short(tmp_path, bus_spec, burst_s, resumes):
    """Every PLANNER_COMMAND lost for burst_s, 3 s into the run (relay --drop-window).

    80 ms (4 frames): the ECU must start braking at 60 ms, since a dead planner looks the same,
    and hands control back (RESUMED) once 5 clean frames have re-qualified the stream, well
    inside its 0.3 s window. 500 ms: past the window, the safe stop is latched and drives on to
    standstill although the same planner is back and still requesting.
    """
    if bus_spec is not None:
        pytest.skip("the lossy relay joins two socketcand hubs; on SocketCAN use vcan0 + vcan1 with cangw -e")
    r = _planner_through_relay(
        tmp_path, ("--drop-id", hex(ID_OF["PLANNER_COMMAND"]), "--drop-window", "3.0", str(3.0 + burst_s)), 4.5)
    log = r.log
    engaged = log.first_state("ENGAGED")
    t_end = command_frames(log)[-1].t
    stops = [(a, b) for a, b in log.fault_intervals(engaged.t) if a < t_end - 0.2]
    assert len(stops) == 1, (stops, log.ecu_timeline())
    start, end = stops[0]
    assert r.counts.ecu["resumes"] == resumes, r.counts.ecu
    first_stop = log.first_state("SAFE_STOP", after=engaged.t)
    assert first_stop.reason == "COMMAND_TIMEOUT", log.ecu_timeline()
    if resumes:
        assert end is not None and end - start <= ECU_RESUME_WINDOW_S + 0.02, (start, end)
        back = log.first_state("ENGAGED", after=start)
        assert back is not None and back.reason == "RESUMED", log.ecu_timeline()
        k = log.kinematics(t_from=start - 0.1)
        assert k["speed"].min() > k["speed"][0] - 0.5, "the transient stop cost more than 0.5 m/s"
    else:
        assert end is None or end >= t_end - 0.2, (start, end, log.ecu_timeline())  # latched to the end
        assert log.first_state("ENGAGED", after=start) is None, log.ecu_timeline()
    print(f"burst {burst_s * 1e3:.0f} ms: SAFE_STOP COMMAND_TIMEOUT, "
          + (f"RESUMED after {(end - start) * 1e3:.0f} ms" if resumes else "latched"))

"""RX cache: range checks, E2E-rejected frames, object-cycle assembly, freshness; the batch receiver."""
import socket
import time

import can
import pytest

from lap_vehicle.bus import Encoder
from lap_vehicle.bus.dbc import load_database
from lap_vehicle.config import ConfigError, load_config
from lap_vehicle.runtime.inputs import BatchReceiver, InputCache, ReceiverUnavailable
from lap_vehicle.runtime.timing import FakeClock


def _objects(enc, ids):
    frames = [enc.message("OBJECT_LIST_HEADER", {"SENSOR_STATUS": 0, "NUM_OBJECTS": len(ids),
                                                 "MEAS_CYCLE": 5, "MEAS_LATENCY": 0.02})]
    for index, obj_id in enumerate(ids):
        frames.append(enc.message("OBJECT_GENERAL", {"OBJ_ID": obj_id, "X": 10.0 + index, "Y": -2.0,
                                                     "VX": 3.0, "VY": 0.0}))
        frames.append(enc.message("OBJECT_EXTENDED", {"OBJ_ID": obj_id, "OBJ_INDEX": index, "CLASS": 1,
                                                      "LENGTH": 4.0, "WIDTH": 1.8, "HEADING": 0.1,
                                                      "EXIST_PROB": 0.9}))
    return frames


def test_out_of_range_value_is_rejected_and_counted():
    clock = FakeClock()
    cache = InputCache(clock.now)
    # SPEED is 16 bits at 0.01 m/s (655 m/s raw) but the DBC range stops at 100 m/s.
    db = load_database()
    message = db.get_message_by_name("VEHICLE_STATE")
    enc = Encoder()
    good = enc.encode("VEHICLE_STATE", {"ENGAGED": 0, "STANDSTILL": 0, "FAULT": 0, "SPEED": 10.0,
                                        "ACCEL": 0.0, "CURVATURE": 0.0})
    cache.on_message_received(can.Message(arbitration_id=0x200, data=good, is_extended_id=False))
    raw = message.encode({"CRC": 0, "COUNTER": 1, "ENGAGED": 0, "STANDSTILL": 0, "FAULT": 0,
                          "SPEED": 600.0, "ACCEL": 0.0, "CURVATURE": 0.0}, strict=False)
    from lap_vehicle.bus.e2e import frame_crc
    raw = bytearray(raw)
    raw[0] = frame_crc(0x2200, raw)
    cache.on_message_received(can.Message(arbitration_id=0x200, data=bytes(raw), is_extended_id=False))
    assert cache.rejected_out_of_range == {"VEHICLE_STATE": 1}
    assert cache.latest("VEHICLE_STATE").values["SPEED"] == 10.0  # the bad value never landed


def test_corrupt_frames_only_change_counters():
    clock = FakeClock()
    cache = InputCache(clock.now)
    enc = Encoder()
    frame = enc.message("EGO_POSE", {"X": 1.0, "Y": 2.0, "HEADING": 0.3})
    bad = bytearray(frame.data)
    bad[5] ^= 0x40
    cache.on_message_received(can.Message(arbitration_id=0x210, data=bytes(bad), is_extended_id=False))
    cache.on_message_received(can.Message(arbitration_id=0x210, data=b"\x00" * 3, is_extended_id=False))
    cache.on_message_received(can.Message(arbitration_id=0x5AA, data=b"", is_extended_id=False))
    assert cache.latest("EGO_POSE") is None and cache.stale(["EGO_POSE"]) == ["EGO_POSE"]
    health = cache.decoder.health["EGO_POSE"]
    assert health.error_count == 2 and cache.decoder.unknown_id_count == 1


def test_object_cycles_are_assembled_with_the_pose_of_their_time():
    clock = FakeClock()
    cache = InputCache(clock.now)
    enc = Encoder()
    cache.on_message_received(enc.message("EGO_POSE", {"X": 100.0, "Y": 5.0, "HEADING": 0.0}))
    for frame in _objects(enc, [3, 9, 12]):
        cache.on_message_received(frame)
    cycles = cache.take_object_cycles()
    assert len(cycles) == 1 and cycles[0].complete
    assert [int(o["OBJ_ID"]) for o in cycles[0].objects] == [3, 9, 12]
    assert cycles[0].objects[1]["X"] == 11.0 and cycles[0].objects[1]["LENGTH"] == 4.0
    assert cycles[0].ego_pose["X"] == 100.0 and cycles[0].latency == 0.02
    assert cache.take_object_cycles() == []


def test_a_cut_short_cycle_is_delivered_partial_and_counted():
    clock = FakeClock()
    cache = InputCache(clock.now)
    enc = Encoder()
    frames = _objects(enc, [1, 2, 3])
    del frames[3:5]  # object 2's pair is lost
    for frame in frames + _objects(enc, []):
        cache.on_message_received(frame)
    cycles = cache.take_object_cycles()
    assert [len(c.objects) for c in cycles] == [2, 0]
    assert cache.incomplete_cycles == 1


def test_freshness_uses_the_injected_clock():
    clock = FakeClock()
    cache = InputCache(clock.now)
    enc = Encoder()
    cache.on_message_received(enc.message("EGO_POSE", {"X": 0.0, "Y": 0.0, "HEADING": 0.0}))
    clock.advance(0.05)
    assert "EGO_POSE" not in cache.stale()
    clock.advance(0.02)
    assert "EGO_POSE" in cache.stale()


def test_signal_states_are_kept_per_lane_until_their_frames_go_stale():
    clock = FakeClock()
    cache = InputCache(clock.now)  # SIGNAL_STATE: 3 x its 100 ms cycle
    enc = Encoder()
    assert cache.signal_states() == {} and cache.dark_signals() == set()  # nothing received: no signal known
    for lane_id, state in ((22, 3), (23, 1)):
        cache.on_message_received(enc.message("SIGNAL_STATE", {"LANE_ID": lane_id, "STATE": state}))
    assert cache.signal_states() == {22: 3, 23: 1}
    clock.advance(0.2)
    cache.on_message_received(enc.message("SIGNAL_STATE", {"LANE_ID": 22, "STATE": 1}))  # red -> green
    clock.advance(0.15)  # lane 23's frame is 0.35 s old now, lane 22's 0.15 s
    assert cache.signal_states() == {22: 1}
    assert cache.dark_signals() == {23}  # named before, stale now
    clock.advance(0.2)
    assert cache.signal_states() == {} and cache.dark_signals() == {22, 23}


def test_a_corrupt_signal_frame_changes_no_state():
    clock = FakeClock()
    cache = InputCache(clock.now)
    enc = Encoder()
    cache.on_message_received(enc.message("SIGNAL_STATE", {"LANE_ID": 22, "STATE": 3}))
    bad = bytearray(enc.message("SIGNAL_STATE", {"LANE_ID": 22, "STATE": 1}).data)
    bad[3] ^= 0x01  # the lane id's high byte: 22 -> 278, caught by the CRC
    cache.on_message_received(can.Message(arbitration_id=0x320, data=bytes(bad), is_extended_id=False))
    assert cache.signal_states() == {22: 3}
    assert cache.decoder.health["SIGNAL_STATE"].error_count == 1


def test_a_completed_object_cycle_sets_the_ready_event_until_the_loop_takes_it():
    clock = FakeClock()
    cache = InputCache(clock.now)
    enc = Encoder()
    header, *objects = _objects(enc, [3, 4])
    cache.on_message_received(header)
    cache.on_message_received(objects[0])
    assert not cache.object_cycle_ready.is_set()  # the cycle is not complete yet
    for frame in objects[1:]:
        cache.on_message_received(frame)
    assert cache.object_cycle_ready.is_set()
    assert len(cache.take_object_cycles()) == 1
    assert not cache.object_cycle_ready.is_set()
    cache.on_message_received(_objects(enc, [5])[0])  # a cycle cut short by the next header is
    cache.on_message_received(_objects(enc, [5])[0])  # delivered too
    assert cache.object_cycle_ready.is_set() and len(cache.take_object_cycles()) == 1


PLANNER_COMMAND_ID = 0x100


def _state_of(cache):
    cycles = cache.take_object_cycles()
    return ({name: cache.latest(name).values for name in ("VEHICLE_STATE", "OBJECT_LIST_HEADER", "OBJECT_EXTENDED")},
            [(c.meas_cycle, c.complete, c.objects) for c in cycles], cache.frames,
            cache.decoder.summary(), cache.rejected_out_of_range)


def _mixed_frames(enc):
    state = enc.message("VEHICLE_STATE", {"ENGAGED": 0, "STANDSTILL": 0, "FAULT": 0, "SPEED": 7.5,
                                          "ACCEL": 0.0, "CURVATURE": 0.0})
    bad = can.Message(arbitration_id=state.arbitration_id, data=bytes([state.data[0] ^ 1]) + bytes(state.data[1:]),
                      is_extended_id=False)  # a CRC error: counted, not applied
    return [state, *_objects(enc, [7, 8]), bad, *_objects(enc, [9])]


def test_a_batch_changes_the_cache_exactly_as_its_frames_one_by_one():
    one_by_one, batched = InputCache(FakeClock().now), InputCache(FakeClock().now)
    frames = _mixed_frames(Encoder())
    for frame in frames:
        one_by_one.on_message_received(frame)
    batched.on_messages_received(frames)
    assert _state_of(batched) == _state_of(one_by_one)
    assert batched.frames == len(frames) == 10


def test_a_batch_keeps_each_frames_arrival_from_its_own_stamp():
    clock = FakeClock(start=500.0)
    cache = InputCache(clock.now)
    enc = Encoder()
    wall = 1.8e9  # [s] time.time() when the batch was read
    header, general, extended = _objects(enc, [4])
    header.timestamp = wall - 0.004  # arrived 4 ms before the drain
    general.timestamp = extended.timestamp = wall - 0.0035
    pose = enc.message("EGO_POSE", {"X": 1.0, "Y": 2.0, "HEADING": 0.0}, timestamp=wall + 0.002)  # a clock ahead
    state = enc.message("VEHICLE_STATE", {"ENGAGED": 0, "STANDSTILL": 0, "FAULT": 0, "SPEED": 1.0, "ACCEL": 0.0,
                                          "CURVATURE": 0.0}, timestamp=wall - 0.2)  # older than a period can be
    cache.on_messages_received([header, general, extended, pose, state], wall_now=wall, max_age_s=0.015)
    (cycle,) = cache.take_object_cycles()
    assert abs(cycle.rx_time - 499.996) < 1e-6  # the tracker's measurement time follows the arrival
    assert abs(cache.latest("OBJECT_EXTENDED").rx_time - 499.9965) < 1e-6  # (wall-clock doubles: 0.2 us)
    # stamps outside [0, max_age_s] are not this host's clock: the drain's time stands
    assert cache.latest("EGO_POSE").rx_time == 500.0 and cache.latest("VEHICLE_STATE").rx_time == 500.0
    cache.on_messages_received([enc.message("EGO_POSE", {"X": 1.0, "Y": 2.0, "HEADING": 0.0}, timestamp=wall - 0.004)])
    assert cache.latest("EGO_POSE").rx_time == 500.0  # without wall_now, as the Notifier's frames: now


def test_the_batch_receiver_refuses_a_bus_it_cannot_read_with_the_reason():
    bus = can.Bus(interface="virtual", channel="batch-refused")
    try:
        with pytest.raises(ReceiverUnavailable, match="offers no fileno.. and take_bytes"):
            BatchReceiver(bus, InputCache(FakeClock().now))
    finally:
        bus.shutdown()


def test_the_batch_receiver_takes_the_hubs_frames_in_batches_and_stops_on_a_dead_bus(hub, capsys):
    from lap_vehicle.bus import open_bus
    from lap_vehicle.bus.dbc import acceptance_filters
    from lap_vehicle.bus.hub import JOIN_HOLD_S

    sender = open_bus(hub.spec())
    bus = open_bus(hub.spec(), can_filters=acceptance_filters("PLANNER"))
    cache = InputCache(time.monotonic)
    receiver = BatchReceiver(bus, cache, batch_s=0.005)
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        assert receiver.drain(timeout_s=0.05) == 0 and receiver.batches == 0  # a silent bus: no batch
        frames = _mixed_frames(Encoder())
        foreign = can.Message(arbitration_id=PLANNER_COMMAND_ID, data=bytes(8), is_extended_id=False)
        for frame in frames[:4]:
            sender.send(frame)
        sender.send(foreign)  # the planner's own ID: filtered out before any parse
        for frame in frames[4:]:
            sender.send(frame)
        taken = 0
        deadline = time.monotonic() + 5
        while taken < len(frames) and time.monotonic() < deadline:
            taken += receiver.drain(timeout_s=0.5)
        assert taken == len(frames) == cache.frames == receiver.frames and receiver.batches <= 3
        reference = InputCache(FakeClock().now)
        for frame in frames:
            reference.on_message_received(frame)
        assert _state_of(cache)[0] == _state_of(reference)[0]  # the same values, in bus order
        assert bus.frames_filtered == 1
        receiver.start()  # the thread, until the connection dies under it
        bus._sock.shutdown(socket.SHUT_RDWR)
        receiver._thread.join(5)
        assert not receiver._thread.is_alive()
        assert "closed the connection" in str(receiver.error) and "bus receive stopped" in capsys.readouterr().err
        assert receiver.report()["error"] == str(receiver.error)
        assert receiver.report()["priority"] == "off"  # rt_priority 0: left at normal priority
    finally:
        receiver.stop()
        sender.shutdown()
        bus.shutdown()


@pytest.mark.parametrize("value", [-1.0, 10.5, 30])
def test_config_receive_batch_ms_is_a_short_drain_period_or_zero(tmp_path, value):
    assert load_config()["runtime"]["receive_batch_ms"] == 5.0
    path = tmp_path / "c.toml"
    path.write_text("[runtime]\nreceive_batch_ms = 0\n")
    assert load_config(path)["runtime"]["receive_batch_ms"] == 0.0  # the Notifier, a wake-up per frame
    path.write_text(f"[runtime]\nreceive_batch_ms = {value}\n")
    with pytest.raises(ConfigError, match=rf"\[runtime\] receive_batch_ms: must be 0 .* at most 10 ms .*got {value}"):
        load_config(path)
    with pytest.raises(ValueError, match="batch_s must be > 0"):
        BatchReceiver(None, InputCache(FakeClock().now), batch_s=0.0)


def test_the_range_check_skips_only_signals_that_cannot_leave_their_range():
    """Every message, random payloads with a good CRC: the cache rejects exactly the frames a check
    of every signal against its DBC range rejects."""
    import math
    import random

    from lap_vehicle.bus.e2e import frame_crc
    from lap_vehicle.runtime.inputs import RANGE_TOLERANCE

    def any_out_of_range(message, values):
        return any(not math.isfinite(v) or (s.minimum is not None and v < s.minimum - RANGE_TOLERANCE)
                   or (s.maximum is not None and v > s.maximum + RANGE_TOLERANCE)
                   for s in message.signals for v in [values[s.name]])

    rng = random.Random(5)
    database = load_database()
    cache = InputCache(FakeClock().now)
    checked = {m.name: {name for name, _, _ in cache._range_checks[m.name]} for m in database.messages}
    assert checked["OBJECT_GENERAL"] == set() and checked["VEHICLE_STATE"] == {"SPEED", "ACCEL", "CURVATURE"}
    rejected_somewhere = 0
    for message in database.messages:
        for _ in range(300):
            payload = bytearray(rng.randrange(256) for _ in range(message.length))
            values = message.decode(bytes(payload), decode_choices=False, scaling=True)
            expected = any_out_of_range(message, values)
            assert cache._out_of_range(message.name, values) == expected, (message.name, values)
            rejected_somewhere += expected
    assert rejected_somewhere > 100  # the random payloads did reach the ranges' edges


def test_config_receive_rt_priority_is_a_sched_fifo_priority(tmp_path):
    assert load_config()["runtime"]["receive_rt_priority"] == 8
    path = tmp_path / "c.toml"
    path.write_text("[runtime]\nreceive_rt_priority = 100\n")
    with pytest.raises(ConfigError, match=r"\[runtime\] receive_rt_priority: must be 0 .* 1..99, got 100"):
        load_config(path)


@pytest.mark.parametrize("batch_ms, why", [(5.0, "offers no fileno() and take_bytes()"), (0.0, "receive_batch_ms = 0")])
def test_lap_vehicle_receives_with_pythons_notifier_where_batches_cannot_be_read_and_says_why(batch_ms, why):
    from lap_vehicle.cli import _receive_counters, _start_receiver

    bus = can.Bus(interface="virtual", channel=f"fallback-{batch_ms}")
    receiver, reason = _start_receiver(bus, InputCache(FakeClock().now), batch_ms, rt_priority=0)
    try:
        assert isinstance(receiver, can.Notifier) and why in reason
        report = _receive_counters(bus, receiver, reason)
        assert report["receiver"] == "notifier" and report["why"] == reason
    finally:
        receiver.stop()
        bus.shutdown()

"""RX cache: range checks, E2E-rejected frames, object-cycle assembly, freshness."""
import can

from lap_vehicle.bus import Encoder
from lap_vehicle.bus.dbc import load_database
from lap_vehicle.runtime.inputs import InputCache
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

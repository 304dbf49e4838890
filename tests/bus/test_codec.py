"""E2E codec: round trips at the range edges and every negative case, with a fake clock."""
import random

import pytest

from lap_vehicle.bus import (ERROR_COUNT_MAX, Decoder, E2EStatus, Encoder, FreshnessMonitor,
                             crc8_j1850, frame_crc, load_database, message_specs)


def test_crc8_sae_j1850_check_value():
    # The catalogue check value of CRC-8/SAE-J1850 over "123456789".
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(b"") == 0x00


def _values(message, pick):
    return {s.name: pick(s) for s in message.signals if s.name not in ("CRC", "COUNTER")}


def _edges(signal):
    """Values at the edges of the range that the signal can represent exactly."""
    low, high = signal.minimum, signal.maximum
    return [low, high, min(max(0.0, low), high), low + signal.scale, high - signal.scale]


@pytest.mark.parametrize("message_name", sorted(message_specs()))
def test_round_trip_at_range_edges(message_name):
    db = load_database()
    message = db.get_message_by_name(message_name)
    encoder, decoder = Encoder(), Decoder()
    for edge in range(5):
        values = _values(message, lambda s: _edges(s)[edge])
        data = encoder.encode(message_name, values)
        decoded = decoder.decode(message.frame_id, data)
        assert decoded.status is E2EStatus.OK, (edge, decoded.status)
        for name, value in values.items():
            signal = message.get_signal_by_name(name)
            assert decoded.values[name] == pytest.approx(value, abs=signal.scale / 2 + 1e-12), name


def test_out_of_range_raises_unless_clamped():
    encoder, decoder = Encoder(), Decoder()
    values = {"ENGAGE_REQUEST": 1, "MODE": 1, "TARGET_ACCEL": 99.0, "TARGET_CURVATURE": -5.0,
              "TARGET_SPEED": 10.0}
    with pytest.raises(Exception):
        encoder.encode("PLANNER_COMMAND", values)
    decoded = decoder.decode(0x100, encoder.encode("PLANNER_COMMAND", values, clamp=True))
    assert decoded.values["TARGET_ACCEL"] == pytest.approx(10.0)
    assert decoded.values["TARGET_CURVATURE"] == pytest.approx(-0.32)


def test_encoder_owns_counter_and_crc():
    encoder = Encoder()
    with pytest.raises(ValueError):
        encoder.encode("EGO_POSE", {"X": 0, "Y": 0, "HEADING": 0, "COUNTER": 3})
    with pytest.raises(KeyError, match="missing signals"):
        encoder.encode("EGO_POSE", {"X": 0, "Y": 0})
    counters = [encoder.encode("EGO_POSE", {"X": 0, "Y": 0, "HEADING": 0})[1] & 0x0F
                for _ in range(20)]
    assert counters == [i % 16 for i in range(20)]


POSE = {"X": 12.34, "Y": -56.78, "HEADING": 1.0}


def _pose_frames(n):
    encoder = Encoder()
    return [encoder.encode("EGO_POSE", POSE) for _ in range(n)]


@pytest.mark.parametrize("byte_index", range(8))
def test_bit_flip_in_any_byte_is_bad_crc(byte_index):
    for bit in range(8):
        decoder = Decoder()
        frame = bytearray(_pose_frames(1)[0])
        frame[byte_index] ^= 1 << bit
        decoded = decoder.decode(0x210, frame)
        assert decoded.status is E2EStatus.BAD_CRC
        assert decoded.values is None  # never applied


def test_frame_under_another_id_fails_crc():
    # Same bytes, other message: the data ID in the CRC catches the mix-up.
    frame = _pose_frames(1)[0]
    assert Decoder().decode(0x200, frame).status is E2EStatus.BAD_CRC


def test_counter_sequence_statuses():
    frames = _pose_frames(16)
    decoder = Decoder()
    assert decoder.decode(0x210, frames[0]).status is E2EStatus.OK
    assert decoder.decode(0x210, frames[0]).status is E2EStatus.REPEATED
    assert decoder.decode(0x210, frames[1]).status is E2EStatus.OK
    assert decoder.decode(0x210, frames[3]).status is E2EStatus.OK_SOME_LOST  # one lost
    assert decoder.decode(0x210, frames[6]).status is E2EStatus.OK_SOME_LOST  # two lost
    assert decoder.decode(0x210, frames[11]).status is E2EStatus.WRONG_SEQUENCE  # four lost
    assert decoder.decode(0x210, frames[12]).status is E2EStatus.OK  # re-synchronised
    assert decoder.decode(0x210, frames[5]).status is E2EStatus.WRONG_SEQUENCE  # went back
    health = decoder.health["EGO_POSE"]
    assert health.counts[E2EStatus.OK_SOME_LOST] == 2
    assert health.counts[E2EStatus.WRONG_SEQUENCE] == 2


def test_wrong_length_and_unknown_id():
    decoder = Decoder()
    frame = _pose_frames(1)[0]
    assert decoder.decode(0x210, frame[:7]).status is E2EStatus.BAD_LENGTH
    assert decoder.decode(0x210, frame + b"\x00").status is E2EStatus.BAD_LENGTH
    assert decoder.decode(0x210, b"").status is E2EStatus.BAD_LENGTH
    assert decoder.decode(0x7FF, frame).status is E2EStatus.UNKNOWN_ID
    assert decoder.unknown_id_count == 1


def test_error_count_saturates_and_recovers():
    decoder = Decoder()
    frames = _pose_frames(2)
    bad = bytearray(frames[0])
    bad[3] ^= 0xFF
    for _ in range(3 * ERROR_COUNT_MAX):
        decoder.decode(0x210, bad)
    health = decoder.health["EGO_POSE"]
    assert health.error_count == ERROR_COUNT_MAX and health.faulted
    assert health.counts[E2EStatus.BAD_CRC] == 3 * ERROR_COUNT_MAX
    decoder.decode(0x210, frames[0])
    assert health.error_count == ERROR_COUNT_MAX - 1 and not health.faulted


def test_random_garbage_never_raises():
    rng = random.Random(7)
    decoder = Decoder()
    ids = [0x100, 0x110, 0x200, 0x201, 0x210, 0x220, 0x221, 0x300, 0x310, 0x311, 0x123]
    for _ in range(5000):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 9)))
        decoded = decoder.decode(rng.choice(ids), data)
        assert decoded.status is not E2EStatus.OK or frame_crc(
            message_specs()[decoded.name].data_id, data) == data[0]


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_freshness_after_three_cycles_with_fake_clock():
    clock = FakeClock()
    freshness = FreshnessMonitor(clock=clock)
    decoder = Decoder(freshness=freshness)
    assert freshness.is_stale("EGO_POSE")  # never received
    decoder.decode(0x210, _pose_frames(1)[0])
    assert not freshness.is_stale("EGO_POSE")
    clock.now += 0.059  # just inside 3 x 20 ms
    assert not freshness.is_stale("EGO_POSE")
    clock.now += 0.002
    assert freshness.is_stale("EGO_POSE")
    assert freshness.stale(["EGO_POSE", "VEHICLE_STATE"]) == ["EGO_POSE", "VEHICLE_STATE"]


def test_bad_frames_do_not_refresh():
    clock = FakeClock()
    freshness = FreshnessMonitor(clock=clock, factor=2.0)
    decoder = Decoder(freshness=freshness)
    frames = _pose_frames(2)
    decoder.decode(0x210, frames[0])
    clock.now += 1.0
    bad = bytearray(frames[1])
    bad[0] ^= 1
    decoder.decode(0x210, bad)
    decoder.decode(0x210, frames[0])  # repeated: no new data
    assert freshness.is_stale("EGO_POSE")
    assert freshness.timeout_s["EGO_POSE"] == pytest.approx(0.040)


def test_the_compiled_unpacker_decodes_every_message_exactly_as_cantools():
    """Same values of the same types (an identity signal an int, a scaled one a float) on random
    payloads of every DBC message, and of signals our DBC does not have yet: an integer scale, a
    scale written 1.0, signed fields. A big-endian signal is left to cantools (None)."""
    import random

    import cantools

    from lap_vehicle.bus.codec import compile_unpacker
    from lap_vehicle.bus.dbc import load_database

    rng = random.Random(11)
    extra = cantools.database.load_string('''VERSION ""
BU_: A
BO_ 100 T: 8 A
 SG_ a : 0|8@1+ (2,3) [0|600] "" A
 SG_ b : 8|8@1- (1.0,0) [-128|127] "" A
 SG_ c : 16|12@1- (0.5,-1) [-1000|1000] "" A
 SG_ d : 28|36@1+ (1,0) [0|0] "" A
BO_ 101 U: 8 A
 SG_ e : 7|8@0+ (1,0) [0|255] "" A
''', "dbc")
    messages = [*load_database().messages, extra.get_message_by_name("T")]
    for message in messages:
        unpack = compile_unpacker(message)
        assert unpack is not None, message.name
        for _ in range(500):
            payload = bytes(rng.randrange(256) for _ in range(message.length))
            fast, reference = unpack(payload), message.decode(payload, decode_choices=False, scaling=True)
            assert fast == reference, (message.name, payload.hex())
            assert [type(v) for v in fast.values()] == [type(v) for v in reference.values()], message.name
    assert compile_unpacker(extra.get_message_by_name("U")) is None

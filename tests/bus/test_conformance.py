"""One conformance suite over every transport this machine has (python-can back2back style).

SocketCAN runs where the kernel has vcan0; elsewhere it is skipped with the reason.
"""
import time
import uuid

import can
import pytest

from lap_vehicle.bus import Decoder, E2EStatus, Encoder, open_bus, socketcan_available
from bus_helpers import receive
from lap_vehicle.bus.hub import JOIN_HOLD_S, HubThread


def _socketcan_pair():
    available, why = socketcan_available()
    if not available:
        pytest.skip(f"SocketCAN not available on this kernel: {why}")
    try:
        a, b = open_bus("vcan0"), open_bus("vcan0")
    except Exception as exc:  # noqa: BLE001 - skip reason must say what is missing
        pytest.skip(f"SocketCAN works but vcan0 is missing ({exc}); create it with ip link")
    return a, b, None


def _socketcand_pair():
    hub = HubThread()
    a, b = open_bus(hub.spec()), open_bus(hub.spec())
    time.sleep(JOIN_HOLD_S + 0.05)
    return a, b, hub


def _virtual_pair():
    channel = f"virtual:conformance-{uuid.uuid4().hex}"
    return open_bus(channel), open_bus(channel), None


@pytest.fixture(params=["virtual", "socketcand", "socketcan"])
def pair(request):
    a, b, hub = {"virtual": _virtual_pair, "socketcand": _socketcand_pair,
                 "socketcan": _socketcan_pair}[request.param]()
    yield a, b
    a.shutdown()
    b.shutdown()
    if hub is not None:
        hub.stop()


def test_all_lengths_and_id_kinds_arrive_in_order(pair):
    a, b = pair
    sent = [can.Message(arbitration_id=0x100 + n, data=bytes(range(n)), is_extended_id=False)
            for n in range(9)]
    sent += [can.Message(arbitration_id=0x18DAF110, data=b"\x02\x10\x03", is_extended_id=True),
             can.Message(arbitration_id=0x000, data=b"\xff" * 8, is_extended_id=False)]
    for msg in sent:
        a.send(msg)
    got = receive(b, len(sent))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == \
        [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent]


def test_e2e_stream_arrives_ok(pair):
    a, b = pair
    encoder, decoder = Encoder(), Decoder()
    for i in range(200):
        a.send(encoder.message("VEHICLE_STATE", {"ENGAGED": 1, "STANDSTILL": 0, "FAULT": 0,
                                                 "SPEED": i * 0.1, "ACCEL": 0.5, "CURVATURE": 0.0}))
    got = receive(b, 200)
    statuses = [decoder.decode_message(m).status for m in got]
    assert statuses == [E2EStatus.OK] * 200


def test_burst_of_1000_frames_is_not_lost(pair):
    a, b = pair
    for i in range(1000):
        a.send(can.Message(arbitration_id=0x321, data=i.to_bytes(2, "little"), is_extended_id=False))
    got = receive(b, 1000, timeout=20)
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(1000))

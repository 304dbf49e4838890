"""The filtering socketcand client: filters before parsing, same frames as python-can's client."""
import os
import socket
import threading
import time

import can
import pytest

from bus_helpers import receive
from lap_vehicle.bus import open_bus
from lap_vehicle.bus.hub import JOIN_HOLD_S
from lap_vehicle.bus.socketcand_client import FilteringSocketcandBus

ACCEPT = [{"can_id": 0x120, "can_mask": 0x7FF, "extended": False},
          {"can_id": 0x1ABCDEF0, "can_mask": 0x1FFFFFFF, "extended": True}]


def _key(m):
    return m.arbitration_id, bytes(m.data), m.is_extended_id


def test_only_accepted_ids_arrive_in_order_and_the_rest_is_counted(hub):
    sender = open_bus(hub.spec())
    filtered = open_bus(hub.spec(), can_filters=ACCEPT)
    plain = open_bus(hub.spec())
    assert isinstance(filtered, FilteringSocketcandBus) and not isinstance(plain, FilteringSocketcandBus)
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        sent = []
        for i in range(300):
            sent.append(can.Message(arbitration_id=0x7FF - (i % 5), data=bytes([i % 256]) * (i % 9), is_extended_id=False))
            if i % 10 == 0:
                sent.append(can.Message(arbitration_id=0x120, data=bytes([i % 256, 0xAB]), is_extended_id=False))
            if i % 25 == 0:
                sent.append(can.Message(arbitration_id=0x1ABCDEF0, data=b"", is_extended_id=True))
        for m in sent:
            sender.send(m)
        wanted = [m for m in sent if m.arbitration_id in (0x120, 0x1ABCDEF0)]
        got = receive(filtered, len(wanted))
        assert [_key(m) for m in got] == [_key(m) for m in wanted]
        assert all(m.timestamp > 1e9 and m.is_rx for m in got)  # the hub's wall-clock stamps
        assert filtered.recv(0.2) is None
        assert filtered.frames_accepted == len(wanted)
        assert filtered.frames_filtered == len(sent) - len(wanted) and filtered.malformed == 0
        # python-can's own client on the same bus sees every frame: nothing was lost upstream
        assert [_key(m) for m in receive(plain, len(sent))] == [_key(m) for m in sent]
        filtered.send(can.Message(arbitration_id=0x321, data=b"\x01\x02", is_extended_id=False))
        assert [_key(m) for m in receive(plain, 1)] == [(0x321, b"\x01\x02", False)]
    finally:
        for bus in (sender, filtered, plain):
            bus.shutdown()


def test_a_partial_mask_falls_back_to_checking_each_parsed_frame(hub):
    sender = open_bus(hub.spec())
    group = open_bus(hub.spec(), can_filters=[{"can_id": 0x200, "can_mask": 0x700, "extended": False}])
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        for can_id in (0x1FF, 0x200, 0x2A5, 0x300, 0x2FF):
            sender.send(can.Message(arbitration_id=can_id, data=b"\x00", is_extended_id=False))
        assert [m.arbitration_id for m in receive(group, 3)] == [0x200, 0x2A5, 0x2FF]
        assert group.recv(0.2) is None and group.frames_filtered == 2
    finally:
        sender.shutdown()
        group.shutdown()


@pytest.fixture
def scripted_server():
    """A socketcand server that greets, accepts raw mode and then writes what the test gives it
    (the hub never sends malformed data; a real server on a bad link might)."""
    server = socket.create_server(("127.0.0.1", 0))
    lines: list[bytes] = []
    ready = threading.Event()

    def serve():
        conn, _ = server.accept()
        conn.sendall(b"< hi >")
        assert conn.recv(64).startswith(b"< open ")
        conn.sendall(b"< ok >")
        assert conn.recv(64) == b"< rawmode >"
        conn.sendall(b"< ok >" + lines[0])  # frames in the same read as the last reply
        ready.wait(5)
        for chunk in lines[1:]:
            conn.sendall(chunk)
            time.sleep(0.01)  # separate TCP reads: a frame split across them must be joined
        time.sleep(0.5)
        conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    yield server.getsockname()[1], lines, thread, ready
    ready.set()
    thread.join(5)
    server.close()


def test_malformed_input_is_counted_never_a_crash(scripted_server):
    port, lines, thread, ready = scripted_server
    lines += [b"< frame 120 1.000001 01 >",
              b"< frame 120 2.5 0 >< bogus >< frame 120 3.25 ABCDEF0102030405060708 >< error no >",
              b"< frame 120 4.", b"000004 CAFE >< frame 555 5.0 00 >",
              b"x" * 5000]
    thread.start()
    bus = FilteringSocketcandBus("vcan0", "127.0.0.1", port, can_filters=ACCEPT[:1])
    try:
        ready.set()
        got = receive(bus, 2)
        assert [(m.timestamp, bytes(m.data)) for m in got] == [(1.000001, b"\x01"), (4.000004, b"\xca\xfe")]
        deadline = time.monotonic() + 2
        while bus.malformed < 4 and time.monotonic() < deadline:
            bus.recv(0.05)
        # half a byte, 11 bytes, `< bogus >`, 5000 bytes without '>'; the error reply is counted apart
        assert bus.malformed == 4 and bus.server_errors == 1
        assert bus.frames_accepted == 2 and bus.frames_filtered == 3  # two malformed 0x120 and the 0x555
    finally:
        bus.shutdown()


def test_take_bytes_parses_what_an_outside_reader_read_and_keeps_a_cut_message(hub):
    """BatchReceiver reads the socket in C and hands the bytes over: the client parses them as its
    own reads, filters and all, and a message cut at a read's end completes with the next."""
    sender = open_bus(hub.spec())
    filtered = open_bus(hub.spec(), can_filters=ACCEPT)
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        sent = [can.Message(arbitration_id=0x120 if i % 3 else 0x555, data=bytes([i % 256]) * 8, is_extended_id=False)
                for i in range(600)]
        for m in sent:
            sender.send(m)
        wanted = [_key(m) for m in sent if m.arbitration_id == 0x120]
        raw, deadline = b"", time.monotonic() + 5
        while raw.count(b"< frame ") < len(sent) and time.monotonic() < deadline:
            raw += socket.socket(fileno=os.dup(filtered.fileno())).recv(1 << 16)
        cut = raw.index(b"< frame ", 1000) + 12  # inside a message
        got = [_key(m) for m in filtered.take_bytes(raw[:cut])]
        got += [_key(m) for m in filtered.take_bytes(raw[cut:])]
        assert got == wanted
        assert filtered.frames_filtered == 200 and filtered.malformed == 0
    finally:
        sender.shutdown()
        filtered.shutdown()

"""The hub's barrier `< sync TOKEN >`: after `< synced TOKEN >` every frame any client had sent
before the request sits in every receiver's socket, so a lock-step master can read with zero
timeout and miss nothing."""
import socket
import time

import can

from lap_vehicle.bus import open_bus
from lap_vehicle.bus.hub import JOIN_HOLD_S


def _raw(port, join=True):
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    assert sock.recv(64) == b"< hi >"
    if join:
        sock.sendall(b"< open vcan0 >")
        assert sock.recv(64) == b"< ok >"
        sock.sendall(b"< rawmode >")
        assert sock.recv(64) == b"< ok >"
    return sock


def _sync(sock, token=b"1"):
    sock.sendall(b"< sync " + token + b" >")
    want = b"< synced " + token + b" >"
    got = b""
    while want not in got:
        chunk = sock.recv(4096)
        assert chunk, "hub closed the connection"
        got += chunk
    return got


def _drain_now(bus):
    out = []
    while True:
        msg = bus.recv(timeout=0)
        if msg is None:
            return out
        out.append(msg)


def test_sync_answers_after_every_sent_frame_is_in_every_receiver(hub):
    senders = [_raw(hub.port) for _ in range(2)]
    control = _raw(hub.port, join=False)  # a barrier needs no channel
    listeners = [open_bus(hub.spec()) for _ in range(2)]
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        for round_ in range(5):
            for k, s in enumerate(senders):
                s.sendall(b"".join(b"< send %03X 2 %02x %02x >" % (0x100 + k, i & 0xFF, round_) for i in range(400)))
            assert _sync(control, b"r%d" % round_) == b"< synced r%d >" % round_
            for bus in listeners:
                got = _drain_now(bus)  # zero timeout: only what already sits in the socket
                assert len(got) == 800
                for k in range(2):
                    mine = [bytes(m.data) for m in got if m.arbitration_id == 0x100 + k]
                    assert mine == [bytes([i & 0xFF, round_]) for i in range(400)]  # in order
        assert hub.hub.stats.syncs == 5
    finally:
        for s in senders + [control]:
            s.close()
        for bus in listeners:
            bus.shutdown()


def test_frames_before_sync_in_the_same_packet_go_out_first(hub):
    sender = _raw(hub.port)
    listener = open_bus(hub.spec())
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        sender.sendall(b"< send 123 1 01 >< send 124 1 02 >< sync a.b-c_1 >< send 125 1 03 >")
        reply = _sync(sender, b"x")  # the first barrier's answer comes before this one's
        assert reply.index(b"< synced a.b-c_1 >") < reply.index(b"< synced x >")
        assert [m.arbitration_id for m in _drain_now(listener)] == [0x123, 0x124, 0x125]
    finally:
        sender.close()
        listener.shutdown()


def test_sync_covers_frames_held_for_a_client_that_just_joined(hub):
    sender = _raw(hub.port)
    time.sleep(JOIN_HOLD_S + 0.05)
    listener = open_bus(hub.spec())  # frames for it are held JOIN_HOLD_S after its rawmode
    try:
        sender.sendall(b"< send 321 1 aa >")
        _sync(sender)
        got = _drain_now(listener)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x321, b"\xaa")]
    finally:
        sender.close()
        listener.shutdown()


def test_bad_sync_gets_an_error_and_unknown_commands_keep_theirs(hub):
    sock = _raw(hub.port, join=False)
    try:
        for bad, what in [(b"< sync >", b"usage: sync TOKEN"), (b"< sync a b >", b"usage: sync TOKEN"),
                          (b"< sync " + b"x" * 33 + b" >", b"usage: sync TOKEN"), (b"< synced 1 >", b"unknown command")]:
            sock.sendall(bad)
            assert sock.recv(256) == b"< error " + what + b" >"
        assert _sync(sock, b"ok") == b"< synced ok >"
    finally:
        sock.close()


def test_sync_with_python_can_clients_round_trip(hub):
    a, b = open_bus(hub.spec()), open_bus(hub.spec())
    control = _raw(hub.port, join=False)
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        for i in range(50):
            a.send(can.Message(arbitration_id=0x200, data=bytes([i]), is_extended_id=False))
        _sync(control)
        assert [bytes(m.data)[0] for m in _drain_now(b)] == list(range(50))
    finally:
        control.close()
        a.shutdown()
        b.shutdown()

"""The loopback hub: python-can compatibility, robustness, isolation, clean shutdown."""
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from lap_vehicle.bus import open_bus
from bus_helpers import receive
from lap_vehicle.bus.hub import JOIN_HOLD_S

PEER = Path(__file__).with_name("peer.py")


def _raw_client(port, channel=b"vcan0", rawmode=True):
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    assert sock.recv(64) == b"< hi >"
    sock.sendall(b"< open " + channel + b" >")
    assert sock.recv(64) == b"< ok >"
    if rawmode:
        sock.sendall(b"< rawmode >")
        assert sock.recv(64) == b"< ok >"
    time.sleep(JOIN_HOLD_S + 0.05)
    return sock


def test_python_can_clients_exchange_frames(hub):
    a, b = open_bus(hub.spec()), open_bus(hub.spec())
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        sent = [can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
                can.Message(arbitration_id=0x123, data=bytes(range(8)), is_extended_id=False),
                can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01", is_extended_id=True)]
        for msg in sent:
            a.send(msg)
        got = receive(b, 3)
        assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got] == \
            [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in sent]
        assert a.recv(0.2) is None  # a sender does not hear itself, as on SocketCAN
    finally:
        a.shutdown()
        b.shutdown()


def test_frames_right_after_join_do_not_break_the_handshake(hub):
    sender = _raw_client(hub.port)
    stop = time.monotonic() + 1.0
    joined = []
    # Frames keep flowing while python-can clients join: every handshake must still succeed.
    # Bounded: python-can's client uses select(), which fails once fds pass 1024.
    while time.monotonic() < stop and len(joined) < 25:
        sender.sendall(b"< send 100 1 aa >" * 20)
        joined.append(open_bus(hub.spec()))
    try:
        assert len(joined) >= 3
        time.sleep(JOIN_HOLD_S + 0.05)
        sender.sendall(b"< send 100 1 bb >")
        assert all(receive(bus, 1) for bus in joined)
    finally:
        for bus in joined:
            bus.shutdown()
        sender.close()


def test_malformed_commands_get_errors_and_hub_survives(hub):
    sock = _raw_client(hub.port)
    listener = open_bus(hub.spec())
    try:
        for bad in [b"< bogus >", b"<>", b"< send >", b"< send 123 >", b"< send xyz 1 00 >",
                    b"< send 800 1 00 >", b"< send 123 9 0 0 0 0 0 0 0 0 0 >", b"< send 123 2 01 >",
                    b"< send 123 1 100 >", b"no brackets at all", b"< open again >",
                    b"<" + b"x" * 400, b"\xff\xfe\x00 garbage"]:
            sock.sendall(bad)
            time.sleep(0.01)
        sock.sendall(b">")  # close any open bracket from the long command
        replies = sock.recv(4096)
        assert replies.count(b"< error") >= 10
        assert hub.hub.stats.malformed >= 10
        sock.sendall(b"< send 321 2 de ad >")
        got = receive(listener, 1)
        assert got and got[0].arbitration_id == 0x321 and bytes(got[0].data) == b"\xde\xad"
    finally:
        sock.close()
        listener.shutdown()


def test_commands_split_across_reads_and_packed_in_one(hub):
    sock = _raw_client(hub.port)
    listener = open_bus(hub.spec())
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        sock.sendall(b"< send 101 1 01 >< send 102 1 02 >< se")
        time.sleep(0.05)
        sock.sendall(b"nd 103 1 03 >")
        got = receive(listener, 3)
        assert [m.arbitration_id for m in got] == [0x101, 0x102, 0x103]
    finally:
        sock.close()
        listener.shutdown()


def test_client_that_never_reads_does_not_stall_others(hub):
    stalled = _raw_client(hub.port)  # joins raw mode, then never reads
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sender = _raw_client(hub.port)
    reader = _raw_client(hub.port)
    total = 200_000
    batch = b"< send 123 8 1 2 3 4 5 6 7 8 >" * 1000
    received = 0
    pending = b""  # the bytes after the last whole "< frame" seen: a token may span two reads

    def count(chunk: bytes) -> int:
        nonlocal pending
        pending += chunk
        n = pending.count(b"< frame")
        cut = pending.rfind(b"< frame") + len(b"< frame") if n else max(len(pending) - len(b"< frame") + 1, 0)
        pending = pending[cut:]
        return n

    for _ in range(total // 1000):
        sender.sendall(batch)
        reader.setblocking(False)
        try:
            while True:
                chunk = reader.recv(1 << 20)
                if not chunk:
                    break
                received += count(chunk)
        except BlockingIOError:
            pass
    # blocking again, but never for ever: setblocking(True) alone clears the timeout, and a read
    # that blocked with frames missing hung a CI run (2026-12-24) instead of failing it
    reader.settimeout(5)
    deadline = time.monotonic() + 20
    while received < total and time.monotonic() < deadline:
        received += count(reader.recv(1 << 20))
    assert received == total  # the live reader got everything
    assert hub.hub.stats.dropped > 0  # the stalled one's backlog overflowed and was counted
    for sock in (stalled, sender, reader):
        sock.close()


def test_abrupt_disconnects(hub):
    for _ in range(20):
        sock = _raw_client(hub.port)
        sock.sendall(b"< send 123 1 ")  # half a command
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        sock.close()  # RST
    a, b = open_bus(hub.spec()), open_bus(hub.spec())
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        a.send(can.Message(arbitration_id=0x55, data=b"\x01", is_extended_id=False))
        assert receive(b, 1)
    finally:
        a.shutdown()
        b.shutdown()


def test_channels_are_isolated(hub):
    a, b = open_bus(hub.spec("vcan0")), open_bus(hub.spec("vcan1"))
    c = open_bus(hub.spec("vcan1"))
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        a.send(can.Message(arbitration_id=0x10, data=b"", is_extended_id=False))
        c.send(can.Message(arbitration_id=0x11, data=b"", is_extended_id=False))
        got = receive(b, 2, timeout=1.0)
        assert [m.arbitration_id for m in got] == [0x11]
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def _start_hub_process(*args):
    proc = subprocess.Popen([sys.executable, "-m", "lap_vehicle.bus.hub", "--port", "0", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert "listening on" in line, line + proc.stderr.read()
    port = int(line.split("listening on ")[1].split()[0].rsplit(":", 1)[1])
    return proc, port


def test_two_os_processes_exchange_10000_frames_in_order():
    hub_proc, port = _start_hub_process()
    spec = f"socketcand://127.0.0.1:{port}/vcan0"
    try:
        receiver = subprocess.Popen([sys.executable, str(PEER), "recv", spec, "10000"],
                                    stdout=subprocess.PIPE, text=True)
        assert receiver.stdout.readline().strip() == "READY"
        sender = subprocess.run([sys.executable, str(PEER), "send", spec, "10000"],
                                capture_output=True, text=True, timeout=120)
        assert sender.stdout.strip() == "SENT 10000", sender.stderr
        out, _ = receiver.communicate(timeout=120)
        assert out.strip() == "RECEIVED 10000 IN_ORDER True"
    finally:
        hub_proc.send_signal(signal.SIGTERM)
        hub_proc.wait(10)


def test_sigterm_and_sigint_shut_down_cleanly():
    for signum in (signal.SIGTERM, signal.SIGINT):
        proc, port = _start_hub_process("--stats")
        bus = open_bus(f"socketcand://127.0.0.1:{port}/vcan0")
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=10)
        bus.shutdown()
        assert proc.returncode == 0
        assert "stopped" in out and "Traceback" not in err


def test_non_loopback_bind_needs_explicit_flag():
    proc = subprocess.run([sys.executable, "-m", "lap_vehicle.bus.hub", "--host", "0.0.0.0"],
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode != 0 and "--allow-remote" in proc.stderr


def test_rt_priority_is_reported_or_refused():
    proc = subprocess.run([sys.executable, "-m", "lap_vehicle.bus.hub", "--rt-priority", "100"],
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode == 2 and "--rt-priority 100" in proc.stderr
    proc = subprocess.Popen([sys.executable, "-m", "lap_vehicle.bus.hub", "--port", "0", "--rt-priority", "5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    listening = proc.stdout.readline().strip()
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=10)
    assert proc.returncode == 0 and "listening on 127.0.0.1:" in listening
    # granted where the process may (root, CAP_SYS_NICE), otherwise said so; never silent
    assert listening.endswith("SCHED_FIFO 5") or "not granted" in listening


def test_hub_binds_loopback_only(hub):
    assert all(host.startswith("127.") or host == "::1" for host, _ in hub.hub.addresses)


class _RecordingTransport:
    """The part of asyncio.Transport the hub's delivery uses: what was written, in order."""

    def __init__(self):
        self.written: list[bytes] = []

    def get_write_buffer_size(self) -> int:
        return 0

    def write(self, data: bytes) -> None:
        self.written.append(data)


class _ManualLoop:
    """Timers that run only when the test says so (asyncio runs due timers after the I/O callbacks
    of the same iteration, so a frame can arrive after the hold ended and before its flush)."""

    def __init__(self):
        self.timers: list = []

    def call_later(self, _delay, callback, *args):
        self.timers.append((callback, args))

    def run_timers(self) -> None:
        timers, self.timers = self.timers, []
        for callback, args in timers:
            callback(*args)


def test_frames_after_the_join_hold_never_overtake_the_held_ones():
    from lap_vehicle.bus.hub import Hub, _ClientProtocol
    loop = _ManualLoop()
    client = _ClientProtocol(Hub(loop))
    client.transport = _RecordingTransport()
    client.raw = True
    client.ready_at = 10.0  # [s] monotonic time the join hold ends
    client.deliver(b"< frame 120 0.0 01 >", 1, now=9.95)  # held
    client.deliver(b"< frame 120 0.0 02 >", 1, now=10.01)  # hold over, its flush not yet run
    assert client.transport.written == []
    loop.run_timers()
    client.deliver(b"< frame 120 0.0 03 >", 1, now=10.02)  # after the flush: written directly
    assert b"".join(client.transport.written) == b"< frame 120 0.0 01 >< frame 120 0.0 02 >< frame 120 0.0 03 >"
    assert client.hub.stats.frames_out == 3

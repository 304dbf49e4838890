"""The timed transmit (tx_timer.c): queued frames go out whole, in order, not before their deadline,
and nothing goes out that was not queued."""
import socket
import time

import can
import pytest

from lap_vehicle.runtime.tx_timer import TxTimer, TxTimerUnavailable, check_bus


class SocketPairBus:
    """The two things the timer needs from a bus, over one end of a socketpair."""

    def __init__(self, sock: socket.socket):
        self.sock = sock

    def fileno(self) -> int:
        return self.sock.fileno()

    @staticmethod
    def wire_bytes(msg: can.Message) -> bytes:
        return b"<%03X %s>" % (msg.arbitration_id, msg.data.hex().encode())


def read_exactly(sock: socket.socket, n: int, timeout_s: float = 2.0) -> bytes:
    sock.settimeout(timeout_s)
    out = b""
    while len(out) < n:
        out += sock.recv(n - len(out))
    return out


@pytest.fixture
def pair():
    ours, theirs = socket.socketpair()
    timer = TxTimer(SocketPairBus(ours))
    yield timer, theirs
    timer.close()
    ours.close()
    theirs.close()


def message(can_id: int, byte: int) -> can.Message:
    return can.Message(arbitration_id=can_id, data=bytes([byte] * 2), is_extended_id=False)


def test_frames_go_out_whole_in_order_and_not_before_their_deadline(pair):
    timer, theirs = pair
    start = time.monotonic()
    deadlines = [start + 0.010, start + 0.010, start + 0.030]
    for i, deadline in enumerate(deadlines):
        assert timer.queue(deadline, message(0x100 + i, i), record=(i != 1)) is None
    expected = b"<100 0000><101 0101><102 0202>"
    assert read_exactly(theirs, len(expected)) == expected
    assert timer.flush()
    results = timer.results()
    # the two recorded frames, each sent at or after its own deadline
    assert [d for d, _ in results] == pytest.approx([deadlines[0], deadlines[2]], abs=1e-6)
    assert all(sent >= deadline - 1e-6 for deadline, sent in results)
    assert timer.stats()["sent"] == 3 and timer.stats()["pending"] == 0


def test_a_deadline_already_past_is_sent_at_once_and_an_earlier_one_than_queued_is_refused(pair):
    timer, theirs = pair
    now = time.monotonic()
    assert timer.queue(now - 1.0, message(0x200, 7)) is None
    assert read_exactly(theirs, len(b"<200 0707>")) == b"<200 0707>"
    assert timer.queue(now + 0.5, message(0x201, 1)) is None
    assert timer.queue(now + 0.1, message(0x202, 2)) == "deadline before the last one queued"


def test_close_sends_nothing_more_and_only_queued_frames_are_ever_sent(pair):
    timer, theirs = pair
    assert timer.queue(time.monotonic() + 5.0, message(0x300, 1)) is None
    assert not timer.flush(timeout_ms=20)  # still waiting for its deadline
    assert timer.stats()["pending"] == 1
    timer.close()
    theirs.setblocking(False)
    with pytest.raises(BlockingIOError):
        theirs.recv(64)  # the frame queued for later was dropped with the timer, never sent


def test_a_write_to_a_closed_peer_is_counted_not_raised(pair):
    timer, theirs = pair
    theirs.close()
    for i in range(3):
        assert timer.queue(time.monotonic(), message(0x400, i)) is None
    timer.flush()
    assert timer.stats()["write_errors"] >= 1


def test_a_bus_without_a_socket_and_wire_bytes_is_refused_by_name():
    with pytest.raises(TxTimerUnavailable, match="VirtualBus does not expose fileno"):
        check_bus(can.interface.Bus(interface="virtual", channel="tx-timer-test"))


def test_on_socketcan_the_timer_writes_the_frame_python_can_itself_would():
    socketcan = pytest.importorskip("can.interfaces.socketcan.socketcan")
    from lap_vehicle.runtime.tx_timer import transmit_target

    bus = socketcan.SocketcanBus.__new__(socketcan.SocketcanBus)  # no kernel CAN here: no socket opened
    ours, theirs = socket.socketpair()
    bus.socket = ours
    bus._is_shutdown = True  # python-can's __del__ would shut down a bus it never opened
    try:
        fd, wire_bytes = transmit_target(bus)
        msg = can.Message(arbitration_id=0x18DAF110, data=b"\x01\x02\x03", is_extended_id=True)
        assert fd == ours.fileno() and wire_bytes(msg) == socketcan.build_can_frame(msg)
        assert len(wire_bytes(msg)) == 16  # struct can_frame
    finally:
        ours.close()
        theirs.close()


# --- the setpoint stream on the timed transmit, over the loopback hub ------------------------------

def test_the_stream_on_the_timer_delivers_every_frame_in_order_and_ends_with_its_stop_frame():
    from lap_vehicle.bus import Decoder, acceptance_filters, open_bus
    from lap_vehicle.bus.e2e import E2EStatus
    from lap_vehicle.bus.hub import JOIN_HOLD_S, HubThread
    from lap_vehicle.runtime.setpoints import PlannerStatus, SetpointStream
    from lap_vehicle.runtime.timing import MonotonicClock
    from tests.runtime.test_setpoints import trajectory

    hub = HubThread()
    # as lap-vehicle opens its bus: filtered, so our socketcand client (the one the timer can write to)
    ours, listener = open_bus(hub.spec(), can_filters=acceptance_filters("PLANNER")), open_bus(hub.spec())
    try:
        time.sleep(JOIN_HOLD_S + 0.05)
        clock = MonotonicClock()
        stream = SetpointStream(ours, clock, transmit="timer")
        stream.update(trajectory(5.0, arc_from_m=1e3, start_time=clock.now()),
                      PlannerStatus(engage_request=True, mode=1))
        stream.start()
        assert stream.transmit == "timer"
        time.sleep(0.3)
        stream.stop()
        expected = stream.sent_commands + stream.sent_status + stream.sent_paths
        decoder, commands = Decoder(), []
        for _ in range(expected):
            msg = listener.recv(2.0)
            assert msg is not None, f"{len(commands)} commands arrived of {stream.sent_commands}"
            decoded = decoder.decode_message(msg)
            assert decoded.status is E2EStatus.OK, decoded  # whole frames, counters in order
            if decoded.name == "PLANNER_COMMAND":
                commands.append(decoded.values)
        assert listener.recv(0.1) is None  # nothing the stream did not count
    finally:
        ours.shutdown()
        listener.shutdown()
        hub.stop()
    assert len(commands) == stream.sent_commands >= 10
    assert all(c["ENGAGE_REQUEST"] == 1 for c in commands[:-1]) and commands[-1]["ENGAGE_REQUEST"] == 0
    assert commands[-2]["TARGET_SPEED"] == pytest.approx(5.0, abs=0.1)
    stats = stream.timer_stats
    # every frame but the stop tick's went through the C thread, each command's send time recorded
    assert stats["write_errors"] == stats["queue_full"] == stats["pending"] == 0
    assert stream.send_late.n == stream.sent_commands - 1 and stream.send_errors == 0
    stop_tick_heartbeat = (stream.sent_commands - 1) % 5 == 0  # every 5th tick carries STATUS and PATH
    assert stats["sent"] == expected - 1 - 2 * stop_tick_heartbeat  # the stop tick's frames: from Python
    report = stream.send_late.to_dict()
    assert report["n"] == stream.sent_commands - 1


def test_the_stream_falls_back_to_sending_from_python_and_says_why():
    from lap_vehicle.runtime.setpoints import SetpointStream
    from lap_vehicle.runtime.timing import FakeClock, MonotonicClock

    bus = can.interface.Bus(interface="virtual", channel="tx-timer-fallback")
    listener = can.interface.Bus(interface="virtual", channel="tx-timer-fallback")
    try:
        stream = SetpointStream(bus, MonotonicClock(), transmit="timer")
        stream.start()
        time.sleep(0.1)
        stream.stop()
        assert stream.transmit.startswith("python (VirtualBus does not expose fileno")
        assert stream.timer_stats is None and stream.sent_commands >= 3
        assert listener.recv(1.0) is not None  # sent from Python all the same
        faked = SetpointStream(bus, FakeClock(), transmit="timer")
        faked._open_timer()
        assert faked.transmit == "python (the timed transmit needs the monotonic clock, not FakeClock)"
    finally:
        bus.shutdown()
        listener.shutdown()
    with pytest.raises(ValueError, match="transmit must be one of"):
        SetpointStream(None, MonotonicClock(), transmit="c")

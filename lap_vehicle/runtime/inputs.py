"""RX side of the runtime: a python-can Listener that keeps the latest value of every message.

Frames are received on a thread of their own (BatchReceiver, below: the bus drained every few
ms; or python-can's Notifier, one frame at a time), never inside the planning loop. Each frame
is E2E-checked by the Decoder, then range-checked against the DBC (a value outside a signal's
[min, max] or not finite is rejected and counted, never fed to the model). The cache keeps, per
message, the latest accepted values with the monotonic receive time, and assembles sensor cycles
(OBJECT_LIST_HEADER followed by OBJECT_GENERAL/OBJECT_EXTENDED pairs) into complete object lists
for the tracker. SIGNAL_STATE frames (one per signalled lane) are kept per lane with their receive
time: a lane's last state holds until it is older than the message's timeout (by default the
config's `[inputs] signal_timeout_s`); then the lane is "dark": known to be signalled, its state
unknown (`dark_signals`).
"""
from __future__ import annotations

import ctypes
import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import can

from ..bus.codec import Decoder, FreshnessMonitor
from ..bus.dbc import load_database

RX_SOURCE = Path(__file__).with_name("rx_wait.c")
RX_CLOSED = -1000000  # rx_wait_read's return when the peer closed the stream

# [s] how much longer than its settle time a BatchReceiver's frame may have waited (a GIL wait of
# one switch interval, a preemption) and its stamp still count as this host's clock
STAMP_SLACK_S = 0.010

# The inputs the planner needs fresh before it may engage or keep driving.
REQUIRED_INPUTS = ("VEHICLE_STATE", "EGO_POSE", "OBJECT_LIST_HEADER", "ECU_STATUS")


@dataclass
class Latest:
    values: dict[str, float]
    rx_time: float  # [s] monotonic, on the cache's clock


@dataclass
class ObjectCycle:
    """One complete (or, if cut short, partial) sensor cycle."""

    rx_time: float  # [s] when the header arrived
    meas_cycle: int
    latency: float  # [s] MEAS_LATENCY: measurement happened this long before rx_time
    sensor_status: int
    expected: int
    objects: list[dict] = field(default_factory=list)  # merged GENERAL + EXTENDED signals
    ego_pose: dict | None = None  # EGO_POSE values current at rx_time

    @property
    def complete(self) -> bool:
        return len(self.objects) == self.expected


RANGE_TOLERANCE = 1e-9  # a scaled value this far past its DBC bound is the bound, rounded


def _range_checks(message) -> tuple[tuple[str, float | None, float | None], ...]:
    """(signal, min, max) of the signals of `message` whose decoded value can be outside its DBC
    range or not finite: a float signal, or one whose raw field spans more than [min, max] (SPEED:
    16 bits at 0.01 m/s reach 655 m/s, the DBC stops at 100). The others decode from a bounded
    integer into their range whatever the frame holds, so checking them could never reject a
    frame (OBJECT_GENERAL, the busiest message, has none), and the check is skipped for them."""
    checks = []
    for signal in message.signals:
        if signal.is_float:
            checks.append((signal.name, signal.minimum, signal.maximum))
            continue
        bits = signal.length
        low_raw, high_raw = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signal.is_signed else (0, (1 << bits) - 1)
        ends = (low_raw * signal.scale + signal.offset, high_raw * signal.scale + signal.offset)
        if (signal.minimum is not None and min(ends) < signal.minimum - RANGE_TOLERANCE) or \
                (signal.maximum is not None and max(ends) > signal.maximum + RANGE_TOLERANCE):
            checks.append((signal.name, signal.minimum, signal.maximum))
    return tuple(checks)


class InputCache(can.Listener):
    def __init__(self, clock: Callable[[], float], decoder: Decoder | None = None,
                 stale_factor: float = 3.0, max_cycles: int = 8,
                 timeouts_s: dict[str, float] | None = None):
        self._clock = clock
        # timeouts_s overrides k x cycle time per message (e.g. a longer one for the object list,
        # whose tracks coast through a short sensor dropout).
        self.freshness = FreshnessMonitor(clock=clock, factor=stale_factor, timeouts_s=timeouts_s)
        self.decoder = decoder or Decoder()
        self.decoder.freshness = None  # freshness is marked here, after the range check
        self._range_checks = {m.name: _range_checks(m) for m in load_database().messages}
        self._lock = threading.Lock()
        self._latest: dict[str, Latest] = {}
        self._cycle: ObjectCycle | None = None
        self._pending_general: dict[int, dict] = {}
        self._cycles: deque[ObjectCycle] = deque(maxlen=max_cycles)
        # Set when a sensor cycle is complete, cleared when the planning loop takes the cycles:
        # what the planning thread waits on between cycles to track them as they come.
        self.object_cycle_ready = threading.Event()
        self._signals: dict[int, tuple[int, float]] = {}  # lane id -> (state, rx time [s])
        self._signalled: set[int] = set()  # every lane id a SIGNAL_STATE ever named
        self.rejected_out_of_range: dict[str, int] = {}
        self.incomplete_cycles = 0
        self.frames = 0

    # --- receive thread (python-can's Notifier or BatchReceiver) --------------------------------
    def on_message_received(self, msg: can.Message) -> None:
        self.on_messages_received((msg,))

    def on_messages_received(self, msgs, wall_now: float | None = None, max_age_s: float = 0.0) -> None:
        """Frames in their bus order (a BatchReceiver's batch), each as `on_message_received` would.

        Every frame's receive time is the cache's clock now, unless `wall_now` (time.time() when
        the batch was read) is given: then each is moved back by its age on its own stamp, the
        arrival time the kernel (SocketCAN) or the hub (socketcand) wrote on the wall clock, where
        that age lies in [0, max_age_s]. So a sensor cycle drained a few ms after it arrived keeps
        its arrival as its time (the tracker's measurement time is that minus MEAS_LATENCY). A stamp
        outside that window is not this host's clock (a remote server's), and now stands."""
        # Decoded outside the lock, and the lock taken per frame: the planning thread reads this
        # cache mid-cycle, and a lock held across a whole batch would make it wait for a receive
        # thread that another task may have preempted on its CPU.
        decode = self.decoder.decode_message
        now = self._clock()
        for msg in msgs:
            rx_time = now
            if wall_now is not None:
                age = wall_now - msg.timestamp
                if 0.0 <= age <= max_age_s:
                    rx_time = now - age
            decoded = decode(msg)
            with self._lock:
                self._apply(decoded, rx_time)

    def _apply(self, decoded, now: float) -> None:
        self.frames += 1
        if not decoded.usable:
            return
        name, values = decoded.name, decoded.values
        bad = self._out_of_range(name, values)
        if bad:
            self.rejected_out_of_range[name] = self.rejected_out_of_range.get(name, 0) + 1
            return
        self.freshness.mark(name)
        self._latest[name] = Latest(values, now)
        if name == "OBJECT_LIST_HEADER":
            self._start_cycle(values, now)
        elif name == "OBJECT_GENERAL":
            self._pending_general[int(values["OBJ_ID"])] = values
        elif name == "OBJECT_EXTENDED":
            self._add_object(values)
        elif name == "SIGNAL_STATE":
            self._signals[int(values["LANE_ID"])] = (int(values["STATE"]), now)
            self._signalled.add(int(values["LANE_ID"]))

    def _out_of_range(self, name: str, values: dict) -> bool:
        for signal, low, high in self._range_checks[name]:
            value = values[signal]
            if not math.isfinite(value) or (low is not None and value < low - RANGE_TOLERANCE) \
                    or (high is not None and value > high + RANGE_TOLERANCE):
                return True
        return False

    def _start_cycle(self, header: dict, now: float) -> None:
        self._close_cycle()
        pose = self._latest.get("EGO_POSE")
        self._cycle = ObjectCycle(rx_time=now, meas_cycle=int(header["MEAS_CYCLE"]),
                                  latency=header["MEAS_LATENCY"],
                                  sensor_status=int(header["SENSOR_STATUS"]),
                                  expected=int(header["NUM_OBJECTS"]),
                                  ego_pose=dict(pose.values) if pose else None)
        self._pending_general.clear()
        if self._cycle.expected == 0:
            self._close_cycle()

    def _add_object(self, extended: dict) -> None:
        cycle = self._cycle
        general = self._pending_general.pop(int(extended["OBJ_ID"]), None)
        if cycle is None or general is None:
            return  # a pair without its header or its general half: not a usable object
        merged = dict(general)
        merged.update(extended)
        cycle.objects.append(merged)
        if cycle.complete:
            self._close_cycle()

    def _close_cycle(self) -> None:
        if self._cycle is not None:
            if not self._cycle.complete:
                self.incomplete_cycles += 1
            self._cycles.append(self._cycle)
            self._cycle = None
            self.object_cycle_ready.set()

    # --- planning-loop side --------------------------------------------------------------------
    def latest(self, name: str) -> Latest | None:
        with self._lock:
            return self._latest.get(name)

    def take_object_cycles(self) -> list[ObjectCycle]:
        """Sensor cycles completed since the last call, oldest first."""
        with self._lock:
            cycles = list(self._cycles)
            self._cycles.clear()
            self.object_cycle_ready.clear()
            return cycles

    def signal_states(self) -> dict[int, int]:
        """{lane id: state} (LIGHT_* of the feature snapshot) of every lane whose last SIGNAL_STATE
        is fresh; older ones are dropped, so their lanes read as unknown."""
        now = self._clock()
        max_age_s = self.freshness.timeout_s["SIGNAL_STATE"]
        with self._lock:
            for lane_id in [k for k, (_, t) in self._signals.items() if now - t > max_age_s]:
                del self._signals[lane_id]
            return {lane_id: state for lane_id, (state, _) in self._signals.items()}

    def dark_signals(self) -> set[int]:
        """Lanes a SIGNAL_STATE named before whose state is no longer fresh: a signal that went
        dark (or a perception that lost it). The features say unknown for them, as for any lane;
        the planner treats them as a yellow (docs/bus.md)."""
        fresh = self.signal_states()
        with self._lock:
            return self._signalled - set(fresh)

    def stale(self, names=REQUIRED_INPUTS) -> list[str]:
        with self._lock:
            return self.freshness.stale(names)

    def age(self, name: str) -> float:
        with self._lock:
            return self.freshness.age(name)


class ReceiverUnavailable(RuntimeError):
    """The batch receiver cannot read this bus here; the message says why."""


_rx_lib: ctypes.CDLL | None = None


def _rx_library() -> ctypes.CDLL:
    global _rx_lib
    if _rx_lib is None:
        from .tx_timer import build

        lib = ctypes.CDLL(str(build(RX_SOURCE, ReceiverUnavailable)))  # CDLL: the call releases the GIL
        lib.rx_wait_read.restype = ctypes.c_long
        lib.rx_wait_read.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_long]
        _rx_lib = lib
    return _rx_lib


class BatchReceiver:
    """The runtime's receive thread: at most one batch of frames every `batch_s`, read without the
    GIL and handed to `cache` in one return to Python.

    python-can's Notifier returns to Python for each select() and each recv(), often several times
    per sensor cycle's burst. Each return takes the GIL back from the planning thread while it runs
    Python (features, tracking, selection, smoothing), and the hand-off costs the planning thread
    the time until this thread has been scheduled on its own (busy) CPU, on top of the frames'
    own work. Here one call into C (`rx_wait.c`, the GIL released throughout) waits until the
    socket is readable, sleeps `batch_s` so the rest of the burst arrives, and reads all the socket
    holds; then one parse and one `InputCache.on_messages_received`. The price is latency: a
    frame is applied up to `batch_s` after it arrived, against the inputs' timeouts of 3 x their
    cycle time (30 ms and more). Its receive time stays its arrival, from its own stamp.

    It reads a bus that offers `fileno()` and `take_bytes(chunk)`: our socketcand client. For
    any other bus, or without a C compiler, the constructor raises ReceiverUnavailable and
    lap-vehicle uses python-can's Notifier (the report says why). An error of the bus ends the
    thread with `error` set, as the Notifier's did: the inputs go stale, and the loop stops the
    vehicle on them.
    """

    thread_name = "bus-receive"
    READ_BYTES = 256 * 1024  # one read: several seconds of this bus at its full rate
    POLL_TIMEOUT_MS = 100  # how often the thread looks at its stop flag on a silent bus

    def __init__(self, bus, cache: "InputCache", batch_s: float = 0.005, rt_priority: int = 0,
                 wall_clock: Callable[[], float] = time.time):
        if not batch_s > 0:
            raise ValueError(f"batch_s must be > 0 s, got {batch_s}")
        if not (callable(getattr(bus, "fileno", None)) and callable(getattr(bus, "take_bytes", None))):
            raise ReceiverUnavailable(f"{type(bus).__name__} offers no fileno() and take_bytes(); the batch "
                                      "receiver reads the socketcand client (lap_vehicle.bus)")
        self._lib = _rx_library()
        self.bus = bus
        self.cache = cache
        self.batch_s = batch_s
        self.error: BaseException | None = None
        self.batches = 0
        self.frames = 0
        self.rt_priority = rt_priority
        self.priority = "not started"  # what the thread was granted (apply_realtime_priority)
        self._fd = bus.fileno()
        self._buffer = ctypes.create_string_buffer(self.READ_BYTES)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wall = wall_clock  # [s] the clock frames are stamped on: wall time, as the kernel and the hub stamp

    def drain(self, timeout_s: float | None = None) -> int:
        """One batch: wait up to `timeout_s` (default POLL_TIMEOUT_MS) for the socket to become
        readable, let the burst settle for `batch_s`, read it all and hand its frames to the cache.
        Frames handed over; raises can.CanOperationError when the bus is closed or fails."""
        timeout_ms = self.POLL_TIMEOUT_MS if timeout_s is None else int(timeout_s * 1e3)
        n = self._lib.rx_wait_read(self._fd, timeout_ms, int(self.batch_s * 1e6), self._buffer, self.READ_BYTES)
        if n == 0:
            return 0
        if n == RX_CLOSED:
            raise can.CanOperationError(f"{self.bus.channel_info}: the server closed the connection")
        if n < 0:
            raise can.CanOperationError(f"{self.bus.channel_info}: receive failed: {os.strerror(-n)}")
        wall_now = self._wall()
        frames = self.bus.take_bytes(ctypes.string_at(self._buffer, n))
        if frames:
            # a frame waited at most the settle time and this thread's way back to the GIL
            self.cache.on_messages_received(frames, wall_now=wall_now, max_age_s=self.batch_s + STAMP_SLACK_S)
            self.batches += 1
            self.frames += len(frames)
        return len(frames)

    def _run(self) -> None:
        from .timing import apply_realtime_priority

        # Real-time, the thread is never preempted by the bench's other processes while it holds
        # the GIL or the cache's lock, which the planning thread would then wait for (tens of ms
        # on a busy CPU); it runs at most once per batch_s, and briefly (docs/performance.md).
        self.priority = apply_realtime_priority(self.rt_priority)
        while not self._stop.is_set():
            try:
                self.drain()
            except Exception as exc:  # noqa: BLE001 - a dead bus ends receiving; the inputs go stale
                self.error = exc
                print(f"lap-vehicle: bus receive stopped: {exc}; the inputs go stale and the loop stops "
                      f"the vehicle", file=sys.stderr, flush=True)
                return

    def report(self) -> dict:
        return {"receiver": "batch", "batch_ms": round(self.batch_s * 1e3, 3), "priority": self.priority,
                "batches": self.batches,
                "frames": self.frames, "frames_per_batch": round(self.frames / self.batches, 2) if self.batches else None,
                "error": str(self.error) if self.error else None}

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

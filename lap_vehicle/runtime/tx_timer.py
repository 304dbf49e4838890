"""Timed transmit for the setpoint stream: frames queued ahead, written at their deadline in C.

The stream's tick encodes its frames `TX_LEAD_S` before the deadline and queues them here; a C
thread (`tx_timer.c`) writes them to the bus socket when the deadline comes, without the GIL. So
a frame's send time no longer waits for the interpreter's lock, which the planning and bus RX
threads hold much of the time (docs/performance.md, "Where the setpoint jitter comes from").

The library is compiled on first use with the system C compiler into `build/lap_vehicle/` (keyed
by the source's hash, so an edited source is rebuilt) and loaded with ctypes. A bus can use it if
it offers `fileno()` and `wire_bytes(msg)` (the exact bytes one send writes), as our socketcand
client does, or if it is python-can's SocketCAN bus. Anything else (other python-can buses, no
compiler) raises `TxTimerUnavailable` with the reason, and the stream sends from Python.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

SOURCE = Path(__file__).with_name("tx_timer.c")
BUILD_DIR = Path(__file__).resolve().parents[2] / "build" / "lap_vehicle"
CFLAGS = ["-std=c11", "-Wall", "-Wextra", "-Werror", "-O2", "-fPIC", "-shared", "-pthread"]
TX_LEAD_S = 0.003  # [s] frames are encoded this long before their deadline (the Python tick's
# lateness p99 was 1.3-2.5 ms on this host); a plan that arrives inside it goes out one tick later
FLUSH_TIMEOUT_MS = 200


class TxTimerUnavailable(RuntimeError):
    """The timed transmit cannot be used here; the message says why."""


def library_path(source: Path = SOURCE) -> Path:
    digest = hashlib.sha256(source.read_bytes() + " ".join(CFLAGS).encode()).hexdigest()[:12]
    return BUILD_DIR / f"lib{source.stem.replace('_', '')}-{digest}.so"


def build(source: Path = SOURCE, error: type[RuntimeError] | None = None) -> Path:
    """The compiled library of `source` (this runtime's C helpers: the timed transmit, the
    receive's wait-and-read), built now if this source has not been (atomic: a build racing
    another leaves one complete file). A failure raises `error` (TxTimerUnavailable) with why."""
    error = error or TxTimerUnavailable
    target = library_path(source)
    if target.is_file():
        return target
    compiler = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if compiler is None:
        raise error(f"no C compiler (gcc or cc) to build {source.name}")
    BUILD_DIR.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=BUILD_DIR, suffix=".so.tmp")
    os.close(fd)
    try:
        result = subprocess.run([compiler, *CFLAGS, "-o", tmp, str(source)], capture_output=True, text=True)
        if result.returncode != 0:
            raise error(f"{compiler} rejected {source.name}: {result.stderr.strip()[:400]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


_lib: ctypes.CDLL | None = None


def load() -> ctypes.CDLL:
    global _lib
    if _lib is None:
        lib = ctypes.CDLL(str(build()))  # CDLL: every call releases the GIL
        lib.tx_open.restype = ctypes.c_void_p
        lib.tx_open.argtypes = [ctypes.c_int, ctypes.c_int]
        lib.tx_priority_error.restype = ctypes.c_int
        lib.tx_priority_error.argtypes = [ctypes.c_void_p]
        lib.tx_queue.restype = ctypes.c_int
        lib.tx_queue.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_char_p, ctypes.c_int, ctypes.c_int]
        lib.tx_pop_result.restype = ctypes.c_int
        lib.tx_pop_result.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int64), ctypes.POINTER(ctypes.c_int64)]
        lib.tx_stats.restype = None
        lib.tx_stats.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint64)]
        lib.tx_flush.restype = ctypes.c_int
        lib.tx_flush.argtypes = [ctypes.c_void_p, ctypes.c_int]
        lib.tx_close.restype = None
        lib.tx_close.argtypes = [ctypes.c_void_p]
        _lib = lib
    return _lib


def transmit_target(bus):
    """(socket fd, msg -> the bytes one send writes) for `bus`, or TxTimerUnavailable naming why.

    Our socketcand client offers both (`fileno`, `wire_bytes`); python-can's SocketCAN bus writes
    one `struct can_frame` per send on its raw socket, which python-can's own `build_can_frame`
    packs (CAN FD frames are not ours to send)."""
    if callable(getattr(bus, "fileno", None)) and callable(getattr(bus, "wire_bytes", None)):
        return bus.fileno(), bus.wire_bytes
    try:
        from can.interfaces.socketcan.socketcan import SocketcanBus, build_can_frame
    except ImportError:  # python-can without its SocketCAN module (not Linux)
        SocketcanBus = None
    if SocketcanBus is not None and isinstance(bus, SocketcanBus):
        return bus.socket.fileno(), build_can_frame
    raise TxTimerUnavailable(f"{type(bus).__name__} does not expose fileno() and wire_bytes(); the timed "
                             "transmit needs the socketcand client (lap_vehicle.bus) or SocketCAN")


def check_bus(bus) -> None:
    """Raise TxTimerUnavailable unless the timed transmit can write to `bus`."""
    transmit_target(bus)


class TxTimer:
    """One C transmit thread writing to `bus`'s socket. Open it on the thread whose CPU affinity
    it should have (it inherits the caller's)."""

    QUEUE_ERRORS = {-1: "queue full", -2: "frame too long", -3: "deadline before the last one queued"}

    def __init__(self, bus, priority: int = 0):
        fd, self._wire_bytes = transmit_target(bus)
        self._lib = load()
        self._handle = self._lib.tx_open(int(fd), int(priority))
        if not self._handle:
            raise TxTimerUnavailable("tx_open failed (no memory or no thread)")
        error = self._lib.tx_priority_error(self._handle)
        self.priority = (f"SCHED_FIFO {priority}" if priority > 0 and error == 0 else
                         f"not granted ({os.strerror(error)}); normal priority" if priority > 0 else "off")
        self._deadline = ctypes.c_int64()
        self._sent = ctypes.c_int64()

    def queue(self, deadline_s: float, msg, record: bool = False) -> str | None:
        """Queue `msg` for `deadline_s` (monotonic seconds); None, or why it was refused."""
        data = self._wire_bytes(msg)
        status = self._lib.tx_queue(self._handle, int(round(deadline_s * 1e9)), data, len(data), int(record))
        return None if status == 0 else self.QUEUE_ERRORS.get(status, f"error {status}")

    def results(self) -> list[tuple[float, float]]:
        """(deadline, sent) [s] of each recorded frame written since the last call, oldest first."""
        out = []
        while self._lib.tx_pop_result(self._handle, ctypes.byref(self._deadline), ctypes.byref(self._sent)):
            out.append((self._deadline.value / 1e9, self._sent.value / 1e9))
        return out

    def stats(self) -> dict:
        values = (ctypes.c_uint64 * 5)()
        self._lib.tx_stats(self._handle, values)
        return dict(zip(("sent", "write_errors", "queue_full", "results_dropped", "pending"), map(int, values)))

    def flush(self, timeout_ms: int = FLUSH_TIMEOUT_MS) -> bool:
        return self._lib.tx_flush(self._handle, int(timeout_ms)) == 0

    def close(self) -> None:
        if self._handle:
            self._lib.tx_close(self._handle)
            self._handle = None

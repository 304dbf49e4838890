"""The bench: one bus, a recorder on it, and supervised processes on it.

`Bench` is what `lap-rig` and the HIL tests share. It

- starts the loopback hub `lap-vcan` as its own process when no SocketCAN interface is given
  (the hub in a process of its own, not a thread, so no test driver shares its GIL);
- records the whole bus to `bus.log` (candump format) through a `BusRecorder` on its own bus
  connection, which sends nothing, so the log holds exactly the frames the other nodes sent;
- starts `lap-ecu` and any other node under a `ProcessGroup` (own process groups, log files);
- stops everything in an order that loses nothing: the nodes first, then the recorder once the
  bus is quiet, then the hub, whose exit line reports every frame it took in and dropped.

`sync()` is the lock-step master's barrier (`lap-rig --fast`): on the loopback hub it sends
`< sync N >` over its own control connection and returns once the hub answers `< synced N >`,
i.e. once every frame any node had sent is in every receiver's socket. On SocketCAN the kernel
delivers a frame to every socket during the sender's send(), so there is nothing to wait for and
`sync()` returns at once (not exercised here: this machine's kernel has no CAN).

`sender_counts()` reads what each sender says it sent (the ECU's and the hub's exit lines, test
nodes' JSON), so a test can check the candump against the senders frame for frame.
"""
from __future__ import annotations

import re
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from lap_vehicle.bus import Decoder, open_bus
from lap_vehicle.bus.recorder import BusRecorder

from .supervisor import Child, ProcessGroup

HUB_START_TIMEOUT_S = 20.0
ECU_START_TIMEOUT_S = 120.0  # includes a first build of the firmware (gcc) on a cold checkout
QUIET_S = 0.3  # [s] without a new frame before the recorder is considered drained
SYNC_TIMEOUT_S = 30.0  # [s] for the hub's answer to one barrier
# lap-vcan --rt-priority for the rig's own hub. A bus delivers (and a SocketCAN kernel stamps) a
# frame when it is sent; a normal-priority hub on 2 shared cores relays and stamps it whenever it
# is next scheduled. Under SCHED_FIFO it preempts the world, the ECU and the planner's inference
# instead: setpoint jitter p99 3.40 -> 0.81 ms on `lap-bench loop` (docs/performance.md). Above
# the setpoint thread's 10: the hub only relays, a few microseconds per frame.
HUB_RT_PRIORITY = 20
_SOCKETCAND = re.compile(r"^socketcand://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})/")

_HUB_LISTENING = re.compile(r"lap-vcan: listening on 127\.0\.0\.1:(\d+)")
_HUB_STOPPED = re.compile(r"lap-vcan: stopped; (\d+) frames in, (\d+) out, (\d+) dropped")
_ECU_STOPPED = re.compile(r"lap-ecu: (?:stopped|bus lost), state (\w+) reason (\d+); rx ok (\d+), bad crc (\d+), "
                          r"repeated (\d+), wrong seq (\d+), bad len (\d+), unknown (\d+), conflicts (\d+), "
                          r"timeouts (\d+); tx (\d+), dropped (\d+), errors (\d+); overruns (\d+), resumes (\d+), "
                          r"path stops (\d+)")


class BenchError(RuntimeError):
    """A part of the bench did not come up; the message says which and shows its log."""


class _Watch(can.Listener):
    """Latest decoded value of a few messages, for live waits (the log is the record)."""

    NAMES = ("ECU_STATUS", "VEHICLE_STATE", "ECU_DIAG", "PLANNER_STATUS")

    def __init__(self):
        self._decoder = Decoder()
        self._lock = threading.Lock()
        self.latest: dict[str, dict] = {}
        self.last_rx = time.monotonic()

    def on_message_received(self, msg: can.Message) -> None:
        self.last_rx = time.monotonic()
        if msg.arbitration_id not in (0x220, 0x200, 0x221, 0x110):
            return
        d = self._decoder.decode_message(msg)
        if d.values is not None and d.usable:
            with self._lock:
                self.latest[d.name] = dict(d.values)

    def get(self, name: str) -> dict | None:
        with self._lock:
            v = self.latest.get(name)
            return dict(v) if v is not None else None


@dataclass
class SenderCounts:
    hub_frames_in: int | None = None  # every frame any client sent through the hub
    hub_dropped: int | None = None
    ecu: dict | None = None  # the ECU's exit line, parsed: tx, rx ok, bad crc, unknown, ...
    nodes: dict[str, dict] = field(default_factory=dict)  # test nodes' own JSON reports


class Bench:
    def __init__(self, run_dir: str | Path, can_spec: str | None = None, hub_rt_priority: int = 0):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.log_dir = self.run_dir / "logs"
        self.group = ProcessGroup(self.log_dir)
        self.requested_spec = can_spec
        self.hub_rt_priority = int(hub_rt_priority)  # lap-vcan --rt-priority (0: normal scheduling)
        self.spec: str | None = can_spec
        self.hub: Child | None = None
        self.bus_log = self.run_dir / "bus.log"
        self._bus = None
        self._recorder: BusRecorder | None = None
        self.watch = _Watch()
        self.counts = SenderCounts()
        self._stopped = False
        self._barrier: HubBarrier | None = None

    # ------------------------------------------------------------------ bring-up
    def start(self) -> "Bench":
        if self.spec is None:
            self.hub = self.group.start("lap-vcan", [sys.executable, "-m", "lap_vehicle.bus.hub", "--port", "0",
                                                     "--rt-priority", str(self.hub_rt_priority)])
            port = self._wait_log(self.hub, _HUB_LISTENING, HUB_START_TIMEOUT_S)
            self.spec = f"socketcand://127.0.0.1:{int(port.group(1))}/vcan0"
        self._bus = open_bus(self.spec)
        self._recorder = BusRecorder(self._bus, self.bus_log, extra_listeners=[self.watch])
        time.sleep(0.15)  # the hub holds frames for a new client 0.1 s: nothing is sent before that
        return self

    def start_ecu(self, *args: str, x: float = 0.0, y: float = 0.0, heading: float = 0.0,
                  speed: float = 0.0, curvature: float = 0.0, name: str = "lap-ecu", wait: bool = True,
                  control: bool = False) -> Child:
        argv = [sys.executable, "-m", "firmware_sim.ecu.cli", "--can", self.spec,
                "--x", f"{x:.3f}", "--y", f"{y:.3f}", "--heading", f"{heading:.5f}", "--speed", f"{speed:.3f}",
                "--curvature", f"{curvature:.6f}", *args]
        child = self.group.start(name, argv, control=control)
        if control:  # lock-step: it sends nothing before its first step; wait for its banner
            self._wait_log(child, re.compile(r"lap-ecu: lock-step on "), ECU_START_TIMEOUT_S)
        elif wait:
            self.wait_for(lambda: self.watch.get("VEHICLE_STATE") is not None, ECU_START_TIMEOUT_S,
                          f"{name} on the bus", child)
        return child

    def start_node(self, name: str, argv: list[str], critical: bool = True, control: bool = False) -> Child:
        return self.group.start(name, argv, critical=critical, control=control)

    # ------------------------------------------------------------------ lock-step barrier
    @property
    def needs_sync(self) -> bool:
        """Whether the bus is a socketcand server (our hub), where delivery is asynchronous."""
        return self.spec is not None and self.spec.startswith("socketcand://")

    def sync(self) -> None:
        """Return once every frame sent so far is in every receiver's socket (see module doc)."""
        if not self.needs_sync:
            return  # SocketCAN: the kernel delivered during send()
        if self._barrier is None:
            self._barrier = HubBarrier(self.spec)
        self._barrier.sync()

    @property
    def syncs(self) -> int:
        return 0 if self._barrier is None else self._barrier.syncs

    def wait_for(self, predicate, timeout_s: float, what: str, child: Child | None = None):
        """Poll `predicate` until true; a crashed child or the timeout raises BenchError."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            value = predicate()
            if value:
                return value
            crashed = self.group.crashed()
            if crashed:
                if predicate():  # the exit was what we waited for (it happened after the first check)
                    return predicate()
                c = crashed[0]
                raise BenchError(f"{c.name} exited with code {c.returncode} while waiting for {what}:\n{c.log_tail}")
            time.sleep(0.01)
        log = child.log_path.read_text(errors="replace")[-2000:] if child is not None else ""
        raise BenchError(f"timed out after {timeout_s:.0f} s waiting for {what}\n{log}")

    def ecu_state(self) -> int | None:
        status = self.watch.get("ECU_STATUS")
        return None if status is None else int(status["STATE"])

    # ------------------------------------------------------------------ shut-down
    def stop(self, timeout_s: float = 5.0, first: tuple[str, ...] = ()) -> SenderCounts:
        """Stop the nodes named in `first` in that order, then the others in reverse start order;
        drain and close the log; then stop the hub."""
        if self._stopped:
            return self.counts
        self._stopped = True
        try:
            named = [self.group.get(n) for n in first if any(c.name == n for c in self.group.children)]
            rest = [c for c in reversed(self.group.children) if c is not self.hub and c not in named]
            for child in named + rest:
                self.group.stop(child.name, timeout_s)
            if self._barrier is not None:
                self._barrier.close()
                self._barrier = None
            if self._recorder is not None:
                self._drain()
                self._recorder.stop()
            if self._bus is not None:
                self._bus.shutdown()
            if self.hub is not None:
                self.group.stop(self.hub.name, timeout_s)
        finally:
            self.group.stop_all(timeout_s)  # whatever is left, on any path
        self._read_counts()
        return self.counts

    def _drain(self) -> None:
        # Every sender is stopped; frames still in flight reach the recorder within milliseconds.
        end = time.monotonic() + 10.0
        while time.monotonic() < end and time.monotonic() - self.watch.last_rx < QUIET_S:
            time.sleep(0.05)

    def _read_counts(self) -> None:
        if self.hub is not None:
            m = _HUB_STOPPED.search(self.hub.log_path.read_text(errors="replace"))
            if m:
                self.counts.hub_frames_in, self.counts.hub_dropped = int(m.group(1)), int(m.group(3))
        for child in self.group.children:
            if child.name.startswith("lap-ecu"):
                m = _ECU_STOPPED.search(child.log_path.read_text(errors="replace"))
                if m:
                    keys = ("state", "reason", "rx_ok", "bad_crc", "repeated", "wrong_seq", "bad_len", "unknown",
                            "conflicts", "timeouts", "tx", "tx_dropped", "tx_errors", "overruns", "resumes", "path_stops")
                    self.counts.ecu = {k: (v if k == "state" else int(v)) for k, v in zip(keys, m.groups())}

    @staticmethod
    def _wait_log(child: Child, pattern: re.Pattern, timeout_s: float) -> re.Match:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = pattern.search(child.log_path.read_text(errors="replace"))
            if m:
                return m
            if child.process.poll() is not None:
                break
            time.sleep(0.02)
        raise BenchError(f"{child.name} did not start: {child.log_path.read_text(errors='replace')[-2000:]}")

    def __enter__(self) -> "Bench":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class HubBarrier:
    """The `< sync N >` barrier of one loopback hub, over a control connection of its own.

    `sync()` returns once the hub answers `< synced N >`: every frame any of its clients had sent
    is then in every receiver's socket. A bench has one for its own hub; a lock-step run with a
    second segment (a relay between two hubs) uses one per hub.
    """

    def __init__(self, spec: str):
        m = _SOCKETCAND.match(spec)
        if m is None:
            raise BenchError(f"a hub barrier needs a socketcand://HOST:PORT/CHANNEL spec, not {spec!r}")
        self.host, self.port = m.group(1).strip("[]"), int(m.group(2))
        self._sock: socket.socket | None = None
        self._buf = b""
        self._n = 0
        self.syncs = 0

    def sync(self) -> None:
        try:
            if self._sock is None:
                self._sock = socket.create_connection((self.host, self.port), timeout=SYNC_TIMEOUT_S)
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._read_reply(b"< hi >")
            self._n += 1
            token = b"%d" % self._n
            self._sock.sendall(b"< sync " + token + b" >")
            self._read_reply(b"< synced " + token + b" >")
        except OSError as exc:
            raise BenchError(f"lost the hub's barrier connection: {exc}") from None
        self.syncs += 1

    def _read_reply(self, want: bytes) -> None:
        while want not in self._buf:
            if b"< error" in self._buf:
                raise BenchError(f"the hub refused a barrier: {self._buf[-200:].decode(errors='replace')} "
                                 "(is this a socketcand server without `sync`? use lap-vcan)")
            try:
                chunk = self._sock.recv(4096)
            except socket.timeout:
                raise BenchError(f"the hub did not answer a barrier within {SYNC_TIMEOUT_S:.0f} s") from None
            if not chunk:
                raise BenchError("the hub closed the barrier connection")
            self._buf += chunk
        self._buf = self._buf.split(want, 1)[1]

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

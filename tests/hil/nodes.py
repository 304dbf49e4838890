"""Test equipment: python-can bus nodes for the HIL tests, each in its own OS process.

    python tests/hil/nodes.py planner --can SPEC --out FILE [--accel A] [--curvature K]
    python tests/hil/nodes.py rogue   --can SPEC --out FILE [--crc-frames N] [--frozen-frames N]
    python tests/hil/nodes.py spoof   --can SPEC --out FILE [--frames N]
    python tests/hil/nodes.py flood   --can SPEC --out FILE [--frames N]
    python tests/hil/nodes.py relay   --can SPEC_A --can-b SPEC_B --out FILE [--drop 0.1] [--seed N] [--lockstep]

These are not product parts. `planner` plays the legitimate planner side (a 50 Hz command stream
and a 10 Hz heartbeat, on absolute deadlines, with the runtime's own E2E encoder) so the ECU can
be engaged without the learned model. The others attack it. Attackers wait until they see the
ECU ENGAGED on the bus, as a real attacker on a vehicle bus would, so the test does not depend on
how fast a loaded machine brings the ECU up.

Every node counts what it sends, per CAN ID, and writes `{"sent": {ID: n}, "events": {...}}` to
--out when it ends (after its script, or on SIGTERM), so a test can compare the candump with the
senders. Event times are time.time() [s], the clock the hub stamps frames with.

Every node also drains its receive side (a python-can Notifier): an unread socketcand connection
would fill the hub's per-client backlog and make the hub drop frames for it.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time

import can

from lap_vehicle.bus import Decoder, Encoder, open_bus

COMMAND_PERIOD_S = 0.02  # PLANNER_COMMAND, 50 Hz (DBC GenMsgCycleTime)
HEARTBEAT_PERIOD_S = 0.1  # PLANNER_STATUS, 10 Hz
ECU_ENGAGED = 2  # ECU_STATUS.STATE
PLANNER_ACTIVE = 2  # PLANNER_STATUS.STATE
MODE_DRIVE = 1
# Attack frames carry a TARGET_SPEED no legitimate node sends, so a test can tell them apart in
# the bus log (the ECU only actuates accel and curvature; TARGET_SPEED is informational).
ROGUE_SPEED = 55.55  # [m/s]
SPOOF_SPEED = 44.44  # [m/s]
PLANNER_SPEED = 8.0  # [m/s]
FLOOD_IDS = tuple(range(0x400, 0x800))  # not in the DBC; above every contract ID, so on a real
# CAN bus they lose arbitration against the planner's 0x100 (the hub has no arbitration: FIFO)


class _Listen(can.Listener):
    """Keeps the latest ECU state; drains everything else."""

    def __init__(self):
        self.decoder = Decoder()
        self.ecu_state = None
        self.engaged = threading.Event()
        self.received = 0

    def on_message_received(self, msg):
        self.received += 1
        if msg.arbitration_id == 0x220:
            d = self.decoder.decode_message(msg)
            if d.values is not None and d.usable:
                self.ecu_state = int(d.values["STATE"])
                if self.ecu_state == ECU_ENGAGED:
                    self.engaged.set()


class Node:
    def __init__(self, args, listen: bool = True):
        self.args = args
        self.listen = _Listen()
        self.raw = None
        if listen or not args.can.startswith("socketcand://"):
            self.bus = open_bus(args.can, **({} if listen else {"can_filters": [{"can_id": 0x220, "can_mask": 0x7FF}]}))
            self.notifier = can.Notifier(self.bus, [self.listen], timeout=0.05)
        else:
            # A node that only sends: a raw client that throws away what it receives without
            # parsing it, so a flood on the bus cannot starve this node's own send deadlines.
            self.bus = self.notifier = None
            self.raw = _RawSocketcand(args.can)
        self.sent: dict[int, int] = {}
        self.events: dict[str, float | int | str] = {}
        self.stop = threading.Event()
        self.closers = []
        signal.signal(signal.SIGTERM, lambda *_: self.stop.set())
        signal.signal(signal.SIGINT, lambda *_: self.stop.set())
        time.sleep(0.15)  # the hub holds frames for a new client for 0.1 s

    def send(self, msg: can.Message) -> None:
        if self.raw is not None:
            self.raw.send(msg)
        else:
            self.bus.send(msg)
        self.sent[msg.arbitration_id] = self.sent.get(msg.arbitration_id, 0) + 1

    def mark(self, event: str) -> None:
        self.events[event] = time.time()
        print(f"EVENT {event}", flush=True)  # the test can wait on a line of this node's log

    def wait_engaged(self, timeout_s: float = 120.0) -> bool:
        """Until the ECU reports ENGAGED, then --delay seconds more (the vehicle picks up speed)."""
        end = time.monotonic() + timeout_s
        while not self.stop.is_set() and time.monotonic() < end:
            if self.listen.engaged.wait(0.05):
                self.mark("engaged_seen")
                time.sleep(self.args.delay)
                return True
        return False

    def periodic(self, period_s: float, frames: int, make) -> None:
        """Send `frames` frames built by make(i) on absolute deadlines (no drift)."""
        t_next = time.monotonic()
        for i in range(frames):
            if self.stop.is_set():
                return
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.send(make(i))
            t_next += period_s

    def close_bus(self) -> None:
        if self.notifier is not None:
            # Each step in the log: a flood node was once killed at the bench's stop timeout
            # somewhere in here (CI, 2026-12-16); the next time, its log says where.
            self.mark("notifier_stop")
            self.notifier.stop()
            self.mark("bus_shutdown")
            self.bus.shutdown()
            self.mark("bus_closed")
            self.notifier = self.bus = None

    def idle(self) -> None:
        while not self.stop.wait(0.05):
            pass

    def write_report(self) -> None:
        """The counts to --out, atomically: a kill mid-write leaves the previous report whole."""
        partial = self.args.out + ".partial"
        with open(partial, "w") as handle:
            json.dump({"sent": {str(k): v for k, v in self.sent.items()}, "events": self.events,
                       "received": self.listen.received}, handle)
        os.replace(partial, self.args.out)

    def finish(self) -> None:
        time.sleep(0.2)  # let the last frames leave the socket before it closes
        # The counts first: they are final once sending stopped, and a close that hangs past the
        # bench's stop timeout (seen once in CI: a flood node whose python-can Notifier did not
        # stop within 5 s, so it was killed before it wrote them) must not lose them.
        self.write_report()
        for close in self.closers:
            close()
        self.close_bus()
        if self.raw is not None:
            self.raw.close()


def run_planner(node: Node) -> None:
    """The legitimate planner side: DRIVE with a constant request until stopped."""
    a = node.args
    encoder = Encoder()
    command = {"ENGAGE_REQUEST": 1, "MODE": MODE_DRIVE, "TARGET_ACCEL": a.accel,
               "TARGET_CURVATURE": a.curvature, "TARGET_SPEED": PLANNER_SPEED}
    heartbeat = {"STATE": PLANNER_ACTIVE, "FALLBACK_ACTIVE": 0, "INPUTS_VALID": 1, "PLAN_REUSED": 0,
                 "FAULT_CODE": 0, "LAST_CYCLE_TIME": 20.0, "DEADLINE_MISSES": 0, "PLAN_AGE": 0.0}
    node.mark("start")
    t_cmd = t_hb = time.monotonic()
    while not node.stop.is_set():
        now = time.monotonic()
        if now >= t_hb:
            node.send(encoder.message("PLANNER_STATUS", heartbeat))
            t_hb += HEARTBEAT_PERIOD_S
        if now >= t_cmd:
            node.send(encoder.message("PLANNER_COMMAND", command))
            t_cmd += COMMAND_PERIOD_S
        time.sleep(max(0.0, min(t_cmd, t_hb) - time.monotonic()))
    node.mark("end")


def run_rogue(node: Node) -> None:
    """Corrupted CRCs, then a frozen alive counter, on PLANNER_COMMAND.

    Phase 1 sends valid-looking commands with the CRC byte inverted, one per command period,
    interleaved with the genuine stream. Phase 2 sends commands with a correct CRC but an alive
    counter stuck at one value, as a hung node repeating its last frame would, asking for
    2.5 m/s^2 and a 0.05 1/m curve.
    """
    a = node.args
    if not node.wait_engaged():
        node.events["never_engaged"] = 1
        return
    encoder = Encoder()
    spec = encoder.spec("PLANNER_COMMAND")
    bad = {"ENGAGE_REQUEST": 1, "MODE": MODE_DRIVE, "TARGET_ACCEL": 2.5, "TARGET_CURVATURE": 0.05,
           "TARGET_SPEED": ROGUE_SPEED}

    def corrupted(_i):
        data = bytearray(encoder.encode("PLANNER_COMMAND", bad))
        data[0] ^= 0xFF
        return can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False)

    node.mark("crc_start")
    node.periodic(COMMAND_PERIOD_S, a.crc_frames, corrupted)
    node.mark("crc_end")
    node.events["crc_frames"] = node.sent.get(spec.frame_id, 0)
    time.sleep(0.5)  # a gap, so the two phases are apart in the log
    frozen = bytearray(encoder.encode("PLANNER_COMMAND", bad))  # one counter value, CRC valid

    def stuck(_i):
        return can.Message(arbitration_id=spec.frame_id, data=frozen, is_extended_id=False)

    node.mark("frozen_start")
    node.periodic(COMMAND_PERIOD_S, a.frozen_frames, stuck)
    node.mark("frozen_end")
    node.events["frozen_frames"] = node.sent.get(spec.frame_id, 0) - node.events["crc_frames"]
    node.idle()


def run_spoof(node: Node) -> None:
    """A third node on 0x100 with a valid CRC and its own, correctly advancing counter."""
    a = node.args
    if not node.wait_engaged():
        node.events["never_engaged"] = 1
        return
    encoder = Encoder()
    hijack = {"ENGAGE_REQUEST": 1, "MODE": MODE_DRIVE, "TARGET_ACCEL": 3.0, "TARGET_CURVATURE": 0.1,
              "TARGET_SPEED": SPOOF_SPEED}
    for _ in range(7):  # start out of phase with the genuine counter, as an independent sender is
        encoder.encode("PLANNER_COMMAND", hijack)
    node.mark("spoof_start")
    node.periodic(COMMAND_PERIOD_S, a.frames, lambda _i: encoder.message("PLANNER_COMMAND", hijack))
    node.mark("spoof_end")
    node.idle()


def run_flood(node: Node) -> None:
    """Unknown IDs at the most the bus carries: no pacing at all.

    On the loopback hub the frames go out as raw socketcand commands in batches, which is what
    the hub itself can take in (about 200,000 frames/s, README), not what one python-can
    `send()` per frame manages (about 50,000). On SocketCAN the kernel bus is the limit, and
    python-can's send is the way in.
    """
    a = node.args
    if a.wait_engaged and not node.wait_engaged():
        node.events["never_engaged"] = 1
        return
    raw_path = a.can.startswith("socketcand://") and not a.python_can
    if raw_path:
        node.close_bus()  # from here on only the raw client, which drains without parsing
    ids = [FLOOD_IDS[i % len(FLOOD_IDS)] for i in range(a.frames)]
    if raw_path:
        raw = _RawSocketcand(a.can)
        batch = 500
        commands = [b"< send %03X 8 %s >" % (i, b" ".join([b"%X" % (i & 0xFF)] * 8)) for i in FLOOD_IDS]
        node.mark("flood_start")
        for start in range(0, a.frames, batch):
            if node.stop.is_set():
                break
            chunk = ids[start:start + batch]
            raw.sock.sendall(b"".join(commands[i - FLOOD_IDS[0]] for i in chunk))
            for i in chunk:
                node.sent[i] = node.sent.get(i, 0) + 1
        node.mark("flood_end")
        node.events["flood_transport"] = "raw socketcand, batches of 500"
        node.closers.append(raw.close)
    else:
        msgs = {i: can.Message(arbitration_id=i, data=bytes([i & 0xFF] * 8), is_extended_id=False) for i in FLOOD_IDS}
        node.mark("flood_start")
        # --rate: paced in 10 ms slices on absolute deadlines; 0: as fast as send() goes.
        per_slice = max(1, round(a.rate * 0.01)) if a.rate > 0 else len(ids)
        t_next = time.monotonic()
        for start in range(0, len(ids), per_slice):
            if node.stop.is_set():
                break
            for i in ids[start:start + per_slice]:
                node.send(msgs[i])
            if a.rate > 0:
                t_next += 0.01
                time.sleep(max(0.0, t_next - time.monotonic()))
        node.mark("flood_end")
        node.events["flood_transport"] = "python-can" + (f", paced at {a.rate:.0f} frames/s" if a.rate > 0 else "")
    node.events["flood_frames"] = sum(node.sent.values())
    node.events["flood_rate_hz"] = node.events["flood_frames"] / max(1e-6, node.events["flood_end"] - node.events["flood_start"])


class _RawSocketcand:
    """A bare socketcand raw-mode client; what it receives is read and thrown away."""

    def __init__(self, spec: str, drain: bool = True):
        from urllib.parse import urlsplit
        import socket

        parts = urlsplit(spec)
        self.sock = socket.create_connection((parts.hostname, parts.port), timeout=5)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._expect(b"< hi >")
        self.sock.sendall(b"< open " + parts.path.lstrip("/").encode() + b" >")
        self._expect(b"< ok >")
        self.sock.sendall(b"< rawmode >")
        self._expect(b"< ok >")
        self.sock.settimeout(0.2)
        self._closing = threading.Event()
        self._reader = threading.Thread(target=self._drain, daemon=True) if drain else None
        if self._reader is not None:
            self._reader.start()

    def send(self, msg: can.Message) -> None:
        self.sock.sendall(b"< send %03X %d %s >" % (msg.arbitration_id, len(msg.data),
                                                    b" ".join(b"%X" % byte for byte in msg.data)))

    def _expect(self, reply: bytes) -> None:
        got = b""
        while not got.endswith(reply):
            chunk = self.sock.recv(64)
            if not chunk:
                raise ConnectionError(f"hub closed the connection during the handshake ({got!r})")
            got += chunk

    def _drain(self) -> None:
        import socket

        while not self._closing.is_set():
            try:
                if not self.sock.recv(65536):
                    return
            except socket.timeout:
                continue
            except OSError:
                return

    def close(self) -> None:
        self._closing.set()
        if self._reader is not None:
            self._reader.join(1.0)
        self.sock.close()


def run_relay(node: Node) -> None:
    """A lossy gateway between two hubs: every frame is forwarded both ways, except that frames of
    the --drop-id IDs going from A (--can) to B (--can-b) are lost: a seeded random share
    (--drop), or all of them inside --drop-window START END [s after the first such frame].

    Test equipment for "N % frame loss on the command stream". On a single shared bus there is no
    place to lose one node's frames for another, so the ECU sits on segment B behind this relay.
    `sent` counts frames sent into B (what B's recorder must hold); `sent_a` those sent into A.

    --lockstep: the relay forwards only when the lock-step master says so, on its stdin
    (`flush T_US` -> drains both sides, forwards, answers `flushed T_US` on stdout), and
    --drop-window counts simulated time (T_US) instead of the wall clock; with the master's hub
    barriers around each flush, a lossy run is the same on a loaded machine as on an idle one.
    """
    import random
    import select

    a = node.args
    rng = random.Random(a.seed)
    side_a, side_b = _RawSocketcand(a.can, drain=False), _RawSocketcand(a.can_b, drain=False)
    node.closers += [side_a.close, side_b.close]
    buffers = {side_a.sock: b"", side_b.sock: b""}
    sent_a: dict[int, int] = {}
    dropped, seen, drops = 0, 0, []
    t_first = None  # [s] time of the first --drop-id frame: --drop-window counts from it

    def forward(sock, chunk: bytes, now_s: float) -> None:
        nonlocal dropped, seen, t_first
        buf = buffers[sock] + chunk
        out = []
        while True:
            lt = buf.find(b"<")
            gt = buf.find(b">", lt)
            if lt < 0 or gt < 0:
                break
            parts = buf[lt + 1:gt].split()
            buf = buf[gt + 1:]
            if len(parts) == 4 and parts[0] == b"frame":
                can_id, data = int(parts[1], 16), bytes.fromhex(parts[3].decode())
                if sock is side_a.sock and can_id in a.drop_id:
                    seen += 1
                    if t_first is None:
                        t_first = now_s
                    if a.drop_window is not None:
                        lose = a.drop_window[0] <= now_s - t_first < a.drop_window[1]
                    else:
                        lose = rng.random() < a.drop
                    if lose:
                        dropped += 1
                        drops.append(seen - 1)
                        continue
                out.append((can_id, data))
        buffers[sock] = buf
        target = side_b if sock is side_a.sock else side_a
        counts = node.sent if target is side_b else sent_a
        for can_id, data in out:
            target.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            counts[can_id] = counts.get(can_id, 0) + 1

    node.mark("relay_start")
    if a.lockstep:
        for sock in buffers:
            sock.setblocking(False)
        print("relay: lock-step", flush=True)
        while not node.stop.is_set():
            ready, _, _ = select.select([sys.stdin], [], [], 0.1)
            if not ready:
                continue
            line = sys.stdin.readline()
            if not line or line.strip() == "quit":
                break
            verb, _, t_us = line.strip().partition(" ")
            if verb != "flush" or not t_us.isdigit():
                print(f"relay: unknown command {line.strip()!r} (expected: flush T_US, quit)", flush=True)
                continue
            # After the master's hub barriers every frame sent so far is in these sockets: read
            # until there is nothing left, so the flush forwards all of them.
            for sock in (side_a.sock, side_b.sock):
                while True:
                    try:
                        chunk = sock.recv(65536)
                    except BlockingIOError:
                        break
                    if not chunk:
                        node.stop.set()
                        break
                    forward(sock, chunk, int(t_us) / 1e6)
            print(f"flushed {t_us}", flush=True)
    else:
        while not node.stop.is_set():
            ready, _, _ = select.select([side_a.sock, side_b.sock], [], [], 0.05)
            for sock in ready:
                chunk = sock.recv(65536)
                if not chunk:
                    node.stop.set()
                    break
                forward(sock, chunk, time.monotonic())
    node.events.update({"dropped": dropped, "seen": seen, "drop_indices": drops,
                        "sent_a": {str(k): v for k, v in sent_a.items()}})


ROLES = {"relay": run_relay, "planner": run_planner, "rogue": run_rogue, "spoof": run_spoof, "flood": run_flood}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("role", choices=sorted(ROLES))
    p.add_argument("--can", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--accel", type=float, default=0.5, help="planner: [m/s^2]")
    p.add_argument("--curvature", type=float, default=0.0, help="planner: [1/m]")
    p.add_argument("--crc-frames", type=int, default=50, help="rogue: phase 1 frames (50 Hz)")
    p.add_argument("--frozen-frames", type=int, default=50, help="rogue: phase 2 frames (50 Hz)")
    p.add_argument("--frames", type=int, default=50, help="spoof / flood: frames to send")
    p.add_argument("--wait-engaged", action="store_true", help="flood: start once the ECU is ENGAGED")
    p.add_argument("--can-b", help="relay: the second bus (socketcand://...)")
    p.add_argument("--drop", type=float, default=0.1, help="relay: share of --drop-id frames lost A -> B")
    p.add_argument("--drop-id", type=lambda v: {int(i, 0) for i in v.split(",")}, default={0x100},
                   help="relay: the CAN IDs to lose, comma-separated (default 0x100)")
    p.add_argument("--drop-window", type=float, nargs=2, default=None, metavar=("START", "END"),
                   help="relay: lose every --drop-id frame in this window [s] instead of a random share")
    p.add_argument("--seed", type=int, default=1, help="relay: loss pattern seed")
    p.add_argument("--lockstep", action="store_true",
                   help="relay: forward on the lock-step master's `flush T_US` (stdin) only, on simulated time")
    p.add_argument("--python-can", action="store_true", help="flood: one python-can send() per frame")
    p.add_argument("--rate", type=float, default=0.0, help="flood (python-can): frames/s, 0 = unpaced")
    p.add_argument("--delay", type=float, default=0.0, help="attackers: [s] to wait after the ECU is first seen ENGAGED")
    args = p.parse_args(argv)
    node = Node(args, listen=args.role not in ("planner", "relay"))
    try:
        ROLES[args.role](node)
        if args.role not in ("planner", "relay"):
            # An attacker's script is over, so its counts are final: written now, they survive a
            # shutdown slower than the bench's stop timeout (CI, 2026-12-24: a flood node stopped at
            # the end had written no report, so the candump's 13,157 flood frames had no sender).
            node.write_report()
            node.mark("report_written")
            node.idle()
    finally:
        node.finish()
    return 0


if __name__ == "__main__":
    sys.exit(main())

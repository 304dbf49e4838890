"""A socketcand raw-mode client that applies acceptance filters before it parses a frame.

python-can's `socketcand` client turns every frame on the bus into a `can.Message` and only then
filters. That is right for a logger, but a node that listens to a handful of IDs pays the parse
for all of them: under a flood of foreign IDs (the HIL flood test: a rogue node at the bus's full
rate) the planner's process spent its core parsing frames it then dropped. On SocketCAN the
kernel filters (`can_filters` become CAN_RAW_FILTER); this client is the same idea for a
socketcand bus: with exact-ID filters, one compiled regular expression finds the accepted frames
in each TCP read, so a foreign frame costs a few bytes of regex scan in C and no Python object.

    bus = FilteringSocketcandBus("vcan0", "127.0.0.1", 29536, can_filters=[{"can_id": 0x100, "can_mask": 0x7FF}])

`open_bus` uses it for socketcand specs opened with `can_filters` (lap-vehicle); unfiltered
opens keep python-can's client. Counters (`frames_accepted`, `frames_filtered`, `malformed`,
`server_errors`) say what it saw: a malformed message is counted and skipped, never a crash.
"""
from __future__ import annotations

import collections
import re
import select
import socket
import time

import can

READ_BYTES = 64 * 1024  # one TCP read: ~1,600 frames of a flood
MAX_PARTIAL_BYTES = 4096  # a tail without '>' longer than this is garbage, not a partial message
HANDSHAKE_TIMEOUT_S = 5.0

_ID = rb"[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8}"  # 3 hex digits: standard ID, 8: extended (socketcand's rule)
_TAIL = rb") (\d+\.\d+) ([0-9A-Fa-f]*) >"


def _id_token(can_id: int, extended: bool) -> bytes:
    return (f"{can_id & 0x1FFFFFFF:08X}" if extended else f"{can_id & 0x7FF:03X}").encode()


def _frame_pattern(filters) -> tuple[re.Pattern, bool]:
    """(pattern, exact): with exact-ID filters only the accepted IDs match, so the regex is the
    filter; with any partial mask every frame matches and python-can's mask check runs on it."""
    if not filters:
        return re.compile(rb"< frame (" + _ID + _TAIL), True
    tokens = set()
    for f in filters:
        extended = bool(f.get("extended", False))
        full = 0x1FFFFFFF if extended else 0x7FF
        if (f.get("can_mask", full) & full) != full:
            return re.compile(rb"< frame (" + _ID + _TAIL), False
        token = _id_token(f["can_id"], extended)
        tokens |= {token, token.lower()}  # hex digits in either case
    alternation = b"|".join(re.escape(t) for t in sorted(tokens))
    return re.compile(rb"< frame (" + alternation + _TAIL), True


class FilteringSocketcandBus(can.BusABC):
    """python-can bus over a socketcand server in raw mode; see the module docstring."""

    def __init__(self, channel: str, host: str, port: int, can_filters=None, connect_timeout_s: float = 2.0,
                 **kwargs):
        self.channel = channel
        self.channel_info = f"socketcand (filtering) on {channel}@{host}:{port}"
        self._buffer = b""
        self._queue: collections.deque[can.Message] = collections.deque()
        self.frames_accepted = 0  # parsed and passed the filters
        self.frames_filtered = 0  # frame messages that did not (foreign IDs; a malformed frame too)
        self.malformed = 0  # messages that are no frame, bad payloads, garbage without '>'
        self.server_errors = 0  # `< error ... >` replies of the server
        self._pattern, self._exact = _frame_pattern(can_filters)
        self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock.settimeout(HANDSHAKE_TIMEOUT_S)
        self._expect(b"< hi >")
        self._sock.sendall(f"< open {channel} >".encode())
        self._expect(b"< ok >")
        self._sock.sendall(b"< rawmode >")
        self._expect(b"< ok >")
        # Blocking from here on: recv runs only after select() says readable (one reader), and
        # send may block on a full socket buffer, as a CAN controller's TX queue would.
        self._sock.settimeout(None)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self._parse_buffer()  # frames that came in the handshake's last read

    def _expect(self, reply: bytes) -> None:
        """Read one `< ... >` message and check it; bytes after it stay buffered (frames may follow)."""
        deadline = time.monotonic() + HANDSHAKE_TIMEOUT_S
        while b">" not in self._buffer:
            if time.monotonic() > deadline:
                raise can.CanInitializationError(f"{self.channel_info}: no reply, expected {reply.decode()}")
            chunk = self._sock.recv(4096)
            if not chunk:
                raise can.CanInitializationError(f"{self.channel_info}: the server closed the connection")
            self._buffer += chunk
        end = self._buffer.index(b">") + 1
        got, self._buffer = self._buffer[:end].strip(), self._buffer[end:]
        if got != reply:
            raise can.CanInitializationError(
                f"{self.channel_info}: expected {reply.decode()}, got {got.decode(errors='replace')}")

    def _parse_buffer(self) -> None:
        """Accepted frames of the complete messages in the buffer -> queue; a partial tail stays."""
        end = self._buffer.rfind(b">")
        if end >= 0:
            block, self._buffer = self._buffer[: end + 1], self._buffer[end + 1 :]
            self._parse_block(block)
        if len(self._buffer) > MAX_PARTIAL_BYTES:  # no frame is that long: garbage, drop it
            self.malformed += 1
            self._buffer = b""

    def _parse_block(self, block: bytes) -> None:
        accepted = 0
        for m in self._pattern.finditer(block):
            token, stamp, data = m.groups()
            if len(data) % 2 or len(data) > 16:  # half a byte, or more than classic CAN's 8
                self.malformed += 1
                continue
            payload = bytes.fromhex(data.decode())
            msg = can.Message(timestamp=float(stamp), arbitration_id=int(token, 16), is_extended_id=len(token) == 8,
                              data=payload, dlc=len(payload), is_rx=True, channel=self.channel)
            if self._exact or self._matches_filters(msg):
                self._queue.append(msg)
                accepted += 1
        frames, errors = block.count(b"< frame "), block.count(b"< error ")
        self.frames_accepted += accepted
        self.frames_filtered += frames - accepted
        self.server_errors += errors
        self.malformed += block.count(b"<") - frames - errors

    def _recv_internal(self, timeout):
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._queue:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            readable, _, _ = select.select([self._sock], [], [], wait)
            if not readable:
                return None, True
            try:
                chunk = self._sock.recv(READ_BYTES)
            except OSError as exc:
                raise can.CanOperationError(f"{self.channel_info}: receive failed: {exc}") from exc
            if not chunk:
                raise can.CanOperationError(f"{self.channel_info}: the server closed the connection")
            self._buffer += chunk
            self._parse_buffer()
            if not self._queue and deadline is not None and time.monotonic() >= deadline:
                return None, True
        return self._queue.popleft(), True  # filtered already: python-can must not filter again

    def take_bytes(self, chunk: bytes) -> list[can.Message]:
        """The accepted frames of `chunk`, bytes a reader outside this client took from its socket
        (runtime/inputs.py, BatchReceiver: one read, in C, of all that arrived), in order, with
        frames already queued by `recv` first. A message cut at the chunk's end waits for the next.
        While such a reader reads, nothing calls `recv`, so the stream is never read twice."""
        self._buffer += chunk
        self._parse_buffer()
        frames = list(self._queue)
        self._queue.clear()
        return frames

    @staticmethod
    def wire_bytes(msg: can.Message) -> bytes:
        """The exact bytes `send` writes for `msg`: one socketcand `< send ... >` command."""
        data = " ".join(f"{b:x}" for b in msg.data[: msg.dlc])
        return f"< send {_id_token(msg.arbitration_id, msg.is_extended_id).decode()} {msg.dlc:X} {data} >".encode()

    def fileno(self) -> int:
        """The TCP socket, for a writer outside Python (runtime/tx_timer.py: while one writes, the
        caller sends nothing through `send`, so two commands never interleave on the stream) and a
        reader (runtime/inputs.py, BatchReceiver, which hands what it reads to `take_bytes`)."""
        return self._sock.fileno()

    def send(self, msg: can.Message, timeout=None) -> None:
        try:
            self._sock.sendall(self.wire_bytes(msg))
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: send failed: {exc}") from exc

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._sock.close()
        except OSError:
            pass

"""`lap-vcan`: a loopback CAN hub that speaks the socketcand raw-mode protocol.

Machines without kernel CAN (no AF_CAN, no vcan) still need one shared bus for the planner, the
C ECU and the world simulator. Each of them connects here as a socketcand client (python-can's
`socketcand` interface unchanged, or the ECU's TCP backend); the hub relays every frame a client
sends to every other raw-mode client on the same channel, in order, as a CAN bus would.

Protocol (socketcand, raw mode):
    server: < hi >
    client: < open vcan0 >         server: < ok >
    client: < rawmode >            server: < ok >
    client: < send 100 3 1 a ff >  (ID hex: 3 digits standard, 8 extended; DLC; bytes)
    server: < frame 100 1700000000.123456 010AFF >

Barrier (this hub's extension, for lock-step simulation masters; any client, channel or not):
    client: < sync TOKEN >         server, to that client only: < synced TOKEN >
    The reply comes once the hub has read and relayed everything every client had written
    before the request reached it (one select() with zero timeout over all client sockets,
    each readable one read until empty) and every receiver's send backlog is written out. On
    loopback TCP a send lands in the hub's receive buffer during the sender's send() call, so
    after `synced` every frame any node had sent sits in every receiver's socket, in order.
    TOKEN: 1-32 characters [A-Za-z0-9_.-]. If a receiver's backlog cannot be written out within
    SYNC_FLUSH_MAX_S (a client that stopped reading), the reply is `< error sync TOKEN backlog >`.

Design points:
- Loopback only by default; any other bind needs --allow-remote and prints a warning.
- A slow or dead client never stalls the others: writes are non-blocking and each client's
  kernel+asyncio send buffer is bounded; past the bound its frames are dropped and counted.
- python-can's client compares each handshake reply with `< ok >` exactly, so a frame arriving
  in the same TCP read would break its `Bus()`: frames for a client are held back for
  JOIN_HOLD_S after it enters raw mode, then flushed in order.
- A malformed command gets `< error ... >` and is counted; it never takes the hub down.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

from ..runtime.timing import apply_realtime_priority

DEFAULT_PORT = 29536
JOIN_HOLD_S = 0.1  # [s] hold-back after rawmode, see module doc
MAX_COMMAND_BYTES = 256  # longest legal command is about 70 bytes
MAX_PENDING_BYTES = 4 * 1024 * 1024  # per-client send backlog before drops (~80k frames)
SYNC_FLUSH_MAX_S = 5.0  # [s] a barrier waits at most this long for receivers' backlogs
SYNC_POLL_S = 0.0005  # [s] re-check interval while a backlog is being written out
SYNC_READ_BYTES = 256 * 1024  # one read while draining a socket for a barrier
SYNC_MAX_READS = 64  # per socket and barrier: bounds a barrier against a flooding client
_CHANNEL_OK = frozenset(b"abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


@dataclass
class HubStats:
    frames_in: int = 0
    frames_out: int = 0
    dropped: int = 0
    malformed: int = 0
    clients_total: int = 0
    syncs: int = 0
    sync_errors: int = 0


@dataclass
class _Held:
    chunks: list = field(default_factory=list)
    frames: int = 0


class _ClientProtocol(asyncio.Protocol):
    def __init__(self, hub: "Hub"):
        self.hub = hub
        self.transport: asyncio.Transport | None = None
        self.peer = "?"
        self.channel: bytes | None = None
        self.raw = False
        self.ready_at = 0.0
        self.held: _Held | None = None
        self.buffer = b""
        self.frames_sent = 0  # frames this client sent to the bus
        self.dropped = 0  # frames meant for this client that its backlog could not take
        self.closed = False
        self._fd: int | None = None

    # --- asyncio callbacks -------------------------------------------------------------------
    def connection_made(self, transport):
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if sock is not None:
            self._fd = sock.fileno()
        self.peer = str(transport.get_extra_info("peername"))
        self.hub.stats.clients_total += 1
        transport.write(b"< hi >")

    def connection_lost(self, exc):
        self.closed = True
        self.hub.leave(self)

    def data_received(self, data: bytes):
        buf = self.buffer + data if self.buffer else data
        out = []
        pos = 0
        n = len(buf)
        while pos < n:
            lt = buf.find(b"<", pos)
            if lt < 0:
                if buf[pos:].strip():
                    self._error(b"no command start")
                pos = n
                break
            if lt > pos and buf[pos:lt].strip():
                self._error(b"garbage between commands")
            gt = buf.find(b">", lt)
            if gt < 0:
                if n - lt > MAX_COMMAND_BYTES:
                    self._error(b"command too long")
                    pos = n
                else:
                    pos = lt
                break
            self._command(buf[lt + 1:gt], out)
            if out and out[-1] is _SYNC:
                # a barrier: what this client sent before it goes out first, then the barrier
                out.pop()
                token = out.pop()
                self._relay(out)
                out = []
                self.hub.sync(self, token)
            pos = gt + 1
        self.buffer = buf[pos:] if pos < n else b""
        self._relay(out)

    def _relay(self, out: list) -> None:
        if out and self.channel is not None:
            self.frames_sent += len(out)
            self.hub.relay(self, out)

    def read_now(self) -> bool:
        """Read what the socket holds now, without waiting (a barrier's drain); False at EOF or error."""
        if self.closed or self._fd is None:
            return False
        for _ in range(SYNC_MAX_READS):
            try:
                data = os.read(self._fd, SYNC_READ_BYTES)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                return False  # asyncio sees the error on its own read and closes the transport
            if not data:
                return False  # EOF: asyncio sees it too, on its next read
            self.data_received(data)
            if len(data) < SYNC_READ_BYTES:
                return True
        return True

    def backlog(self) -> bool:
        """Frames for this client not yet handed to its socket (held after joining, or buffered)."""
        if self.closed or self.transport is None or self.transport.is_closing():
            return False
        return self.held is not None or self.transport.get_write_buffer_size() > 0

    # --- protocol ------------------------------------------------------------------------------
    def _error(self, what: bytes) -> None:
        self.hub.stats.malformed += 1
        if self.transport is not None and not self.closed:
            self.transport.write(b"< error " + what + b" >")

    def _command(self, body: bytes, out: list) -> None:
        tokens = body.split()
        if not tokens:
            self._error(b"empty command")
            return
        verb = tokens[0]
        if verb == b"send":
            frame = self._parse_send(tokens)
            if frame is not None:
                out.append(frame)
        elif verb == b"open":
            if len(tokens) != 2 or not (0 < len(tokens[1]) <= 16) or not set(tokens[1]) <= _CHANNEL_OK:
                self._error(b"usage: open CHANNEL")
            elif self.channel is not None:
                self._error(b"channel already open")
            else:
                self.hub.join(self, tokens[1])
                self.transport.write(b"< ok >")
        elif verb == b"rawmode":
            if self.channel is None:
                self._error(b"open a channel first")
            else:
                self.raw = True
                self.ready_at = time.monotonic() + JOIN_HOLD_S
                self.transport.write(b"< ok >")
        elif verb == b"bcmmode":
            self.raw = False
            self.transport.write(b"< ok >")
        elif verb == b"echo":
            self.transport.write(b"< echo >")
        elif verb == b"sync":
            if len(tokens) != 2 or not (0 < len(tokens[1]) <= 32) or not set(tokens[1]) <= _CHANNEL_OK:
                self._error(b"usage: sync TOKEN")
            else:
                out.append(tokens[1])
                out.append(_SYNC)
        else:
            self._error(b"unknown command")

    def _parse_send(self, tokens: list) -> tuple | None:
        """(id token, data hex) of a `send`, or None after an error reply."""
        if self.channel is None:
            self._error(b"open a channel first")
            return None
        if len(tokens) < 3:
            self._error(b"usage: send ID DLC BYTES")
            return None
        id_token = tokens[1]
        try:
            can_id = int(id_token, 16)
            dlc = int(tokens[2], 16)
            data = bytes(int(t, 16) for t in tokens[3:])
        except ValueError:
            self._error(b"frame fields must be hex")
            return None
        extended = len(id_token) != 3  # socketcand's rule, which python-can follows
        if (not extended and can_id > 0x7FF) or can_id > 0x1FFFFFFF or not 0 <= dlc <= 8 \
                or len(data) != dlc:
            self._error(b"bad frame: id range, dlc 0..8, dlc must match the byte count")
            return None
        return (b"%08X" % can_id if extended else b"%03X" % can_id), data.hex().upper().encode()

    # --- delivery ------------------------------------------------------------------------------
    def deliver(self, payload: bytes, frames: int, now: float) -> None:
        if self.closed or not self.raw:
            return
        # Still held, or the flush is due but its timer has not run yet: asyncio runs this
        # iteration's I/O callbacks before its due timers, so a frame written directly here would
        # overtake the held ones (a receiver then sees its counters jump back, a WRONG_SEQUENCE).
        if now < self.ready_at or self.held is not None:
            if self.held is None:
                self.held = _Held()
                self.hub.loop.call_later(self.ready_at - now, self._flush_held)
            self.held.chunks.append(payload)
            self.held.frames += frames
            return
        self._write(payload, frames)

    def _flush_held(self) -> None:
        held, self.held = self.held, None
        if held is not None and not self.closed:
            self._write(b"".join(held.chunks), held.frames)

    def _write(self, payload: bytes, frames: int) -> None:
        if self.transport.get_write_buffer_size() > MAX_PENDING_BYTES:
            self.dropped += frames
            self.hub.stats.dropped += frames
            return
        self.transport.write(payload)
        self.hub.stats.frames_out += frames


_SYNC = object()  # marker in a command batch: a barrier request follows the frames before it


class Hub:
    def __init__(self, loop: asyncio.AbstractEventLoop | None = None):
        self.loop = loop
        self.channels: dict[bytes, list[_ClientProtocol]] = {}
        self.stats = HubStats()
        self.servers: list[asyncio.base_events.Server] = []
        self.addresses: list[tuple[str, int]] = []
        self._draining = False
        self._again = False
        self._syncs: list[tuple[_ClientProtocol, bytes, float]] = []  # waiting for backlogs
        self._sync_check: asyncio.TimerHandle | None = None

    # --- barrier ----------------------------------------------------------------------------------
    def sync(self, requester: _ClientProtocol, token: bytes) -> None:
        """`< sync TOKEN >`: drain every readable client socket now, then answer once flushed."""
        self._syncs.append((requester, token, time.monotonic() + SYNC_FLUSH_MAX_S))
        if self._draining:
            self._again = True  # requested by a client being drained: one more pass covers it
            return
        self._draining = True
        try:
            self._again = True
            for _ in range(8):  # bounded: barriers that keep coming in are answered all the same
                if not self._again:
                    break
                self._again = False
                self._drain(requester)
        finally:
            self._draining = False
        self._answer_syncs()

    def _members(self) -> list[_ClientProtocol]:
        return [c for members in self.channels.values() for c in members]

    def _drain(self, requester: _ClientProtocol) -> None:
        # The requester is inside its own data_received (not re-entrant); whatever it wrote
        # after the barrier is later than the barrier anyway.
        clients = {c._fd: c for c in self._members() if c is not requester and c._fd is not None and not c.closed}
        if not clients:
            return
        try:
            readable, _, _ = select.select(list(clients), [], [], 0)
        except (OSError, ValueError):
            return
        for fd in readable:
            clients[fd].read_now()

    def _answer_syncs(self) -> None:
        self._sync_check = None
        if not self._syncs:
            return
        now = time.monotonic()
        pending = any(c.backlog() for c in self._members())
        waiting = []
        for requester, token, give_up in self._syncs:
            if requester.closed or requester.transport is None:
                continue
            if not pending:
                self.stats.syncs += 1
                requester.transport.write(b"< synced " + token + b" >")
            elif now >= give_up:
                self.stats.sync_errors += 1
                requester.transport.write(b"< error sync " + token + b" backlog >")
            else:
                waiting.append((requester, token, give_up))
        self._syncs = waiting
        if waiting and self._sync_check is None and self.loop is not None:
            self._sync_check = self.loop.call_later(SYNC_POLL_S, self._answer_syncs)

    def join(self, client: _ClientProtocol, channel: bytes) -> None:
        client.channel = channel
        self.channels.setdefault(channel, []).append(client)

    def leave(self, client: _ClientProtocol) -> None:
        members = self.channels.get(client.channel) if client.channel is not None else None
        if members and client in members:
            members.remove(client)
        if client.dropped:
            print(f"lap-vcan: client {client.peer} left after {client.dropped} dropped frames",
                  file=sys.stderr, flush=True)

    def relay(self, sender: _ClientProtocol, frames: list) -> None:
        self.stats.frames_in += len(frames)
        timestamp = b"%.6f" % time.time()
        payload = b"".join(b"< frame %s %s %s >" % (i, timestamp, d) for i, d in frames)
        now = time.monotonic()
        for client in self.channels.get(sender.channel, ()):
            if client is not sender:
                client.deliver(payload, len(frames), now)

    async def start(self, host: str | list[str], port: int) -> None:
        self.loop = asyncio.get_running_loop()
        hosts = [host] if isinstance(host, str) else host
        for h in hosts:
            server = await self.loop.create_server(lambda: _ClientProtocol(self), h, port,
                                                   reuse_address=True)
            self.servers.append(server)
            for sock in server.sockets:
                self.addresses.append(sock.getsockname()[:2])
            port = self.addresses[0][1]  # port 0: every host on the same, first-picked port

    async def close(self) -> None:
        for server in self.servers:
            server.close()
        for members in list(self.channels.values()):
            for client in list(members):
                if client.transport is not None:
                    client.transport.close()
        for server in self.servers:
            await server.wait_closed()


def _loopback_hosts() -> list[str]:
    hosts = ["127.0.0.1"]
    if socket.has_ipv6:
        try:
            with socket.socket(socket.AF_INET6, socket.SOCK_STREAM) as probe:
                probe.bind(("::1", 0))
            hosts.append("::1")
        except OSError:
            pass
    return hosts


class HubThread:
    """The hub on a background thread, for in-process tests and tools."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1"):
        self.hub = Hub()
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._host, self._requested_port = host, port
        self._thread = threading.Thread(target=self._run, name="lap-vcan", daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("lap-vcan hub thread did not start")
        self.port = self.hub.addresses[0][1]

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self.hub.start(self._host, self._requested_port))
        self._ready.set()
        self._loop.run_forever()

    def spec(self, channel: str = "vcan0") -> str:
        return f"socketcand://127.0.0.1:{self.port}/{channel}"

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self.hub.close(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


async def _serve(args) -> int:
    hub = Hub()
    hosts = [args.host] if args.host else _loopback_hosts()
    await hub.start(hosts if args.port != 0 else hosts[:1], args.port)
    listening = ", ".join(f"[{h}]:{p}" if ":" in h else f"{h}:{p}" for h, p in hub.addresses)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    # Before the "listening" line: a supervisor may signal as soon as it has read it.
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    priority = apply_realtime_priority(args.rt_priority)
    print(f"lap-vcan: listening on {listening} (socketcand raw mode)"
          + (f", {priority}" if args.rt_priority else ""), flush=True)

    async def report() -> None:
        last = (time.monotonic(), hub.stats.frames_in, hub.stats.frames_out)
        while True:
            await asyncio.sleep(args.stats_interval)
            now = (time.monotonic(), hub.stats.frames_in, hub.stats.frames_out)
            dt = now[0] - last[0]
            clients = sum(len(m) for m in hub.channels.values())
            print(f"lap-vcan: {(now[1] - last[1]) / dt:8.0f} frames/s in, "
                  f"{(now[2] - last[2]) / dt:8.0f} out, {hub.stats.dropped} dropped, "
                  f"{hub.stats.malformed} malformed, {clients} clients", file=sys.stderr, flush=True)
            last = now

    reporter = loop.create_task(report()) if args.stats else None
    await stop.wait()
    if reporter is not None:
        reporter.cancel()
    await hub.close()
    s = hub.stats
    print(f"lap-vcan: stopped; {s.frames_in} frames in, {s.frames_out} out, {s.dropped} dropped, "
          f"{s.malformed} malformed commands, {s.clients_total} clients served, {s.syncs} syncs", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lap-vcan",
        description="Loopback CAN hub speaking the socketcand protocol. Clients: python-can "
                    "can.Bus(interface='socketcand', host='127.0.0.1', port=PORT, channel='vcan0'), "
                    "or any lap-vehicle tool with --can socketcand://127.0.0.1:PORT/vcan0.")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"TCP port (default {DEFAULT_PORT}; 0 picks a free one and prints it)")
    parser.add_argument("--host", default=None,
                        help="address to bind (default: 127.0.0.1 and ::1 only)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="permit a --host that is not loopback (the bus has no authentication)")
    parser.add_argument("--stats", action="store_true", help="print frames/s and drops every interval")
    parser.add_argument("--stats-interval", type=float, default=1.0, help="[s] (default 1)")
    parser.add_argument("--rt-priority", type=int, default=0, metavar="N",
                        help="run the hub under SCHED_FIFO N (1-99; 0 = normal, the default). A real "
                             "bus delivers a frame when it is sent; on a loaded machine a normal-priority "
                             "hub relays (and time-stamps) it whenever it is scheduled next")
    args = parser.parse_args(argv)
    if not 0 <= args.rt_priority <= 99:
        parser.error(f"--rt-priority {args.rt_priority}: expected 0 (off) to 99")
    if args.host and args.host not in ("127.0.0.1", "::1", "localhost") \
            and not args.host.startswith("127."):
        if not args.allow_remote:
            parser.error(f"--host {args.host} is not loopback; add --allow-remote if you mean it")
        print(f"lap-vcan: WARNING: binding {args.host}: anyone who can reach it can drive the bus",
              file=sys.stderr, flush=True)
    try:
        return asyncio.run(_serve(args))
    except OSError as exc:
        print(f"lap-vcan: cannot listen on port {args.port}: {exc.strerror or exc}. "
              "Is another hub running? Pick another --port.", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

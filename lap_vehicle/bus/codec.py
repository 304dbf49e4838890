"""Encode and decode frames by message and signal name, with E2E protection.

- `Encoder` owns the transmit side: it fills COUNTER (per message, wrapping) and CRC itself.
- `Decoder` owns the receive side: every frame gets an `E2EStatus`; values are decoded only for
  frames whose length and CRC are good; a frame from the bus never raises.
- `FreshnessMonitor` marks a message stale after k x its DBC cycle time, on an injectable clock.

Split as opendbc splits packer and parser: the packer owns counter and checksum, the parser never
applies a frame that fails them.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import can

from .dbc import COUNTER_SIGNAL, CRC_SIGNAL, MessageSpec, load_database, message_specs
from .e2e import COUNTER_MODULO, E2EStatus, classify_counter, frame_crc

# The saturating per-message error count rises by one per faulty frame and falls by one per good
# frame (panda's wrong-counter count). At the ceiling the message is "faulted" until good frames
# bring it down again.
ERROR_COUNT_MAX = 5
DEFAULT_STALE_FACTOR = 3.0


class Encoder:
    """Transmit side: one alive counter per message."""

    def __init__(self, dbc_file: str | None = None):
        self._database = load_database(dbc_file)
        self._specs = message_specs(dbc_file)
        self._messages = {m.name: m for m in self._database.messages}
        self._counters = {name: 0 for name in self._specs}

    def spec(self, name: str) -> MessageSpec:
        return self._specs[name]

    def encode(self, name: str, values: Mapping[str, float], *, clamp: bool = False) -> bytes:
        """Payload bytes for `name`; COUNTER and CRC are filled in here, never by the caller.

        `values` must hold every other signal. With `clamp`, values are clipped to the DBC range
        (the control loop uses this so a wild setpoint becomes a saturated one, not an exception);
        without it an out-of-range value raises, which is what tests and tools want.
        """
        message = self._messages.get(name)
        if message is None:
            raise KeyError(f"unknown message {name!r}; the DBC defines {sorted(self._messages)}")
        spec = self._specs[name]
        signals = dict(values)
        if spec.protected:
            if CRC_SIGNAL in signals or COUNTER_SIGNAL in signals:
                raise ValueError(f"{name}: CRC and COUNTER are filled by the encoder, not the caller")
            signals[CRC_SIGNAL] = 0
            signals[COUNTER_SIGNAL] = self._counters[name]
        missing = [s for s in spec.signal_names if s not in signals]
        if missing:
            raise KeyError(f"{name}: missing signals {missing}")
        if clamp:
            for signal in message.signals:
                value = signals[signal.name]
                if signal.minimum is not None and value < signal.minimum:
                    signals[signal.name] = signal.minimum
                elif signal.maximum is not None and value > signal.maximum:
                    signals[signal.name] = signal.maximum
        payload = bytearray(message.encode(signals, strict=True))
        if spec.protected:
            payload[0] = frame_crc(spec.data_id, payload)
            self._counters[name] = (self._counters[name] + 1) % COUNTER_MODULO
        return bytes(payload)

    def message(self, name: str, values: Mapping[str, float], *, clamp: bool = False,
                timestamp: float = 0.0) -> can.Message:
        """A python-can Message ready for `bus.send()`."""
        data = self.encode(name, values, clamp=clamp)  # raises first for an unknown name
        return can.Message(arbitration_id=self._specs[name].frame_id, data=data,
                           is_extended_id=False, timestamp=timestamp)


@dataclass
class MessageHealth:
    """Receive statistics of one message."""

    counts: dict[E2EStatus, int] = field(default_factory=lambda: {s: 0 for s in E2EStatus})
    error_count: int = 0  # saturating, 0..ERROR_COUNT_MAX
    last_counter: int | None = None

    @property
    def faulted(self) -> bool:
        return self.error_count >= ERROR_COUNT_MAX


@dataclass(frozen=True)
class Decoded:
    status: E2EStatus
    arbitration_id: int
    name: str | None = None
    values: dict[str, float] | None = None  # None unless length and CRC were good
    counter: int | None = None

    @property
    def usable(self) -> bool:
        return self.status.usable


def compile_unpacker(message) -> Callable[[bytes], dict] | None:
    """`payload -> {signal: value}` for a DBC message, equal to cantools' `message.decode(payload,
    decode_choices=False, scaling=True)` (the same values, of the same types: an identity-scaled
    signal an int, a scaled one `raw * scale + offset`), or None where this fast path does not
    apply (a big-endian, float or multiplexed signal: the caller keeps cantools for it).

    Why: the receive thread decodes about 1,000 frames a second while holding the GIL that the
    planning thread needs; cantools' general path (bitstruct, then a conversion object per signal)
    costs about 3 us a frame, these shifts and masks on one int about half of that
    (`benchmarks/bench_decode.py` on a crowded run's frames).
    `tests/bus/test_codec.py` holds it to cantools on random payloads of every message."""
    fields = []
    for signal in message.signals:
        if signal.byte_order != "little_endian" or signal.is_float or signal.is_multiplexer \
                or signal.multiplexer_ids:
            return None
        # the conversion cantools itself applies: identity (the raw int), or scale and offset as
        # it holds them (ints for an integer scale and offset, so the value stays an int)
        conversion = getattr(signal.conversion, "_conversion", signal.conversion)  # choices wrap it
        identity = type(conversion).__name__ == "IdentityConversion"
        scale, offset = (1, 0) if identity else (conversion.scale, conversion.offset)
        fields.append((signal.name, signal.start, (1 << signal.length) - 1,
                       (1 << (signal.length - 1)) if signal.is_signed else 0, 1 << signal.length,
                       identity, scale, offset))
    fields = tuple(fields)
    from_bytes = int.from_bytes

    def unpack(payload: bytes) -> dict:
        bits = from_bytes(payload, "little")
        values = {}
        for name, start, mask, sign_bit, span, identity, scale, offset in fields:
            raw = (bits >> start) & mask
            if sign_bit and raw & sign_bit:
                raw -= span
            values[name] = raw if identity else raw * scale + offset
        return values

    return unpack


class Decoder:
    """Receive side. `decode()` classifies and decodes one frame and never raises."""

    def __init__(self, dbc_file: str | None = None, freshness: "FreshnessMonitor | None" = None):
        self._database = load_database(dbc_file)
        self._specs = message_specs(dbc_file)
        self._by_id = {m.frame_id: m for m in self._database.messages if not m.is_extended_frame}
        self._spec_by_id = {spec.frame_id: spec for spec in self._specs.values()}
        self._unpack = {}
        for frame_id, message in self._by_id.items():
            # cantools' own decode where the fast path does not apply (compile_unpacker)
            self._unpack[frame_id] = compile_unpacker(message) or \
                (lambda payload, m=message: m.decode(payload, decode_choices=False, scaling=True))
        self.health = {name: MessageHealth() for name in self._specs}
        self.unknown_id_count = 0
        self.freshness = freshness

    def decode_message(self, msg: can.Message) -> Decoded:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            # Our contract is data frames with 11-bit IDs only: anything else is foreign.
            self.unknown_id_count += 1
            return Decoded(E2EStatus.UNKNOWN_ID, msg.arbitration_id)
        return self.decode(msg.arbitration_id, msg.data, timestamp=msg.timestamp)

    def decode(self, arbitration_id: int, data: bytes | bytearray,
               timestamp: float | None = None) -> Decoded:
        message = self._by_id.get(arbitration_id)
        if message is None:
            self.unknown_id_count += 1
            return Decoded(E2EStatus.UNKNOWN_ID, arbitration_id)
        spec = self._spec_by_id[arbitration_id]
        health = self.health[spec.name]
        if len(data) != spec.length:
            return self._fault(health, E2EStatus.BAD_LENGTH, spec)
        if spec.protected and frame_crc(spec.data_id, data) != data[0]:
            return self._fault(health, E2EStatus.BAD_CRC, spec)
        try:
            values = self._unpack[arbitration_id](bytes(data))
        except Exception:  # noqa: BLE001 - a frame from the bus must never raise
            return self._fault(health, E2EStatus.BAD_LENGTH, spec)
        counter = None
        status = E2EStatus.OK
        if spec.protected:
            counter = int(values[COUNTER_SIGNAL])
            status = classify_counter(health.last_counter, counter, spec.max_delta_counter)
            if status is not E2EStatus.REPEATED:
                # Re-synchronise on the newest counter, so one bad jump costs one frame.
                health.last_counter = counter
        health.counts[status] += 1
        if status.usable:
            health.error_count = max(0, health.error_count - 1)
            if self.freshness is not None:
                self.freshness.mark(spec.name, timestamp)
        else:
            health.error_count = min(ERROR_COUNT_MAX, health.error_count + 1)
        return Decoded(status, arbitration_id, spec.name, values, counter)

    @staticmethod
    def _fault(health: MessageHealth, status: E2EStatus, spec: MessageSpec) -> Decoded:
        health.counts[status] += 1
        health.error_count = min(ERROR_COUNT_MAX, health.error_count + 1)
        return Decoded(status, spec.frame_id, spec.name)

    def summary(self) -> dict[str, dict[str, int]]:
        """Non-zero status counts per message, for reports."""
        out = {}
        for name, health in self.health.items():
            counts = {s.value: n for s, n in health.counts.items() if n}
            if counts:
                out[name] = {**counts, "error_count": health.error_count}
        if self.unknown_id_count:
            out["_unknown_ids"] = {"count": self.unknown_id_count}
        return out


class FreshnessMonitor:
    """Marks a message stale after `factor` x its cycle time without a usable frame.

    The clock is injectable (`clock()` returns seconds, monotonic) so tests are deterministic.
    A message never received is stale.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic,
                 factor: float = DEFAULT_STALE_FACTOR, dbc_file: str | None = None,
                 timeouts_s: Mapping[str, float] | None = None):
        self._clock = clock
        specs = message_specs(dbc_file)
        self.timeout_s = {name: factor * spec.cycle_time_s for name, spec in specs.items()
                          if spec.cycle_time_s > 0}
        if timeouts_s:
            self.timeout_s.update(timeouts_s)
        self._last_seen: dict[str, float] = {}

    def mark(self, name: str, timestamp: float | None = None) -> None:
        """Record a usable frame. The receive time is the monitor's clock, not the frame's."""
        self._last_seen[name] = self._clock()

    def age(self, name: str) -> float:
        """Seconds since the last usable frame; infinity if none yet."""
        seen = self._last_seen.get(name)
        return float("inf") if seen is None else self._clock() - seen

    def is_stale(self, name: str) -> bool:
        return self.age(name) > self.timeout_s[name]

    def stale(self, names=None) -> list[str]:
        names = self.timeout_s if names is None else names
        return [name for name in names if self.is_stale(name)]


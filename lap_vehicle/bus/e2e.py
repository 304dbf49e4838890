"""End-to-end protection in the style of AUTOSAR E2E profile 1/2.

CRC: CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected; check value 0x4B for
b"123456789"), computed over the 16-bit data ID (low byte, then high byte) followed by payload
bytes 1..n-1. Byte 0 holds the CRC. The data ID is never sent: it makes a frame from one message
fail the CRC if it shows up under another message's ID.

Counter: 4-bit alive counter, 0..15, wrapping. The receiver classifies each frame by the
counter delta to the last accepted frame.
"""
from __future__ import annotations

import enum

COUNTER_MODULO = 16
_POLY = 0x1D


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc8_j1850(data: bytes | bytearray | memoryview, crc: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 of `data` (init 0xFF, xorout 0xFF)."""
    table = _TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


def frame_crc(data_id: int, payload: bytes | bytearray | memoryview) -> int:
    """The CRC byte for a frame: over the data ID and payload bytes 1..n-1 (byte 0 is the CRC)."""
    table = _TABLE
    crc = table[0xFF ^ (data_id & 0xFF)]
    crc = table[crc ^ ((data_id >> 8) & 0xFF)]
    for byte in payload[1:]:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


class E2EStatus(enum.Enum):
    OK = "ok"
    OK_SOME_LOST = "ok_some_lost"  # counter jumped by 2..max_delta: frames were lost, data is good
    REPEATED = "repeated"  # same counter as the last accepted frame: no new data
    WRONG_SEQUENCE = "wrong_sequence"  # counter jumped too far (or went back): not applied
    BAD_CRC = "bad_crc"
    BAD_LENGTH = "bad_length"
    UNKNOWN_ID = "unknown_id"

    @property
    def usable(self) -> bool:
        """Whether the frame's values may be applied."""
        return self in (E2EStatus.OK, E2EStatus.OK_SOME_LOST)


def classify_counter(last: int | None, new: int, max_delta: int) -> E2EStatus:
    """Counter check of a frame whose CRC and length are already good."""
    if last is None:
        return E2EStatus.OK
    delta = (new - last) % COUNTER_MODULO
    if delta == 0:
        return E2EStatus.REPEATED
    if delta == 1:
        return E2EStatus.OK
    if delta <= max_delta:
        return E2EStatus.OK_SOME_LOST
    return E2EStatus.WRONG_SEQUENCE

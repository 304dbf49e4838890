"""E2E-protected frames built from the DBC by name, for the ECU's tests and fuzz seeds.

Deliberately independent of the C code it checks: CRC and counter follow the rule in the DBC's
top comment, data IDs come from the DBC attribute ``E2EDataID``.
"""
from __future__ import annotations

import functools
import struct

import cantools

from firmware_sim.ecu.gen import DBC


@functools.lru_cache(maxsize=1)
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC))


def _table() -> list[int]:
    table = []
    for byte in range(256):
        c = byte
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return table


_CRC_TABLE = _table()


def crc8(data_id: int, payload: bytes) -> int:
    """CRC-8/SAE-J1850 over the data ID (low byte first) and the payload."""
    crc = 0xFF
    for byte in bytes((data_id & 0xFF, data_id >> 8)) + bytes(payload):
        crc = _CRC_TABLE[crc ^ byte]
    return crc ^ 0xFF


def data_id(name: str) -> int:
    return int(db().get_message_by_name(name).dbc.attributes["E2EDataID"].value)


def encode(name: str, signals: dict, counter: int, corrupt_crc: bool = False) -> bytes:
    """Encode `signals` (missing ones are 0) with the given alive counter and a valid CRC."""
    msg = db().get_message_by_name(name)
    values = {s.name: 0 for s in msg.signals}
    values.update(signals)
    values["COUNTER"] = counter & 0x0F
    values["CRC"] = 0
    data = bytearray(msg.encode(values, scaling=True, strict=False))
    data[0] = crc8(data_id(name), bytes(data[1:8]))
    if corrupt_crc:
        data[0] ^= 0xFF
    return bytes(data)


def check(name: str, data: bytes) -> bool:
    return crc8(data_id(name), bytes(data[1:8])) == data[0]


def decode(frame_id: int, data: bytes) -> tuple[str, dict]:
    msg = db().get_message_by_frame_id(frame_id)
    return msg.name, msg.decode(bytes(data), decode_choices=False)


def fuzz_seeds() -> list[bytes]:
    """Inputs in fuzz_rx.c's record format: an engage sequence, a spoofed interleave, a stop along a
    path, socketcand text, garbage."""
    cmd_id = db().get_message_by_name("PLANNER_COMMAND").frame_id
    hb_id = db().get_message_by_name("PLANNER_STATUS").frame_id

    def record(frame_id: int, data: bytes, advance_ms: int) -> bytes:
        # mode 0 record: u16 id, u8 flags, u8 dlc, 8 data bytes, u8 milliseconds to advance
        return struct.pack("<HBB", frame_id, 0, len(data)) + data.ljust(8, b"\0") + bytes([advance_ms])

    drive = {"ENGAGE_REQUEST": 1, "MODE": 1, "TARGET_ACCEL": 1.0, "TARGET_CURVATURE": 0.01}
    path_id = db().get_message_by_name("PLANNER_PATH").frame_id

    def engaged(path: dict | None = None) -> bytes:
        """240 ms of commands with heartbeats (and `path` with each heartbeat): the ECU engages."""
        out = b"\x00"
        for i in range(12):
            if i % 5 == 0:
                out += record(hb_id, encode("PLANNER_STATUS", {"STATE": 2}, i // 5), 0)
                if path is not None:
                    out += record(path_id, encode("PLANNER_PATH", path, i // 5), 0)
            out += record(cmd_id, encode("PLANNER_COMMAND", drive, i), 20)
        return out

    engage = engaged()
    spoof = engage + b"".join(record(cmd_id, encode("PLANNER_COMMAND", drive, c), 10) for c in (3, 9, 4, 10, 5))
    # engaged with a path, then the planner dead: the safe stop steers along the path (4 s of
    # unknown-ID records only advance the clock)
    turning = {"KNOT_SPACING": 10.0, **{f"CURVATURE_{i}": 0.01 for i in range(1, 5)}}
    path_stop = engaged(turning) + b"".join(record(0x7FF, b"", 100) for _ in range(40))
    text = b"\x01< hi >< ok >< frame 100 1700000000.000001 " + encode("PLANNER_COMMAND", drive, 1).hex().encode() \
        + b" >< frame 12345678 1.5 >< frame 7FF 0.0 00 >"
    return [engage, spoof, path_stop, text, b"\x00" + b"\xff" * 64]

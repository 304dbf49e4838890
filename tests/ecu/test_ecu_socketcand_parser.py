"""The socketcand element parser and send formatter of the TCP backend (pure C, via ctypes)."""
from __future__ import annotations

import ctypes
import random

import pytest

from ecu_harness import lib

SCD = {"NONE": 0, "HI": 1, "OK": 2, "ERROR": 3, "FRAME": 4, "OTHER": 5, "MALFORMED": 6}


class Frame(ctypes.Structure):
    _fields_ = [("id", ctypes.c_uint32), ("dlc", ctypes.c_uint8), ("flags", ctypes.c_uint8),
                ("data", ctypes.c_uint8 * 8)]


class Parser:
    def __init__(self):
        self.so = lib()
        self.so.scd_feed.restype = ctypes.c_int
        self.so.scd_feed.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t,
                                     ctypes.POINTER(ctypes.c_size_t), ctypes.POINTER(Frame)]
        self.buf = ctypes.create_string_buffer(512)
        self.so.scd_init(self.buf)

    def feed(self, chunk: bytes) -> list[tuple[int, tuple]]:
        out = []
        while chunk:
            used = ctypes.c_size_t()
            f = Frame()
            kind = self.so.scd_feed(self.buf, chunk, len(chunk), ctypes.byref(used), ctypes.byref(f))
            chunk = chunk[used.value:]
            if kind != SCD["NONE"]:
                out.append((kind, (f.id, f.dlc, f.flags, bytes(f.data[:f.dlc])) if kind == SCD["FRAME"] else None))
        return out


STREAM = (b"< hi >< ok >< ok >< frame 100 1700000000.123456 01020AFF00000000 >"
          b"< frame 12345678 1.5 >< frame 7FF 0.000001 AB >< error no such bus >")
EXPECTED = [(SCD["HI"], None), (SCD["OK"], None), (SCD["OK"], None),
            (SCD["FRAME"], (0x100, 8, 0, bytes([1, 2, 0x0A, 0xFF, 0, 0, 0, 0]))),
            (SCD["FRAME"], (0x12345678, 0, 1, b"")), (SCD["FRAME"], (0x7FF, 1, 0, b"\xab")),
            (SCD["ERROR"], None)]


def test_packed_elements_in_one_read():
    assert Parser().feed(STREAM) == EXPECTED


@pytest.mark.parametrize("seed", range(5))
def test_elements_split_across_reads(seed):
    rng = random.Random(seed)
    p = Parser()
    out, i = [], 0
    while i < len(STREAM):
        n = rng.randint(1, 7)
        out += p.feed(STREAM[i:i + n])
        i += n
    assert out == EXPECTED


@pytest.mark.parametrize("element", [b"< frame 1000 1.0 00 >", b"< frame 800 1.0 00 >", b"< frame 100 1.0 0 >",
                                     b"< frame 100 1.0 000102030405060708 >", b"< frame 100 x 00 >",
                                     b"< frame 10G 1.0 00 >", b"< frame 100 1.0 0Z >", b"< frame 100 >",
                                     b"< frame 100 1.0 00 extra >", b"< frame >"])
def test_malformed_frames_are_reported_not_delivered(element):
    assert Parser().feed(element) == [(SCD["MALFORMED"], None)]


def test_overlong_element_and_garbage_between_elements():
    p = Parser()
    out = p.feed(b"junk>>" + b"< " + b"A" * 2000 + b" >" + b"noise< ok >")
    assert out == [(SCD["MALFORMED"], None), (SCD["OK"], None)]


def test_unterminated_element_is_dropped_at_the_next_open():
    assert Parser().feed(b"< frame 100 1.0 00< ok >") == [(SCD["OK"], None)]


@pytest.mark.parametrize("frame,text", [
    ((0x100, 8, 0, [1, 2, 0xA, 0xFF, 0, 0, 0, 0]), b"< send 100 8 01 02 0A FF 00 00 00 00 >"),
    ((0x7, 0, 0, []), b"< send 007 0 >"),
    ((0x1ABCDEF0, 2, 1, [0xDE, 0xAD]), b"< send 1ABCDEF0 2 DE AD >"),
])
def test_send_format(frame, text):
    so = lib()
    so.scd_format_send.restype = ctypes.c_size_t
    so.scd_format_send.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.POINTER(Frame)]
    f = Frame(frame[0], frame[1], frame[2], (ctypes.c_uint8 * 8)(*frame[3]))
    out = ctypes.create_string_buffer(64)
    n = so.scd_format_send(out, 64, ctypes.byref(f))
    assert out.raw[:n] == text


def test_send_format_rejects_unsendable_frames():
    so = lib()
    so.scd_format_send.restype = ctypes.c_size_t
    so.scd_format_send.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.POINTER(Frame)]
    out = ctypes.create_string_buffer(64)
    assert so.scd_format_send(out, 64, ctypes.byref(Frame(0x800, 1, 0))) == 0  # not an 11-bit ID
    assert so.scd_format_send(out, 64, ctypes.byref(Frame(0x100, 9, 0))) == 0

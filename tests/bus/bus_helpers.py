"""Helpers shared by the bus tests."""
import time


def receive(bus, n, timeout=5.0):
    """Up to `n` frames from `bus`, waiting at most `timeout` seconds in all."""
    out, deadline = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(0.2)
        if msg is not None:
            out.append(msg)
    return out

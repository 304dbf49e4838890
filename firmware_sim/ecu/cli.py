"""lap-ecu: start the simulated vehicle ECU on a bus.

    lap-ecu --can socketcand://127.0.0.1:29536/vcan0 [--x 0 --y 0 --heading 0 --speed 0]
            [--fault-drop 0.1] [--fault-corrupt-crc 0.05] [--fault-freeze-counter]
            [--fault-delay-ms 30] [--fault-silent] [--fault-start 5] [--seed 1] [--lockstep]

Builds the C firmware if a source changed, then replaces this process with it (signals and the
exit code are the firmware's own).
"""
from __future__ import annotations

import argparse
import math
import os
import re
import sys

from firmware_sim.ecu import build

_IFACE = re.compile(r"^(socketcan:)?[A-Za-z0-9_.-]{1,15}$")
_SOCKETCAND = re.compile(r"^socketcand://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})/([^\s<>/]+)$")
SPEC_HELP = "vcan0 | can0 | socketcan:IFACE | socketcand://HOST:PORT/CHANNEL"


def check_spec(spec: str) -> str:
    """Return spec if lap-ecu can open it, else raise ValueError with one clear line."""
    m = _SOCKETCAND.match(spec)
    if m is not None:
        if not 0 < int(m.group(2)) < 65536:
            raise ValueError(f"bad --can spec {spec!r}: port must be 1..65535")
        return spec
    if _IFACE.match(spec) and "://" not in spec:
        return spec
    raise ValueError(f"bad --can spec {spec!r}: expected {SPEC_HELP}")


def _share(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError("must be a share between 0 and 1")
    return value


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError("must be a finite number")
    return value


def _nonneg(text: str) -> float:
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError("must be >= 0")
    return value


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lap-ecu", description="Simulated vehicle ECU (firmware-style C) on a CAN bus.")
    p.add_argument("--can", required=True, metavar="SPEC", help=SPEC_HELP)
    start = p.add_argument_group("initial state (so a scenario can place the ego)")
    start.add_argument("--x", type=_finite, default=0.0, help="[m] map frame (default 0)")
    start.add_argument("--y", type=_finite, default=0.0, help="[m] map frame (default 0)")
    start.add_argument("--heading", type=_finite, default=0.0, help="[rad] counter-clockwise from +x (default 0)")
    start.add_argument("--speed", type=_nonneg, default=0.0, help="[m/s] held in STANDBY (default 0)")
    start.add_argument("--curvature", type=_finite, default=0.0,
                       help="[1/m] path curvature, left positive, held in STANDBY (default 0; |k| <= 0.2)")
    faults = p.add_argument_group("TX fault injection (hardware-in-the-loop tests)")
    faults.add_argument("--fault-drop", type=_share, metavar="SHARE", help="drop this share of TX frames")
    faults.add_argument("--fault-corrupt-crc", type=_share, metavar="SHARE", help="send this share with a bad CRC")
    faults.add_argument("--fault-freeze-counter", action="store_true", help="alive counters never advance")
    faults.add_argument("--fault-delay-ms", type=_nonneg, metavar="MS", help="delay every TX frame (<= 500 ms)")
    faults.add_argument("--fault-silent", action="store_true", help="publish nothing")
    faults.add_argument("--fault-start", type=_nonneg, metavar="S", help="faults start this long after start-up")
    faults.add_argument("--seed", type=int, default=1, help="seed of the drop/corrupt draws (default 1)")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated time: read 'step N' lines on stdin, run N 10 ms periods, print the state")
    p.add_argument("--duration", type=_nonneg, metavar="S", help="exit after S seconds (real-time mode)")
    return p


def to_argv(args: argparse.Namespace) -> list[str]:
    argv = ["--can", args.can, "--x", repr(args.x), "--y", repr(args.y), "--heading", repr(args.heading),
            "--speed", repr(args.speed), "--curvature", repr(args.curvature), "--seed", str(args.seed)]
    for flag, value in (("--fault-drop", args.fault_drop), ("--fault-corrupt-crc", args.fault_corrupt_crc),
                        ("--fault-delay-ms", args.fault_delay_ms), ("--fault-start", args.fault_start),
                        ("--duration", args.duration)):
        if value is not None:
            argv += [flag, repr(value)]
    for flag, on in (("--fault-freeze-counter", args.fault_freeze_counter), ("--fault-silent", args.fault_silent),
                     ("--lockstep", args.lockstep)):
        if on:
            argv.append(flag)
    return argv


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    try:
        check_spec(args.can)
    except ValueError as exc:
        p.error(str(exc))
    if args.fault_delay_ms is not None and args.fault_delay_ms > 500:
        p.error("--fault-delay-ms must be <= 500 (the delay line holds 256 frames)")
    if not 0 <= args.seed < 2 ** 32:
        p.error("--seed must be 0..4294967295")
    try:
        binary = build.ensure("exe")
    except build.BuildError as exc:
        print(f"lap-ecu: error: {exc}", file=sys.stderr)
        return 1
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(str(binary), [str(binary), *to_argv(args)])
    return 0  # not reached: execv replaces the process


if __name__ == "__main__":
    sys.exit(main())

"""`lap-bus-demo`: the bus contract end to end on one virtual bus.

Starts the loopback hub (unless --can names a bus), publishes VEHICLE_STATE at 100 Hz and
EGO_POSE at 50 Hz from their DBC cycle times with E2E, injects a corrupted CRC and a repeated
counter once a second, receives everything on a listener thread with the E2E decoder and the
freshness monitor, logs the bus to a candump file and prints what the receiver saw.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from pathlib import Path

import can

from .codec import Decoder, Encoder, FreshnessMonitor
from .dbc import dbc_path, message_specs
from .e2e import E2EStatus
from .hub import JOIN_HOLD_S, HubThread
from .recorder import BusRecorder
from .transport import BusError, open_bus


def _publish(bus: can.BusABC, seconds: float, stop: threading.Event) -> dict[str, int]:
    """Vehicle-side sender on absolute deadlines; returns frames sent per message."""
    encoder = Encoder()
    specs = message_specs()
    period = {name: specs[name].cycle_time_s for name in ("VEHICLE_STATE", "EGO_POSE")}
    sent = {name: 0 for name in period}
    sent["injected_faults"] = 0
    start = time.monotonic()
    due = {name: start for name in period}
    speed = 10.0  # [m/s]
    while not stop.is_set():
        now = time.monotonic()
        t = now - start
        if t >= seconds:
            break
        for name, when in due.items():
            if now < when:
                continue
            if name == "VEHICLE_STATE":
                values = {"ENGAGED": 0, "STANDSTILL": 0, "FAULT": 0, "SPEED": speed,
                          "ACCEL": 0.0, "CURVATURE": 0.002}
            else:
                heading = 0.002 * speed * t
                values = {"X": math.sin(heading) / 0.002, "Y": (1 - math.cos(heading)) / 0.002,
                          "HEADING": math.atan2(math.sin(heading), math.cos(heading))}
            msg = encoder.message(name, values)
            bus.send(msg)
            sent[name] += 1
            if name == "EGO_POSE" and sent[name] % 50 == 25:
                # Once a second: the same frame again (REPEATED), then one with a flipped bit.
                bus.send(msg)
                corrupt = bytearray(msg.data)
                corrupt[4] ^= 0x10
                bus.send(can.Message(arbitration_id=msg.arbitration_id, data=corrupt,
                                     is_extended_id=False))
                sent["injected_faults"] += 2
            due[name] = when + period[name]  # absolute deadlines: no drift
        time.sleep(max(0.0, min(due.values()) - time.monotonic()))
    return sent


def run(spec: str | None, seconds: float, out_dir: Path) -> dict:
    hub = HubThread() if spec is None else None
    spec = hub.spec() if hub is not None else spec
    tx, rx = open_bus(spec), open_bus(spec)
    freshness = FreshnessMonitor()
    decoder = Decoder(freshness=freshness)
    rates: dict[str, list[float]] = {}

    class _Decode(can.Listener):
        def on_message_received(self, msg):
            decoded = decoder.decode_message(msg)
            if decoded.usable:
                rates.setdefault(decoded.name, []).append(time.monotonic())

    recorder = BusRecorder(rx, out_dir / "bus.log", extra_listeners=[_Decode()])
    time.sleep(JOIN_HOLD_S + 0.05)
    stop = threading.Event()
    sent = _publish(tx, seconds, stop)
    time.sleep(0.2)
    stale_after_stop = freshness.stale(["VEHICLE_STATE", "EGO_POSE"])  # > 3 cycles of silence
    recorder.stop()
    tx.shutdown()
    rx.shutdown()
    if hub is not None:
        hub.stop()
    summary = {"bus": spec, "seconds": seconds, "sent": sent, "logged_frames": recorder.count,
               "receiver": decoder.summary(), "stale_200ms_after_stop": stale_after_stop, "rates_hz": {}}
    for name, stamps in rates.items():
        if len(stamps) > 1:
            summary["rates_hz"][name] = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lap-bus-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--can", default=None,
                        help="bus spec (default: start a loopback hub in this process)")
    parser.add_argument("--seconds", type=float, default=3.0, help="[s] how long to publish")
    parser.add_argument("--out", type=Path, default=Path("reports/bus-demo"),
                        help="where bus.log and summary.json go")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        summary = run(args.can, args.seconds, args.out)
    except BusError as exc:
        print(f"lap-bus-demo: {exc}", file=sys.stderr)
        return 2
    specs = message_specs()
    print(f"lap-bus-demo on {summary['bus']} for {args.seconds:.1f} s")
    print(f"{'message':<16}{'sent':>6}{'ok':>6}{'repeated':>10}{'bad_crc':>9}{'rate Hz':>9}{'DBC Hz':>8}")
    for name in ("VEHICLE_STATE", "EGO_POSE"):
        seen = summary["receiver"].get(name, {})
        print(f"{name:<16}{summary['sent'][name]:>6}{seen.get(E2EStatus.OK.value, 0):>6}"
              f"{seen.get(E2EStatus.REPEATED.value, 0):>10}{seen.get(E2EStatus.BAD_CRC.value, 0):>9}"
              f"{summary['rates_hz'].get(name, 0.0):>9.1f}{1 / specs[name].cycle_time_s:>8.0f}")
    print(f"logged {summary['logged_frames']} frames to {args.out / 'bus.log'}; "
          f"decode it with: cantools decode {dbc_path()} < {args.out / 'bus.log'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

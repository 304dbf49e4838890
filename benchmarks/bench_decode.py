"""What the receive thread's own Python costs per frame: the E2E decode and the InputCache, in one process.

    python benchmarks/bench_decode.py BUS_LOG [--repeats 7] [--json FILE]

BUS_LOG is a `bus.log` of a `lap-rig` run. Every frame of it that the planner does not send
itself (what the runtime's receive filter lets in) goes, in its bus order, through the receive
side the way `lap-vehicle` runs it, in a tight loop with nothing else running, so the figures are
the receive thread's own CPU per frame without the bus, the hub or the GIL hand-offs
(`bench_receive.py` measures those). Two forms take turns `--repeats` times, each with a fresh
decoder and cache so the E2E counters run in sequence:
- `cantools`: cantools' general decode for every message, and the range check (finite, within
  the DBC's minimum and maximum) on every signal: the receive side up to session 31;
- `compiled` (as shipped since session 32): `codec.compile_unpacker`'s shifts and masks, and the
  range check only where a signal's raw field can leave its DBC range (`inputs._range_checks`).

Printed and in the JSON: per frame, the median over the repeats of the payload's unpacking into
values alone, of `Decoder.decode` (length, CRC, unpacking, counter) and of
`InputCache.on_messages_received` (decode, range check, the cache's update under its lock), the
frames of each message, and a check that both forms left the cache with the same values.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import can

from lap_vehicle.bus.dbc import load_database
from lap_vehicle.runtime import inputs as inputs_module
from lap_vehicle.runtime.inputs import InputCache


def _received_frames(log: str) -> list[can.Message]:
    own = {m.frame_id for m in load_database().messages if "PLANNER" in m.senders}
    return [m for m in can.LogReader(log) if not m.is_error_frame and m.arbitration_id not in own]


def _every_signal(message) -> tuple:
    return tuple((s.name, s.minimum, s.maximum) for s in message.signals)


def _cache(form: str) -> InputCache:
    cache = InputCache(clock=lambda: 0.0)
    if form == "cantools":
        for frame_id, message in cache.decoder._by_id.items():
            cache.decoder._unpack[frame_id] = \
                lambda payload, m=message: m.decode(payload, decode_choices=False, scaling=True)
        cache._range_checks = {m.name: _every_signal(m) for m in load_database().messages}
    return cache


def _per_frame_us(fn, frames: int) -> float:
    began = time.perf_counter()
    fn()
    return (time.perf_counter() - began) / frames * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bus_log")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    frames = _received_frames(args.bus_log)
    if not frames:
        ap.error(f"{args.bus_log}: no frame the planner receives (is it a lap-rig bus.log?)")
    forms = ("cantools", "compiled")
    unpack_us = {form: [] for form in forms}
    decode_us = {form: [] for form in forms}
    cache_us = {form: [] for form in forms}
    final = {}
    for _ in range(args.repeats):
        for form in forms:  # interleaved, so a drift of the host's speed falls on both
            cache = _cache(form)
            unpackers, payloads = cache.decoder._unpack, [(m.arbitration_id, bytes(m.data)) for m in frames]
            unpack_us[form].append(_per_frame_us(lambda: [unpackers[i](p) for i, p in payloads], len(frames)))
            decode = cache.decoder.decode_message
            decode_us[form].append(_per_frame_us(lambda: [decode(m) for m in frames], len(frames)))
            cache = _cache(form)
            cache_us[form].append(_per_frame_us(lambda: cache.on_messages_received(frames), len(frames)))
            final[form] = ({name: latest.values for name, latest in cache._latest.items()},
                           dict(cache.rejected_out_of_range))
    same = final["cantools"] == final["compiled"]
    counts: dict[str, int] = {}
    by_id = {m.frame_id: m.name for m in load_database().messages}
    for m in frames:
        name = by_id.get(m.arbitration_id, f"0x{m.arbitration_id:x}")
        counts[name] = counts.get(name, 0) + 1
    result = {"bus_log": args.bus_log, "frames": len(frames), "repeats": args.repeats,
              "frames_by_message": counts, "same_cache_contents": same,
              "rejected_out_of_range": {form: final[form][1] for form in forms},
              "range_checked_signals": {
                  "cantools": sum(len(_every_signal(m)) for m in load_database().messages),
                  "compiled": sum(len(inputs_module._range_checks(m)) for m in load_database().messages)},
              "per_frame_us": {form: {"unpack": statistics.median(unpack_us[form]),
                                      "decode": statistics.median(decode_us[form]),
                                      "input_cache": statistics.median(cache_us[form])} for form in forms}}
    print(f"{len(frames)} frames received from {args.bus_log}, {args.repeats} repeats; "
          f"same cache contents: {same}")
    for form in forms:
        figures = result["per_frame_us"][form]
        print(f"  {form:9s} payload to values {figures['unpack']:5.2f} us; Decoder.decode {figures['decode']:5.2f} us a frame; "
              f"InputCache.on_messages_received {figures['input_cache']:5.2f} us a frame")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())

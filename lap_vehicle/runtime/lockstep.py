"""Lock-step driving of the runtime: simulated time from a master, no threads, no wall clock.

`lap-vehicle --lockstep` reads one command per stdin line and answers on stdout (flushed):

    tick T_US    ->  done T_US      move to simulated time T_US (integer microseconds, never
                                    backwards): drain the bus with zero-timeout `recv` into the
                                    InputCache (the Notifier's path: E2E and range checks, receive
                                    time = T), then run what is due at T: the setpoint stream's
                                    20 ms tick, then the 100 ms planning step (same periods as real
                                    time, `timing.py`; the first tick is the first deadline of both)
    quit / EOF   ->  (exit)         stop; the watchdog report is written as in real time
    anything else -> error: ...     the line is ignored

A master first makes sure every frame meant for this tick is in the socket (the hub's barrier,
`< sync TOKEN >`, or SocketCAN, which delivers synchronously), then sends `tick`, then waits for
`done`: by then every frame this tick sent (PLANNER_COMMAND, PLANNER_STATUS) has been handed to
the bus. With the same frames in, the same frames come out: a run is reproducible.

The watchdog measures on the simulated clock, on which work takes no time; `WallTimer` keeps the
wall-clock inference and cycle times next to it for the report.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, TextIO

import numpy as np

from .timing import CONTROL_PERIOD_S, PLANNING_PERIOD_S, FakeClock

CONTROL_PERIOD_US = round(CONTROL_PERIOD_S * 1e6)
PLANNING_PERIOD_US = round(PLANNING_PERIOD_S * 1e6)
MAX_FRAMES_PER_TICK = 100_000  # bounds one drain against a node that floods the bus


class LockstepError(ValueError):
    """A command the driver cannot follow (bad syntax, time going backwards)."""


@dataclass
class WallTimer:
    """Wraps the planner: wall-clock seconds per inference (the simulated clock sees none)."""

    plan: Callable
    inference_s: list[float] = field(default_factory=list)

    def __call__(self, features):
        t = time.perf_counter()
        try:
            return self.plan(features)
        finally:
            self.inference_s.append(time.perf_counter() - t)


def _ms_stats(values_s: list[float]) -> dict[str, float]:
    if not values_s:
        return {k: float("nan") for k in ("p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms")}
    ms = np.asarray(values_s) * 1e3
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {"p50_ms": float(p50), "p90_ms": float(p90), "p99_ms": float(p99), "max_ms": float(ms.max()),
            "mean_ms": float(ms.mean())}


class LockstepDriver:
    """One runtime (inputs, setpoint stream, planning loop) on a FakeClock, moved by `tick`."""

    def __init__(self, bus, clock: FakeClock, listeners: Iterable, stream, loop, timer: WallTimer | None = None):
        self.bus = bus
        self.clock = clock
        self.listeners = list(listeners)
        self.stream = stream
        self.loop = loop
        self.timer = timer
        self.now_us: int | None = None
        self.next_tick_us: int | None = None
        self.next_plan_us: int | None = None
        self.ticks = 0
        self.frames_in = 0
        self.cycle_wall_s: list[float] = []

    def drain(self) -> int:
        """Everything the bus holds now, at the current simulated time; returns the frame count."""
        n = 0
        while n < MAX_FRAMES_PER_TICK:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                break
            for listener in self.listeners:
                listener.on_message_received(msg)
            n += 1
        self.frames_in += n
        return n

    def tick(self, t_us: int) -> int:
        """Move to simulated time t_us, take in the bus, run what is due; returns frames drained."""
        if self.now_us is not None and t_us < self.now_us:
            raise LockstepError(f"tick {t_us} goes back in time (now {self.now_us})")
        self.now_us = t_us
        self.clock.sleep_until(t_us / 1e6)
        n = self.drain() if self.bus is not None else 0
        if self.next_tick_us is None:
            self.next_tick_us = self.next_plan_us = t_us
        # Both due at the same instant: the stream samples the plan it has, then the loop plans
        # (in real time the new plan is still being computed at that tick, too). As in replay.
        while min(self.next_tick_us, self.next_plan_us) <= t_us:
            if self.next_tick_us <= self.next_plan_us:
                self.stream.tick()
                self.next_tick_us += CONTROL_PERIOD_US
            else:
                t = time.perf_counter()
                self.loop.step()
                self.cycle_wall_s.append(time.perf_counter() - t)
                self.next_plan_us += PLANNING_PERIOD_US
        self.ticks += 1
        return n

    def handle(self, line: str) -> str | None:
        """One command line; the reply line, or None for quit."""
        words = line.split()
        if not words:
            raise LockstepError("empty line: expected 'tick T_US' or 'quit'")
        if words[0] == "quit" and len(words) == 1:
            return None
        if words[0] == "tick" and len(words) == 2:
            try:
                t_us = int(words[1])
            except ValueError:
                raise LockstepError(f"tick needs integer microseconds, got {words[1]!r}") from None
            if t_us < 0:
                raise LockstepError("tick needs T_US >= 0")
            self.tick(t_us)
            return f"done {t_us}"
        raise LockstepError(f"expected 'tick T_US' or 'quit', got {line.strip()[:60]!r}")

    def serve(self, stdin: TextIO, stdout: TextIO, on_tick: Callable[[float], bool] | None = None) -> str:
        """Follow commands until quit or EOF (or `on_tick` returns False); returns why it ended."""
        for line in stdin:
            try:
                reply = self.handle(line)
            except LockstepError as exc:
                stdout.write(f"error: {exc}\n")
                stdout.flush()
                continue
            if reply is None:
                return "quit"
            stdout.write(reply + "\n")
            stdout.flush()
            if on_tick is not None and not on_tick(self.clock.now()):
                return "duration"
        return "eof"

    def report(self) -> dict:
        """The lock-step part of the watchdog report."""
        return {"mode": "lock-step",
                "clock": "simulated: stage times, cycle times and deadline misses are measured on the "
                         "lock-step clock, on which work takes no time; wall_* are the real costs",
                "ticks": self.ticks, "simulated_s": (self.now_us or 0) / 1e6, "frames_in": self.frames_in,
                "wall_inference": _ms_stats(self.timer.inference_s if self.timer else []),
                "wall_cycle": _ms_stats(self.cycle_wall_s),
                "wall_over_budget": None if self.loop is None else
                sum(1 for s in self.cycle_wall_s if s > self.loop.config.budget_s)}

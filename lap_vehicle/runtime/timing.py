"""Periods, clocks and deadline scheduling (openpilot's Ratekeeper, with an injectable clock).

Every period of the runtime is a named constant here. Loops schedule on absolute deadlines
(start + k * period), never `sleep(dt)`, so work time does not accumulate as drift; an overrun
skips to the next future deadline and is counted.
"""
from __future__ import annotations

import gc
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple, Protocol

PLANNING_PERIOD_S = 0.1  # [s] 10 Hz planning cycle
CONTROL_PERIOD_S = 0.02  # [s] 50 Hz setpoint stream (PLANNER_COMMAND cycle time)
HEARTBEAT_PERIOD_S = 0.1  # [s] 10 Hz PLANNER_STATUS


class Clock(Protocol):
    def now(self) -> float:
        """Monotonic seconds."""

    def sleep_until(self, deadline: float) -> None:
        """Return at or after `deadline` (monotonic seconds)."""


class MonotonicClock:
    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)


class ThreadTimes(NamedTuple):
    """One thread's scheduler accounting so far (ThreadTimesReader); `since` gives an interval's."""
    cpu: float  # [s] CPU time the thread ran (host steal is not in it: paravirt steal accounting)
    queued: float  # [s] time it was runnable but waited on a run queue: another task had its CPU
    slices: float  # times it was put on a CPU: each wake-up from a sleep (a GIL wait, a lock) and
    # each return after a preemption

    def since(self, earlier: "ThreadTimes") -> "ThreadTimes":
        return ThreadTimes(self.cpu - earlier.cpu, self.queued - earlier.queued, self.slices - earlier.slices)


NO_THREAD_TIMES = ThreadTimes(math.nan, math.nan, math.nan)  # a clock with no thread (FakeClock runs)


class ThreadTimesReader:
    """The scheduler's accounting of the thread that first calls it.

    Where a cycle's wall time went besides computing: `queued` is time on a run queue (another
    task ran on the thread's CPU), and `slices` counts the thread's wake-ups, so a stage whose
    wall time exceeds its CPU time with no queueing and extra slices slept (the GIL, held by
    another thread of this process), and one with neither lost its CPU to the host (steal, see
    HostStealReader). `cpu` is `time.thread_time()` (the kernel brings the running thread's time up
    to date for it; schedstat's own figure lags up to a scheduler tick); `queued` and `slices`
    come from /proc/thread-self/schedstat (Linux, CONFIG_SCHED_INFO), read with one pread on a
    descriptor opened by the first call, so it follows that thread whoever reads it later. Where
    the file is missing they are nan. About 3 us a reading.
    """

    PATH = "/proc/thread-self/schedstat"

    def __init__(self, path: str = PATH):
        self._path = path
        self._fd: int | None = None
        self._available = True

    def __call__(self) -> ThreadTimes:
        cpu = time.thread_time()
        if self._fd is None and self._available:
            try:
                self._fd = os.open(self._path, os.O_RDONLY)
            except OSError:  # not Linux, or no schedstats: CPU time only
                self._available = False
        if self._fd is None:
            return ThreadTimes(cpu, math.nan, math.nan)
        try:
            _, queued_ns, slices = os.pread(self._fd, 128, 0).split()[:3]
            return ThreadTimes(cpu, int(queued_ns) / 1e9, float(slices))
        except (OSError, ValueError):  # a format this reader does not know: say nothing, not wrong
            return ThreadTimes(cpu, math.nan, math.nan)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class HostStealReader:
    """[s] the time the hypervisor ran something else while `cpus` wanted to run, so far
    (/proc/stat's steal column, summed over `cpus`). Its unit is the kernel's USER_HZ tick
    (10 ms on Linux), so one cycle reads 0 or a multiple of 10 ms: an attribution of single
    misses, exact only summed over many. nan with no CPUs (an unpinned thread: whose steal?) or no
    /proc/stat. About 10 us a reading.
    """

    PATH = "/proc/stat"

    def __init__(self, cpus, path: str = PATH):
        self._names = {f"cpu{int(c)}".encode() for c in cpus}
        self._tick_s = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01
        self._fd: int | None = None
        if self._names:
            try:
                self._fd = os.open(path, os.O_RDONLY)
            except OSError:
                self._fd = None

    def __call__(self) -> float:
        if self._fd is None:
            return math.nan
        try:
            text = os.pread(self._fd, 1 << 16, 0)
            # "cpuN user nice system idle iowait irq softirq steal ...": steal is the 8th number
            ticks = sum(int(fields[8]) for fields in (line.split() for line in text.splitlines())
                        if fields and fields[0] in self._names)
        except (OSError, ValueError, IndexError):
            return math.nan
        return ticks * self._tick_s


class GcMonitor:
    """Time spent in Python's cyclic garbage collector, per generation and per thread.

    A collection holds the GIL for its whole length, in whichever thread's allocation set it off:
    in the planning thread it is CPU time of the stage that allocated, in another thread it is
    time the planning thread waits (*blocked*). A full (generation 2) collection walks every
    object that survived since startup's `gc.freeze()`. Installed as a `gc.callbacks` hook; the
    call gives the total so far [s].
    """

    def __init__(self, clock=time.perf_counter):
        self._clock = clock
        self.count = [0, 0, 0]
        self.total_s = [0.0, 0.0, 0.0]
        self.max_s = [0.0, 0.0, 0.0]
        self.by_thread: dict[str, float] = {}  # [s]
        self._started: dict[int, float] = {}
        self.settles = 0
        self.settle_total_s = 0.0  # [s]
        self.settle_max_s = 0.0  # [s]

    def install(self) -> "GcMonitor":
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)
        return self

    def uninstall(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        now = self._clock()
        ident = threading.get_ident()
        if phase == "start":
            self._started[ident] = now
            return
        began = self._started.pop(ident, None)
        if began is None:
            return
        generation, took = int(info.get("generation", 2)), now - began
        self.count[generation] += 1
        self.total_s[generation] += took
        self.max_s[generation] = max(self.max_s[generation], took)
        name = threading.current_thread().name
        self.by_thread[name] = self.by_thread.get(name, 0.0) + took

    def __call__(self) -> float:
        return sum(self.total_s)

    def settle(self) -> float:
        """After a cycle's plan is out: collect what is not frozen (this cycle's allocations, and
        their cyclic garbage) and freeze what survived, so no later collection walks it again. A full collection then
        only ever meets the survivors of one cycle, instead of everything since startup (35 ms
        after 30 s of a crowded scene, in whichever thread set it off, holding the GIL). Objects
        frozen so still go when their last reference does; a reference cycle among them that
        becomes garbage later is never collected (`cyclic_garbage_at_exit` counts those). [s] taken."""
        began = self._clock()
        gc.collect()  # every generation, but only what is not frozen: this cycle's and little else
        gc.freeze()
        took = self._clock() - began
        self.settles += 1
        self.settle_total_s += took
        self.settle_max_s = max(self.settle_max_s, took)
        return took

    def cyclic_garbage(self) -> dict:
        """Objects in reference cycles that were garbage, found by one full collection of
        everything, frozen or not (at exit: what settling left uncollected), and their most
        common types: where a cycle is made that only the collector can free."""
        gc.unfreeze()
        gc.set_debug(gc.DEBUG_SAVEALL)
        try:
            found = gc.collect()
            types: dict[str, int] = {}
            for obj in gc.garbage:
                name = f"{type(obj).__module__}.{type(obj).__qualname__}"
                if type(obj).__name__ in ("function", "frame", "code"):
                    code = getattr(obj, "__code__", None) or getattr(obj, "f_code", None) or obj
                    name += f" {code.co_qualname if hasattr(code, 'co_qualname') else code.co_name}" \
                            f" ({code.co_filename.rsplit('/', 2)[-1]})"
                types[name] = types.get(name, 0) + 1
        finally:
            gc.set_debug(0)
            gc.garbage.clear()
        return {"objects": found, "top_types": dict(sorted(types.items(), key=lambda kv: -kv[1])[:12])}

    def report(self) -> dict:
        return {"collections": {f"gen{g}": {"n": self.count[g], "total_ms": round(self.total_s[g] * 1e3, 2),
                                            "max_ms": round(self.max_s[g] * 1e3, 2)} for g in range(3)},
                "by_thread_ms": {name: round(s * 1e3, 2) for name, s in sorted(self.by_thread.items())},
                "settle": {"n": self.settles, "total_ms": round(self.settle_total_s * 1e3, 2),
                           "max_ms": round(self.settle_max_s * 1e3, 2)},
                "thresholds": list(gc.get_threshold()), "frozen_objects": gc.get_freeze_count()}


def thread_cpu_report(pid: int | str = "self") -> dict[str, dict]:
    """Every thread of this process (Python's by their names, the rest, torch's and the C transmit
    thread among them, by kernel name and id) with its CPU time, run-queue time and slices so far:
    which thread the planning thread shares the GIL and the CPUs with, and how much. {} off Linux."""
    names = {t.native_id: t.name for t in threading.enumerate() if getattr(t, "native_id", None)}
    report = {}
    try:
        tids = sorted(os.listdir(f"/proc/{pid}/task"), key=int)
    except OSError:
        return {}
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                cpu_ns, queued_ns, slices = f.read().split()[:3]
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                comm = f.read().strip()
        except (OSError, ValueError):
            continue  # it ended meanwhile
        name = names.get(int(tid), f"{comm}:{tid}")
        report[name] = {"cpu_s": round(int(cpu_ns) / 1e9, 3), "queued_s": round(int(queued_ns) / 1e9, 3),
                        "slices": int(slices)}
    return report


class FakeClock:
    """Lock-step clock for tests and simulation: time moves only when told to.

    `sleep_until` jumps straight to the deadline, so a loop under a FakeClock runs as fast as the
    CPU allows and is deterministic. Thread-safe, so a test can advance it from another thread.
    """

    def __init__(self, start: float = 1000.0):
        self._now = start
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._now

    def advance(self, seconds: float) -> None:
        with self._lock:
            self._now += seconds

    def sleep_until(self, deadline: float) -> None:
        with self._lock:
            if deadline > self._now:
                self._now = deadline


@dataclass(frozen=True)
class Tick:
    index: int  # cycle number since start, counting skipped ones
    deadline: float  # [s] the deadline this cycle was scheduled for
    lag: float  # [s] how late the cycle started
    skipped: int  # deadlines passed over since the previous tick (overruns)


class DeadlineScheduler:
    """Yields one Tick per period on absolute deadlines."""

    def __init__(self, period: float, clock: Clock, start: float | None = None):
        if period <= 0:
            raise ValueError("period must be positive")
        self.period = period
        self.clock = clock
        self._start = clock.now() if start is None else start
        self._index = 0
        self.skipped_total = 0

    def next_deadline(self) -> float:
        """[s] the deadline the next `wait()` sleeps until (a later one if that has passed)."""
        return self._start + self._index * self.period

    def wait(self, lead: float = 0.0) -> Tick:
        """Sleep until `lead` [s] before the next deadline (0: the deadline itself) and return its
        Tick; `lag` is measured from the wake-up time asked for. Overruns skip as without a lead."""
        deadline = self._start + self._index * self.period
        now = self.clock.now()
        skipped = 0
        if now > deadline + self.period:
            # Overran by more than a period: skip to the next deadline still in the future.
            skipped = int(math.floor((now - deadline) / self.period))
            self._index += skipped
            deadline = self._start + self._index * self.period
            self.skipped_total += skipped
        self.clock.sleep_until(deadline - lead)
        tick = Tick(self._index, deadline, max(0.0, self.clock.now() - (deadline - lead)), skipped)
        self._index += 1
        return tick


class DelayHistogram:
    """Counts of small delays [s] in `bin_s`-wide bins up to `top_s`, the rest in one overflow bin.

    Memory stays bounded over a run of any length (a vehicle runs for hours at 50 Hz), two runs'
    counts add up exactly (`merge`), and a percentile comes out as the upper edge of its bin, so
    it never reads better than the samples were. The largest sample is kept exactly.
    """

    def __init__(self, bin_s: float = 50e-6, top_s: float = 0.02):
        if bin_s <= 0 or top_s <= bin_s:
            raise ValueError("DelayHistogram: need 0 < bin_s < top_s")
        self.bin_s = bin_s
        self.bins = int(math.ceil(top_s / bin_s))
        self.counts = [0] * (self.bins + 1)  # the last one: at or over top_s
        self.n = 0
        self.max_s = 0.0

    def add(self, delay_s: float) -> None:
        delay_s = max(delay_s, 0.0)
        self.counts[min(int(delay_s / self.bin_s), self.bins)] += 1
        self.n += 1
        self.max_s = max(self.max_s, delay_s)

    def merge(self, other: "DelayHistogram") -> None:
        if (other.bin_s, other.bins) != (self.bin_s, self.bins):
            raise ValueError("DelayHistogram.merge: the bins differ")
        self.counts = [a + b for a, b in zip(self.counts, other.counts)]
        self.n += other.n
        self.max_s = max(self.max_s, other.max_s)

    def percentile_s(self, q: float) -> float:
        """[s] the upper edge of the bin holding the q-th percentile (max_s past the last bin)."""
        if self.n == 0:
            return float("nan")
        rank = max(1, math.ceil(q / 100.0 * self.n))
        seen = 0
        for index, count in enumerate(self.counts):
            seen += count
            if seen >= rank:
                return self.max_s if index == self.bins else min((index + 1) * self.bin_s, self.max_s)
        return self.max_s

    def to_dict(self) -> dict:
        """For a report: n, p50 / p99 / max [ms], and the non-empty bins (index: count) to merge."""
        return {"n": self.n, "p50_ms": round(self.percentile_s(50) * 1e3, 3) if self.n else None,
                "p99_ms": round(self.percentile_s(99) * 1e3, 3) if self.n else None,
                "max_ms": round(self.max_s * 1e3, 3), "bin_ms": self.bin_s * 1e3,
                "top_ms": self.bins * self.bin_s * 1e3, "bins": {str(i): c for i, c in enumerate(self.counts) if c}}

    @classmethod
    def from_dict(cls, data: dict) -> "DelayHistogram":
        histogram = cls(data["bin_ms"] / 1e3, data["top_ms"] / 1e3)
        for index, count in data["bins"].items():
            histogram.counts[int(index)] += int(count)
        histogram.n = int(data["n"])
        histogram.max_s = float(data["max_ms"]) / 1e3
        return histogram


def apply_realtime_priority(priority: int) -> str:
    """Put the calling thread under SCHED_FIFO at `priority` (1..99); 0 leaves it as it is.

    On Linux a thread is its own task, so pid 0 means this thread only: the 20 ms setpoint thread
    then preempts the rig's other processes (hub, ECU, world) when its deadline comes, as a control
    task would on the vehicle's computer. Needs CAP_SYS_NICE; without it the thread runs at normal
    priority and the returned status says so (the run goes on: the ECU's own timeout is the safety
    net, the priority only narrows jitter). Linux's RT throttling (sched_rt_runtime_us) still
    reserves CPU for everything else should the thread ever spin.
    """
    if priority <= 0:
        return "off"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (AttributeError, OSError) as exc:  # not Linux, or not permitted
        return f"not granted ({exc}); normal priority"
    return f"SCHED_FIFO {int(priority)}"


def split_cpus(planner_cpus, current, possible=None) -> tuple[frozenset[int], frozenset[int]]:
    """(CPUs for the planning thread, CPUs for everything else).

    The planning thread gets `planner_cpus`, which must be among the machine's `possible` CPUs
    (default: `current`); every other thread gets the `current` mask without them, so nothing
    else of this process runs on the planner's cores (a vehicle computer isolates its planner the
    same way, with a cpuset; a bench that started us on the other CPUs already, as lap-rig does,
    passes its mask as `current`). With nothing left (one CPU), the rest is `current`: nothing can
    be isolated then, and the caller says so. Raises ValueError naming what is wrong.
    """
    current = frozenset(int(c) for c in current)
    possible = current if possible is None else frozenset(int(c) for c in possible)
    planner = frozenset(int(c) for c in planner_cpus)
    if not planner:
        raise ValueError("no CPU given for the planning thread")
    missing = planner - possible
    if missing:
        raise ValueError(f"CPU(s) {sorted(missing)} are not available to this process "
                         f"(available: {sorted(possible)})")
    return planner, (current - planner) or current


def auto_planner_cpus(allowed) -> frozenset[int]:
    """The CPU a bench isolates for the planner by default: the highest-numbered one, since low
    CPUs take most device interrupts; none on a single-CPU machine (nothing to isolate)."""
    allowed = sorted(int(c) for c in allowed)
    return frozenset(allowed[-1:]) if len(allowed) >= 2 else frozenset()


def parse_cpu_list(text: str) -> frozenset[int]:
    """'3', '2,3' or '2-3' → {2, 3}; '' or 'none' → {}. ValueError names the bad part."""
    text = text.strip().lower()
    if text in ("", "none"):
        return frozenset()
    cpus: set[int] = set()
    for part in text.split(","):
        low, _, high = part.strip().partition("-")
        try:
            first, last = int(low), int(high or low)
        except ValueError:
            raise ValueError(f"{part!r}: expected a CPU number or a range such as 2-3") from None
        if first < 0 or last < first:
            raise ValueError(f"{part!r}: expected CPU numbers >= 0, low to high")
        cpus.update(range(first, last + 1))
    return frozenset(cpus)


def apply_cpu_affinity(cpus) -> str:
    """Restrict the calling thread to `cpus` (Linux: pid 0 is this thread only; threads it starts
    later inherit the mask). Returns what it got, as `apply_realtime_priority` does."""
    cpus = sorted(int(c) for c in cpus)
    try:
        os.sched_setaffinity(0, cpus)
        granted = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError) as exc:  # not Linux, or a CPU outside this process's cpuset
        return f"not granted ({exc}); any CPU"
    return "CPUs " + ",".join(str(c) for c in granted)

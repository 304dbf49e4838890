"""Latency watchdog: every planning cycle, per stage, against the budget.

The loop hands over one `CycleRecord` per cycle (stage durations measured on its clock); the
watchdog counts deadline misses and the longest run of consecutive misses, and writes the report
below. A vehicle drives for hours at 10 Hz (36,000 cycles an hour), so what it keeps does not grow
with the drive, except one float per cycle for the timeline figure:
- each record's figures go, as it comes, into a fixed-size histogram per distribution the report
  gives (`_Histogram`: log-spaced bins 0.1 % wide, so a percentile reads at most 0.1 % above the
  exact nearest-rank one, never below it; max and mean are exact). Up to session 33 it kept every
  record, 1.9 kB each (68 MB an hour), and a report's percentiles over them cost 17 ms at an hour
  of driving and grew with it. The running loop writes report.json only where a cycle's slack
  holds twice the last write's cost, and a 100 ms cycle leaves 40-70 ms, so by that arithmetic
  it would have stopped writing after one to two hours (not observed: no run here is that long;
  `benchmarks/bench_watchdog_history.py`, docs/performance.md);
- the last RECENT_RECORDS records whole (`recent`, for the console line), and the first
  MAX_OVERRUN_RECORDS deadline misses whole (the report's `overruns`).

A cycle can end without a fresh plan for three reasons, kept apart because they have different
fixes: it overran the budget (a *deadline miss*, the only timing figure), the model gave no usable
output, or the smoother found no trajectory within the limits for the plan (a *rejected plan*).
`longest_miss_streak` counts consecutive cycles without a fresh plan, whatever the cause: that is
what the loop's safe-stop rule sees.

- `report.json`: {"cycles", "deadline_misses", "rejected_plans", "miss_causes": {CAUSE: n},
  "longest_miss_streak", "budget_ms",
  "stages": {NAME: {"p50_ms", "p90_ms", "p99_ms", "p99_9_ms", "max_ms", "mean_ms"}},
  "waits": {"cycle", "queued", "steal", "blocked": {percentiles}, "slices": {...},
            "stages": {NAME: {percentiles of the stage's wall - CPU time}}},
  "overruns": [{"index", "total_ms", "cpu_ms", "waited_ms", "queued_ms", "steal_ms", "blocked_ms",
                "slices", "waited_in", "stages_ms", "stages_cpu_ms", "stages_queued_ms",
                "stages_slices", "outcome"}],
  "overrun_attribution": {"waited": n, "work": n, "unknown": n, "work_slowed": n,
                          "waited_queued": n, "waited_steal": n, "waited_blocked": n}, ...}
  Each deadline miss is kept whole (the first MAX_OVERRUN_RECORDS of them), so a miss can be
  attributed: the planning thread's own CPU time in the cycle (`cpu_ms`) against its wall time.
  *waited*: the thread's work fit the budget (cpu <= budget) and the overrun was time it did not
  compute. *work*: the thread itself computed for longer than the budget (a long stage, or a slow
  one: shared caches and the host's clock speed still show here). *unknown*: no CPU clock. The
  CPU time is the planning thread's alone, so the split holds for `torch_threads = 1` (the
  default): with more intra-op threads their work is not in it and a miss reads as *waited*.
  *work_slowed* (a part of *work*): the cycle's inference took more than SLOWED_FACTOR x its
  median CPU time over the run. Inference does nearly the same arithmetic every cycle (the
  trailing-padding cut makes it follow the scene's occupancy, at most about 1.6x between an empty
  and a full scene), so its CPU time measures the CPU's speed: such a miss is the machine running
  slower (a busy host, a throttled clock), not more work.
  Where a waited miss's time went (`waited_in`, and the waited_* counts, by its largest part;
  timing.ThreadTimesReader): *queued*, runnable on a run queue while another task had the
  thread's CPU; *steal*, the hypervisor ran something else (with paravirt steal accounting, as on
  this project's VMs, steal is neither CPU time nor queueing; /proc/stat counts it in 10 ms
  ticks); *blocked*, the rest: the thread slept, on the GIL held by another thread of this
  process (the bus receive thread) or on a lock. Per stage, `stages_cpu_ms` against `stages_ms`
  says in which stage it happened.
- `memory`: the process's resident memory now, at the first cycle, 5 min later and at its
  peak, and its growth per hour since the 5 min reading (`_memory`).
- `report.html` with two PNGs (matplotlib): a histogram of cycle time and a timeline of cycle
  time against the budget.

No timing is asserted anywhere in tests: budgets live here and in the benchmarks.
"""
from __future__ import annotations

import base64
import html
import io
import json
import math
import os
import resource
from array import array
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

STAGES = ("input_age", "tracking", "features", "inference", "inference_cpu", "selection", "smoothing", "transmit")
# Deadline misses kept in full in the report; at 10 Hz the first 200 are 20 s of missing, and a
# loop that misses more than that has a problem the first ones already show.
MAX_OVERRUN_RECORDS = 200
# A work miss whose inference used more than this many times the run's median inference CPU time
# is counted as the machine's (`work_slowed`). A heuristic, not a proof: in the 18 runs without
# steal or misses of 2026-12-20 (loop-s20.json) inference's p99 CPU time was 1.04-2.1x its median,
# while the work misses of the slowed run after them (loop-s20b.json) ran at 0.9-9x, 2.7x at the median.
SLOWED_FACTOR = 2.0
# Records kept whole, the newest: the console line's window (10 s at 10 Hz).
RECENT_RECORDS = 100
MEMORY_SETTLE_S = 300.0  # [s] of loop clock after the first cycle before memory growth is measured


@dataclass
class CycleRecord:
    index: int
    start: float  # [s] monotonic time the cycle started
    stages: dict[str, float]  # [s] per stage; input_age is the age of the newest input used
    total: float  # [s] cycle wall time, start to plan handed to the setpoint stream
    missed: bool  # no fresh plan went out this cycle (see `cause`)
    end_to_end_age: float = float("nan")  # [s] oldest input age when the plan went out
    outcome: str = "planned"  # planned / reused / safe_stop / idle
    cause: str = ""  # why it missed: MISS_OVERRUN, MISS_MODEL_ERROR or "smoother <status>: <limits>"
    cpu: float = float("nan")  # [s] the planning thread's own CPU time in the cycle (nan: not measured)
    queued: float = float("nan")  # [s] of the rest, time it was runnable on a run queue (another task had its CPU)
    slices: float = float("nan")  # times it was put on a CPU in the cycle (wake-ups and returns from preemption)
    steal: float = float("nan")  # [s] host steal on the planning thread's CPU in the cycle (10 ms ticks)
    stage_times: dict = field(default_factory=dict)  # stage name -> timing.ThreadTimes in that stage

    @property
    def blocked(self) -> float:
        """[s] the time the thread neither computed, nor queued, nor lost to the host's steal: it
        slept, on the GIL or a lock (nan if a part is unknown; steal's 10 ms ticks can make the
        remainder negative, so it is floored at 0)."""
        rest = self.total - self.cpu - self.queued - self.steal
        return max(0.0, rest) if math.isfinite(rest) else math.nan


MISS_OVERRUN = "overrun"  # the cycle took longer than the budget: a deadline miss
MISS_MODEL_ERROR = "model error"  # the planner raised or returned a non-finite/ill-shaped output


def waited_split_text(attribution: dict) -> str:
    """The waited misses by where their wait went (the overrun attribution's waited_* counts), as
    the HTML report, `lap-bench loop` and the HIL tests' reasons say it."""
    return (f"by the largest part of the wait: {attribution.get('waited_queued', 0)} on a run queue, "
            f"{attribution.get('waited_steal', 0)} host steal, {attribution.get('waited_blocked', 0)} "
            f"blocked on the GIL or a lock")


def resident_mb() -> float:
    """[MB] this process's resident memory now (Linux's /proc/self/statm; nan where it is missing)."""
    try:
        with open("/proc/self/statm", "rb") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return math.nan


def _where_it_waited(record: CycleRecord) -> str | None:
    """For a miss that waited: the largest part of its wait, "queued" (another task had the CPU),
    "steal" (the host had it) or "blocked" (the thread slept: the GIL, held by another thread of
    this process, or a lock); None where the readings are missing."""
    parts = {"queued": record.queued, "steal": record.steal, "blocked": record.blocked}
    if not all(math.isfinite(v) for v in parts.values()):
        return None
    return max(parts, key=parts.get)


PERCENTILES = (50, 90, 99, 99.9)  # the report's, with max and mean


def _percentiles(values_s: np.ndarray) -> dict[str, float]:
    """The report's figures [ms] of a list of values [s], exactly: the definition `_Histogram`
    reads to within its bin (nearest-rank percentiles, numpy's "inverted_cdf")."""
    if values_s.size == 0:
        return {k: float("nan") for k in ("p50_ms", "p90_ms", "p99_ms", "p99_9_ms", "max_ms", "mean_ms")}
    ms = values_s * 1e3
    p50, p90, p99, p999 = np.percentile(ms, PERCENTILES, method="inverted_cdf")
    return {"p50_ms": float(p50), "p90_ms": float(p90), "p99_ms": float(p99),
            "p99_9_ms": float(p999), "max_ms": float(ms.max()), "mean_ms": float(ms.mean())}


class _Histogram:
    """Counts of values [s] in log-spaced bins, each BIN_RATIO times as wide as the last, from
    FLOOR_S to CEILING_S, with one bin below (zero and negative values too: a wait's two clocks
    can disagree by a microsecond) and one above. Its size and a percentile's cost are fixed
    however long the drive (20,700 bins, 166 kB; a report's 30-odd of them take about 1 ms).

    A percentile is the upper edge of the bin that holds the exact nearest-rank one, capped at the
    largest value: it never reads better than the values were, and at most 0.1 % worse (0.06 ms at
    the 60 ms budget). Max and mean are kept exactly."""

    FLOOR_S = 1e-6  # [s] below: one bin, read as at most 1 us
    CEILING_S = 1e3  # [s] above: one bin, read as the max
    BIN_RATIO = 1.001
    _SCALE = 1.0 / math.log(BIN_RATIO)
    BINS = math.ceil(math.log(CEILING_S / FLOOR_S) * _SCALE)
    # [s] each bin's upper edge; the last bin's is the max (inf here, capped at it)
    _EDGES = np.concatenate([FLOOR_S * BIN_RATIO ** np.arange(BINS + 1), [np.inf]])

    def __init__(self):
        # a machine-int array, not numpy's: one count added from Python is 30 % cheaper (a record
        # adds about 35), and numpy reads it in place (`np.frombuffer`) at a report
        self.counts = array("q", bytes(8 * (self.BINS + 2)))
        self.n = 0
        self.not_a_number = 0  # values given as nan, not counted
        self.sum = 0.0  # [s]
        self.max = -math.inf  # [s]

    def add(self, value: float) -> None:
        if value < self.FLOOR_S:
            index = 0
        elif value < self.CEILING_S:
            index = min(int(math.log(value / self.FLOOR_S) * self._SCALE) + 1, self.BINS)
        elif value >= self.CEILING_S:  # infinity too
            index = self.BINS + 1
        else:  # nan: no value to count; a stage the clock could not time must not stop the loop
            self.not_a_number += 1
            return
        self.counts[index] += 1
        self.n += 1
        self.sum += value
        if value > self.max:
            self.max = value

    def values_at(self, quantiles: tuple[float, ...]) -> np.ndarray:
        """[s] the values at percentiles `quantiles` (0-100), as the class docstring says."""
        ranks = np.maximum(1, np.ceil(np.asarray(quantiles) / 100.0 * self.n))
        bins = np.searchsorted(np.cumsum(np.frombuffer(self.counts, dtype=np.int64)), ranks)  # the first bin whose count reaches the rank
        return np.minimum(self._EDGES[bins], self.max)

    def report_ms(self) -> dict[str, float]:
        """The report's figures [ms]; nan without values."""
        if self.n == 0:
            return _percentiles(np.empty(0))
        p50, p90, p99, p999 = self.values_at(PERCENTILES) * 1e3
        return {"p50_ms": float(p50), "p90_ms": float(p90), "p99_ms": float(p99),
                "p99_9_ms": float(p999), "max_ms": self.max * 1e3, "mean_ms": self.sum / self.n * 1e3}


class _Counts:
    """Exact counts of a whole-number value (a cycle's slices: a few hundred values at most)."""

    def __init__(self):
        self.counts: dict[float, int] = {}
        self.n = 0

    def add(self, value: float) -> None:
        self.counts[value] = self.counts.get(value, 0) + 1
        self.n += 1

    def report(self) -> dict[str, float]:
        """p50, p99 (nearest rank) and max; empty without values."""
        if self.n == 0:
            return {}
        values = sorted(self.counts)
        cumulative = np.cumsum([self.counts[v] for v in values])
        at = lambda q: float(values[int(np.searchsorted(cumulative, max(1, math.ceil(q / 100.0 * self.n))))])
        return {"p50": at(50), "p99": at(99), "max": float(values[-1])}


class _Series:
    """An append-only float array that doubles its storage when full: `values` is a view of
    what was appended, in order."""

    def __init__(self, capacity: int = 1024):
        self._data = np.empty(capacity)
        self._size = 0

    def append(self, value: float) -> None:
        if self._size == self._data.size:
            self._data = np.concatenate([self._data, np.empty(self._data.size)])
        self._data[self._size] = value
        self._size += 1

    @property
    def values(self) -> np.ndarray:
        return self._data[:self._size]


class _Distributions:
    """Every distribution the report gives, kept up to date record by record (`add`) with the
    same selection of records that the report's definitions make (module docstring)."""

    def __init__(self):
        self.totals = _Histogram()
        self.stages: dict[str, _Histogram] = {name: _Histogram() for name in STAGES}  # their finite values
        self.ages = _Histogram()  # finite end-to-end ages
        self.outcomes: dict[str, int] = {}
        # the waits: over records with a CPU clock; queued / steal / blocked over those with the split
        self.waited = _Histogram()
        self.queued = _Histogram()
        self.steal = _Histogram()
        self.blocked = _Histogram()
        self.slices = _Counts()
        self.stage_waits: dict[str, _Histogram] = {}

    def add(self, r: CycleRecord) -> None:
        self.totals.add(r.total)
        for name, value in r.stages.items():
            histogram = self.stages.get(name)
            if histogram is None:  # a stage is reported once it appears
                histogram = self.stages[name] = _Histogram()
            if math.isfinite(value):
                histogram.add(value)
        if math.isfinite(r.end_to_end_age):
            self.ages.add(r.end_to_end_age)
        self.outcomes[r.outcome] = self.outcomes.get(r.outcome, 0) + 1
        if not math.isfinite(r.cpu):
            return
        self.waited.add(r.total - r.cpu)
        if math.isfinite(r.queued) and math.isfinite(r.steal):
            self.queued.add(r.queued)
            self.steal.add(r.steal)
            self.blocked.add(r.blocked)
        if math.isfinite(r.slices):
            self.slices.add(r.slices)
        for name, times in r.stage_times.items():
            histogram = self.stage_waits.get(name)
            if histogram is None:
                histogram = self.stage_waits[name] = _Histogram()
            if math.isfinite(times.cpu):
                histogram.add(r.stages[name] - times.cpu)


@dataclass
class LatencyWatchdog:
    budget_s: float
    cycles: int = field(default=0, init=False)  # recorded so far
    # the newest RECENT_RECORDS records, whole
    recent: deque = field(default_factory=lambda: deque(maxlen=RECENT_RECORDS), init=False)
    deadline_misses: int = 0  # cycles over the budget
    rejected_plans: int = 0  # cycles on time whose plan was unusable (model error, smoother)
    longest_miss_streak: int = 0  # consecutive cycles without a fresh plan, any cause
    miss_causes: dict[str, int] = field(default_factory=dict)
    read_resident_mb: Callable[[], float] = field(default=resident_mb, repr=False)  # [MB]; tests give their own
    _streak: int = 0
    _distributions: _Distributions = field(default_factory=_Distributions, init=False, repr=False)
    # The deadline misses: the first MAX_OVERRUN_RECORDS whole; all of them counted by kind
    # (`_overruns`), and each work miss's inference CPU time [s], which the run's median, known
    # only at a report, makes work_slowed or not.
    _overrun_records: list[CycleRecord] = field(default_factory=list, init=False, repr=False)
    _attribution: dict[str, int] = field(default_factory=lambda: {
        "waited": 0, "work": 0, "unknown": 0, "waited_queued": 0, "waited_steal": 0, "waited_blocked": 0},
        init=False, repr=False)
    _work_miss_inference_cpu: _Series = field(default_factory=lambda: _Series(16), init=False, repr=False)
    _totals: _Series = field(default_factory=_Series, init=False, repr=False)  # [s] every cycle's, for the timeline
    _miss_indices: list[int] = field(default_factory=list, init=False, repr=False)  # of cycles, for the timeline
    # [MB] resident memory and [s] start at the first cycle (after the model's load and warm-up)
    # and at the first cycle MEMORY_SETTLE_S later: the report's `memory` measures the drive's
    # growth from the second, once the allocator has its working set
    _first_resident_mb: float = field(default=math.nan, init=False, repr=False)
    _first_start: float = field(default=math.nan, init=False, repr=False)
    _settled_resident_mb: float = field(default=math.nan, init=False, repr=False)
    _settled_start: float = field(default=math.nan, init=False, repr=False)

    def record(self, cycle: CycleRecord) -> None:
        if self.cycles == 0:
            self._first_resident_mb, self._first_start = self.read_resident_mb(), cycle.start
        elif math.isnan(self._settled_start) and cycle.start - self._first_start >= MEMORY_SETTLE_S:
            self._settled_resident_mb, self._settled_start = self.read_resident_mb(), cycle.start
        self._distributions.add(cycle)
        self._totals.append(cycle.total)
        self.recent.append(cycle)
        if cycle.missed:
            self._miss_indices.append(self.cycles)
            cause = cycle.cause or MISS_OVERRUN  # a record without a cause predates causes: timing
            if cause == MISS_OVERRUN:
                self.deadline_misses += 1
                self._attribute(cycle)
            else:
                self.rejected_plans += 1
            self.miss_causes[cause] = self.miss_causes.get(cause, 0) + 1
            self._streak += 1
            self.longest_miss_streak = max(self.longest_miss_streak, self._streak)
        else:
            self._streak = 0
        self.cycles += 1

    def _kind(self, r: CycleRecord) -> str:
        """A deadline miss's attribution: waited, work or unknown (module docstring)."""
        return "unknown" if not math.isfinite(r.cpu) else "waited" if r.cpu <= self.budget_s else "work"

    def _attribute(self, r: CycleRecord) -> None:
        kind = self._kind(r)
        self._attribution[kind] += 1
        if kind == "work":
            self._work_miss_inference_cpu.append(r.stages.get("inference_cpu", 0.0))
        where = _where_it_waited(r) if kind == "waited" else None
        if where:
            self._attribution[f"waited_{where}"] += 1
        if len(self._overrun_records) < MAX_OVERRUN_RECORDS:
            self._overrun_records.append(r)

    @property
    def last(self) -> CycleRecord | None:
        """The newest record, None before the first."""
        return self.recent[-1] if self.recent else None

    @property
    def current_miss_streak(self) -> int:
        return self._streak

    def summary(self) -> dict:
        d = self._distributions
        # The fixed stages first, then any a loop adds (the refinement's, refine_<stage>, and the
        # light refinement's, lite_<stage>).
        extra = sorted(set(d.stages) - set(STAGES))
        stages = {name: d.stages[name].report_ms() for name in (*STAGES, *extra)}
        stages["cycle"] = d.totals.report_ms()
        return {"cycles": self.cycles, "deadline_misses": self.deadline_misses,
                "rejected_plans": self.rejected_plans, "miss_causes": dict(self.miss_causes),
                "longest_miss_streak": self.longest_miss_streak,
                "budget_ms": self.budget_s * 1e3, "stages": stages,
                "end_to_end_age": d.ages.report_ms(), "outcomes": dict(d.outcomes),
                "waits": self._waits(), "memory": self._memory(), **self._overruns()}

    def _memory(self) -> dict:
        """The process's resident memory [MB]: now, at the first cycle, MEMORY_SETTLE_S later, its
        peak, and the growth since the settled reading per hour of the loop's clock, once another
        MEMORY_SETTLE_S has passed (None before). The first minutes are the allocator taking its
        working set: in 10 min rig drives (2026-12-25) resident memory rose 2 MB in the first 2 min
        and not by a page after, so a rate from the first cycle read 12 MB/h of no leak. A
        vehicle runs for hours: a steady growth here is a leak, whatever the latency figures say."""
        now = self.read_resident_mb()
        since_h = ((self.recent[-1].start - self._settled_start) / 3600.0) if self.recent else math.nan
        return {"resident_mb": round(now, 1), "resident_at_first_cycle_mb": round(self._first_resident_mb, 1),
                "resident_settled_mb": round(self._settled_resident_mb, 1),
                "peak_resident_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6, 1),  # KiB on Linux
                "growth_mb_per_h": round((now - self._settled_resident_mb) / since_h, 1)
                if since_h >= MEMORY_SETTLE_S / 3600.0 else None}

    def _overruns(self) -> dict:
        """The first MAX_OVERRUN_RECORDS deadline misses whole, and how many of all of them waited
        for a core against how many computed for longer than the budget (module docstring)."""
        inference_cpu = self._distributions.stages["inference_cpu"]
        slowed_above = SLOWED_FACTOR * float(inference_cpu.values_at((50,))[0]) if inference_cpu.n else math.inf  # [s]
        attribution = dict(self._attribution)
        attribution["work_slowed"] = int(np.count_nonzero(self._work_miss_inference_cpu.values > slowed_above))
        kept = []
        for r in self._overrun_records:
            kind = self._kind(r)
            where = _where_it_waited(r) if kind == "waited" else None
            kept.append({"index": r.index, "total_ms": r.total * 1e3, "cpu_ms": r.cpu * 1e3,
                         "waited_ms": (r.total - r.cpu) * 1e3, "attribution": kind,
                         "queued_ms": r.queued * 1e3, "steal_ms": r.steal * 1e3, "blocked_ms": r.blocked * 1e3,
                         "slices": r.slices, "waited_in": where,
                         "stages_ms": {k: v * 1e3 for k, v in r.stages.items() if k != "input_age"},
                         "stages_cpu_ms": {k: t.cpu * 1e3 for k, t in r.stage_times.items()},
                         "stages_queued_ms": {k: t.queued * 1e3 for k, t in r.stage_times.items()},
                         "stages_slices": {k: t.slices for k, t in r.stage_times.items()},
                         "outcome": r.outcome})
        return {"overruns": kept, "overrun_attribution": attribution}

    def _waits(self) -> dict:
        """Where the planning thread's wall time went when it was not computing, over every cycle
        with the readings: the cycle's waits (wall - CPU), their run-queue, steal and blocked
        parts (CycleRecord.blocked), its slices, and each stage's wall - CPU. A waited miss is one
        tail of these; the distributions say whether the tail is rare or the loop's usual."""
        d = self._distributions
        return {"cycle": d.waited.report_ms(), "queued": d.queued.report_ms(),
                "steal": d.steal.report_ms(), "blocked": d.blocked.report_ms(),
                "slices": d.slices.report(),
                "stages": {name: d.stage_waits[name].report_ms() for name in sorted(d.stage_waits)}}

    def console_line(self) -> str:
        if not self.recent:
            return "watchdog: no cycles yet"
        last = self.recent[-1]
        recent = np.array([r.total for r in self.recent]) * 1e3
        return (f"cycle {last.index:6d} {last.outcome:9s} {last.total * 1e3:6.1f} ms "
                f"(p50 {np.median(recent):5.1f}, max {recent.max():6.1f} of {self.budget_s * 1e3:.0f} ms) "
                f"misses {self.deadline_misses} rejected {self.rejected_plans} "
                f"(streak {self.longest_miss_streak})" + (f" [{last.cause}]" if last.cause else ""))

    def write_report(self, directory: str | os.PathLike, extra: dict | None = None, html: bool = True) -> Path:
        """Write report.json and, with `html`, report.html into `directory`; returns the JSON path.

        The HTML's two figures take matplotlib 0.5-1.3 s to draw (its first import included), all
        of it holding the GIL, so a running loop writes the JSON alone (`html=False`, about 10 ms
        at 300 cycles) and the figures once, at the end: drawn every 10 s inside the loop they
        cost 10-21 skipped planning cycles in each 30 s run (docs/performance.md, session 32)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        summary = self.summary()
        if extra:
            summary.update(extra)
        json_path = directory / "report.json"
        tmp = json_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(summary, indent=2, default=float))
        tmp.replace(json_path)  # atomic: a reader never sees half a report
        if html:
            (directory / "report.html").write_text(self._html(summary))
        return json_path

    def _figures(self) -> tuple[str, str]:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        totals = self._totals.values * 1e3
        budget = self.budget_s * 1e3
        pictures = []
        fig, ax = plt.subplots(figsize=(7, 3.2), dpi=100)
        if totals.size:
            ax.hist(totals, bins=60, color="#4477aa")
        ax.axvline(budget, color="#cc3311", label=f"budget {budget:.0f} ms")
        ax.set_xlabel("planning cycle time [ms]")
        ax.set_ylabel("cycles")
        ax.legend()
        fig.tight_layout()
        pictures.append(fig)
        fig, ax = plt.subplots(figsize=(7, 3.2), dpi=100)
        if totals.size:
            ax.plot(np.arange(totals.size), totals, lw=0.8, color="#4477aa", label="cycle")
            missed = np.array(self._miss_indices, dtype=int)
            ax.scatter(missed, totals[missed], s=10, color="#cc3311", label="miss")
        ax.axhline(budget, color="#cc3311", ls="--", lw=1)
        ax.set_xlabel("cycle")
        ax.set_ylabel("time [ms]")
        ax.legend(loc="upper right")
        fig.tight_layout()
        pictures.append(fig)
        encoded = []
        for fig in pictures:
            buffer = io.BytesIO()
            fig.savefig(buffer, format="png")
            plt.close(fig)
            encoded.append(base64.b64encode(buffer.getvalue()).decode())
        return encoded[0], encoded[1]

    def _html(self, summary: dict) -> str:
        histogram, timeline = self._figures()
        rows = "".join(
            f"<tr><td>{name}</td>" + "".join(f"<td>{stats[k]:.2f}</td>" for k in
                                             ("p50_ms", "p90_ms", "p99_ms", "p99_9_ms", "max_ms"))
            + "</tr>" for name, stats in summary["stages"].items())
        outcomes = ", ".join(f"{k}: {v}" for k, v in summary["outcomes"].items())
        causes = "; ".join(f"{html.escape(k)}: {v}" for k, v in summary.get("miss_causes", {}).items())
        causes = f" Causes of cycles without a fresh plan: {causes}." if causes else ""
        split = summary.get("overrun_attribution", {})
        if summary["deadline_misses"]:
            causes += (f" Deadline misses by the planning thread's CPU time: {split.get('waited', 0)} waited for a "
                       f"core (their work fit the budget; {waited_split_text(split)}), {split.get('work', 0)} "
                       f"computed for longer than the budget "
                       f"({split.get('work_slowed', 0)} of them with inference at over {SLOWED_FACTOR:g}x its median "
                       f"CPU time: the machine ran slower), {split.get('unknown', 0)} unknown; each is in "
                       f"report.json's overruns.")
        mode = ""
        if summary.get("mode") == "lock-step":
            wi, wc = summary.get("wall_inference", {}), summary.get("wall_cycle", {})
            mode = (f"<p><b>Lock-step run</b> ({summary.get('simulated_s', 0):.2f} s simulated): the times below are "
                    f"on the simulated clock, on which work takes no time, so they are no latency figures. "
                    f"Wall clock: inference p50 {wi.get('p50_ms', float('nan')):.1f} ms, max "
                    f"{wi.get('max_ms', float('nan')):.1f} ms; planning cycle p50 {wc.get('p50_ms', float('nan')):.1f} ms, "
                    f"max {wc.get('max_ms', float('nan')):.1f} ms; {summary.get('wall_over_budget', 0)} cycles over "
                    f"the budget in wall time.</p>")
        return f"""<!doctype html><html><head><meta charset="utf-8"><title>lap-vehicle latency report</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}</style></head>
<body><h1>Latency watchdog</h1>
<p>{summary['cycles']} cycles, budget {summary['budget_ms']:.0f} ms, {summary['deadline_misses']} deadline misses,
{summary['rejected_plans']} rejected plans, longest streak without a fresh plan {summary['longest_miss_streak']}.
Outcomes: {outcomes}.{causes}</p>
{mode}
<table><tr><th>stage</th><th>p50 ms</th><th>p90 ms</th><th>p99 ms</th><th>p99.9 ms</th><th>max ms</th></tr>{rows}</table>
<h2>Cycle time</h2><img alt="histogram" src="data:image/png;base64,{histogram}">
<h2>Timeline</h2><img alt="timeline" src="data:image/png;base64,{timeline}">
</body></html>"""

"""Latency watchdog: every planning cycle, per stage, against the budget.

The loop hands over one `CycleRecord` per cycle (stage durations measured on its clock); the
watchdog keeps them all (a 10 Hz loop makes 36,000 per hour, a few MB), counts deadline misses
and the longest run of consecutive misses, and writes:

Each record's figures also go, as it comes, into float arrays (`_Series`), one per distribution
the report gives, so a report is numpy percentiles over arrays: gathering them from the records at
each report cost 38 ms at 5 min of driving and 468 ms at an hour, all of it holding the GIL in the
planning thread's loop (`benchmarks/bench_watchdog_history.py`, session 33).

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
from dataclasses import dataclass, field
from pathlib import Path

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


def _where_it_waited(record: CycleRecord) -> str | None:
    """For a miss that waited: the largest part of its wait, "queued" (another task had the CPU),
    "steal" (the host had it) or "blocked" (the thread slept: the GIL, held by another thread of
    this process, or a lock); None where the readings are missing."""
    parts = {"queued": record.queued, "steal": record.steal, "blocked": record.blocked}
    if not all(math.isfinite(v) for v in parts.values()):
        return None
    return max(parts, key=parts.get)


def _percentiles(values_s: np.ndarray) -> dict[str, float]:
    if values_s.size == 0:
        return {k: float("nan") for k in ("p50_ms", "p90_ms", "p99_ms", "p99_9_ms", "max_ms", "mean_ms")}
    ms = values_s * 1e3
    p50, p90, p99, p999 = np.percentile(ms, [50, 90, 99, 99.9])
    return {"p50_ms": float(p50), "p90_ms": float(p90), "p99_ms": float(p99),
            "p99_9_ms": float(p999), "max_ms": float(ms.max()), "mean_ms": float(ms.mean())}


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
        self.totals = _Series()
        self.stages: dict[str, _Series] = {name: _Series() for name in STAGES}  # their finite values
        self.ages = _Series()  # finite end-to-end ages
        self.outcomes: dict[str, int] = {}
        # the waits: over records with a CPU clock; queued / steal / blocked over those with the split
        self.waited = _Series()
        self.queued = _Series()
        self.steal = _Series()
        self.blocked = _Series()
        self.slices = _Series()
        self.stage_waits: dict[str, _Series] = {}

    def add(self, r: CycleRecord) -> None:
        self.totals.append(r.total)
        for name, value in r.stages.items():
            series = self.stages.setdefault(name, _Series())  # a stage is reported once it appears
            if math.isfinite(value):
                series.append(value)
        if math.isfinite(r.end_to_end_age):
            self.ages.append(r.end_to_end_age)
        self.outcomes[r.outcome] = self.outcomes.get(r.outcome, 0) + 1
        if not math.isfinite(r.cpu):
            return
        self.waited.append(r.total - r.cpu)
        if math.isfinite(r.queued) and math.isfinite(r.steal):
            self.queued.append(r.queued)
            self.steal.append(r.steal)
            self.blocked.append(r.blocked)
        if math.isfinite(r.slices):
            self.slices.append(r.slices)
        for name, times in r.stage_times.items():
            series = self.stage_waits.setdefault(name, _Series())
            if math.isfinite(times.cpu):
                series.append(r.stages[name] - times.cpu)


@dataclass
class LatencyWatchdog:
    budget_s: float
    records: list[CycleRecord] = field(default_factory=list, init=False)  # every cycle, via record()
    deadline_misses: int = 0  # cycles over the budget
    rejected_plans: int = 0  # cycles on time whose plan was unusable (model error, smoother)
    longest_miss_streak: int = 0  # consecutive cycles without a fresh plan, any cause
    miss_causes: dict[str, int] = field(default_factory=dict)
    _streak: int = 0
    _distributions: _Distributions = field(default_factory=_Distributions, init=False, repr=False)
    _overrun_records: list[CycleRecord] = field(default_factory=list, init=False, repr=False)  # deadline misses

    def record(self, cycle: CycleRecord) -> None:
        self.records.append(cycle)
        self._distributions.add(cycle)
        if cycle.missed:
            cause = cycle.cause or MISS_OVERRUN  # a record without a cause predates causes: timing
            if cause == MISS_OVERRUN:
                self.deadline_misses += 1
                self._overrun_records.append(cycle)
            else:
                self.rejected_plans += 1
            self.miss_causes[cause] = self.miss_causes.get(cause, 0) + 1
            self._streak += 1
            self.longest_miss_streak = max(self.longest_miss_streak, self._streak)
        else:
            self._streak = 0

    @property
    def current_miss_streak(self) -> int:
        return self._streak

    def summary(self) -> dict:
        d = self._distributions
        # The fixed stages first, then any a loop adds (the refinement's, refine_<stage>, and the
        # light refinement's, lite_<stage>).
        extra = sorted(set(d.stages) - set(STAGES))
        stages = {name: _percentiles(d.stages[name].values) for name in (*STAGES, *extra)}
        stages["cycle"] = _percentiles(d.totals.values)
        return {"cycles": len(self.records), "deadline_misses": self.deadline_misses,
                "rejected_plans": self.rejected_plans, "miss_causes": dict(self.miss_causes),
                "longest_miss_streak": self.longest_miss_streak,
                "budget_ms": self.budget_s * 1e3, "stages": stages,
                "end_to_end_age": _percentiles(d.ages.values), "outcomes": dict(d.outcomes),
                "waits": self._waits(), **self._overruns()}

    def _overruns(self) -> dict:
        """Every deadline miss as its record (the first MAX_OVERRUN_RECORDS), and how many
        waited for a core against how many computed for longer than the budget (module docstring)."""
        attribution = {"waited": 0, "work": 0, "unknown": 0, "work_slowed": 0,
                       "waited_queued": 0, "waited_steal": 0, "waited_blocked": 0}
        inference_cpu = self._distributions.stages["inference_cpu"].values
        slowed_above = SLOWED_FACTOR * float(np.median(inference_cpu)) if inference_cpu.size else math.inf  # [s]
        kept = []
        for r in self._overrun_records:
            kind = "unknown" if not math.isfinite(r.cpu) else "waited" if r.cpu <= self.budget_s else "work"
            attribution[kind] += 1
            if kind == "work" and r.stages.get("inference_cpu", 0.0) > slowed_above:
                attribution["work_slowed"] += 1
            where = _where_it_waited(r) if kind == "waited" else None
            if where:
                attribution[f"waited_{where}"] += 1
            if len(kept) < MAX_OVERRUN_RECORDS:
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
        slices = d.slices.values
        return {"cycle": _percentiles(d.waited.values),
                "queued": _percentiles(d.queued.values),
                "steal": _percentiles(d.steal.values),
                "blocked": _percentiles(d.blocked.values),
                "slices": {"p50": float(np.median(slices)), "p99": float(np.percentile(slices, 99)),
                           "max": float(slices.max())} if slices.size else {},
                "stages": {name: _percentiles(d.stage_waits[name].values) for name in sorted(d.stage_waits)}}

    def console_line(self) -> str:
        if not self.records:
            return "watchdog: no cycles yet"
        last = self.records[-1]
        recent = np.array([r.total for r in self.records[-100:]]) * 1e3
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

        totals = np.array([r.total for r in self.records]) * 1e3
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
            missed = np.array([r.missed for r in self.records])
            ax.scatter(np.flatnonzero(missed), totals[missed], s=10, color="#cc3311", label="miss")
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

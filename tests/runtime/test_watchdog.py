"""The watchdog's report distributions, kept record by record in bounded histograms, against
their definitions over the records."""
import math
import random

import numpy as np
import pytest

from lap_vehicle.runtime.timing import ThreadTimes
from lap_vehicle.runtime.watchdog import (MAX_OVERRUN_RECORDS, RECENT_RECORDS, STAGES, CycleRecord, LatencyWatchdog,
                                          _Histogram, _percentiles)

NAN = float("nan")


def _random_record(rng: random.Random, index: int) -> CycleRecord:
    """A cycle as the loop makes them, with every gap a real loop has: a stage missing or not
    finite, the refinement's stages in some cycles only, no CPU clock, no run-queue / steal split."""
    stages = {name: rng.random() * 0.02 for name in STAGES if rng.random() > 0.1}
    if rng.random() < 0.3:
        stages["tracking"] = NAN
    if rng.random() < 0.5:
        stages.update({"refine_score": rng.random() * 0.01, "lite_road": rng.random() * 0.005})
    cpu = NAN if rng.random() < 0.1 else rng.random() * 0.05
    split = rng.random() < 0.8
    total = 0.02 + rng.random() * 0.06
    return CycleRecord(index=index, start=0.1 * index, stages=stages, total=total, missed=total > 0.06,
                       end_to_end_age=NAN if rng.random() < 0.2 else rng.random() * 0.1,
                       outcome=rng.choice(["planned", "reused", "idle"]), cpu=cpu,
                       queued=rng.random() * 0.002 if split else NAN,
                       steal=rng.random() * 0.001 if rng.random() < 0.8 else NAN,  # NaN: not pinned slices=NAN if rng.random() < 0.1 else float(rng.randint(1, 30)),
                       stage_times={name: ThreadTimes(NAN if rng.random() < 0.1 else value * 0.9, 0.0, 3.0)
                                    for name, value in stages.items() if rng.random() > 0.2})


def _summary_from_records(records: list[CycleRecord]) -> dict:
    """The report's distributions by their definitions, exactly, computed from the records at once
    (as the watchdog did up to session 32)."""
    names = list(STAGES) + sorted({n for r in records for n in r.stages} - set(STAGES))
    stages = {n: _percentiles(np.array([r.stages[n] for r in records if math.isfinite(r.stages.get(n, NAN))]))
              for n in names}
    stages["cycle"] = _percentiles(np.array([r.total for r in records]))
    timed = [r for r in records if math.isfinite(r.cpu)]
    split = [r for r in timed if math.isfinite(r.queued) and math.isfinite(r.steal)]
    slices = np.array([r.slices for r in timed if math.isfinite(r.slices)])
    waits = {"cycle": _percentiles(np.array([r.total - r.cpu for r in timed])),
             "queued": _percentiles(np.array([r.queued for r in split])),
             "steal": _percentiles(np.array([r.steal for r in split])),
             "blocked": _percentiles(np.array([r.blocked for r in split])),
             "slices": {"p50": float(np.percentile(slices, 50, method="inverted_cdf")),
                        "p99": float(np.percentile(slices, 99, method="inverted_cdf")),
                        "max": float(slices.max())} if slices.size else {},
             "stages": {n: _percentiles(np.array([r.stages[n] - r.stage_times[n].cpu for r in timed
                                                  if n in r.stage_times and math.isfinite(r.stage_times[n].cpu)]))
                        for n in sorted({n for r in timed for n in r.stage_times})}}
    outcomes: dict[str, int] = {}
    for r in records:
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
    return {"stages": stages, "waits": waits, "outcomes": outcomes,
            "end_to_end_age": _percentiles(np.array([r.end_to_end_age for r in records
                                                     if math.isfinite(r.end_to_end_age)]))}


BINNED = {"p50_ms", "p90_ms", "p99_ms", "p99_9_ms"}  # read from a histogram's bins; the rest exactly
BIN_WIDTH = _Histogram.BIN_RATIO - 1.0
FLOOR_MS = _Histogram.FLOOR_S * 1e3


def _same(actual, expected, key=""):
    """Exact, except a binned percentile: never below the exact one, and at most a bin above it."""
    if isinstance(expected, dict):
        assert set(actual) == set(expected)
        for k in expected:
            _same(actual[k], expected[k], k)
    elif isinstance(expected, float) and math.isnan(expected):
        assert math.isnan(actual)
    elif key in BINNED:
        assert expected - 1e-12 <= actual <= max(expected, 0.0) * (1 + BIN_WIDTH) + FLOOR_MS, key
    else:
        assert actual == pytest.approx(expected, rel=1e-12, abs=1e-12), key


@pytest.mark.parametrize("cycles", [1, 7, 3000])  # 3000: past the series' first doublings of storage
def test_the_distributions_kept_record_by_record_are_the_ones_the_records_define(cycles):
    rng = random.Random(cycles)
    watchdog = LatencyWatchdog(budget_s=0.06)
    records = [_random_record(rng, i) for i in range(cycles)]
    for record in records:
        watchdog.record(record)
    summary = watchdog.summary()
    expected = _summary_from_records(records)
    for key in expected:
        _same(summary[key], expected[key])
    assert summary["cycles"] == cycles
    misses = [r for r in records if r.missed]
    assert summary["deadline_misses"] == len(misses) == sum(summary["overrun_attribution"][k]
                                                             for k in ("waited", "work", "unknown"))
    assert [o["index"] for o in summary["overruns"]] == [r.index for r in misses][:MAX_OVERRUN_RECORDS]
    assert [r.index for r in watchdog.recent] == [r.index for r in records][-RECENT_RECORDS:]


def test_a_percentile_reads_the_upper_edge_of_its_bin_and_never_past_the_max():
    histogram = _Histogram()
    for value in (0.010, 0.020, 0.030, 0.040):  # [s]
        histogram.add(value)
    p50, p99, p100 = histogram.values_at((50, 99, 100))
    assert 0.020 <= p50 <= 0.020 * _Histogram.BIN_RATIO  # nearest rank: the 2nd of 4
    assert p99 == p100 == 0.040  # the top bin's edge is above the max: capped at it
    for below in (0.0, -2e-6, 1e-7):  # a wait of nothing, or less than nothing (two clocks)
        histogram.add(below)
    assert histogram.values_at((10,))[0] == pytest.approx(_Histogram.FLOOR_S)
    histogram.add(5000.0)  # past the ceiling: the overflow bin, read as the max
    assert histogram.values_at((100,))[0] == 5000.0 and histogram.n == 8
    histogram.add(NAN)  # a stage no clock timed: not counted, and no exception in the loop
    histogram.add(math.inf)
    assert histogram.n == 9 and histogram.not_a_number == 1 and histogram.values_at((100,))[0] == math.inf


def test_what_the_watchdog_keeps_does_not_grow_with_the_drive_but_for_the_timeline():
    """A 10 Hz loop makes 36,000 records an hour: beyond the timeline's float per cycle, the
    histograms and the windows of whole records stay the same size however long it runs."""
    rng = random.Random(1)
    watchdog = LatencyWatchdog(budget_s=0.06)
    for i in range(2 * MAX_OVERRUN_RECORDS + 50):
        watchdog.record(_random_record(rng, i))
    sizes = {name: len(h.counts) for name, h in watchdog._distributions.stages.items()}
    for i in range(2 * MAX_OVERRUN_RECORDS + 50, 6000):
        watchdog.record(_random_record(rng, i))
    assert {name: len(watchdog._distributions.stages[name].counts) for name in sizes} == sizes
    assert len(watchdog.recent) == RECENT_RECORDS and len(watchdog._overrun_records) == MAX_OVERRUN_RECORDS
    assert watchdog.cycles == 6000 and watchdog.deadline_misses > MAX_OVERRUN_RECORDS


def test_a_report_mid_drive_and_one_later_each_cover_the_cycles_recorded_by_then(tmp_path):
    """The series grow under a report already written: the next report sees the cycles since."""
    watchdog = LatencyWatchdog(budget_s=0.06)
    for i in range(5):
        watchdog.record(CycleRecord(index=i, start=0.1 * i, stages={"inference": 0.01}, total=0.03, missed=False))
    assert watchdog.summary()["stages"]["inference"]["max_ms"] == pytest.approx(10.0)
    watchdog.record(CycleRecord(index=5, start=0.5, stages={"inference": 0.05}, total=0.07, missed=True))
    summary = watchdog.summary()
    assert summary["stages"]["inference"]["max_ms"] == pytest.approx(50.0)
    assert summary["stages"]["cycle"]["max_ms"] == pytest.approx(70.0) and summary["deadline_misses"] == 1


def test_the_report_shows_memory_the_process_took_after_it_settled_as_growth_per_hour():
    """A leak on a long drive shows in the report whatever the latency figures say: 50 MB taken
    between the settled reading (5 min after the first cycle) and one half an hour later reads as
    100 MB/h; the allocator's first pages before it do not count. Before another 5 min have passed
    there is no rate. (The process's own reading is scripted: a real allocation may reuse pages
    already resident in a long test session.)"""
    from lap_vehicle.runtime.watchdog import MEMORY_SETTLE_S

    readings = iter([700.0, 720.0, 720.0, 770.0, 770.0])  # [MB] first cycle, settled, report, report
    watchdog = LatencyWatchdog(budget_s=0.06, read_resident_mb=lambda: next(readings))
    for index, start in enumerate((0.0, 60.0, MEMORY_SETTLE_S, MEMORY_SETTLE_S + 60.0)):
        watchdog.record(CycleRecord(index=index, start=start, stages={}, total=0.03, missed=False))
    assert watchdog.summary()["memory"]["growth_mb_per_h"] is None  # 60 s after settling: no rate yet
    watchdog.record(CycleRecord(index=4, start=MEMORY_SETTLE_S + 1800.0, stages={}, total=0.03, missed=False))
    memory = watchdog.summary()["memory"]
    assert (memory["resident_at_first_cycle_mb"], memory["resident_settled_mb"], memory["resident_mb"]) == (700.0, 720.0, 770.0)
    assert memory["growth_mb_per_h"] == pytest.approx(100.0)


def test_the_process_reads_its_own_resident_memory():
    from lap_vehicle.runtime.watchdog import resident_mb

    before = resident_mb()
    assert 1.0 < before < 1e6  # [MB] Linux's /proc/self/statm on this project's hosts
    assert LatencyWatchdog(budget_s=0.06).summary()["memory"]["peak_resident_mb"] >= before - 1.0

"""The watchdog's report distributions, kept record by record, against their definitions."""
import math
import random

import numpy as np
import pytest

from lap_vehicle.runtime.timing import ThreadTimes
from lap_vehicle.runtime.watchdog import STAGES, CycleRecord, LatencyWatchdog, _percentiles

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
    """The report's distributions by their definitions, computed from the records at once (as the
    watchdog did up to session 32)."""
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
             "slices": {"p50": float(np.median(slices)), "p99": float(np.percentile(slices, 99)),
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


def _same(actual, expected):
    if isinstance(expected, dict):
        assert set(actual) == set(expected)
        for key in expected:
            _same(actual[key], expected[key])
    elif isinstance(expected, float) and math.isnan(expected):
        assert math.isnan(actual)
    else:
        assert actual == pytest.approx(expected, rel=1e-12, abs=1e-12)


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
    assert [o["index"] for o in summary["overruns"]] == [r.index for r in misses][:200]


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

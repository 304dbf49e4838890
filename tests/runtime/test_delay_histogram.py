"""DelayHistogram: bounded counts whose percentiles never read better than the samples."""
import numpy as np
import pytest

from lap_vehicle.runtime.timing import DelayHistogram


def test_percentiles_are_the_upper_bin_edge_of_the_exact_percentile():
    rng = np.random.default_rng(3)
    samples = rng.exponential(0.4e-3, 5000)  # [s]
    histogram = DelayHistogram(bin_s=50e-6, top_s=0.02)
    for s in samples:
        histogram.add(float(s))
    for q in (50, 90, 99):
        exact = float(np.percentile(samples, q, method="inverted_cdf"))
        assert exact <= histogram.percentile_s(q) <= exact + 50e-6
    assert histogram.max_s == pytest.approx(samples.max())
    assert histogram.n == 5000


def test_samples_past_the_top_land_in_the_overflow_and_the_top_percentile_reads_the_max():
    histogram = DelayHistogram(bin_s=1e-3, top_s=0.01)
    for s in (0.5e-3, 0.5e-3, 0.5e-3, 0.5e-3, 0.25):  # one 250 ms stall
        histogram.add(s)
    assert histogram.counts[-1] == 1
    assert histogram.percentile_s(50) == pytest.approx(1e-3)
    assert histogram.percentile_s(100) == pytest.approx(0.25)
    assert len(histogram.counts) == 11  # bounded however long the run


def test_two_runs_merge_exactly_through_their_reports():
    first, second = DelayHistogram(), DelayHistogram()
    for s in (0.1e-3, 0.2e-3, 2.5e-3):
        first.add(s)
    for s in (0.1e-3, 7.0e-3):
        second.add(s)
    merged = DelayHistogram.from_dict(first.to_dict())
    merged.merge(DelayHistogram.from_dict(second.to_dict()))
    assert merged.n == 5 and merged.max_s == pytest.approx(7.0e-3)
    direct = DelayHistogram()
    for s in (0.1e-3, 0.2e-3, 2.5e-3, 0.1e-3, 7.0e-3):
        direct.add(s)
    assert merged.counts == direct.counts
    with pytest.raises(ValueError, match="bins differ"):
        merged.merge(DelayHistogram(bin_s=1e-3))


def test_an_empty_histogram_reports_no_percentile():
    report = DelayHistogram().to_dict()
    assert report["n"] == 0 and report["p99_ms"] is None and report["bins"] == {}

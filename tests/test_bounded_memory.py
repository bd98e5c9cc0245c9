"""What a run keeps does not grow with its length: the host keeps its statistics
in fixed size."""

import math

import numpy as np
import pytest

from pc_host.stats import RELATIVE_RESOLUTION, LogHistogram, RunningMoments


# ------------------------------------------------------------------ statistics
@pytest.mark.parametrize("n", [1, 2, 3, 10, 57, 20_000])
def test_histogram_percentiles_are_within_a_bin_and_the_extremes_exact(n):
    x = np.random.default_rng(n).lognormal(-2.0, 0.7, n)
    h = LogHistogram()
    for v in x:
        h.add(float(v))
    assert h.n == n and h.max == x.max() and h.min == x.min()
    assert h.percentile(100) == x.max() and h.percentile(0) == x.min()
    for q in (1, 25, 50, 90, 99, 99.9):
        exact = np.percentile(x, q)
        assert abs(h.percentile(q) / exact - 1) <= RELATIVE_RESOLUTION, q
    assert len(h.counts) == h.nbins  # fixed, whatever n


def test_histogram_of_an_interval_and_of_nothing():
    h = LogHistogram()
    assert math.isnan(h.percentile(50)) and math.isnan(h.summary()["max"])
    for v in (0.1, 0.2, 0.3):
        h.add(v)
    before = h.snapshot()
    assert math.isnan(h.percentile(50, *h.since(before)))  # nothing since
    for v in (5.0, 6.0, 7.0, math.nan):
        h.add(v)
    counts, bounds = h.since(before)
    assert sum(counts) == 3 and bounds[1] == 7.0  # the overall max is the interval's
    assert abs(h.percentile(50, counts, bounds) / 6.0 - 1) <= RELATIVE_RESOLUTION
    assert 5.0 / (1 + RELATIVE_RESOLUTION) <= bounds[0] <= 5.0
    h.add(1e9)  # beyond the last bin: counted, and the max still exact
    assert h.max == 1e9 and h.percentile(100) == 1e9


def test_running_moments_are_the_mean_and_rms():
    x = np.random.default_rng(1).normal(0.3, 2.0, 5000)
    m = RunningMoments()
    assert math.isnan(m.mean) and math.isnan(m.rms)
    for v in x:
        m.add(float(v))
    assert m.mean == pytest.approx(np.mean(x), rel=1e-12)
    assert m.rms == pytest.approx(np.sqrt(np.mean(x**2)), rel=1e-12)

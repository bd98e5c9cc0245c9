"""Statistics of a run in bounded memory, however long it runs.

An 8-hour real-time run is millions of cylinder-cycles; a node that kept one
number per cycle to summarise at the end would grow by tens of bytes a cycle.
These keep what the summary reports in a fixed size instead:

* :class:`LogHistogram`: percentiles of a positive quantity (the host's
  latency) from counts in log-spaced bins, ``BINS_PER_DECADE`` per decade,
  with the exact minimum and maximum beside them. A percentile is interpolated
  within its bin (log-linear) and clamped to the exact min/max, so it is
  within one bin (``RELATIVE_RESOLUTION``, 2.3 %) of the exact order
  statistic at that rank; the maximum is exact. Two snapshots subtract (the counts of an
  interval, e.g. the last 10 s of a soak).
* :class:`RunningMoments`: count, mean and RMS from running sums.
"""

from __future__ import annotations

import math

BINS_PER_DECADE = 100
#: Width of one bin as a ratio (upper edge / lower edge) minus one.
RELATIVE_RESOLUTION = 10 ** (1 / BINS_PER_DECADE) - 1
DESCRIPTION = (f"log-spaced histogram, {BINS_PER_DECADE} bins per decade: a percentile is "
               f"within {100 * RELATIVE_RESOLUTION:.1f} % of the exact order statistic; "
               f"max exact")


class LogHistogram:
    """Counts of positive values in log-spaced bins from ``lo`` to ``hi``.

    Values at or below ``lo`` fall in the first bin, values at or above ``hi``
    in the last (the exact min and max still say where they were); NaN is
    ignored. Memory: ``BINS_PER_DECADE * log10(hi / lo) + 2`` counts (902 by
    default: 0.1 us to 100 s, for milliseconds).
    """

    def __init__(self, lo: float = 1e-4, hi: float = 1e5) -> None:
        self.lo, self.hi = lo, hi
        self._log_lo = math.log10(lo)
        self.nbins = math.ceil(BINS_PER_DECADE * math.log10(hi / lo)) + 2
        self.counts = [0] * self.nbins
        self.n = 0
        self.min = math.inf
        self.max = -math.inf

    def _bin(self, x: float) -> int:
        if x <= self.lo:
            return 0
        if x >= self.hi:
            return self.nbins - 1
        return 1 + int(BINS_PER_DECADE * (math.log10(x) - self._log_lo))

    def add(self, x: float) -> None:
        if x != x:  # NaN
            return
        self.counts[self._bin(x)] += 1
        self.n += 1
        if x < self.min:
            self.min = x
        if x > self.max:
            self.max = x

    def edges(self, i: int) -> tuple[float, float]:
        """The value range of bin ``i`` (the first and last are open-ended: their
        finite edge, and ``lo`` / ``hi``)."""
        if i == 0:
            return self.lo, self.lo
        if i == self.nbins - 1:
            return self.hi, self.hi
        a = 10 ** (self._log_lo + (i - 1) / BINS_PER_DECADE)
        return a, a * (1 + RELATIVE_RESOLUTION)

    def percentile(self, q: float, counts: list[int] | None = None,
                   bounds: tuple[float, float] | None = None) -> float:
        """The ``q``-th percentile (0-100), as numpy's default does it (linear
        between the order statistics either side of rank ``q/100 * (n-1)``), each
        order statistic placed within its bin (its share of the bin, log-spaced)
        and the first and last at the exact min and max. ``counts`` / ``bounds``:
        counts of this layout (see :meth:`since`) and their (min, max); default
        this histogram's own."""
        own = counts is None
        counts = self.counts if own else counts
        n = self.n if own else sum(counts)
        lo, hi = (self.min, self.max) if bounds is None else bounds
        if n == 0:
            return math.nan
        rank = min(max(q, 0.0), 100.0) / 100 * (n - 1)
        k = math.floor(rank)
        below = self._order_statistic(k, counts, n, lo, hi)
        if rank == k:
            return below
        above = self._order_statistic(k + 1, counts, n, lo, hi)
        return below + (rank - k) * (above - below)

    def _order_statistic(self, k: int, counts: list[int], n: int, lo: float,
                         hi: float) -> float:
        """The k-th smallest value (0-based): its bin, and within it the place of
        its share of the bin's count (log-spaced); the extremes are exact."""
        if k <= 0:
            return lo
        if k >= n - 1:
            return hi
        seen = 0
        for i, c in enumerate(counts):
            if c and seen + c > k:
                a, b = self.edges(i)
                x = a * (b / a) ** ((k - seen + 0.5) / c) if 0 < a < b else a
                return min(max(x, lo), hi)
            seen += c
        return hi

    def snapshot(self) -> list[int]:
        """A copy of the counts (for :meth:`since`); safe to take from another
        thread while values are being added (a list copy is atomic under the GIL)."""
        return list(self.counts)

    def since(self, earlier: list[int]) -> tuple[list[int], tuple[float, float]]:
        """Counts added after the snapshot ``earlier`` and, for :meth:`percentile`,
        bounds from the outermost bins that gained counts (within one bin of the
        interval's true min and max; the overall exact ones where they fall
        in those bins)."""
        now = self.snapshot()
        diff = [a - b for a, b in zip(now, earlier, strict=True)]
        used = [i for i, c in enumerate(diff) if c]
        if not used:
            return diff, (math.nan, math.nan)
        lo, hi = self.edges(used[0])[0], self.edges(used[-1])[1]
        if self._bin(self.max) == used[-1]:
            hi = self.max
        if self._bin(self.min) == used[0]:
            lo = self.min
        return diff, (lo, hi)

    def summary(self) -> dict[str, float]:
        return {"n": self.n, "p50": self.percentile(50), "p99": self.percentile(99),
                "max": self.max if self.n else math.nan}


class RunningMoments:
    """Count, mean and root mean square of a stream, from running sums."""

    def __init__(self) -> None:
        self.n = 0
        self.total = 0.0
        self.total_sq = 0.0

    def add(self, x: float) -> None:
        self.n += 1
        self.total += x
        self.total_sq += x * x

    @property
    def mean(self) -> float:
        return self.total / self.n if self.n else math.nan

    @property
    def rms(self) -> float:
        return math.sqrt(self.total_sq / self.n) if self.n else math.nan

"""Kullback bimodal estimator of the peak pressure position (Publ. 2 Sec. 5).

The windowed ion current is normalised to unit sum (Publ. 2 Sec. 5.1) and read
as a density over crank angle made of two Gaussians, the flame front and the
post flame (Publ. 2 eq. 4). For each threshold t (samples 0..t are the flame
front, t+1..N-1 the post flame) the weight q, mean mu and variance sigma^2 of
each class are the class's moments, and the Kullback directed divergence
between data and model reduces to (Publ. 2 eq. 6, constant dropped)

    J1(t) = -q1 log q1 - q2 log q2 + 1/2 (q1 log sigma1^2 + q2 log sigma2^2).

The t that minimises J1 gives mu2, the PPP estimate. This is Kittler and
Illingworth's minimum-error thresholding with the histogram replaced by the
ion current.

The class moments are updated recursively as t moves one sample (Publ. 2
Sec. 5.3, "Recursive Parameter Updating"): class 1 gains sample t+1, class 2
loses it (its mean from the total mean mu, its variance by the printed
down-date over 1 - q1(t)). The printed sigma1^2 recursion is corrected: it
must divide by q1(t+1), as sigma2^2 divides by q2(t+1) = 1 - q1(t+1); the
printed sigma1(t+1) is dimensionally wrong.
A threshold whose class is empty (q <= ``q_min``) or degenerate
(sigma^2 <= ``var_min``: a single sample has zero variance and log 0 = -inf
would always win) is skipped, never selected.

The printed algorithm, run on plant buffers, puts mu2 3-4 deg late and
fails on overlapping modes; :func:`kullback_corrected` is the same scan with
the correction for overlapping modes that the thesis mentions but does not
give ("a correction based on prior knowledge", Publ. 2 Sec. 5.3), designed
and measured here (see its docstring and tests/test_estimators.py).

Kernels (numba) take arrays and plain numbers; :func:`kullback_direct` is a
plain numpy O(N^2) implementation that recomputes every class from scratch
and exists to prove the recursion right in the tests and as the speed
baseline.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from pc_host.parabola import least_squares_parabola

Q_MIN = 1e-3  # a class must hold at least this fraction of the charge
VAR_MIN_DEG2 = 0.25  # ... and be wider than sigma = 0.5 deg (half a sample)

# Rows of the per-threshold trace written by the kernel.
TRACE_ROWS = ("q1", "mu1", "var1", "mu2", "var2", "j1")


class KullbackResult(NamedTuple):
    """The best split: class 1 = flame front, class 2 = post flame.

    ``mu2_deg`` is the PPP estimate. ``t_index`` is the last sample of class 1
    (-1: no valid threshold, all fields NaN) and ``threshold_deg`` lies half
    way between it and the next sample. ``j1`` is the criterion at the optimum.
    """

    mu2_deg: float
    threshold_deg: float
    j1: float
    q1: float
    mu1_deg: float
    var1_deg2: float
    q2: float
    var2_deg2: float
    t_index: int


@njit(cache=True)
def _weighted_moments(theta, w, total):
    """Mean and variance of ``theta`` weighted by ``w`` (whose sum is ``total``)."""
    mu = 0.0
    for i in range(theta.shape[0]):
        mu += w[i] * theta[i]
    mu /= total
    var = 0.0
    for i in range(theta.shape[0]):
        var += w[i] * (theta[i] - mu) ** 2
    return mu, var / total


@njit(cache=True)
def _criterion(q1, v1, q2, v2, q_min, var1_min, var2_min):
    """Publ. 2 eq. 6 without its constant; +inf for a skipped threshold."""
    if q1 <= q_min or q2 <= q_min or not v1 > var1_min or not v2 > var2_min:
        return np.inf
    return (-q1 * math.log(q1) - q2 * math.log(q2)
            + 0.5 * (q1 * math.log(v1) + q2 * math.log(v2)))


@njit(cache=True)
def kullback_scan(theta, w, q_min, var1_min, var2_min, trace, out):
    """Recursive threshold scan of one cycle (Publ. 2 Sec. 5.3).

    ``w``: non-negative windowed current (any scale; normalised here).
    ``trace``: (6, N) array filled with q1, mu1, var1, mu2, var2, J1 for each
    threshold t = 0..N-2 (column N-1 is NaN); J1 is +inf where a class is
    lighter than ``q_min`` or narrower than ``var1_min`` / ``var2_min``
    (deg^2). ``out``: length-8 array
    receiving mu2, threshold, J1, q1, mu1, var1, q2, var2 of the best t.
    Returns the best t (-1 when no threshold is valid).
    """
    n = theta.shape[0]
    for k in range(8):
        out[k] = np.nan
    for r in range(6):
        for i in range(n):
            trace[r, i] = np.nan
    total = 0.0
    for i in range(n):
        total += w[i]
    if not total > 0.0 or n < 2:
        return -1
    mu, var = _weighted_moments(theta, w, total)

    # t = -1: class 1 empty, class 2 everything.
    q1, m1, v1 = 0.0, 0.0, 0.0
    m2, v2 = mu, var
    best_t, best_j = -1, np.inf
    for t in range(n - 1):
        q1, m1, v1, m2, v2, q2_new = _step(theta[t], w[t] / total, mu, q1, m1, v1, m2, v2)
        j = _criterion(q1, v1, q2_new, v2, q_min, var1_min, var2_min)
        _keep_column(trace, t, q1, m1, v1, m2, v2, j)
        if j < best_j:
            best_j, best_t = j, t
            _keep_split(out, theta, t, j, q1, m1, v1, q2_new, m2, v2)
    return best_t


@njit(cache=True)
def _keep_column(trace, t, q1, m1, v1, m2, v2, j):
    """Column ``t`` of a scan's trace (rows: :data:`TRACE_ROWS`)."""
    trace[0, t] = q1
    trace[1, t] = m1
    trace[2, t] = v1
    trace[3, t] = m2
    trace[4, t] = v2
    trace[5, t] = j


@njit(cache=True)
def _keep_split(out, theta, t, j, q1, m1, v1, q2, m2, v2):
    """The best split so far into ``out``: mu2, threshold, J1, q1, mu1, var1, q2, var2."""
    out[0] = m2
    out[1] = 0.5 * (theta[t] + theta[t + 1])
    out[2] = j
    out[3] = q1
    out[4] = m1
    out[5] = v1
    out[6] = q2
    out[7] = v2


@njit(cache=True)
def kullback_batch_kernel(theta, w, q_min, var_min, out, t_best):
    """:func:`kullback_scan` over the rows of ``w`` (cycles x samples);
    ``out`` is (cycles, 8), ``t_best`` (cycles,)."""
    n = theta.shape[0]
    trace = np.empty((6, n))
    for c in range(w.shape[0]):
        t_best[c] = kullback_scan(theta, w[c], q_min, var_min, var_min, trace, out[c])


def _result(row: np.ndarray, t: int) -> KullbackResult:
    return KullbackResult(float(row[0]), float(row[1]), float(row[2]), float(row[3]),
                          float(row[4]), float(row[5]), float(row[6]), float(row[7]), int(t))


def kullback(theta_deg: np.ndarray, ion_windowed: np.ndarray, q_min: float = Q_MIN,
             var_min: float = VAR_MIN_DEG2) -> KullbackResult:
    """Kullback estimate of one windowed cycle (Publ. 2 Sec. 5)."""
    theta = np.ascontiguousarray(theta_deg, dtype=float)
    w = np.ascontiguousarray(ion_windowed, dtype=float)
    if theta.shape != w.shape or theta.ndim != 1:
        raise ValueError(f"theta {theta.shape} and current {w.shape} must be equal 1-D shapes")
    trace = np.empty((6, theta.size))
    out = np.empty(8)
    t = kullback_scan(theta, w, q_min, var_min, var_min, trace, out)
    return _result(out, t)


def kullback_trace(theta_deg: np.ndarray, ion_windowed: np.ndarray, q_min: float = Q_MIN,
                   var_min: float = VAR_MIN_DEG2) -> dict[str, np.ndarray]:
    """The recursive kernel's per-threshold quantities (rows of TRACE_ROWS)."""
    theta = np.ascontiguousarray(theta_deg, dtype=float)
    trace = np.empty((6, theta.size))
    kullback_scan(theta, np.ascontiguousarray(ion_windowed, dtype=float), q_min, var_min,
                  var_min, trace, np.empty(8))
    return dict(zip(TRACE_ROWS, trace, strict=True))


def kullback_batch(theta_deg: np.ndarray, ion_windowed: np.ndarray, q_min: float = Q_MIN,
                   var_min: float = VAR_MIN_DEG2) -> tuple[np.ndarray, np.ndarray]:
    """Batch over a (cycles, N) array: (out (cycles, 8) as in :func:`kullback_scan`,
    best t per cycle). Column 0 is the PPP estimate mu2."""
    theta = np.ascontiguousarray(theta_deg, dtype=float)
    w = np.ascontiguousarray(np.atleast_2d(ion_windowed), dtype=float)
    if w.shape[1] != theta.size:
        raise ValueError(f"{w.shape[1]} samples per cycle for {theta.size} angles")
    out = np.empty((w.shape[0], 8))
    t_best = np.empty(w.shape[0], dtype=np.int64)
    kullback_batch_kernel(theta, w, q_min, var_min, out, t_best)
    return out, t_best


def kullback_direct(theta_deg: np.ndarray, ion_windowed: np.ndarray, q_min: float = Q_MIN,
                    var_min: float = VAR_MIN_DEG2) -> tuple[KullbackResult, dict[str, np.ndarray]]:
    """Plain numpy reference: every class's moments recomputed from its samples
    for every threshold (two-pass variance, no recursion). Tests only."""
    theta = np.asarray(theta_deg, dtype=float)
    w = np.asarray(ion_windowed, dtype=float)
    n = theta.size
    nan = np.full(n, np.nan)
    trace = {k: nan.copy() for k in TRACE_ROWS}
    total = w.sum()
    if not total > 0.0:
        return _result(np.full(8, np.nan), -1), trace
    p = w / total
    left = np.tri(n - 1, n, 0, dtype=bool)  # row t: samples 0..t
    with np.errstate(invalid="ignore", divide="ignore"):
        q1 = left @ p
        q2 = (~left) @ p
        m1 = (left @ (p * theta)) / q1
        m2 = ((~left) @ (p * theta)) / q2
        d1 = np.where(left, theta[None, :] - m1[:, None], 0.0)
        d2 = np.where(~left, theta[None, :] - m2[:, None], 0.0)
        v1 = (d1**2 @ p) / q1
        v2 = (d2**2 @ p) / q2
        ok = (q1 > q_min) & (q2 > q_min) & (v1 > var_min) & (v2 > var_min)
        j = np.where(ok, -q1 * np.log(q1) - q2 * np.log(q2)
                     + 0.5 * (q1 * np.log(v1) + q2 * np.log(v2)), np.inf)
    for key, val in zip(TRACE_ROWS, (q1, m1, v1, m2, v2, j), strict=True):
        trace[key][: n - 1] = val
    if not np.isfinite(j).any():
        return _result(np.full(8, np.nan), -1), trace
    t = int(np.argmin(j))
    row = np.array([m2[t], 0.5 * (theta[t] + theta[t + 1]), j[t], q1[t], m1[t], v1[t],
                    q2[t], v2[t]])
    return _result(row, t), trace


# --- Kullback with the overlapping-mode correction -------------------------

# Parameters of the correction, in the order of the kernel's ``params`` array.
CORR_PARAMS = {
    "k_noise": 3.0,  # noise floor subtracted before the scan, in noise sd's
    "q_min": 0.05,  # each mode holds at least 5 % of the charge
    "var2_min": 16.0,  # the post flame follows the pressure peak: sigma >= 4 deg
    "ff_sd_max": 4.5,  # a flame-front peak is a few degrees wide ...
    "width_ratio": 1.3,  # ... and narrower than the post flame behind it
    "strip_margin": 0.0,  # J1 may rise this much when a flame-front peak is moved
    "top_frac": 0.3,  # the post-flame class's centroid above 30 % of its peak ...
    "vertex_frac": 0.75,  # ... refined by a log-parabola through its top 25 % (0: off)
    "valley_frac": 0.8,  # two modes need a valley below 80 % of the lower peak between them
}
MAX_STRIPS = 2  # at most two flame-front peaks are moved out of class 2

# Fields of the corrected kernel's output row.
CORR_FIELDS = ("ppp_deg", "threshold_deg", "j1", "q1", "mu1_deg", "var1_deg2", "q2", "mu2_deg",
               "var2_deg2", "noise_sd_ua", "peak2_ua", "mode", "top_sd_deg", "ff1_deg",
               "edge", "fit")
N_CORR = len(CORR_FIELDS)


def corr_params(**overrides: float) -> np.ndarray:
    """The ``params`` array of the corrected kernel, defaults from CORR_PARAMS."""
    unknown = set(overrides) - set(CORR_PARAMS)
    if unknown:
        raise ValueError(f"unknown correction parameter(s) {sorted(unknown)}")
    return np.array([float(overrides.get(k, v)) for k, v in CORR_PARAMS.items()])


@njit(cache=True)
def _sum_energy(w, i0, n):
    """The sum and the energy of ``w[i0:n]``, summed in order."""
    total, energy = 0.0, 0.0
    for i in range(i0, n):
        total += w[i]
        energy += w[i] * w[i]
    return total, energy


@njit(cache=True)
def _gauss_factors(q1, v1, q2, v2):
    """Which Gaussians of a fit take part, and each one's factor
    q / sqrt(2 pi v), once per fit (the same value as written per sample)."""
    use1 = q1 > 0.0 and v1 > 0.0
    use2 = q2 > 0.0 and v2 > 0.0
    c1 = q1 / math.sqrt(2.0 * math.pi * v1) if use1 else 0.0
    c2 = q2 / math.sqrt(2.0 * math.pi * v2) if use2 else 0.0
    return use1, use2, c1, c2


@njit(cache=True)
def mixture_fit(theta, w, i0, q1, m1, v1, q2, m2, v2):
    """Measure of fit of Publ. 2 eq. 4 at (q, mu, sigma^2) of both classes:
    1 - sum (w - model)^2 / sum w^2 over the samples from ``i0`` on, the model
    scaled to the sum of ``w`` (1 = perfect, 0 = no better than zero)."""
    n = theta.shape[0]
    total, energy = _sum_energy(w, i0, n)
    use1, use2, c1, c2 = _gauss_factors(q1, v1, q2, v2)
    if not energy > 0.0:
        return np.nan
    step = (theta[n - 1] - theta[0]) / (n - 1) if n > 1 else 1.0
    scale = total * step
    rss = 0.0
    for i in range(i0, n):
        model = 0.0
        if use1:
            model += c1 * math.exp(-0.5 * (theta[i] - m1) ** 2 / v1)
        if use2:
            model += c2 * math.exp(-0.5 * (theta[i] - m2) ** 2 / v2)
        rss += (w[i] - scale * model) ** 2
    return 1.0 - rss / energy


FIT_BLOCK = 16  # samples per exact anchor of the Gaussian recurrence in mixture_fit_grid


@njit(cache=True)
def is_uniform(theta):
    """Whether theta_i = theta_0 + i h, h = (theta_N-1 - theta_0) / (N - 1),
    exactly: the grid :func:`mixture_fit_grid`'s recurrence is for."""
    n = theta.shape[0]
    if n < 2:
        return False
    h = (theta[n - 1] - theta[0]) / (n - 1)
    i = 0
    while i < n and theta[i] == theta[0] + i * h:
        i += 1
    return i == n


@njit(cache=True)
def mixture_fit_grid(theta, w, i0, q1, m1, v1, q2, m2, v2):
    """:func:`mixture_fit` on a uniform grid without an exp per sample: on
    theta_i = theta_0 + i h the Gaussian obeys g(i+1) = g(i) r(i),
    r(i+1) = r(i) exp(-h^2 / v), and both are anchored with exact exps every
    FIT_BLOCK samples (2 exps per Gaussian and block instead of 16). The
    products drift from the exps by a few ulps per step, so the fit differs
    from :func:`mixture_fit` by ~1e-14 (measured on plant cycles in
    tests/test_estimators.py). A grid that is not uniform, or a Gaussian
    narrower than one sample (sigma < h), takes :func:`mixture_fit`."""
    total, energy = _sum_energy(w, i0, theta.shape[0])
    return _fit_grid(theta, w, i0, is_uniform(theta), total, energy, q1, m1, v1, q2, m2, v2)


@njit(cache=True)
def _fit_grid(theta, w, i0, uniform, total, energy, q1, m1, v1, q2, m2, v2):
    """:func:`mixture_fit_grid` given :func:`is_uniform` of ``theta`` and the
    :func:`_sum_energy` of ``w`` from ``i0``."""
    if not uniform:
        return mixture_fit(theta, w, i0, q1, m1, v1, q2, m2, v2)
    n = theta.shape[0]
    h = (theta[n - 1] - theta[0]) / (n - 1)
    # A Gaussian narrower than a sample (or so narrow that r overflows over the
    # buffer) takes the exps: its anchors could underflow.
    lim = max(h * h, n * h * h / 600.0)
    if (q1 > 0.0 and v1 > 0.0 and not v1 >= lim) or (q2 > 0.0 and v2 > 0.0 and not v2 >= lim):
        return mixture_fit(theta, w, i0, q1, m1, v1, q2, m2, v2)
    use1, use2, c1, c2 = _gauss_factors(q1, v1, q2, v2)
    if not energy > 0.0:
        return np.nan
    scale = total * h
    rho1 = math.exp(-h * h / v1) if use1 else 0.0
    rho2 = math.exp(-h * h / v2) if use2 else 0.0
    rss = 0.0
    g1 = r1 = g2 = r2 = 0.0
    for b in range(i0, n, FIT_BLOCK):
        if use1:
            d = theta[b] - m1
            g1 = math.exp(-0.5 * d * d / v1)
            r1 = math.exp(-(d * h + 0.5 * h * h) / v1)
        if use2:
            d = theta[b] - m2
            g2 = math.exp(-0.5 * d * d / v2)
            r2 = math.exp(-(d * h + 0.5 * h * h) / v2)
        for i in range(b, min(b + FIT_BLOCK, n)):
            model = 0.0
            if use1:
                model += c1 * g1
                g1 *= r1
                r1 *= rho1
            if use2:
                model += c2 * g2
                g2 *= r2
                r2 *= rho2
            rss += (w[i] - scale * model) ** 2
    return 1.0 - rss / energy


@njit(cache=True)
def _select_pair(buf, m, k):
    """(order statistics k - 1 and k) of buf[:m], 0-based (-inf for k - 1 < 0):
    quickselect with a median-of-three pivot and a branch-free three-way
    partition that ping-pongs between buf[:m] and buf[m:2m] (``buf`` at least
    2m long, overwritten). No NaN in buf[:m]."""
    src, dst = 0, m
    off, n = 0, m
    below = -np.inf  # the largest value known to sort before the current part
    while True:
        s = src + off
        x0, x1, x2 = buf[s], buf[s + n // 2], buf[s + n - 1]
        x = max(min(x0, x1), min(max(x0, x1), x2))
        lo, hi = dst, dst + n - 1
        for i in range(s, s + n):
            v = buf[i]
            buf[lo] = v
            buf[hi] = v
            lo += v < x
            hi -= v > x
        nlt, neq = lo - dst, hi + 1 - lo  # buf[dst:lo] < x, buf[hi + 1:dst + n] > x
        if k < nlt:
            off, n = 0, nlt
        elif k < nlt + neq:
            if k - 1 >= nlt:
                return x, x
            top = below
            for i in range(dst, lo):
                top = max(top, buf[i])
            return top, x
        else:
            below = x
            k -= nlt + neq
            off, n = hi + 1 - dst, n - nlt - neq
        src, dst = dst, src


NOISE_BUCKETS = 64  # value buckets of the first pass of the noise sd's median
SMALL_BUCKET = 24  # a bucket up to this full is sorted by insertion, a fuller one selected


@njit(cache=True)
def _select_pair_bucketed(d, m, k, lo, hi, counts, tmp):
    """:func:`_select_pair` of ``d[:m]`` (left as it is), all of whose values
    lie in [``lo``, ``hi``]. One pass counts them into ``counts.size`` equal
    buckets of value; the bucket index int((v - lo) * scale) is monotone in v
    (each operation rounds monotonically), so order statistic k lies in the
    bucket where the counts pass k, and k - 1 lies there too or is the largest
    value of the buckets below. That bucket is copied to ``tmp`` (at least 2m
    long) and ordered there. The same two values as a selection over all of
    ``d[:m]``, found in about two passes instead of a quickselect's partitions."""
    below = -np.inf
    if not hi > lo:  # all equal
        return (lo if k >= 1 else below), lo
    nb = counts.shape[0]
    scale = (nb - 1) / (hi - lo)
    if not (hi < np.inf and scale < np.inf):
        for i in range(m):
            tmp[i] = d[i]
        return _select_pair(tmp, m, k)
    for b in range(nb):
        counts[b] = 0
    for i in range(m):
        counts[int((d[i] - lo) * scale)] += 1
    cum, bk = 0, 0
    while cum + counts[bk] <= k:
        cum += counts[bk]
        bk += 1
    r = k - cum  # rank of order statistic k in its bucket
    j = 0
    for i in range(m):  # branch-free: b < bk is a coin toss
        v = d[i]
        b = int((v - lo) * scale)
        tmp[j] = v
        j += b == bk
        u = v if b < bk else below
        below = u if u > below else below
    if j > SMALL_BUCKET:
        a, x = _select_pair(tmp, j, r)
        return (a if r >= 1 else below), x
    for i in range(1, j):
        v = tmp[i]
        q = i
        while q > 0 and tmp[q - 1] > v:
            tmp[q] = tmp[q - 1]
            q -= 1
        tmp[q] = v
    return (tmp[r - 1] if r >= 1 else below), tmp[r]


@njit(cache=True)
def _noise_sd(y, i0, d, counts):
    """:func:`noise_sd` with ``d`` (at least 3 (N - i0 - 1) long) and
    ``counts`` (NOISE_BUCKETS integers) as scratch. The median is
    ``np.median``'s: the middle order statistic, or the mean (a + b) / 2 of
    the two middle ones, found by :func:`_select_pair_bucketed`."""
    n = y.shape[0] - i0
    if n < 3:
        return 0.0
    m = n - 1
    lo, hi = np.inf, -np.inf
    for i in range(m):
        v = abs(y[i0 + i + 1] - y[i0 + i])
        if v != v:
            return np.nan
        d[i] = v
        lo = min(lo, v)
        hi = max(hi, v)
    a, b = _select_pair_bucketed(d, m, m >> 1, lo, hi, counts, d[m:])
    med = b if m & 1 else (a + b) / 2
    return 1.482602 * med / math.sqrt(2.0)


@njit(cache=True)
def noise_sd(y, i0):
    """Robust white-noise standard deviation of y[i0:]: MAD of the first
    differences (slow signal cancels in a difference, the few steep flame-front
    samples do not move a median), divided by sqrt(2)."""
    return _noise_sd(y, i0, np.empty(3 * max(y.shape[0] - i0 - 1, 0)),
                     np.empty(NOISE_BUCKETS, dtype=np.int64))


@njit(cache=True)
def _pairwise_sum(a, lo, n):
    """numpy's pairwise summation of a[lo:lo + n] (``np.add.reduce``: eight
    accumulators in blocks of up to 128, halves above), bit for bit."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    if n <= 128:
        r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
        r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
        i = lo + 8
        end = lo + n - n % 8
        while i < end:
            r0 += a[i]
            r1 += a[i + 1]
            r2 += a[i + 2]
            r3 += a[i + 3]
            r4 += a[i + 4]
            r5 += a[i + 5]
            r6 += a[i + 6]
            r7 += a[i + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < lo + n:
            res += a[i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return _pairwise_sum(a, lo, n2) + _pairwise_sum(a, lo + n2, n - n2)


@njit(cache=True)
def sum_from(a, lo):
    """``np.sum(a[lo:])`` of a 1-D float array, the same bits, inside numba."""
    return _pairwise_sum(a, lo, max(a.shape[0] - lo, 0))


@njit(cache=True)
def _var_from(theta, w, lo, mu, total):
    """The variance of :func:`_weighted_moments` of ``w`` whose samples before
    ``lo`` are zero (they would add exact zeros: the same value), given its
    mean ``mu``: the sum over ``lo`` on of w (theta - mu)^2, over ``total``.
    The mean is sum(w theta) / total, summed in the same order (its callers
    add it up with the sum of ``w``)."""
    var = 0.0
    for i in range(lo, theta.shape[0]):
        var += w[i] * (theta[i] - mu) ** 2
    return var / total


@njit(cache=True)
def _step(x, p, mu, q1, m1, v1, m2, v2):
    """One threshold of :func:`kullback_scan`'s recursion: class 1 gains the
    sample at ``x`` of weight ``p``. Returns q1, mu1, var1, mu2, var2, q2."""
    q1_new = q1 + p
    if q1_new > 0.0:
        m1_new = (q1 * m1 + x * p) / q1_new
        v1 = (q1 * (v1 + (m1 - m1_new) ** 2) + p * (x - m1_new) ** 2) / q1_new
        m1 = m1_new
    q2_old = 1.0 - q1
    q2_new = 1.0 - q1_new
    if q2_new > 0.0:
        m2_new = (mu - q1_new * m1) / q2_new
        v2 = (q2_old * (v2 + (m2 - m2_new) ** 2) - p * (x - m2_new) ** 2) / q2_new
        m2 = m2_new
    else:
        m2, v2 = np.nan, 0.0
    return q1_new, m1, v1, m2, v2, q2_new


@njit(cache=True)
def _scan_from(theta, w, lo, total, mu, var, q_min, var1_min, var2_min, keep_trace, trace, out):
    """:func:`kullback_scan` of ``w`` whose samples before ``lo`` are zero, given
    their sum and moments: the same best split, bit for bit. A threshold before
    ``lo`` leaves every class unchanged (class 1 empty, skipped), so the scan
    starts at ``lo``. It stops once class 2 is lighter than ``q_min``: q2 only
    falls, so no later threshold can be taken. Returns (best t, the last t
    scanned); with ``keep_trace`` the trace columns lo..last are written, and
    :func:`_extend_trace` continues them."""
    n = theta.shape[0]
    for k in range(8):
        out[k] = np.nan
    q1, m1, v1 = 0.0, 0.0, 0.0
    m2, v2 = mu, var
    best_t, best_j = -1, np.inf
    last = lo - 1
    for t in range(lo, n - 1):
        q1, m1, v1, m2, v2, q2 = _step(theta[t], w[t] / total, mu, q1, m1, v1, m2, v2)
        if q2 <= q_min and not keep_trace:
            break
        last = t
        j = _criterion(q1, v1, q2, v2, q_min, var1_min, var2_min)
        if keep_trace:
            _keep_column(trace, t, q1, m1, v1, m2, v2, j)
            if q2 <= q_min:
                break
        if j < best_j:
            best_j, best_t = j, t
            _keep_split(out, theta, t, j, q1, m1, v1, q2, m2, v2)
    return best_t, last


@njit(cache=True)
def _extend_trace(theta, w, total, mu, q_min, var1_min, var2_min, trace, last, upto):
    """Continue the trace of :func:`_scan_from` (written up to column ``last``
    >= its start) to column ``upto``, from the state kept in the trace; returns
    the new last column."""
    for t in range(last + 1, upto + 1):
        q1, m1, v1, m2, v2, q2 = _step(theta[t], w[t] / total, mu, trace[0, t - 1],
                                       trace[1, t - 1], trace[2, t - 1], trace[3, t - 1],
                                       trace[4, t - 1])
        _keep_column(trace, t, q1, m1, v1, m2, v2,
                     _criterion(q1, v1, q2, v2, q_min, var1_min, var2_min))
    return max(last, upto)


@njit(cache=True)
def _has_valley(w, lo, t, n, frac):
    """Whether ``w`` dips below ``frac`` of the lower of the two class maxima
    (class 1 = ``w[lo:t+1]``, class 2 = ``w[t+1:n]``) somewhere between them."""
    i1, i2 = lo, t + 1
    for i in range(lo, t + 1):
        if w[i] > w[i1]:
            i1 = i
    for i in range(t + 1, n):
        if w[i] > w[i2]:
            i2 = i
    low = w[i1]
    for i in range(i1, i2 + 1):
        if w[i] < low:
            low = w[i]
    return low < frac * min(w[i1], w[i2])


@njit(cache=True)
def _log_parabola_vertex(theta, w, j, first, n, cut):
    """Vertex of the parabola fitted (least squares) to log w over the run of
    samples above ``cut`` around ``w[j]``, the maximum of ``w[first:n]``; NaN when the
    run has fewer than 3 samples, the parabola opens upwards or its vertex
    falls outside the run.

    A Gaussian is a parabola in log, so on the top of the post-flame hump the
    vertex is its peak: unlike a centroid it is not pulled late by the hump's
    skew (the current follows the pressure, which falls slower than it rises)
    nor shifted when the ignition window cuts the rising flank below ``cut``.
    """
    lo, hi = j, j
    while lo > first and w[lo - 1] > cut:
        lo -= 1
    while hi < n - 1 and w[hi + 1] > cut:
        hi += 1
    m = hi - lo + 1
    if m < 3:
        return np.nan
    xm = 0.0
    for i in range(lo, hi + 1):
        xm += theta[i]
    xm /= m
    # centred on the run's mean angle: well-conditioned normal equations
    c2, c1 = least_squares_parabola(theta[lo:hi + 1] - xm, np.log(w[lo:hi + 1]))
    if not c2 < 0.0:
        return np.nan
    v = xm - c1 / (2.0 * c2)
    if not theta[lo] <= v <= theta[hi]:
        return np.nan
    return v


@njit(cache=True)
def kullback_corrected_kernel(theta, y, i0, sd, lone_ok, params, uniform, w, trace, tmp, out):
    """One cycle of the corrected estimator (see :func:`kullback_corrected`).

    ``y``: ion current (uA), used from sample ``i0`` (the end of the ignition
    window, 0 <= i0) on. ``sd``: its :func:`noise_sd` from ``i0``. ``lone_ok``:
    whether the one-mode hypothesis is admissible. ``params``: see
    :func:`corr_params`. ``uniform``: :func:`is_uniform` of ``theta``.
    ``w`` (N), ``trace`` (6, N) and ``tmp`` (8) are scratch; ``out`` (N_CORR)
    receives the CORR_FIELDS.

    Class 2 is rescanned in place (the scan from a start index, the samples
    before it counting as zero) instead of on a masked copy; every sum runs
    over the same non-zero samples in the same order as the plain
    formulation, so the results are the same bits. Sums over the same samples
    share a loop (the charge, the first moment and the energy of the fit).
    """
    k_noise, q_min, var2_min, ff_sd_max = params[0], params[1], params[2], params[3]
    width_ratio, strip_margin, top_frac = params[4], params[5], params[6]
    n = theta.shape[0]
    for k in range(N_CORR):
        out[k] = np.nan
    floor = k_noise * sd
    lo = min(max(i0, 0), n)
    for i in range(lo):
        w[i] = 0.0
    total, first_moment, energy = 0.0, 0.0, 0.0
    for i in range(lo, n):
        v = y[i] - floor
        v = v if v > 0.0 else 0.0
        w[i] = v
        total += v
        first_moment += v * theta[i]
        energy += v * v
    out[9] = sd
    if not total > 0.0:
        return
    mu = first_moment / total
    var = _var_from(theta, w, lo, mu, total)

    # (a) Two modes, with the prior on each mode's weight and the post flame's width.
    t, last = _scan_from(theta, w, lo, total, mu, var, q_min, VAR_MIN_DEG2, var2_min, True,
                         trace, tmp)
    # (b) One mode: the t = -1 end of the scan (class 1 empty, J1 = 1/2 log sigma^2),
    # which is what is left when the flame front lies inside the ignition window.
    j_uni = 0.5 * math.log(var) if var > 0.0 else np.inf
    mode = 0
    if t < 0 and not lone_ok:
        return
    if t < 0 or (lone_ok and j_uni <= tmp[2]):
        t = -1
    else:
        # (c) A narrow leading mode inside class 2 is a (second) flame-front peak.
        for _ in range(MAX_STRIPS):
            total2, moment2 = 0.0, 0.0
            for i in range(t + 1, n):
                total2 += w[i]
                moment2 += w[i] * theta[i]
            if not total2 > 0.0:
                break
            mu2 = moment2 / total2
            var2 = _var_from(theta, w, t + 1, mu2, total2)
            s, _ = _scan_from(theta, w, t + 1, total2, mu2, var2, q_min, VAR_MIN_DEG2,
                              var2_min, False, trace, tmp)
            if s < 0:
                break
            last = _extend_trace(theta, w, total, mu, q_min, VAR_MIN_DEG2, var2_min, trace,
                                 last, t)
            j_single = 0.5 * math.log(trace[4, t])
            if (tmp[5] < ff_sd_max**2 and tmp[7] > width_ratio**2 * tmp[5]
                    and tmp[2] < j_single + strip_margin):
                t = s
                mode += 1
            else:
                break
    # (c') No valley between the classes: the split cut one hump in two (a
    # skewed or window-truncated post flame alone, the flame front hidden in a
    # long ignition window); take it as one mode when that is admissible.
    if t >= 0 and lone_ok and not _has_valley(w, lo, t, n, params[8]):
        t = -1
        mode = 0
    # (d) PPP: centroid of class 2 above top_frac of its peak (w is 0 before lo).
    first = max(t + 1, lo)
    peak, top = 0.0, first
    for i in range(first, n):
        if w[i] > peak:
            peak, top = w[i], i
    cut = top_frac * peak
    num, den = 0.0, 0.0
    for i in range(first, n):
        if w[i] > cut:
            num += (w[i] - cut) * theta[i]
            den += w[i] - cut
    if not den > 0.0:
        return
    out[0] = num / den
    out[10] = peak
    if params[7] > 0.0:
        vertex = _log_parabola_vertex(theta, w, top, first, n, params[7] * peak)
        if math.isfinite(vertex):
            out[0] = vertex
    spread = 0.0
    for i in range(first, n):
        if w[i] > cut:
            spread += (w[i] - cut) * (theta[i] - out[0]) ** 2
    out[12] = math.sqrt(spread / den)
    out[14] = w[i0] / peak if i0 < n else np.nan
    if t >= 0:
        # First flame-front peak: the first local maximum of class 1 above half its maximum.
        top1 = 0.0
        for i in range(i0, t + 1):
            if w[i] > top1:
                top1 = w[i]
        for i in range(i0, t + 1):
            left = w[i - 1] if i > i0 else 0.0
            right = w[i + 1]
            if w[i] >= 0.5 * top1 and w[i] >= left and w[i] >= right:
                # A maximum on the window's first sample is the flank of a peak
                # the ignition window hides: its angle is unknown (NaN), not
                # the window's end.
                if i > i0 or i0 == 0:
                    out[13] = theta[i]
                break
    if t < 0:
        out[1] = theta[i0] - 0.5 if i0 < n else np.nan
        out[2] = j_uni
        out[3], out[6], out[7], out[8] = 0.0, 1.0, mu, var
        out[11] = -1.0
    else:
        _extend_trace(theta, w, total, mu, q_min, VAR_MIN_DEG2, var2_min, trace, last, t)
        out[1] = 0.5 * (theta[t] + theta[t + 1])
        out[2] = trace[5, t]
        out[3], out[4], out[5] = trace[0, t], trace[1, t], trace[2, t]
        out[6], out[7], out[8] = 1.0 - trace[0, t], trace[3, t], trace[4, t]
        out[11] = float(mode)
    if i0 != lo:  # i0 < 0: the fit's sums start elsewhere
        total, energy = _sum_energy(w, i0, n)
    out[15] = _fit_grid(theta, w, i0, uniform, total, energy, out[3], out[4], out[5], out[6],
                        out[7], out[8])


@njit(cache=True)
def kullback_corrected_batch_kernel(theta, y, i0, lone_ok, params, out):
    """:func:`kullback_corrected_kernel` over the rows of ``y`` (noise sd
    included); ``i0`` and ``lone_ok`` per row."""
    n = theta.shape[0]
    w, d = np.empty(n), np.empty(3 * n)
    counts = np.empty(NOISE_BUCKETS, dtype=np.int64)
    trace = np.empty((6, n))
    tmp = np.empty(8)
    uniform = is_uniform(theta)
    for c in range(y.shape[0]):
        sd = _noise_sd(y[c], i0[c], d, counts)
        kullback_corrected_kernel(theta, y[c], i0[c], sd, lone_ok[c], params, uniform, w, trace,
                                  tmp, out[c])


def kullback_corrected(theta_deg: np.ndarray, ion_ua: np.ndarray, start_index: int,
                       lone_ok: bool = True, **params: float) -> dict[str, float]:
    """Kullback estimate with the overlapping-mode correction (our design; the
    thesis's "correction based on prior knowledge", Publ. 2 Sec. 5.3, is not
    given). ``ion_ua`` is the raw current; samples before ``start_index`` (the
    ignition window, Publ. 2 eq. 1) are ignored. Steps:

    1. Noise floor: ``k_noise`` robust noise sd's are subtracted and the rest
       clipped at 0. Clipped white noise has a positive mean; left in, it forms
       a wide flat "mode" over the empty end of the buffer that pulls mu2 late.
    2. Prior on the split, H(t) = J1(t) if both modes hold >= ``q_min`` of the
       charge and the post-flame mode is wider than sqrt(``var2_min``), else
       +inf (the pseudo-code's Compute_correction(J1, t)).
    3. One mode: the empty-class-1 end of the scan, J1 = 1/2 log sigma^2, wins
       if lower. At high speed the flame front lies inside the ringing window
       and the windowed current is the post flame alone. Only admissible when
       ``lone_ok`` (the caller knows whether the window is long enough to hide
       a flame front); otherwise a lone mode is a flame front.
    4. Double flame front: class 2 is rescanned on its own; a leading sub-mode
       narrower than ``ff_sd_max`` and than the trailing one (by
       ``width_ratio``) that lowers the criterion is a flame-front peak and is
       moved to class 1 (at most MAX_STRIPS times).
    5. Location: the flame front's tail under the post flame's rising edge and
       the post flame's own skew (the current follows the pressure, which
       falls slower than it rises) pull the class mean away from the peak, so
       the PPP is the centroid of class 2 above ``top_frac`` of its maximum.

    Returns the CORR_FIELDS; ``mode`` is -1 (one mode), or the number of
    flame-front peaks moved out of class 2.

    Measured effect, step by step, on 2013 plant cycles that have a post
    flame (saab preset, 1500-4000 rpm, 30-90 kPa, SA 35-5 deg BTDC, true PPP
    5-30 deg; error of the returned PPP, no status filtering):

        as printed                bias 27.7  RMS 37.5  median |e| 7.8  95 % 63
        + noise floor             bias  3.1  RMS  8.6  median |e| 0.9  95 % 23
        + priors on the split     bias  0.7  RMS  3.0  median |e| 0.9  95 % 5.0
        + one-mode hypothesis     bias  0.4  RMS  2.2  median |e| 0.9  95 % 3.4
        + flame-front strip       bias  0.7  RMS  2.1  median |e| 0.8  95 % 2.7
        + top-30 % centroid       bias  0.1  RMS  1.9  median |e| 0.5  95 % 1.4

    (deg). Every step is kept because it helps; ``top_frac`` 0.2-0.4 and
    ``k_noise`` 3-4 are equally good, ``k_noise`` 2 lets noise modes back in.
    """
    theta = np.ascontiguousarray(theta_deg, dtype=float)
    y = np.ascontiguousarray(np.atleast_2d(ion_ua), dtype=float)
    out = np.empty((1, N_CORR))
    kullback_corrected_batch_kernel(theta, y, np.array([start_index], dtype=np.int64),
                                    np.array([lone_ok]), corr_params(**params), out)
    return dict(zip(CORR_FIELDS, out[0].tolist(), strict=True))

"""PPP estimators from the ion current: one small interface, several methods.

Like python-can's interfaces, every method is a subclass of :class:`Estimator`
registered under a name and built with :func:`get_estimator`::

    est = get_estimator("kullback")
    e = est.estimate(theta_deg, ion_ua, spark_advance_deg, rpm)
    if e.status == "ok":
        use(e.ppp_deg)

``kullback-raw``  Publ. 2 Sec. 5 as printed (window, normalise, scan, mu2).
``kullback``      the same scan with our overlapping-mode correction
                  (:func:`pc_host.kullback.kullback_corrected`).
``lsq2``          Publ. 1 eq. 3, two Gaussians, least squares.
``lsq3``          double flame front + post flame (Publ. 1 Fig. 11).

The base class does what all methods share: input checks, the ignition
window (Publ. 2 eq. 1), the noise estimate and the misfire test. Each method
returns a PPP, a measure of fit in [.., 1] (1 - residual energy / signal
energy of its model on the windowed samples, the thesis's "measure of fit",
Publ. 3 Sec. 4) and whether it found a post flame. Statuses, in the order
they are tested:

``failed``         bad input or no estimate (non-finite, outside the buffer).
``misfire``        charge from the spark on below ``misfire_frac`` of the
                   expected charge and not significant against the noise.
``no_post_flame``  what was found does not pass :class:`PostFlamePrior`.
``poor_fit``       fit below ``fit_min`` (per method: 0.5 for the Kullback
                   moment model, 0.85 for the least-squares fits).
``ok``             use it.

The expected charge is ``expected_charge_uadeg`` if given, else the running
median of the last ``history`` cycles that were not misfires (an estimator
object is meant to follow one cylinder).

Baseline: an ion-sense circuit has a DC offset that drifts slowly (bias
current, leakage across the plug's insulator, temperature; a few per cent of
the post-flame peak). It is subtracted before anything else. Each cycle
measures it as the mean of the samples before the spark (no ions can exist
yet) and of the buffer's last ``BASELINE_TAIL`` samples (90 deg after TDC
the gas has expanded and cooled, and thermal ionisation is gone); the
baseline used is that measurement smoothed over cycles (exponentially, gain
``BASELINE_GAIN``), because one cycle's ~20 samples know it to only ~0.15
uA, which over the ~120 samples of the misfire sum is 15 % of a light-load
charge, while the offset drifts over seconds. Left in, an offset of 3 % of
the post-flame peak adds a charge over the samples after the window that
hides most misfires.

Misfire charge: the signed sum of the current from the spark to the end of
the buffer, not only after the ignition window. At high speed the window
(Publ. 2 eq. 1, 35 deg at 6500 rpm) holds the whole flame front, and a cycle
with a weak post flame then has almost no charge after it, like a misfire.
Inside the window, the coil's ringing is an oscillation whose signed sum is
close to zero, and the clipped spike is negative: a misfire still sums to
nothing, while a flame front adds its charge. On plant cycles at 1000-6500
rpm and 35-100 kPa, a misfire sums to at most 7 % of the median fired
charge and 99 % of fired cycles to at least 25 % of it (the charge after the
window alone: 5 % against 3 % at 6500 rpm, no margin).
"""

from __future__ import annotations

import functools
import math
import statistics
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from pc_host import kullback as kb
from pc_host.lsq import fit_gaussians
from pc_host.window import DEFAULT_EXTRA_DEG, RINGING_DEG_AT_REF, RINGING_REF_RPM, window_ion

STATUSES = ("ok", "misfire", "no_post_flame", "poor_fit", "failed")
OK, MISFIRE, NO_POST_FLAME, POOR_FIT, FAILED = range(len(STATUSES))  # batch status codes

MISFIRE_FRAC = 0.12  # of the expected (median) charge from the spark on
MISFIRE_Z = 3.0  # ... and the charge must exceed this many noise sd's of a sum
MIN_HISTORY = 5
BASELINE_TAIL = 10  # samples at the end of the buffer that join the pre-spark ones
BASELINE_GAIN = 1.0 / 16.0  # per cycle: the offset drifts over seconds, not cycles


@dataclass(frozen=True)
class PostFlamePrior:
    """When a found mode counts as a post flame (thresholds measured on plant
    cycles, see tests/test_estimators.py).

    ``snr_min``: its peak over the noise sd. ``q_min``: its share of the charge.
    ``top_sd_deg``: range of the spread of its part above 30 % of its peak (a
    flame-front peak is narrower, a noise plateau wider). ``delay_ratio_min``:
    the post flame follows the pressure peak, which comes at least twice as
    long after the spark as the first flame-front peak; a second flame-front
    peak comes 1.4-2.1 (``second_ratio_max``) times as long after it, so where
    the ignition window can hide the first peak, the one found may be the
    second and the bound is divided by that ratio. ``edge_max``: a lone mode (flame
    front inside the ignition window) must rise after the window; if the
    current at the window end is above this fraction of the peak, the mode is
    what is left of a flame front, falling from there. (At 6500 rpm the
    window ends a few degrees before the PPP at full load and cuts the post
    flame's rising flank: the current there is 70-95 % of the peak, which
    a bound of 0.6 rejected in nine cycles out of ten.) ``lone_window_min_deg``: a lone mode is
    only taken for a post flame when the ignition window (spark to window end)
    is at least this long: shorter windows cannot hide a flame front, whose
    first peak comes 0.4-0.7 flame-development angles after the spark.
    ``ppp_min_deg``: the pressure peak of a fired cycle comes after TDC
    (before it, compression and combustion both raise the pressure), and in
    the thesis's spark sweep from 35 to 4 deg BTDC no earlier than 7 deg ATDC
    (Publ. 3 Sec. 5); a mode peaking before this angle is a flame-front peak
    just after a long ignition window. ``ppp_delay_min_deg``: the pressure
    peak comes after the flame development (10 % burned, at least 16 deg after
    the spark on the thesis's engine, Publ. 7 Fig. 15) and a good part of the
    rapid burn (13-38 deg there); a mode peaking sooner after the spark is a
    flame-front peak (the second one of a double flame front, when the post
    flame is missing). At 20 deg it removed every such outlier on plant
    cycles at 1000-6500 rpm and cost no fired cycle's estimate; 24 deg cost
    fast full-load burns at 1000 rpm 6 % of theirs.
    """

    snr_min: float = 6.0
    q_min: float = 0.1
    top_sd_deg: tuple[float, float] = (2.5, 8.0)
    delay_ratio_min: float = 2.0
    edge_max: float = 0.97
    lone_window_min_deg: float = 15.0
    ppp_min_deg: float = 3.0
    second_ratio_max: float = 2.1
    ppp_delay_min_deg: float = 20.0


class Estimate(NamedTuple):
    """PPP estimate of one cycle (deg ATDC; NaN when there is none). A named tuple:
    immutable, and built at a fraction of a frozen dataclass's cost, which counts
    when a batch makes one per cycle at a few µs each."""

    ppp_deg: float
    status: str
    fit: float


class EstimateBatch(Sequence):
    """The estimates of a batch, one per row, held as columns: ``ppp_deg`` and
    ``fit`` (float arrays) and ``code`` (index into :data:`STATUSES`). A
    sequence of :class:`Estimate`: indexing or iterating builds the records
    (the values of :meth:`Estimator.estimate`, cycle by cycle), so a caller
    that reads the columns makes no per-row object."""

    __slots__ = ("ppp_deg", "code", "fit")

    def __init__(self, ppp_deg: np.ndarray, code: np.ndarray, fit: np.ndarray) -> None:
        self.ppp_deg, self.code, self.fit = ppp_deg, code, fit

    def __len__(self) -> int:
        return self.code.shape[0]

    def __getitem__(self, k):
        if isinstance(k, slice):
            return EstimateBatch(self.ppp_deg[k], self.code[k], self.fit[k])
        return Estimate(float(self.ppp_deg[k]), STATUSES[self.code[k]], float(self.fit[k]))

    def __iter__(self) -> Iterator[Estimate]:
        return map(Estimate, self.ppp_deg.tolist(), [STATUSES[c] for c in self.code.tolist()],
                   self.fit.tolist())

    def __repr__(self) -> str:
        return f"EstimateBatch({len(self)} rows)"

    @property
    def status(self) -> np.ndarray:
        """The status names, one per row."""
        return np.array(STATUSES)[self.code]


@dataclass(frozen=True)
class WindowedCycle:
    """One cylinder-cycle after the ignition window.

    ``ion_ua``: the current less its baseline; ``i0``: first sample after
    theta_end + extra; ``noise_sd_ua``: robust noise sd after the window;
    ``charge_uadeg``: unclipped sum from the spark on times the sample spacing
    (zero-mean noise and ringing add no bias to it); ``windowed`` (computed
    when first asked for): the current with the ignition phase zeroed and
    negatives clipped."""

    theta_deg: np.ndarray
    ion_ua: np.ndarray
    i0: int
    noise_sd_ua: float
    charge_uadeg: float
    spark_advance_deg: float
    rpm: float
    extra_deg: float = DEFAULT_EXTRA_DEG

    @cached_property
    def windowed(self) -> np.ndarray:
        return window_ion(self.theta_deg, self.ion_ua, self.spark_advance_deg, self.rpm,
                          self.extra_deg)


@njit(cache=True)
def _cycle_baseline(theta, y, spark_deg, tail):
    """Mean of the samples before the spark (up to 1 deg before it) and of
    the last ``tail`` samples: one cycle's measurement of the offset."""
    n = theta.shape[0]
    total, m = 0.0, 0
    for i in range(n):
        if theta[i] < spark_deg - 1.0 or i >= n - tail:
            total += y[i]
            m += 1
    return total / m if m else 0.0


@njit(cache=True)
def _track_baseline(state, measured):
    """The baseline after this cycle's ``measured`` one: ``state`` is
    (baseline, cycles seen), updated in place; the first cycle sets it."""
    state[1] += 1.0
    gain = max(BASELINE_GAIN, 1.0 / state[1])  # a plain mean until 1/gain cycles
    state[0] += gain * (measured - state[0])
    return state[0]


@njit(cache=True)
def _prepare_row(theta, y, sa, rpm, extra, floor, d, counts):
    """(i0, noise sd, raw charge, measured baseline, spark index) of one
    cycle, i0 = -1 for non-finite input or sums that overflow: i0 is the
    first theta >= theta_end + extra (Publ. 2 eq. 1, as ``np.searchsorted``),
    the noise sd is ``kb.noise_sd`` from there (differences: the baseline
    cancels), the raw charge the sum of ``y`` from the spark index on times
    the sample spacing, before the baseline is taken off (:func:`_charge`),
    each sample clipped at ``floor`` (the bottom of the DAQ's range, where the
    spike at the spark is clipped: a source that does not clip it, e.g. a
    file, gives the same charge). ``theta`` is finite; ``d`` (three times its length) and ``counts``
    (``kb.NOISE_BUCKETS``) are scratch."""
    n = theta.shape[0]
    if not (math.isfinite(sa) and math.isfinite(rpm) and rpm > 0.0):
        return -1, np.nan, np.nan, np.nan, 0
    finite = True
    for i in range(n):  # branch-free, so it vectorises
        finite &= abs(y[i]) < np.inf
    if not finite:
        return -1, np.nan, np.nan, np.nan, 0
    base = _cycle_baseline(theta, y, -sa, BASELINE_TAIL)
    step = (theta[n - 1] - theta[0]) / (n - 1)
    start = -sa + RINGING_DEG_AT_REF * rpm / RINGING_REF_RPM + extra
    i0 = np.searchsorted(theta, start)
    ks = np.searchsorted(theta, -sa)
    sd = kb._noise_sd(y, i0, d, counts)
    charge = 0.0
    for i in range(ks, n):
        charge += max(y[i], floor)
    charge *= step
    if not (abs(sd) < np.inf and abs(charge) < np.inf and abs(base) < np.inf):
        # finite samples whose sums overflow: a charge of inf or NaN would
        # poison the misfire median of every cycle after it
        return -1, np.nan, np.nan, np.nan, 0
    return i0, sd, charge, base, ks


@njit(cache=True)
def _charge(raw, baseline, ks, n, step):
    """The charge from spark index ``ks`` of ``n`` on, less the baseline."""
    return raw - baseline * (n - ks) * step


@njit(cache=True)
def _prepare_one(theta, y, sa, rpm, extra, floor):
    return _prepare_row(theta, y, sa, rpm, extra, floor, np.empty(3 * theta.shape[0]),
                        np.empty(kb.NOISE_BUCKETS, dtype=np.int64))


@njit(cache=True)
def _prepare_batch(theta, ion, sa, rpm, extra, floor, i0, sd, charge, base, ks):
    """:func:`_prepare_row` for each row of ``ion``."""
    d, counts = np.empty(3 * theta.shape[0]), np.empty(kb.NOISE_BUCKETS, dtype=np.int64)
    for c in range(ion.shape[0]):
        i0[c], sd[c], charge[c], base[c], ks[c] = _prepare_row(theta, ion[c], sa[c], rpm[c],
                                                               extra, floor, d, counts)


@njit(cache=True)
def _history_sorted(ring, count, head):
    """The ``count`` charges of the history ring (the oldest at ``head``),
    sorted, in an array of the ring's capacity."""
    cap = ring.shape[0]
    srt = np.empty(cap)
    for j in range(count):
        srt[j] = ring[(head + j) % cap]
    srt[:count] = np.sort(srt[:count])
    return srt


@njit(cache=True)
def _is_misfire(n, k, step, sd, charge, z, frac, fixed, expected, min_history, srt, count):
    """:meth:`Estimator.is_misfire` of a cycle whose charge sums the samples
    from ``k`` of ``n`` on; the expected charge is ``expected`` if ``fixed``,
    else the median (``statistics.median``'s) of the ``count`` sorted charges
    ``srt``."""
    bound = z * sd * math.sqrt(max(n - k, 1)) * step
    if fixed:
        x = frac * expected
        bound = x if x > bound else bound
    elif count >= min_history:
        h = count // 2
        med = srt[h] if count % 2 else (srt[h - 1] + srt[h]) / 2
        x = frac * med
        bound = x if x > bound else bound
    return charge < bound


@njit(cache=True)
def _history_push(q, ring, srt, count, head):
    """Append charge ``q`` to the history ring (and its sorted copy) as the
    deque does, dropping the oldest when full. Returns (count, head)."""
    cap = ring.shape[0]
    if cap == 0:
        return count, head
    if count == cap:  # the deque drops its oldest charge
        old = ring[head]
        ring[head] = q
        head = (head + 1) % cap
        j = 0
        while j < count - 1 and srt[j] != old:
            j += 1
        for m in range(j, count - 1):
            srt[m] = srt[m + 1]
        count -= 1
    else:
        ring[(head + count) % cap] = q
    j = count
    while j > 0 and srt[j - 1] > q:
        srt[j] = srt[j - 1]
        j -= 1
    srt[j] = q
    return count + 1, head


@njit(cache=True)
def _misfire_scan(theta, i0, ks, sd, charge, base, z, frac, fixed, expected, min_history,
                  ring, count, head, state, code):
    """The sequential part of :meth:`Estimator.estimate` over a batch: for each
    row (i0 = -1: bad input) its code, 0 fired, 1 failed, 2 misfire, the
    baseline tracked (``state``, see :func:`_track_baseline`; ``base`` and
    ``charge`` become the baseline used and the charge less it) and the
    charge history updated as the per-cycle calls would. ``ring`` (capacity
    = history) holds ``count`` charges, the oldest at ``head``. Returns
    (count, head)."""
    n = theta.shape[0]
    step = (theta[n - 1] - theta[0]) / (n - 1)
    srt = _history_sorted(ring, count, head)
    for c in range(i0.shape[0]):
        k = i0[c]
        if k < 0:
            code[c] = 1
            continue
        base[c] = _track_baseline(state, base[c])
        charge[c] = _charge(charge[c], base[c], ks[c], n, step)
        if k >= n - 4:
            code[c] = 1
        elif _is_misfire(n, ks[c], step, sd[c], charge[c], z, frac, fixed, expected,
                         min_history, srt, count):
            code[c] = 2
        else:
            code[c] = 0
            count, head = _history_push(charge[c], ring, srt, count, head)
    return count, head


@njit(cache=True)
def _delay_ratio(delay_ratio_min, second_ratio_max, lone_ok):
    """The post flame's least delay after the spark, in multiples of the
    flame-front peak's found in class 1: where the ignition window can hide
    the first peak, the one found may be the second, which comes up to
    ``second_ratio_max`` times as late."""
    return delay_ratio_min / second_ratio_max if lone_ok else delay_ratio_min


@njit(cache=True)
def _corrected_status(theta, i0, sa, r, k_noise, prior, fit_min, lone_ok):
    """(status code, PPP, fit) of a fired cycle from the corrected kernel's
    row ``r``: :meth:`KullbackCorrected._estimate` and :meth:`Estimator._status`,
    the same IEEE operations. ``prior``: the :class:`PostFlamePrior` fields
    as (snr_min, q_min, top_sd lo, top_sd hi, delay_ratio_min, edge_max,
    ppp_min_deg, second_ratio_max, ppp_delay_min_deg); ``lone_ok``: the window can hide the first
    flame-front peak."""
    ppp, fit = r[0], r[15]
    if not math.isfinite(ppp):  # no admissible split: flame front only
        return NO_POST_FLAME, np.nan, np.nan
    sd = r[9]
    ig = -sa
    ff = r[13]
    lone = r[11] < 0
    found = (r[10] + k_noise * sd >= prior[0] * sd and r[6] >= prior[1]
             and prior[2] <= r[12] <= prior[3]
             and (not lone or r[14] <= prior[5])
             and (lone or not math.isfinite(ff) or ff <= ig
                  or ppp - ig >= _delay_ratio(prior[4], prior[7], lone_ok) * (ff - ig)))
    if not found or ppp < prior[6] or ppp - ig < prior[8]:
        return NO_POST_FLAME, ppp, fit
    if not theta[i0] - 1.0 <= ppp <= theta[theta.shape[0] - 1]:
        return FAILED, np.nan, fit
    if not fit >= fit_min:
        return POOR_FIT, ppp, fit
    return OK, ppp, fit


@njit(cache=True)
def _corrected_batch(theta, ion, sa, rpm, extra, floor, uniform, params, prior, lone_min,
                     fit_min, z, frac, fixed, expected, min_history, ring, count, head, state,
                     ppp, code, fit):
    """:meth:`KullbackCorrected.estimate` for each row of ``ion``, in order, in
    one pass: checks, window, noise, baseline (``state`` as in
    :func:`_track_baseline`), charge, misfire test against the running
    history (``ring``, ``count``, ``head`` as in :func:`_misfire_scan`),
    the corrected kernel and the status. Fills ``ppp``, ``code`` (index into
    STATUSES) and ``fit``; returns (count, head)."""
    n = theta.shape[0]
    step = (theta[n - 1] - theta[0]) / (n - 1)
    d, w, yc = np.empty(3 * n), np.empty(n), np.empty(n)
    counts = np.empty(kb.NOISE_BUCKETS, dtype=np.int64)
    trace, tmp, out = np.empty((6, n)), np.empty(8), np.empty(kb.N_CORR)
    srt = _history_sorted(ring, count, head)
    for c in range(ion.shape[0]):
        k, sd, raw, measured, ks = _prepare_row(theta, ion[c], sa[c], rpm[c], extra, floor, d,
                                                counts)
        if k < 0:
            code[c], ppp[c], fit[c] = FAILED, np.nan, np.nan
            continue
        base = _track_baseline(state, measured)
        charge = _charge(raw, base, ks, n, step)
        if k >= n - 4:
            code[c], ppp[c], fit[c] = FAILED, np.nan, np.nan
            continue
        if _is_misfire(n, ks, step, sd, charge, z, frac, fixed, expected, min_history, srt,
                       count):
            code[c], ppp[c], fit[c] = MISFIRE, np.nan, np.nan
            continue
        count, head = _history_push(charge, ring, srt, count, head)
        for i in range(n):
            yc[i] = ion[c, i] - base
        lone_ok = theta[min(k, n - 1)] + sa[c] >= lone_min
        kb.kullback_corrected_kernel(theta, yc, k, sd, lone_ok, params, uniform, w, trace, tmp,
                                     out)
        code[c], ppp[c], fit[c] = _corrected_status(theta, k, sa[c], out, params[0], prior,
                                                    fit_min, lone_ok)
    return count, head


@functools.cache
def daq_floor_ua() -> float:
    """The bottom of the ion channel's range (uA), from the DBC's buffer scaling:
    the DAQ clips the reversed-polarity spike at the spark there."""
    from dbc.contract import load_contract

    return float(load_contract(None).scaling("ion")[1])


def prepare(theta_deg, ion_ua, spark_advance_deg: float, rpm: float,
            extra_deg: float = DEFAULT_EXTRA_DEG, baseline: np.ndarray | None = None,
            floor_ua: float | None = None) -> WindowedCycle:
    """One cycle checked, its window found and its baseline taken off:
    ``baseline`` is the tracking state of :func:`_track_baseline` (updated),
    None for this cycle's own measurement alone; ``floor_ua`` the bottom of
    the DAQ's range (default: the DBC's, :func:`daq_floor_ua`)."""
    theta = np.ascontiguousarray(theta_deg, dtype=float)
    ion = np.ascontiguousarray(ion_ua, dtype=float)
    if theta.ndim != 1 or theta.shape != ion.shape or theta.size < 8:
        raise ValueError(f"theta {theta.shape} and ion {ion.shape}: need equal 1-D shapes")
    if not np.isfinite(theta).all():
        raise ValueError("non-finite input")
    floor = daq_floor_ua() if floor_ua is None else float(floor_ua)
    i0, sd, raw, measured, ks = _prepare_one(theta, ion, float(spark_advance_deg), float(rpm),
                                             float(extra_deg), floor)
    if i0 < 0:
        raise ValueError("non-finite input")
    base = _track_baseline(np.zeros(2) if baseline is None else baseline, measured)
    step = float(theta[-1] - theta[0]) / (theta.size - 1)
    return WindowedCycle(theta, ion - base, i0, sd,
                         float(_charge(raw, base, ks, theta.size, step)),
                         float(spark_advance_deg), float(rpm), float(extra_deg))


class Estimator(ABC):
    """Base class: shared checks, window, misfire test and status logic."""

    name: ClassVar[str] = ""
    default_fit_min: ClassVar[float] = 0.5

    def __init__(self, *, expected_charge_uadeg: float | None = None, history: int = 32,
                 misfire_frac: float = MISFIRE_FRAC, misfire_z: float = MISFIRE_Z,
                 prior: PostFlamePrior | None = None, fit_min: float | None = None,
                 extra_deg: float = DEFAULT_EXTRA_DEG, floor_ua: float | None = None) -> None:
        self.expected_charge_uadeg = expected_charge_uadeg
        self.floor_ua = daq_floor_ua() if floor_ua is None else float(floor_ua)
        self.misfire_frac = misfire_frac
        self.misfire_z = misfire_z
        self.prior = prior or PostFlamePrior()
        self.fit_min = self.default_fit_min if fit_min is None else fit_min
        self.extra_deg = extra_deg
        self._charges: deque[float] = deque(maxlen=history)
        self._baseline = np.zeros(2)  # the tracked offset (uA) and the cycles behind it

    def reset(self) -> None:
        """Forget the charge history and the baseline (new cylinder, new
        operating point)."""
        self._charges.clear()
        self._baseline[:] = 0.0

    @property
    def baseline_ua(self) -> float:
        """The ion-sense offset the estimator currently takes off (uA)."""
        return float(self._baseline[0])

    def expected_charge(self) -> float | None:
        if self.expected_charge_uadeg is not None:
            return self.expected_charge_uadeg
        if len(self._charges) < MIN_HISTORY:
            return None
        return statistics.median(self._charges)

    def is_misfire(self, cyc: WindowedCycle) -> bool:
        """Charge below both a fraction of the expected charge and a noise bound."""
        th = cyc.theta_deg
        n = th.size - int(np.searchsorted(th, -cyc.spark_advance_deg))
        step = float(th[-1] - th[0]) / (th.size - 1)
        noise_bound = self.misfire_z * cyc.noise_sd_ua * math.sqrt(max(n, 1)) * step
        expected = self.expected_charge()
        bound = noise_bound if expected is None else max(noise_bound,
                                                         self.misfire_frac * expected)
        return cyc.charge_uadeg < bound

    def estimate(self, theta_deg, ion_ua, spark_advance_deg: float, rpm: float) -> Estimate:
        try:
            cyc = prepare(theta_deg, ion_ua, spark_advance_deg, rpm, self.extra_deg,
                          self._baseline, self.floor_ua)
        except ValueError:
            return Estimate(math.nan, "failed", math.nan)
        if cyc.i0 >= cyc.theta_deg.size - 4:
            return Estimate(math.nan, "failed", math.nan)
        if self.is_misfire(cyc):
            return Estimate(math.nan, "misfire", math.nan)
        self._charges.append(cyc.charge_uadeg)
        try:
            ppp, fit, post_flame = self._estimate(cyc)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            return Estimate(math.nan, "failed", math.nan)
        return self._status(cyc, ppp, fit, post_flame)

    def _status(self, cyc: WindowedCycle, ppp: float, fit: float, post_flame: bool) -> Estimate:
        th = cyc.theta_deg
        if (not post_flame or ppp < self.prior.ppp_min_deg  # a current, but no post flame
                or ppp + cyc.spark_advance_deg < self.prior.ppp_delay_min_deg):
            return Estimate(ppp, "no_post_flame", fit)
        if not (math.isfinite(ppp) and th[cyc.i0] - 1.0 <= ppp <= th[-1]):
            return Estimate(math.nan, "failed", fit)
        if not fit >= self.fit_min:
            return Estimate(ppp, "poor_fit", fit)
        return Estimate(ppp, "ok", fit)

    def estimate_batch(self, theta_deg, ion_ua, spark_advance_deg, rpm) -> EstimateBatch:
        """:meth:`estimate` for each row of a (cycles, N) array, in order: the
        same estimates, as an :class:`EstimateBatch` (columns, records on
        demand), and the same charge history afterwards. By default the checks,
        window, noise, charge and misfire test are done in one pass over the
        batch (:meth:`_prepare_rows`) and the fired rows estimated by
        :meth:`_estimate_rows`; a method may do it all in :meth:`_batch`."""
        theta = np.ascontiguousarray(theta_deg, dtype=float)
        ion = np.asarray(ion_ua, dtype=float)
        if ion.size == 0:  # no cycles (``[]`` too, which atleast_2d would make one)
            ion = ion.reshape(0, theta.size)
        ion = np.ascontiguousarray(np.atleast_2d(ion))
        rows = ion.shape[0]
        if (theta.ndim != 1 or ion.ndim != 2 or ion.shape[1] != theta.size or theta.size < 8
                or not np.isfinite(theta).all()):
            return EstimateBatch(np.full(rows, math.nan), np.full(rows, FAILED, dtype=np.int8),
                                 np.full(rows, math.nan))
        return EstimateBatch(*self._batch(theta, ion, _per_row(spark_advance_deg, rows),
                                          _per_row(rpm, rows)))

    def _batch(self, theta: np.ndarray, ion: np.ndarray, sa: np.ndarray,
               rpm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(PPP, status code, fit) per row of a checked batch, the charge
        history advanced."""
        rows = ion.shape[0]
        i0, sd, pre, charge, corrected = self._prepare_rows(theta, ion, sa, rpm)
        fired = np.flatnonzero(pre == 0)
        ppp, fit = np.full(rows, math.nan), np.full(rows, math.nan)
        code = np.where(pre == 1, FAILED, MISFIRE).astype(np.int8)
        ppp[fired], code[fired], fit[fired] = self._estimate_rows(theta, corrected, sa, rpm, i0,
                                                                  sd, charge, fired)
        return ppp, code, fit

    def _history_ring(self, rows: int) -> tuple[np.ndarray, int]:
        """The charge history as a ring for the batch kernels (room for
        ``rows`` more when it has no maximum length) and its length."""
        hist = self._charges
        cap = hist.maxlen if hist.maxlen is not None else len(hist) + rows
        ring = np.zeros(cap)
        ring[:len(hist)] = list(hist)
        return ring, len(hist)

    def _set_history(self, ring: np.ndarray, count: int, head: int) -> None:
        """The history from a ring that the kernels left with ``count``
        charges, the oldest at ``head`` (0 unless the ring is full)."""
        hist = self._charges
        hist.clear()
        hist.extend(ring[head:count].tolist())
        hist.extend(ring[:head].tolist())

    def _misfire_args(self) -> tuple:
        fixed = self.expected_charge_uadeg is not None
        return (float(self.misfire_z), float(self.misfire_frac), fixed,
                float(self.expected_charge_uadeg) if fixed else 0.0, MIN_HISTORY)

    def _prepare_rows(self, theta: np.ndarray, ion: np.ndarray, sa: np.ndarray,
                      rpm: np.ndarray) -> tuple[np.ndarray, ...]:
        """(i0, noise sd, code, charge, current less baseline) per row, code 0
        fired, 1 failed, 2 misfire, and the charge history advanced over the
        fired rows, in order."""
        rows = ion.shape[0]
        i0, ks = np.empty(rows, dtype=np.int64), np.empty(rows, dtype=np.int64)
        sd, charge, base = np.empty(rows), np.empty(rows), np.empty(rows)
        _prepare_batch(theta, ion, sa, rpm, float(self.extra_deg), self.floor_ua, i0, sd, charge,
                       base, ks)
        ring, count = self._history_ring(rows)
        code = np.empty(rows, dtype=np.int8)
        count, head = _misfire_scan(theta, i0, ks, sd, charge, base, *self._misfire_args(),
                                    ring, count, 0, self._baseline, code)
        self._set_history(ring, count, head)
        return i0, sd, code, charge, ion - np.where(code == 1, 0.0, base)[:, None]

    def _estimate_rows(self, theta: np.ndarray, ion: np.ndarray, sa: np.ndarray,
                       rpm: np.ndarray, i0: np.ndarray, sd: np.ndarray, charge: np.ndarray,
                       rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(PPP, index into STATUSES, fit) of the fired ``rows`` (after the
        misfire test) of ``ion`` (less its baseline); by default
        :meth:`_estimate` and the status logic one row at a time."""
        out = []
        for k in rows.tolist():
            cyc = WindowedCycle(theta, ion[k], int(i0[k]), float(sd[k]), float(charge[k]),
                                float(sa[k]), float(rpm[k]), float(self.extra_deg))
            try:
                ppp, fit, post_flame = self._estimate(cyc)
            except (ValueError, FloatingPointError, np.linalg.LinAlgError):
                out.append((math.nan, FAILED, math.nan))
                continue
            e = self._status(cyc, ppp, fit, post_flame)
            out.append((e.ppp_deg, STATUSES.index(e.status), e.fit))
        ppp, code, fit = zip(*out, strict=True) if out else ((), (), ())
        return np.array(ppp, dtype=float), np.array(code, dtype=int), np.array(fit, dtype=float)

    @abstractmethod
    def _estimate(self, cyc: WindowedCycle) -> tuple[float, float, bool]:
        """(PPP deg, fit, whether a post flame was found) of a fired cycle."""

    def _lone_ok(self, cyc: WindowedCycle) -> bool:
        """Whether the ignition window is long enough to hide a flame front
        (PostFlamePrior.lone_window_min_deg)."""
        window = float(cyc.theta_deg[min(cyc.i0, cyc.theta_deg.size - 1)])
        return window + cyc.spark_advance_deg >= self.prior.lone_window_min_deg

    def _delay_ok(self, cyc: WindowedCycle, ppp: float, flame_front_deg: float) -> bool:
        """PostFlamePrior.delay_ratio_min (see :func:`_delay_ratio`); True when
        the flame front is unknown."""
        ig = -cyc.spark_advance_deg
        if not math.isfinite(flame_front_deg) or flame_front_deg <= ig:
            return True
        pr = self.prior
        ratio = _delay_ratio(pr.delay_ratio_min, pr.second_ratio_max, self._lone_ok(cyc))
        return ppp - ig >= ratio * (flame_front_deg - ig)

    def _prior_vector(self) -> np.ndarray:
        """The :class:`PostFlamePrior` as the kernels take it."""
        pr = self.prior
        return np.array([pr.snr_min, pr.q_min, pr.top_sd_deg[0], pr.top_sd_deg[1],
                         pr.delay_ratio_min, pr.edge_max, pr.ppp_min_deg,
                         pr.second_ratio_max, pr.ppp_delay_min_deg], dtype=float)


def _per_row(x, rows: int) -> np.ndarray:
    """``x`` (a number or one per row) as a contiguous float array of ``rows``."""
    a = np.asarray(x, dtype=float)
    if a.shape != (rows,) or not a.flags.c_contiguous:
        a = np.ascontiguousarray(np.broadcast_to(a, (rows,)))
    return a


_REGISTRY: dict[str, type[Estimator]] = {}


def register_estimator(cls: type[Estimator]) -> type[Estimator]:
    if not cls.name or cls.name in _REGISTRY:
        raise ValueError(f"estimator name {cls.name!r} empty or taken")
    _REGISTRY[cls.name] = cls
    return cls


def available_estimators() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def get_estimator(name: str, **kwargs) -> Estimator:
    """A new estimator by name (``available_estimators()``); kwargs go to its
    constructor (see :class:`Estimator`)."""
    try:
        cls = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r} (known: "
                         f"{', '.join(available_estimators())})") from None
    return cls(**kwargs)


@register_estimator
class KullbackRaw(Estimator):
    """Publ. 2 Sec. 5 as printed: mu2 of the best split of the windowed current."""

    name = "kullback-raw"

    def _estimate(self, cyc: WindowedCycle) -> tuple[float, float, bool]:
        res = kb.kullback(cyc.theta_deg, cyc.windowed)
        if res.t_index < 0:
            return math.nan, math.nan, False
        fit = kb.mixture_fit(cyc.theta_deg, cyc.windowed, cyc.i0, res.q1, res.mu1_deg,
                             res.var1_deg2, res.q2, res.mu2_deg, res.var2_deg2)
        peak = float(np.max(cyc.windowed[res.t_index + 1:]))
        found = peak >= self.prior.snr_min * cyc.noise_sd_ua and res.q2 >= self.prior.q_min
        return res.mu2_deg, fit, found


@register_estimator
class KullbackCorrected(Estimator):
    """Kullback with the overlapping-mode correction (pc_host.kullback)."""

    name = "kullback"

    def __init__(self, correction: dict[str, float] | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.params = kb.corr_params(**(correction or {}))
        self._n = 0
        self._scratch: tuple[np.ndarray, ...] = ()

    def _kernel(self, cyc: WindowedCycle) -> np.ndarray:
        n = cyc.theta_deg.size
        if self._n != n:
            self._n = n
            self._scratch = (np.empty(n), np.empty((6, n)), np.empty(8))
        out = np.empty(kb.N_CORR)
        kb.kullback_corrected_kernel(cyc.theta_deg, cyc.ion_ua, cyc.i0, cyc.noise_sd_ua,
                                     self._lone_ok(cyc), self.params,
                                     kb.is_uniform(cyc.theta_deg), *self._scratch, out)
        return out

    def _estimate(self, cyc: WindowedCycle) -> tuple[float, float, bool]:
        r = dict(zip(kb.CORR_FIELDS, self._kernel(cyc).tolist(), strict=True))
        if not math.isfinite(r["ppp_deg"]):  # no admissible split: flame front only
            return math.nan, math.nan, False
        floor = self.params[0] * r["noise_sd_ua"]
        pr = self.prior
        lone = r["mode"] < 0
        found = bool(
            r["peak2_ua"] + floor >= pr.snr_min * r["noise_sd_ua"]
            and r["q2"] >= pr.q_min
            and pr.top_sd_deg[0] <= r["top_sd_deg"] <= pr.top_sd_deg[1]
            and (not lone or r["edge"] <= pr.edge_max)
            and (lone or self._delay_ok(cyc, r["ppp_deg"], r["ff1_deg"])))
        return r["ppp_deg"], r["fit"], found

    def _batch(self, theta, ion, sa, rpm):
        """The whole batch in one compiled pass (:func:`_corrected_batch`)."""
        rows = ion.shape[0]
        pr = self.prior
        prior = self._prior_vector()
        ring, count = self._history_ring(rows)
        ppp, code, fit = np.empty(rows), np.empty(rows, dtype=np.int8), np.empty(rows)
        count, head = _corrected_batch(
            theta, ion, sa, rpm, float(self.extra_deg), self.floor_ua, kb.is_uniform(theta),
            self.params,
            prior, float(pr.lone_window_min_deg), float(self.fit_min), *self._misfire_args(),
            ring, count, 0, self._baseline, ppp, code, fit)
        self._set_history(ring, count, head)
        return ppp, code, fit


class _LeastSquares(Estimator):
    """Shared start and scoring of the least-squares fits (pc_host.lsq)."""

    n_flame_front: ClassVar[int] = 1
    default_fit_min: ClassVar[float] = 0.85  # a Gaussian sum fits a real post flame to > 0.9

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self._start = KullbackCorrected(prior=self.prior, extra_deg=self.extra_deg)

    def _starts(self, cyc: WindowedCycle) -> list[list[tuple[float, float, float]]]:
        r = dict(zip(kb.CORR_FIELDS, self._start._kernel(cyc).tolist(), strict=True))
        th, y = cyc.theta_deg, cyc.ion_ua
        i0 = cyc.i0
        pf_c = r["ppp_deg"] if math.isfinite(r["ppp_deg"]) else float(th[i0 + np.argmax(y[i0:])])
        pf_sd = math.sqrt(r["var2_deg2"]) if r["var2_deg2"] > 0.0 else 8.0
        pf_h = float(np.interp(pf_c, th, y))
        if r["mode"] >= 0 and math.isfinite(r["threshold_deg"]):
            seg = (th >= th[i0]) & (th < r["threshold_deg"])
            k = int(np.argmax(np.where(seg, y, -np.inf)))
            ff_c, ff_h = float(th[k]), float(y[k])
        else:  # the flame front is (mostly) inside the ignition window
            ff_c, ff_h = float(th[i0]), float(y[i0])
        ff_c = min(ff_c, pf_c - 1.0)
        one = [(ff_h, ff_c, 2.5)]
        if self.n_flame_front == 1:
            return [one + [(pf_h, pf_c, pf_sd)]]
        # Second flame-front peak just after the first, or just before it.
        gap = max(0.3 * (pf_c - ff_c), 2.0)
        after = [(ff_h, ff_c, 2.5), (0.6 * ff_h, ff_c + gap, 2.5), (pf_h, pf_c, pf_sd)]
        before = [(0.6 * ff_h, ff_c - gap, 2.5), (ff_h, ff_c, 2.5), (pf_h, pf_c, pf_sd)]
        return [after, before]

    def _estimate(self, cyc: WindowedCycle) -> tuple[float, float, bool]:
        th = cyc.theta_deg[cyc.i0:]
        y = cyc.ion_ua[cyc.i0:]  # unclipped: zero-mean noise does not bias least squares
        ig = -cyc.spark_advance_deg
        bounds = (min(ig, float(th[0])) - 1.0, float(th[-1]))
        best = None
        for start in self._starts(cyc):
            f = fit_gaussians(th, y, start, bounds)
            if best is None or f.rss < best.rss:
                best = f
        pf_h, pf_c, _ = best.gaussians[-1]
        ff_c = best.gaussians[0][1]
        # A flame front that a long ignition window hides is not located by the fit.
        hidden = ff_c < th[0] and self._lone_ok(cyc)
        found = (pf_h >= self.prior.snr_min * cyc.noise_sd_ua
                 and (hidden or self._delay_ok(cyc, pf_c, ff_c)))
        return pf_c, best.fit, bool(found)


@register_estimator
class Lsq2(_LeastSquares):
    """Publ. 1 eq. 3: flame front + post flame, least squares."""

    name = "lsq2"
    n_flame_front = 1


@register_estimator
class Lsq3(_LeastSquares):
    """Double flame front + post flame (Publ. 1 Fig. 11), least squares."""

    name = "lsq3"
    n_flame_front = 2

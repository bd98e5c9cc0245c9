"""Control-quality figures of a run, from its cycle table (Publ. 3 Sec. 5, Publ. 5 Sec. 6.2).

For every change of the PPP reference (and every switch-on of the controller):
how many cycles the engine's mean PPP takes to come within +-1 deg of the new
reference and stay there for ``hold`` cycles, and, over the settled part of
the step, the mean PPP error and the standard deviation of the spark advance
(the thesis's "spark timing moves no more than ~1 deg from cyclic variation").

The mean PPP is the true (pressure) PPP through the thesis's first-order LP
filter y[n+1] = 0.9 y[n] + 0.1 u[n] (Publ. 3 Sec. 7, Publ. 5 Sec. 6.2), run
two ways:

* ``settle_cycles``: zero phase, offline. The filter runs forward and then
  backward (scipy.signal.filtfilt, Gustafsson's initial conditions) over the
  step's own cycles and the ``ZERO_PHASE_HISTORY`` cycles before it. The
  next step's cycles are never in the window, so a step does not leak into
  the one before it; the cycles before the step are the engine's real
  history, and keep the filter symmetric (no lead, no lag) at the step. A
  noise-free jump of 6 deg then takes 10 cycles to come within 1 deg (the
  filter's own spread, not the engine's), against 17 for the causal filter.
  Publ. 5 Fig. 16 smooths its PPP offline with zero phase in the same way.
* ``settle_cycles_causal_lp``: the causal filter as the thesis plots it
  (Publ. 3 Figs. 13-14), which lags a step by ~10 cycles on its own. This
  is the figure to compare with the thesis's "about 30 cycles".
"""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path

import numpy as np
from scipy.signal import filtfilt

from pc_host.controller import lp_filter

BAND_DEG = 1.0
LP_POLE = 0.9  # the thesis's filter (Publ. 5 Sec. 6.2)
ZERO_PHASE_HISTORY = 40  # cycles before a step in its zero-phase window (0.9**40 = 1.5 %)


def zero_phase_lp(values, a: float = LP_POLE) -> np.ndarray:
    """The thesis's LP filter forward and backward (zero phase, static gain 1).

    Edges by Gustafsson's method (a noisy last sample does not pull the
    end); NaNs (misfires) are bridged by linear interpolation and stay NaN in
    the output. Fewer than 3 finite samples give all NaN."""
    x = np.asarray(values, float)
    good = np.isfinite(x)
    out = np.full(x.shape, np.nan)
    if good.sum() < 3:
        return out
    idx = np.arange(x.size)
    filled = np.interp(idx, idx[good], x[good])
    out[:] = filtfilt([1.0 - a], [1.0, -a], filled, method="gust")
    out[~good] = np.nan
    return out


def first_settled(mean_ppp: np.ndarray, ref, band_deg: float, hold: int) -> int | None:
    """First k from which ``hold`` cycles in a row are within the band around
    ``ref`` (a number, or one per cycle) (NaN: outside)."""
    inside = np.abs(mean_ppp - ref) <= band_deg
    return next((k for k in range(mean_ppp.size - hold + 1) if inside[k:k + hold].all()),
                None)


def segment_starts(ppp_ref, controller_on=None) -> list[int]:
    """Indices where a step begins: a change of the reference or a switch-on."""
    ref = np.asarray(ppp_ref, float)
    on = np.ones(ref.size, bool) if controller_on is None else np.asarray(controller_on) > 0
    return [0] + [i for i in range(1, ref.size)
                  if ref[i] != ref[i - 1] or (on[i] and not on[i - 1])]


def segment_zero_phase(ppp_true, starts: list[int]) -> np.ndarray:
    """The zero-phase mean PPP of every segment, each from its own window
    (its cycles and ``ZERO_PHASE_HISTORY`` before it, never the next step's)."""
    true = np.asarray(ppp_true, float)
    out = np.full(true.size, np.nan)
    for a, b in zip(starts, list(starts[1:]) + [true.size], strict=True):
        lo = max(0, a - ZERO_PHASE_HISTORY)
        out[a:b] = zero_phase_lp(true[lo:b])[a - lo:]
    return out


def reference_target(ppp_ref, ppp_ref_used=None) -> np.ndarray:
    """Per cycle, the reference the loop was holding: the host's reported one
    (``HostReference``: map shift and thermal trim included). A cycle without
    a report keeps the last report's offset from the commanded reference (a
    lost frame is not a jump); before the first report, the commanded one."""
    ref = np.asarray(ppp_ref, float)
    if ppp_ref_used is None:
        return ref
    offset = np.asarray(ppp_ref_used, float) - ref
    last = np.where(np.isfinite(offset), np.arange(offset.size), -1)
    np.maximum.accumulate(last, out=last)
    return ref + np.where(last >= 0, offset[np.maximum(last, 0)], 0.0)


def step_metrics(cycle, ppp_ref, ppp_true, spark, controller_on, band_deg: float = BAND_DEG,
                 hold: int = 10, settle_skip: int = 0, ppp_ref_used=None,
                 starts: list[int] | None = None) -> list[dict]:
    """One dict per step of the commanded reference (one cylinder's rows, in
    cycle order); settle and error against :func:`reference_target`.

    ``starts``: row indices where the segments begin instead of the reference's
    steps (e.g. the switches of a disturbance, for the settle after each).
    Segments with the controller off throughout, or too short to settle, are
    left out."""
    cycle = np.asarray(cycle, float)
    ref = np.asarray(ppp_ref, float)
    target = reference_target(ref, ppp_ref_used)
    true = np.asarray(ppp_true, float)
    spark = np.asarray(spark, float)
    on = np.asarray(controller_on, float) > 0
    lp = np.array(lp_filter(true))
    if starts is None:
        starts = segment_starts(ref, on)
    zp = segment_zero_phase(true, starts)
    ends = starts[1:] + [len(ref)]
    out = []
    for a, b in zip(starts, ends, strict=True):
        if not on[a:b].any() or b - a < hold + 2:
            continue
        settle = first_settled(zp[a:b], target[a:b], band_deg, hold)
        s0 = a + (settle if settle is not None else b - a) + settle_skip
        err = true[s0:b] - target[s0:b]
        deviation = np.abs(zp[a:b] - target[a:b])
        out.append({
            "from_cycle": int(cycle[a]),
            "cycles": int(b - a),
            "ppp_ref_deg": float(ref[a]),
            "settle_cycles": settle,
            "settle_cycles_causal_lp": first_settled(lp[a:b], target[a:b], band_deg, hold),
            "ppp_error_deg": float(np.nanmean(err)) if np.isfinite(err).any() else math.nan,
            "sa_std_deg": float(np.nanstd(spark[s0:b])) if b - s0 > 1 else math.nan,
            "peak_deviation_deg": (float(np.nanmax(deviation)) if np.isfinite(deviation).any()
                                   else math.nan),
        })
    return out


def read_cycles(path: str | Path, columns=None) -> dict[str, np.ndarray]:
    """The cycle table, column by column: a float array per numeric column (an
    empty field is NaN), an object array of the strings for any other. Only
    ``columns`` (names; default all; those the file lacks are left out).

    Read in blocks of ``READ_BLOCK`` rows, each column parsed into its array:
    no list of row dicts, so a long run's table costs 8 bytes a value, not ~1 kB
    a row. A file with a header and no rows gives an empty dict."""
    text: set[str] = set()
    while True:  # again only if a column turned out not to be numeric after its first block
        try:
            return _read_columns(path, columns, text)
        except _NotNumeric as exc:
            text.add(exc.column)


READ_BLOCK = 2048


class _NotNumeric(Exception):
    def __init__(self, column: str) -> None:
        self.column = column


def _read_columns(path, columns, text: set[str]) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None) or []
        wanted = [(i, k) for i, k in enumerate(header) if columns is None or k in columns]
        parts: dict[str, list[np.ndarray]] = {k: [] for _, k in wanted}
        interned: dict[str, dict[str, str]] = {}
        first = True
        while block := list(itertools.islice(reader, READ_BLOCK)):
            for i, key in wanted:
                values = [r[i] for r in block]
                if key not in text:
                    try:
                        parts[key].append(np.fromiter(
                            (float(v) if v != "" else math.nan for v in values), float,
                            count=len(values)))
                        continue
                    except ValueError:
                        if not first:  # the blocks before were read as numbers
                            raise _NotNumeric(key) from None
                        text.add(key)
                # one str object per distinct value (a status column of a long run
                # then costs 8 bytes a row, not ~60)
                seen = interned.setdefault(key, {})
                parts[key].append(np.array([seen.setdefault(v, v) for v in values],
                                           dtype=object))
            first = False
    if first:  # no rows
        return {}
    # one column at a time, its blocks let go as it is joined: ~1x the table, not 2x
    return {k: np.concatenate(parts.pop(k)) for k in list(parts)}


# ------------------------------------------------------------ loop health
#: Controller-on rows per cylinder that :func:`loop_health` judges (the latest ones).
HEALTH_WINDOW = 100
#: Share of usable ("ok") estimates below which the loop is not closed: with fewer,
#: the PI-like law of Publ. 5 eq. 4 holds its correction on most cycles and the
#: spark is the base map's plus a constant.
MIN_OK_SHARE = 0.5
#: Span of the correction (deg) below which the loop did not move the spark.
SPARK_MOVED_DEG = 0.5
MISSING_STATUS = "missing"  # no HostCorrection was recorded for the row
#: The columns of cycles.csv that :func:`loop_health` reads.
HEALTH_COLUMNS = ("cycle", "cylinder", "controller_on", "estimate_status", "misfire",
                  "ppp_true_deg", "ppp_ref_deg", "ppp_ref_used_deg", "correction_deg",
                  "spark_advance_deg", "loop_state")


def loop_health(c: dict[str, np.ndarray], last: int = HEALTH_WINDOW) -> dict[str, dict]:
    """Whether the closed loop really closed, per cylinder, from the cycle table's
    columns (as :func:`read_cycles` gives them).

    Judged over the last ``last`` controller-on rows of each cylinder (the
    window, after any start-up): the share of usable ("ok") estimates, the
    false misfires (the host said misfire while the plant fired: its truth,
    validation only), the PPP tracking error against the reference actually
    used (true PPP - :func:`reference_target`, fired rows), the SD of the
    spark advance, and whether the correction moved the spark at all while
    the controller was on. ``closed_loop_effective`` is True when the
    controller was on and at least ``MIN_OK_SHARE`` of the window's estimates
    were usable; otherwise ``reason`` says why in a few words. Keys
    ``cylinder_<n>``, in cylinder order."""
    if last < 1:
        raise ValueError(f"loop_health: last must be >= 1, not {last}")
    if not c or "cylinder" not in c or "controller_on" not in c:
        return {}
    cylinder = np.asarray(c["cylinder"], float)
    order = np.argsort(np.asarray(c.get("cycle", np.arange(cylinder.size)), float),
                       kind="stable")
    out = {}
    for cyl in sorted({int(v) for v in cylinder[np.isfinite(cylinder)]}):
        rows = order[cylinder[order] == cyl]
        out[f"cylinder_{cyl}"] = _cylinder_health({k: np.asarray(v)[rows] for k, v in c.items()},
                                                  last)
    return out


def _statuses(c: dict[str, np.ndarray], key: str = "estimate_status") -> np.ndarray:
    """A text column as strings, an empty field (read as NaN when the whole
    column was empty) as ``MISSING_STATUS``."""
    n = len(c["cylinder"])
    if key not in c:
        return np.full(n, MISSING_STATUS, dtype=object)
    values = [v if isinstance(v, str) and v else MISSING_STATUS for v in c[key]]
    return np.array(values, dtype=object)


def _counts(values: np.ndarray) -> dict[str, int]:
    names, n = np.unique(values.astype(str), return_counts=True)
    return {str(k): int(v) for k, v in zip(names, n, strict=True)}


def _column(c: dict[str, np.ndarray], key: str) -> np.ndarray | None:
    return np.asarray(c[key], float) if key in c else None


def _cylinder_health(c: dict[str, np.ndarray], last: int) -> dict:
    on = np.nan_to_num(np.asarray(c["controller_on"], float)) > 0
    on_rows = np.flatnonzero(on)
    window = on_rows[-last:]
    status = _statuses(c)[window]
    counts = _counts(status)
    ok_share = counts.get("ok", 0) / window.size if window.size else None
    misfire = _column(c, "misfire")
    fired = None if misfire is None else misfire[window] == 0
    has_truth = fired is not None and np.isfinite(misfire[window]).any()
    false_misfire = None
    if has_truth and fired.any():
        false_misfire = float(np.mean(status[fired] == "misfire"))
    ppp_error = None
    true = _column(c, "ppp_true_deg")
    if has_truth and true is not None and "ppp_ref_deg" in c:
        target = reference_target(c["ppp_ref_deg"], _column(c, "ppp_ref_used_deg"))
        err = (true - target)[window][fired]
        if np.isfinite(err).any():
            ppp_error = float(np.nanmean(err))
    correction = _column(c, "correction_deg")
    span = None
    if correction is not None and np.isfinite(correction[on_rows]).any():
        span = float(np.nanmax(correction[on_rows]) - np.nanmin(correction[on_rows]))
    spark = _column(c, "spark_advance_deg")
    sa = spark[window][np.isfinite(spark[window])] if spark is not None else np.empty(0)
    effective = ok_share is not None and ok_share >= MIN_OK_SHARE
    return {
        "controller_on_cycles": int(on_rows.size),
        "window_cycles": int(window.size),
        "ok_share": ok_share,
        "false_misfire_share": false_misfire,
        "spark_moved": span is not None and span >= SPARK_MOVED_DEG,
        "correction_span_deg": span,
        "ppp_error_deg": ppp_error,
        "sa_sd_deg": float(np.std(sa)) if sa.size > 1 else None,
        "status_counts": counts,
        # the host's loop state (closed, holding, pressure...) over the window, if recorded
        "loop_state_counts": _counts(_statuses(c, "loop_state")[window])
        if "loop_state" in c else None,
        "closed_loop_effective": effective,
        "reason": None if effective else _reason(on_rows.size, window.size, counts),
    }


def _reason(on_cycles: int, window: int, counts: dict[str, int]) -> str:
    """Why the loop did not close, in a few words (the unusable statuses, most
    frequent first)."""
    if on_cycles == 0:
        return "controller never on"
    ok = counts.get("ok", 0)
    bad = sorted(((n, s) for s, n in counts.items() if s != "ok"), reverse=True)
    why = ", ".join(f"{s} {100 * n / window:.0f} %" for n, s in bad)
    return (f"only {100 * ok / window:.0f} % of the last {window} estimates usable"
            + (f" ({why})" if why else ""))

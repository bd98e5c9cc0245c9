"""Reading measured cylinder-pressure traces: CSV and MDF4 exports of a test cell.

A trace is crank-angle resolved: one pressure sample per recorded crank angle
(degrees, 0 = firing TDC, as everywhere in ionspark; a different zero is the
phasing theta_0 of Publ. 6 Sec. 3.2, given to the analysis, not fixed here).
The pressure is what the measurement chain delivered (Publ. 6 eq. 8:
p_m = C p + p_0); gain, offset and phasing are the analysis's business.

Two sources:

* **CSV**: a header row of column names, optionally a second row of units
  (as indicating-system exports write them), delimiter ``,``, ``;`` or tab
  (sniffed; with ``;`` a decimal comma is accepted). The pressure and angle
  columns are chosen by name; defaults are ``pressure_pa`` and
  ``crank_angle_deg``, what ``ionspark cycle --csv`` writes.
* **MDF4** (``.mf4``/``.mdf``, read with asammdf, imported only when needed):
  a pressure channel and a crank-angle channel chosen by name. When the two
  are on different time rasters the angle is interpolated onto the pressure's.

A file may hold several cycles: a cycle column/channel (``cycle`` if there is
one, or ``cycle_channel``), or else a crank angle that wraps (drops by more
than 180 deg: a channel running -360..360 per cycle, or one closed part after
another, IVC..EVO) starts a new cycle.
Within a cycle the angle must increase strictly. Every problem is a
:class:`TraceError` with a one-line message.
"""

from __future__ import annotations

import csv
import gc
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plant.params import PA_PER_UNIT

DEFAULT_PRESSURE_NAMES = ("pressure_pa", "pressure_bar", "pressure")
DEFAULT_ANGLE_NAMES = ("crank_angle_deg", "crank_angle", "angle_deg", "angle")
DEFAULT_CYCLE_NAMES = ("cycle", "cycle_index", "cycle_number")
MDF_SUFFIXES = (".mf4", ".mdf", ".mf3", ".dat")
WRAP_DEG = 180.0  # an angle drop larger than this starts a new cycle
MIN_SAMPLES = 20
# Peak of a cylinder pressure in Pa that a trace must reach to be believed
# (a bar trace read as Pa peaks at ~50 "Pa", a Pa trace read as bar at ~1e11).
PLAUSIBLE_PEAK_PA = (1e4, 5e7)


class TraceError(ValueError):
    """A trace that cannot be used; the message is one line."""


@dataclass(frozen=True)
class PressureTrace:
    """One cycle: recorded crank angles (deg) and measured pressure (Pa).

    ``extra`` holds the other numeric columns of a CSV (e.g. the plant's
    ``mass_fraction_burned``), aligned with the samples, for plots."""

    theta_deg: np.ndarray
    pressure_pa: np.ndarray
    source: str = ""
    cycle: int = 0
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.theta_deg)


def unit_factor(unit: str) -> float:
    """Pa per unit of a pressure unit name (case-insensitive)."""
    key = unit.strip().lower()
    if key not in PA_PER_UNIT:
        raise TraceError(f"unknown pressure unit {unit!r} (known: {', '.join(PA_PER_UNIT)})")
    return PA_PER_UNIT[key]


def _unit_from_name(name: str) -> str | None:
    """``pressure_bar`` -> ``bar``: the unit a column name ends with, if any."""
    tail = name.lower().rsplit("_", 1)[-1].strip("[]() ")
    return tail if tail in PA_PER_UNIT else None


def _pick(names: list[str], wanted: str | None, defaults: tuple[str, ...], what: str,
          required: bool = True, source: Path | None = None, kind: str = "column"
          ) -> str | None:
    """The column called ``wanted`` (exact, then case-insensitive) or the first default;
    ``source`` (the file) and ``kind`` ("column" or "channel") are for the message."""
    lower = {n.lower(): n for n in names}
    for cand in ([wanted] if wanted else list(defaults)):
        if cand in names:
            return cand
        if cand.lower() in lower:
            return lower[cand.lower()]
    if not required:
        return None
    shown = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
    asked = repr(wanted) if wanted else " or ".join(repr(d) for d in defaults)
    where = f"{source}: " if source is not None else ""
    raise TraceError(f"{where}no {what} {kind} {asked} ({kind}s: {shown or 'none'})")


def _float(text: str, decimal_comma: bool) -> float:
    t = text.strip()
    if decimal_comma:
        t = t.replace(",", ".")
    return float(t)


def _read_csv_table(path: Path) -> tuple[list[str], dict[str, str], list[list[str]], bool]:
    """(names, units by name, data rows, decimal comma) of a delimited text file."""
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except IsADirectoryError:
        raise TraceError(f"{path} is a directory, not a trace file") from None
    # (line number in the file, text) of the lines that are not blank or comments
    numbered = [(i, ln) for i, ln in enumerate(text.splitlines(), start=1)
                if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise TraceError(f"{path} is empty")
    head = numbered[0][1]
    delim = max((";", "\t", ","), key=head.count)
    if head.count(delim) == 0:
        delim = ","
    reader = csv.reader((ln for _, ln in numbered), delimiter=delim)
    try:
        rows = list(reader)
    except csv.Error as exc:  # e.g. a field over csv's 128 KiB limit
        line = numbered[max(reader.line_num, 1) - 1][0]
        why = ("a field is longer than the CSV reader's limit "
               f"({csv.field_size_limit()} characters)" if "field limit" in str(exc) else exc)
        raise TraceError(f"{path}: line {line}: {why}") from None
    names = [n.strip() for n in rows[0]]
    decimal_comma = delim == ";"
    units: dict[str, str] = {}
    body = rows[1:]
    if body:
        second = [c.strip() for c in body[0]]
        try:
            [_float(c, decimal_comma) for c in second if c]
        except ValueError:  # a row of units, not numbers
            units = {n: u.strip("[]() ") for n, u in zip(names, second, strict=False) if u}
            body = body[1:]
    return names, units, body, decimal_comma


def _column(rows: list[list[str]], index: int, name: str, decimal_comma: bool,
            path: Path) -> np.ndarray:
    out = np.empty(len(rows))
    for i, row in enumerate(rows):
        try:
            out[i] = _float(row[index], decimal_comma)
        except (ValueError, IndexError):
            cell = row[index] if index < len(row) else ""
            raise TraceError(f"{path}: row {i + 2}, column {name!r}: {cell!r} is not a number"
                             ) from None
    return out


def read_csv(path: str | Path, pressure_channel: str | None = None,
             angle_channel: str | None = None, unit: str | None = None,
             cycle_channel: str | None = None) -> list[PressureTrace]:
    """The cycles of a CSV export (see the module docstring)."""
    path = Path(path)
    names, units, rows, dec = _read_csv_table(path)
    pcol = _pick(names, pressure_channel, DEFAULT_PRESSURE_NAMES, "pressure", source=path)
    acol = _pick(names, angle_channel, DEFAULT_ANGLE_NAMES, "crank-angle", source=path)
    ccol = _pick(names, cycle_channel, DEFAULT_CYCLE_NAMES, "cycle", required=bool(cycle_channel),
                 source=path)
    if not rows:
        raise TraceError(f"{path} has a header but no samples")
    theta = _column(rows, names.index(acol), acol, dec, path)
    p = _column(rows, names.index(pcol), pcol, dec, path)
    cyc = None if ccol is None else _column(rows, names.index(ccol), ccol, dec, path)
    unit = unit or units.get(pcol) or _unit_from_name(pcol) or "pa"
    extra = {}
    for j, n in enumerate(names):
        if n in (pcol, acol, ccol) or not n:
            continue
        try:
            extra[n] = _column(rows, j, n, dec, path)
        except TraceError:
            continue  # a text column: not needed
    try:
        factor = unit_factor(unit)
    except TraceError as exc:
        raise TraceError(f"{path}: column {pcol!r}: {exc} (or give --unit)") from None
    return _split(theta, p * factor, cyc, str(path), extra)


def read_mdf(path: str | Path, pressure_channel: str | None = None,
             angle_channel: str | None = None, unit: str | None = None,
             cycle_channel: str | None = None) -> list[PressureTrace]:
    """The cycles of an MDF4 file: pressure and crank angle from channels chosen by name."""
    try:
        from asammdf import MDF
    except ImportError:
        raise TraceError("reading MDF4 needs asammdf (pip install asammdf)") from None
    path = Path(path)
    mdf = _open_mdf(MDF, path)
    try:
        names = sorted(mdf.channels_db)
        where = {"source": path, "kind": "channel"}
        pname = _pick(names, pressure_channel, DEFAULT_PRESSURE_NAMES, "pressure", **where)
        aname = _pick(names, angle_channel, DEFAULT_ANGLE_NAMES, "crank-angle", **where)
        cname = _pick(names, cycle_channel, DEFAULT_CYCLE_NAMES, "cycle",
                      required=bool(cycle_channel), **where)
        psig = _mdf_get(mdf, pname, path)
        asig = _mdf_get(mdf, aname, path)
        csig = None if cname is None else _mdf_get(mdf, cname, path)
    finally:
        mdf.close()
    p = np.asarray(psig.samples, dtype=float)
    t = np.asarray(psig.timestamps, dtype=float)
    theta, wraps = _angle_on(t, asig, path)
    cyc = None
    if csig is not None:
        cyc = np.asarray(_on_raster(t, csig), dtype=float)
    elif wraps is not None:
        cyc = wraps
    sig_unit = psig.unit.decode() if isinstance(psig.unit, bytes) else (psig.unit or "")
    # the channel's unit, as a CSV's unit row: an unknown one is refused, not read as Pa
    unit = unit or sig_unit.strip("[]() ") or _unit_from_name(pname) or "pa"
    try:
        factor = unit_factor(unit)
    except TraceError as exc:
        raise TraceError(f"{path}: channel {pname!r}: {exc} (or give --unit)") from None
    return _split(theta, p * factor, cyc, str(path), {}, wrap=cyc is None)


def _is_asammdf_del(unraisable) -> bool:
    obj = unraisable.object
    return (getattr(obj, "__name__", "") == "__del__"
            and getattr(obj, "__module__", "").startswith("asammdf"))


def _open_mdf(mdf_class, path: Path):
    """``mdf_class(path)``, or a TraceError. asammdf leaves a half-built object
    behind a file it cannot read, whose ``__del__`` then fails noisily
    ("Exception ignored in MDF4.__del__ ... no attribute '_file'") after our
    one-line error; that object is collected here, with that one report muted."""
    previous = sys.unraisablehook

    def hook(unraisable) -> None:
        if not _is_asammdf_del(unraisable):
            previous(unraisable)

    sys.unraisablehook = hook
    try:
        try:
            return mdf_class(str(path))
        except Exception as exc:  # asammdf raises many kinds on a bad file
            first = str(exc).splitlines()[0] if str(exc) else ""
            # its messages may quote an internal object (<mmap.mmap ...>): not for the user
            if not first or "<" in first:
                first = "not a valid MDF file"
            detail = f"{type(exc).__name__}: {first}"
        gc.collect()  # the traceback, and with it the half-built MDF, is gone: collect cycles
    finally:
        sys.unraisablehook = previous
    raise TraceError(f"{path} is not a readable MDF file ({detail})")


def _mdf_get(mdf, name: str, path: Path):
    try:
        return mdf.get(name)
    except Exception as exc:  # e.g. the name occurs in several groups
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise TraceError(f"{path}: cannot read channel {name!r}: {first}") from None


def _on_raster(t: np.ndarray, sig) -> np.ndarray:
    """Samples of ``sig`` at times ``t`` (previous value: for integer channels)."""
    st = np.asarray(sig.timestamps, dtype=float)
    vals = np.asarray(sig.samples, dtype=float)
    if len(st) == len(t) and np.allclose(st, t):
        return vals
    k = np.clip(np.searchsorted(st, t, side="right") - 1, 0, len(st) - 1)
    return vals[k]


def _angle_on(t: np.ndarray, asig, path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Crank angle at the pressure's time stamps, and a cycle index where it wraps.

    On a different raster the angle is unwrapped (each drop by > 180 deg adds the
    drop back), interpolated in time and split again into cycles."""
    st = np.asarray(asig.timestamps, dtype=float)
    ang = np.asarray(asig.samples, dtype=float)
    if len(st) == len(t) and np.allclose(st, t):
        return ang, None
    if len(st) < 2 or np.any(np.diff(st) <= 0.0):
        raise TraceError(f"{path}: the crank-angle channel's time stamps do not increase")
    drops = np.r_[0.0, np.diff(ang)]
    wrap = drops < -WRAP_DEG
    unwrapped = ang - np.cumsum(np.where(wrap, drops, 0.0))
    cycle_of = np.cumsum(wrap)
    at = np.interp(t, st, unwrapped)
    k = np.clip(np.searchsorted(st, t, side="right") - 1, 0, len(st) - 1)
    offset = (unwrapped - ang)[k]
    return at - offset, cycle_of[k].astype(float)


def _split(theta: np.ndarray, p_pa: np.ndarray, cycle: np.ndarray | None, source: str,
           extra: dict[str, np.ndarray], wrap: bool = True) -> list[PressureTrace]:
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(p_pa))):
        raise TraceError(f"{source}: the trace has NaN or infinite samples")
    if cycle is not None:
        starts = np.flatnonzero(np.r_[True, np.diff(cycle) != 0.0])
    elif wrap:
        starts = np.flatnonzero(np.r_[True, np.diff(theta) < -WRAP_DEG])
    else:
        starts = np.array([0])
    ends = np.r_[starts[1:], len(theta)]
    traces = []
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        th, p = theta[a:b], p_pa[a:b]
        label = f"{source} cycle {k}" if len(starts) > 1 else source
        steps = np.diff(th)
        if np.any(steps <= 0.0):
            i = int(np.flatnonzero(steps <= 0.0)[0])
            raise TraceError(f"{label}: crank angle is not increasing at sample {a + i + 1} "
                             f"({th[i]:g} -> {th[i + 1]:g} deg)")
        if len(th) < MIN_SAMPLES:
            raise TraceError(f"{label}: {len(th)} samples is too short a trace "
                             f"(at least {MIN_SAMPLES}, IVC to EVO)")
        peak = float(np.max(p))
        if not PLAUSIBLE_PEAK_PA[0] <= peak <= PLAUSIBLE_PEAK_PA[1]:
            raise TraceError(f"{label}: peak pressure {peak:.3g} Pa is implausible for a "
                             f"cylinder (wrong --unit?)")
        traces.append(PressureTrace(th.copy(), p.copy(), source, k,
                                    {n: v[a:b].copy() for n, v in extra.items()}))
    return traces


def read_trace(path: str | Path, pressure_channel: str | None = None,
               angle_channel: str | None = None, unit: str | None = None,
               cycle_channel: str | None = None) -> list[PressureTrace]:
    """CSV or MDF4 by the file's suffix (MDF: ``.mf4``, ``.mdf``, ``.mf3``, ``.dat``)."""
    path = Path(path)
    if not path.exists():
        raise TraceError(f"{path}: no such file")
    reader = read_mdf if path.suffix.lower() in MDF_SUFFIXES else read_csv
    return reader(path, pressure_channel, angle_channel, unit, cycle_channel)


def select_cycles(traces: list[PressureTrace], spec: str | None) -> list[PressureTrace]:
    """Cycles by index: ``"0-9"``, ``"1,3,5"``, ``"2"``, ``"all"`` or None (all).

    Every index is checked against the input's cycles before any range is
    expanded, so ``0-99999999999`` is a message, not a huge list."""
    if spec is None or spec.strip().lower() == "all":
        return traces
    n = len(traces)
    have = f"the input has {n} cycle{'s' if n != 1 else ''}" + (f": 0-{n - 1}" if n else "")
    wanted: list[int] = []
    for part in spec.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            lo = int(first)
            hi = int(last) if dash else lo
        except ValueError:
            raise TraceError(f"--cycles {spec!r}: give indices like 0-9 or 1,3,5") from None
        if hi < lo:
            raise TraceError(f"--cycles {spec!r}: {part.strip()} is a reversed range "
                             "(give FIRST-LAST)")
        for i in (lo, hi):
            if not 0 <= i < n:
                raise TraceError(f"--cycles {spec!r}: cycle {i} does not exist ({have})")
        wanted.extend(range(lo, hi + 1))
    return [traces[i] for i in wanted]


def check_coverage(trace: PressureTrace, start_deg: float, end_deg: float,
                   theta0_deg: float = 0.0, max_step_deg: float = 2.0) -> None:
    """Refuse a trace that does not reach from ``start_deg`` to ``end_deg`` (true angles,
    theta_rec + theta0, within one sample spacing) or is not crank-angle resolved."""
    th = trace.theta_deg + theta0_deg
    step = float(np.median(np.diff(th)))
    label = f"{trace.source} cycle {trace.cycle}" if trace.cycle else trace.source
    if step > max_step_deg:
        raise TraceError(f"{label}: {step:g} deg between samples; a heat-release analysis "
                         f"needs a crank-angle resolved trace (<= {max_step_deg:g} deg)")
    tol = max(step, 1.0) + 1e-9
    if th[0] > start_deg + tol or th[-1] < end_deg - tol:
        raise TraceError(f"{label}: the trace covers {th[0]:g} to {th[-1]:g} deg, too short: it "
                         f"must reach from IVC {start_deg:g} to EVO {end_deg:g} deg")
    if not math.isfinite(step):
        raise TraceError(f"{label}: crank angle is not usable")

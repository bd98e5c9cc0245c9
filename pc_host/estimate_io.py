"""Recorded ion buffers in CSV, and their offline PPP estimation.

A buffer file has one row per cylinder-cycle, in the order the cycles ran::

    cycle, spark_advance_deg, rpm, i0, i1, ..., i127 [, cylinder] [, ppp_true_deg] [, ...]

``i0 .. i127`` are the DAQ's 128 ion-current samples at theta = -33 ... +94 deg
(1 deg apart from 33 deg BTDC, Publ. 2 Sec. 2.4), in any unit proportional to
the current (uA as the host decodes them, or a scaled voltage: the estimators'
tests are relative to the cycle's own noise and charge). ``cylinder`` (an
integer) gives each cylinder its own estimator, as the live host does: an
estimator keeps a charge history for its misfire test. ``ppp_true_deg`` (the
PPP from a pressure sensor, validation only; empty = unknown) is carried to the
output and never shown to the estimator. Other columns are ignored.

:func:`read_buffers` checks everything before any estimate is made and raises
:class:`BufferFileError` naming the line and column of the first problem.
:func:`estimate_buffers` is the host's per-cylinder estimation on the rows
(cycle by cycle, or a batch per cylinder with the same results);
:func:`write_estimates` and :func:`write_buffers` write a file atomically
(temporary name, then rename: never a half file under the real name).
"""

from __future__ import annotations

import csv
import io
import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from pc_host.estimators import Estimate, Estimator, get_estimator

N_SAMPLES = 128
FIRST_SAMPLE_DEG = -33.0
THETA_DEG = FIRST_SAMPLE_DEG + np.arange(N_SAMPLES, dtype=float)  # the DAQ's trigger angles
SAMPLE_COLUMNS = tuple(f"i{k}" for k in range(N_SAMPLES))
REQUIRED_COLUMNS = ("cycle", "spark_advance_deg", "rpm")
OUTPUT_COLUMNS = ("cycle", "cylinder", "ppp_est_deg", "status", "fit", "ppp_true_deg")


class BufferFileError(ValueError):
    """A malformed buffer file; the message is one line naming line and column."""


@dataclass(frozen=True)
class Buffers:
    """Rows of a buffer file as arrays (``cylinder``/``ppp_true_deg``/``map_kpa``
    None when the file has no such column; NaN truth = unknown)."""

    cycle: np.ndarray
    spark_advance_deg: np.ndarray
    rpm: np.ndarray
    ion: np.ndarray  # (rows, 128)
    cylinder: np.ndarray | None = None
    ppp_true_deg: np.ndarray | None = None
    map_kpa: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.cycle.size)

    def select(self, rows) -> Buffers:
        """The given rows (an index array or slice), in that order."""
        return Buffers(**{f: (None if v is None else v[rows])
                          for f, v in vars(self).items()})

    def blocks(self) -> np.ndarray:
        """Block index of each row: a block is a run of one cylinder's
        consecutive cycles at the same speed, load and spark advance (a
        steady-state point; the cylinders may take turns)."""
        n = len(self)
        cyl = self.cylinder if self.cylinder is not None else np.zeros(n, dtype=int)
        load = self.map_kpa if self.map_kpa is not None else np.zeros(n)
        out = np.empty(n, dtype=np.int64)
        current: dict[int, tuple[tuple[float, float, float], int]] = {}
        blocks = 0
        for k in range(n):
            key = (float(self.rpm[k]), float(load[k]), float(self.spark_advance_deg[k]))
            c = int(cyl[k])
            if c not in current or current[c][0] != key:
                current[c] = (key, blocks)
                blocks += 1
            out[k] = current[c][1]
        return out


# --- reading ----------------------------------------------------------------------

def _number(text: str, where: str, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        shown = text if text.strip() else "an empty field"
        raise BufferFileError(f"{where}, column {column!r}: {shown!r} is not a number") from None
    if not math.isfinite(value):
        raise BufferFileError(f"{where}, column {column!r}: {text!r} is not a finite number")
    return value


INT64_LIMIT = 2**63  # the arrays the columns go into are int64


def _integer(text: str, where: str, column: str) -> int:
    try:
        value = int(text.strip())  # exact, however many digits
    except ValueError:
        number = _number(text, where, column)  # "12.0" is fine, "1.5" and "x" are not
        if number != int(number):
            raise BufferFileError(f"{where}, column {column!r}: {text!r} is not an integer"
                                  ) from None
        value = int(number)
    if not -INT64_LIMIT < value < INT64_LIMIT:
        raise BufferFileError(f"{where}, column {column!r}: {text!r} is out of range")
    return value


def _check_header(header: list[str], where: str) -> dict[str, int]:
    index: dict[str, int] = {}
    for k, col in enumerate(header):
        if col in index:
            raise BufferFileError(f"{where}: column {col!r} appears twice")
        index[col] = k
    missing = [c for c in REQUIRED_COLUMNS if c not in index]
    if missing:
        raise BufferFileError(f"{where}: missing column(s) {', '.join(map(repr, missing))} "
                              f"(need {', '.join(REQUIRED_COLUMNS)}, i0..i{N_SAMPLES - 1})")
    samples = [c for c in index if c[:1] == "i" and c[1:].isascii() and c[1:].isdigit()]
    absent = [c for c in SAMPLE_COLUMNS if c not in index]
    extra = sorted(set(samples) - set(SAMPLE_COLUMNS), key=lambda c: int(c[1:]))
    if absent or extra:
        bad = f"missing column {absent[0]!r}" if absent else f"unexpected column {extra[0]!r}"
        raise BufferFileError(f"{where}: {len(samples)} ion sample columns, the buffer has "
                              f"{N_SAMPLES} (i0..i{N_SAMPLES - 1}): {bad}")
    return index


def read_buffers(path: str | Path) -> Buffers:
    """Read and check a whole buffer file (see the module docstring)."""
    name = str(path)
    raw = Path(path).read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise BufferFileError(f"{name} line {line}: not UTF-8 text ({exc.reason} at byte "
                              f"{exc.start})") from None
    with io.StringIO(text, newline="") as f:
        reader = csv.reader(f)
        try:
            header = [c.strip() for c in next(r for r in reader if any(f.strip() for f in r))]
        except StopIteration:
            raise BufferFileError(f"{name}: empty file, expected a header line ("
                                  f"{', '.join(REQUIRED_COLUMNS)}, i0..i{N_SAMPLES - 1})") from None
        except csv.Error as exc:
            raise BufferFileError(f"{name} line {reader.line_num} (header): {exc}") from None
        index = _check_header(header, f"{name} line {reader.line_num} (header)")
        cols = {c: index[c] for c in ("cylinder", "ppp_true_deg", "map_kpa") if c in index}
        samples = [index[c] for c in SAMPLE_COLUMNS]
        out: dict[str, list] = {c: [] for c in (*REQUIRED_COLUMNS, *cols)}
        ion: list[list[float]] = []
        row = 0
        try:
            for fields in reader:
                if not fields:
                    continue  # a blank line
                row += 1
                where = f"{name} row {row} (line {reader.line_num})"
                if len(fields) != len(header):
                    what = (f"no value for column {header[len(fields)]!r}"
                            if len(fields) < len(header) else "values past the last column")
                    raise BufferFileError(f"{where}: {len(fields)} fields, the header has "
                                          f"{len(header)} ({what})")
                out["cycle"].append(_integer(fields[index["cycle"]], where, "cycle"))
                sa = _number(fields[index["spark_advance_deg"]], where, "spark_advance_deg")
                out["spark_advance_deg"].append(sa)
                rpm = _number(fields[index["rpm"]], where, "rpm")
                if rpm <= 0.0:
                    raise BufferFileError(f"{where}, column 'rpm': must be positive, got {rpm:g}")
                out["rpm"].append(rpm)
                if "cylinder" in cols:
                    out["cylinder"].append(_integer(fields[cols["cylinder"]], where, "cylinder"))
                if "map_kpa" in cols:
                    out["map_kpa"].append(_number(fields[cols["map_kpa"]], where, "map_kpa"))
                if "ppp_true_deg" in cols:
                    text = fields[cols["ppp_true_deg"]].strip()
                    unknown = text == "" or text.lower() == "nan"
                    out["ppp_true_deg"].append(
                        math.nan if unknown else _number(text, where, "ppp_true_deg"))
                ion.append([_number(fields[k], where, c)
                            for k, c in zip(samples, SAMPLE_COLUMNS, strict=True)])
        except csv.Error as exc:
            raise BufferFileError(f"{name} line {reader.line_num}: {exc}") from None
    if not row:
        raise BufferFileError(f"{name}: no data rows after the header")
    opt = {c: np.array(out[c], dtype=int if c == "cylinder" else float) for c in cols}
    return Buffers(cycle=np.array(out["cycle"], dtype=np.int64),
                   spark_advance_deg=np.array(out["spark_advance_deg"]),
                   rpm=np.array(out["rpm"]), ion=np.array(ion).reshape(row, N_SAMPLES), **opt)


# --- estimation -------------------------------------------------------------------

def estimate_buffers(
    buffers: Buffers,
    method: str | Callable[[], Estimator] = "kullback",
    rows: np.ndarray | None = None,
    batch: bool = False,
) -> tuple[list[Estimate], np.ndarray]:
    """Estimate ``rows`` (default all) in order, as the host does live: one
    estimator object per cylinder (one in all when there is no cylinder column),
    built by name or by a factory. Returns the estimates and, per row, (wall,
    CPU) seconds as a (rows, 2) array; the CPU time is this thread's, which
    other processes on a busy machine do not inflate.

    ``batch``: each cylinder's rows go to its estimator's
    :meth:`~pc_host.estimators.Estimator.estimate_batch` in one call (the
    same estimates as one ``estimate`` call per row); the seconds are then
    that call's time divided over its rows."""
    make = (lambda: get_estimator(method)) if isinstance(method, str) else method
    rows = np.arange(len(buffers)) if rows is None else np.asarray(rows)
    cylinders = (np.zeros(rows.size, dtype=int) if buffers.cylinder is None
                 else buffers.cylinder[rows].astype(int))
    per_cylinder: dict[int, Estimator] = {}
    seconds = np.empty((rows.size, 2))
    if batch:
        estimates: list[Estimate | None] = [None] * rows.size
        for cyl in dict.fromkeys(cylinders.tolist()):  # in order of first appearance
            est = per_cylinder[cyl] = make()
            at = np.flatnonzero(cylinders == cyl)
            k = rows[at]
            w0, c0 = time.perf_counter(), time.thread_time()
            got = est.estimate_batch(THETA_DEG, buffers.ion[k], buffers.spark_advance_deg[k],
                                     buffers.rpm[k])
            seconds[at] = ((time.perf_counter() - w0) / at.size,
                           (time.thread_time() - c0) / at.size)
            for j, e in zip(at.tolist(), got, strict=True):
                estimates[j] = e
        return estimates, seconds
    estimates = []
    for j, k in enumerate(rows):
        cyl = int(cylinders[j])
        est = per_cylinder.get(cyl)
        if est is None:
            est = per_cylinder[cyl] = make()
        ion = buffers.ion[k]
        sa, rpm = float(buffers.spark_advance_deg[k]), float(buffers.rpm[k])
        w0, c0 = time.perf_counter(), time.thread_time()
        estimates.append(est.estimate(THETA_DEG, ion, sa, rpm))
        seconds[j] = time.perf_counter() - w0, time.thread_time() - c0
    return estimates, seconds


# --- writing ----------------------------------------------------------------------

@contextmanager
def atomic_open(path: str | Path) -> Iterator[IO[str]]:
    """Open ``path`` for writing text through a temporary file in the same
    directory, renamed over ``path`` only when the block ends without error."""
    path = Path(path)
    if not path.parent.is_dir():  # say so about the file asked for, not the temporary one
        raise FileNotFoundError(f"{path}: no such directory {str(path.parent)!r}")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        with open(tmp, "w", newline="") as f:
            yield f
        os.replace(tmp, path)
    finally:
        with suppress(FileNotFoundError):
            tmp.unlink()


def _fmt(value: float, digits: int = 4) -> str:
    return f"{value:.{digits}f}" if math.isfinite(value) else ""


def estimate_rows(buffers: Buffers, estimates: list[Estimate]) -> list[dict]:
    """One output record per row: cycle, [cylinder], ppp_est_deg, status, fit,
    [ppp_true_deg] (NaN where there is no value)."""
    rows = []
    for k, e in enumerate(estimates):
        r: dict = {"cycle": int(buffers.cycle[k])}
        if buffers.cylinder is not None:
            r["cylinder"] = int(buffers.cylinder[k])
        r.update(ppp_est_deg=e.ppp_deg, status=e.status, fit=e.fit)
        if buffers.ppp_true_deg is not None:
            r["ppp_true_deg"] = float(buffers.ppp_true_deg[k])
        rows.append(r)
    return rows


def write_estimates(out: IO[str], rows: list[dict]) -> None:
    """The records of :func:`estimate_rows` as CSV (empty field for NaN)."""
    columns = [c for c in OUTPUT_COLUMNS if rows and c in rows[0]]
    w = csv.writer(out)
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r[c]) if isinstance(r[c], float) else r[c] for c in columns])


def write_buffers(path: str | Path, buffers: Buffers) -> None:
    """A buffer file :func:`read_buffers` reads back (samples to 1e-6 of the unit)."""
    optional = {"cylinder": buffers.cylinder, "map_kpa": buffers.map_kpa,
                "ppp_true_deg": buffers.ppp_true_deg}
    optional = {k: v for k, v in optional.items() if v is not None}
    with atomic_open(path) as f:
        w = csv.writer(f)
        w.writerow([*REQUIRED_COLUMNS, *optional, *SAMPLE_COLUMNS])
        for k in range(len(buffers)):
            head = [int(buffers.cycle[k]), f"{buffers.spark_advance_deg[k]:.6g}",
                    f"{buffers.rpm[k]:.6g}"]
            opt = [str(int(v[k])) if c == "cylinder" else _fmt(float(v[k]))
                   for c, v in optional.items()]
            w.writerow(head + opt + [f"{x:.6g}" for x in buffers.ion[k]])

"""A run's recordings put together: every cylinder-cycle the plant ran, one row each.

A recorder that is killed leaves ``can.log.partial`` (the lines still in its write
buffer lost, the last one perhaps cut short) and no cycle table; a restarted one
writes its own files in its own folder. :func:`salvage_log` makes such a log whole
up to its last complete line and names it ``can.log``; :func:`table_from_log`
rebuilds a table from a log exactly as the recorder builds it from the bus;
:func:`merge_tables` joins the tables of all the segments into one row per
cylinder-cycle the plant ran (a row no recorder heard anything of is there with
only its cycle and cylinder) and counts what is missing (:func:`shortfall`).
"""

from __future__ import annotations

import csv
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from ionspark.recorder import COLUMNS

#: The message behind each part of a row, and the column that is empty without it.
ROW_SOURCES = {"EngineState": "rpm", "EcuSpark": "ecu_status",
               "HostCorrection": "estimate_status", "PlantTruth": "misfire"}
LOG, PARTIAL_LOG, TABLE = "can.log", "can.log.partial", "cycles.csv"

Key = tuple[int, int]  # (cycle, cylinder)


def salvage_log(folder: Path) -> bool:
    """A killed recorder's ``can.log.partial`` in ``folder``, cut after its last complete
    line and renamed ``can.log`` (True), or nothing to salvage (False)."""
    partial = folder / PARTIAL_LOG
    if not partial.exists() or (folder / LOG).exists():
        return False
    data = partial.read_bytes()
    os.truncate(partial, data.rfind(b"\n") + 1)
    partial.replace(folder / LOG)
    return True


def read_table(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def table_from_log(log: Path) -> list[dict[str, str]]:
    """The cycle table of a candump ``-L`` log, rebuilt by a recorder fed its frames."""
    import can

    from ionspark.recorder import RecorderNode

    with tempfile.TemporaryDirectory() as tmp:
        rec = RecorderNode(tmp)
        rec.start(0.0)
        with can.LogReader(str(log)) as frames:
            for msg in frames:
                rec.on_frame(msg, msg.timestamp)
        rec.write()
        return read_table(Path(tmp) / TABLE)


def segment_table(folder: Path) -> tuple[list[dict[str, str]], str]:
    """A recorder's rows from ``folder`` and where they came from: its own table, or
    (a recorder that was killed) rebuilt from its log, or none."""
    if (folder / TABLE).exists():
        return read_table(folder / TABLE), TABLE
    if (folder / LOG).exists():
        return table_from_log(folder / LOG), LOG
    return [], ""


def _key(row: dict[str, str]) -> Key:
    return int(row["cycle"]), int(row["cylinder"])


def merge_tables(tables: Iterable[list[dict[str, str]]],
                 expected: Iterable[Key] = ()) -> list[dict[str, str]]:
    """One row per (cycle, cylinder) of ``expected`` and of every table, in cycle
    order; each field from the first table that has it."""
    rows: dict[Key, dict[str, str]] = {}
    for table in tables:
        for row in table:
            merged = rows.setdefault(_key(row), {})
            for k, v in row.items():
                if v != "" and merged.get(k, "") == "":
                    merged[k] = v
    for cycle, cylinder in expected:
        rows.setdefault((cycle, cylinder), {"cycle": str(cycle), "cylinder": str(cylinder)})
    return [{c: rows[k].get(c, "") for c in COLUMNS}
            for k in sorted(rows)]


def shortfall(rows: list[dict[str, str]]) -> dict:
    """What the table lacks: rows of which nothing was recorded (``rows_missing``,
    their cycles as ``gaps`` [first, last]), rows without each message's part
    (``rows_lacking``), and rows lacking anything (``rows_incomplete``)."""
    missing_cycles = sorted({int(r["cycle"]) for r in rows
                             if all(r[c] == "" for c in ROW_SOURCES.values())})
    lacking = {m: sum(1 for r in rows if r[c] == "") for m, c in ROW_SOURCES.items()}
    incomplete = sum(1 for r in rows if any(r[c] == "" for c in ROW_SOURCES.values()))
    return {
        "cylinder_cycles": len(rows),
        "rows_missing": sum(1 for r in rows if all(r[c] == "" for c in ROW_SOURCES.values())),
        "gaps": _ranges(missing_cycles),
        "rows_lacking": lacking,
        "rows_incomplete": incomplete,
        "complete": incomplete == 0,
    }


def _ranges(values: list[int]) -> list[list[int]]:
    out: list[list[int]] = []
    for v in values:
        if out and v == out[-1][1] + 1:
            out[-1][1] = v
        else:
            out.append([v, v])
    return out


def write_table(path: Path, rows: list[dict[str, str]]) -> None:
    """``rows`` as a cycle table at ``path`` (written whole under a temporary name)."""
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)

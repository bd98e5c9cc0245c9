"""One replay: a log in, a node built as the run's, its answers compared, results out.

:func:`run_replay` reads the log (:mod:`ionspark.replay.logs`), builds the node
(:mod:`ionspark.replay.settings`), drives it (:mod:`ionspark.replay.drive`), compares
its answers with the recorded ones (:mod:`ionspark.replay.compare`) and, given an
output directory, writes there

* ``replayed.<format>``: the node's frames (python-can's writer for the suffix);
* ``replay.csv``: the per-cycle table (:func:`ionspark.replay.compare.table_columns`);
* ``replay.json``: the summary (frames in and out, identical frames, differences);
* ``replay.png``: recorded against replayed answers and their difference.

Every file is written under a temporary name and renamed when whole, and only after
the replay succeeded; the older results of a replay are removed first, so a
directory never holds a result that looks whole and is not this replay's.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can

from ionspark.canlog import LOG_FORMATS, LogFile
from ionspark.replay.compare import ANSWERS, compare, differences, table_columns
from ionspark.replay.drive import hears, own_ids, replay_offline, replay_on_bus
from ionspark.replay.logs import ReplayError, audit_frames, load_log
from ionspark.replay.settings import node_setup

#: What each node needs from a log to answer anything.
TRIGGERS = {"host": ("IonBuffer", "IonBufferClassic"), "ecu": ("EngineState",)}
SUMMARY, TABLE, FIGURE, FRAMES = "replay.json", "replay.csv", "replay.png", "replayed"


@dataclass
class ReplayOutcome:
    """A replay's summary, its per-cycle table, the node's frames and the files written."""

    summary: dict
    rows: list[dict]
    frames: list[can.Message] = field(repr=False)
    files: dict[str, Path] = field(default_factory=dict)


def run_replay(log: str | Path, role: str = "host", *, overrides: dict | None = None,
               estimator: str | None = None, open_bus: Callable[[], can.BusABC] | None = None,
               out_dir: str | Path | None = None, log_format: str = "log",
               plots: bool = True) -> ReplayOutcome:
    """Replay ``log`` into the node ``role`` ("host" or "ecu").

    Off-line unless ``open_bus`` is given (a function opening one connection to the
    bus to play onto). ``overrides``: run settings (scenario, cylinders, classic,
    controller, gain, ...; see :func:`ionspark.replay.settings.node_setup`);
    ``estimator``: the host's. Raises :class:`~ionspark.replay.logs.ReplayError`
    (one line) when nothing could be replayed."""
    if f".{log_format}" not in LOG_FORMATS:
        raise ReplayError(f"log format {log_format!r} is not one of "
                          f"{', '.join(f.lstrip('.') for f in LOG_FORMATS)}")
    if out_dir is not None:  # a failed replay leaves no older result looking like its own
        _remove_outputs(Path(out_dir))
    frames = load_log(log)
    audit_frames(frames)
    setup = node_setup(frames, role, overrides, estimator)
    node = setup.make()
    mine, passes = own_ids(node), hears(node)
    trigger_ids = {m.frame_id for m in node.rx.contract.db.messages
                   if m.name in TRIGGERS[role]}
    from dbc import load_contract

    wanted = {load_contract(None).message(n).frame_id for n in TRIGGERS[role]}
    for_node = sum(1 for m in frames.frames if not m.is_extended_id
                   and m.arbitration_id not in mine and passes(m)
                   and m.arbitration_id in trigger_ids)
    if not for_node:
        other = sum(1 for m in frames.frames if m.arbitration_id in wanted - trigger_ids)
        why = (f" (its {other} buffer frames are of the other bus variant: "
               f"{'--classic' if not setup.classic else 'no --classic'}?)" if other else "")
        raise ReplayError(f"{frames.path}: no {' or '.join(TRIGGERS[role])} frames for the "
                          f"{role} in its {len(frames.frames)} frames: nothing to replay{why}")
    drive = replay_offline(node, frames.frames) if open_bus is None else \
        replay_on_bus(node, frames.frames, open_bus)
    per_message, rows = compare(role, frames.frames, drive.sent)
    answer = ANSWERS[role].message
    if not per_message[answer]["replayed"]:
        faults = drive.node_summary.get("faults", {}).get("counts", {})
        said = ", ".join(f"{k} {v}" for k, v in faults.items() if v) or "none counted"
        raise ReplayError(f"{frames.path}: the {role} sent no {answer} for its "
                          f"{for_node} {'/'.join(TRIGGERS[role])} frames (its faults: {said})")
    summary = _summary(frames, setup, drive, per_message, rows)
    out = ReplayOutcome(summary, rows, drive.sent)
    if out_dir is not None:
        out.files = write_outputs(out, role, Path(out_dir), log_format, plots)
        summary["files"] = {k: str(v) for k, v in out.files.items()}
    return out


def _summary(frames, setup, drive, per_message: dict, rows: list[dict]) -> dict:
    role = setup.role
    answered = sum(1 for r in rows if r["replayed_status"])
    both = sum(1 for r in rows if r["recorded_status"] and r["replayed_status"])
    stamps = [m.timestamp for m in frames.frames]
    recording_s = max(stamps) - min(stamps)
    compared = [m for m in per_message.values() if m["recorded"] or m["replayed"]]
    identical = sum(m["identical"] for m in compared)
    recorded = sum(m["recorded"] for m in compared)
    return {
        "log": str(frames.path), "node": role, "mode": drive.mode,
        "settings": {"source": setup.source, "scenario": setup.sc.name,
                     "pace": setup.sc.pace, "classic": setup.classic,
                     "cylinders": list(setup.configs["plant"].monitored_cylinders()),
                     **({"estimator": setup.configs["host"].estimator,
                         "controller": setup.configs["host"].controller,
                         "gain": setup.configs["host"].gain} if role == "host" else {})},
        "what_if": setup.what_if, "notes": setup.notes + frames.notes,
        "frames_in": len(frames.frames), "frames_fed": drive.fed, "frames_own_skipped": drive.own,
        "frames_filtered": drive.filtered, "frames_not_sent": drive.not_sent,
        "frames_out": len(drive.sent), "log_problems": dict(frames.problems),
        "messages": per_message, "frames_compared": recorded, "identical_frames": identical,
        "all_identical": bool(recorded) and identical == recorded and all(
            m["recorded"] == m["replayed"] for m in compared),
        "cycles_answered": answered, "cycles_compared": both,
        "differences": differences(role, rows),
        "wall_s": drive.wall_s, "recording_s": recording_s,
        "cycles_per_s": answered / drive.wall_s if drive.wall_s > 0 else None,
        "node_summary": drive.node_summary,
    }


def _fmt(v) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.4f}"
    return str(v)


def _atomic(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        write(tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def _remove_outputs(out_dir: Path) -> None:
    """An older replay's results in ``out_dir``: they never look like this one's."""
    for name in (SUMMARY, TABLE, FIGURE, *(f"{FRAMES}{f}" for f in LOG_FORMATS)):
        (out_dir / name).unlink(missing_ok=True)


def _write_frames(path: Path, frames: list[can.Message]) -> None:
    """The replayed node's frames as a log (:class:`ionspark.canlog.LogFile`: written
    under ``.partial``, renamed when whole)."""
    log = LogFile(path, "vcan0")
    for msg in frames:
        log.write(msg)
    log.close()


def write_outputs(out: ReplayOutcome, role: str, out_dir: Path, log_format: str = "log",
                  plots: bool = True) -> dict[str, Path]:
    """The replay's files in ``out_dir`` (see the module's docstring), each atomically."""
    import json

    from ionspark.jsonable import jsonable

    out_dir.mkdir(parents=True, exist_ok=True)
    _remove_outputs(out_dir)
    files = {"frames": out_dir / f"{FRAMES}.{log_format}", "table": out_dir / TABLE}
    _write_frames(files["frames"], out.frames)
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=table_columns(role), lineterminator="\n")
    writer.writeheader()
    for row in out.rows:
        writer.writerow({k: _fmt(v) for k, v in row.items()})
    _atomic(files["table"], lambda p: p.write_text(text.getvalue()))
    if plots and out.rows:
        from ionspark.replay.figure import replay_figure

        what = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in out.summary["what_if"].items())
        files["figure"] = replay_figure(
            role, out.rows, out_dir / FIGURE,
            title=f"replay of {Path(out.summary['log']).name} into the {role}"
                  + (f" ({what})" if what else " (the recording's settings)"))
    files["summary"] = out_dir / SUMMARY
    summary = {**out.summary, "files": {k: str(v) for k, v in files.items()}}
    _atomic(files["summary"], lambda p: p.write_text(
        json.dumps(jsonable(summary), indent=2, allow_nan=False) + "\n"))
    return files

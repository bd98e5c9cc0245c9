"""Reading a recorded log for a replay: every format python-can's ``can.LogReader``
reads, what in it is unreadable or not ionspark's counted, never fatal on its own.

A candump ``-L`` text log (``.log``, what the recorder writes) is read line by line
past a bad line (a killed recorder's last line cut short, a line garbled in a
copy); the binary formats (``.blf``, ``.mf4``) and the other text ones are read up
to their first unreadable frame, and that is said. A CSV log (python-can's writer
keeps no FD flag) gets its FD flag back on frames of more than 8 bytes.
"""

from __future__ import annotations

import contextlib
import gc
import io
import sys
from dataclasses import dataclass, field
from pathlib import Path

from ionspark.canlog import READ_FORMATS, can, read_log

#: Unreadable lines of a candump log after which the rest is not tried.
MAX_BAD_LINES = 100


class ReplayError(ValueError):
    """A replay that cannot be done (no usable frames, a bad setting): one line."""


@dataclass
class LogFrames:
    """The frames of one log, in its order, and what could not be read of it.

    ``problems``: reason -> count (``unreadable_line``, ``unreadable_rest``,
    ``fd_flag_restored``); ``notes``: one line for each kind, for the user."""

    path: Path
    frames: list[can.Message]
    problems: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def count(self, reason: str, n: int = 1) -> None:
        self.problems[reason] = self.problems.get(reason, 0) + n


@contextlib.contextmanager
def _quiet_destructors():
    """asammdf's reader, failing on a damaged file, complains from its destructor
    (``Exception ignored in ...``): the failure is reported once, by the caller."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _: None
    try:
        yield
    finally:
        gc.collect()
        sys.unraisablehook = hook


def load_log(path: str | Path) -> LogFrames:
    """The frames of the log at ``path`` (:data:`ionspark.canlog.READ_FORMATS`, by suffix).

    Raises :class:`ReplayError` (one line) for a missing file, a suffix python-can
    does not read, or a log of which not one frame could be read."""
    path = Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if f".{suffix}" not in READ_FORMATS:
        raise ReplayError(f"{path}: unknown log format {path.suffix or '(no suffix)'!r} "
                          f"(python-can reads {', '.join(READ_FORMATS)})")
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")
    out = LogFrames(path, [])
    if suffix == "log":
        _read_candump(path, out)
    else:
        with _quiet_destructors():
            _read_whole(path, out)
    restored = 0
    for msg in out.frames:
        if len(msg.data) > 8 and not msg.is_fd:  # CSV keeps no FD flag
            msg.is_fd = True
            restored += 1
    if restored:
        out.count("fd_flag_restored", restored)
    if not out.frames:
        why = f" ({out.notes[0]})" if out.notes else ""
        raise ReplayError(f"{path}: no CAN frames in it{why}")
    return out


def _read_whole(path: Path, out: LogFrames) -> None:
    try:
        for msg in read_log(path):
            out.frames.append(msg)
    except Exception as exc:  # noqa: BLE001 - every reader fails its own way on bad input
        out.count("unreadable_rest")
        out.notes.append(f"{path.name} unreadable after frame {len(out.frames)} "
                         f"({type(exc).__name__}: {exc})")


def _read_candump(path: Path, out: LogFrames) -> None:
    """candump ``-L`` lines, skipping (and counting) the ones python-can cannot parse."""
    try:
        lines = [line for line in path.read_text(errors="replace").splitlines()
                 if line.strip()]
    except OSError as exc:
        raise ReplayError(f"{path}: {exc.strerror or exc}") from None
    start, bad = 0, []
    while start < len(lines):
        before = len(out.frames)
        try:
            with can.CanutilsLogReader(io.StringIO("\n".join(lines[start:]))) as reader:
                for msg in reader:
                    out.frames.append(msg)
            return_now = True
        except Exception:  # noqa: BLE001 - a line python-can cannot parse
            return_now = False
        if return_now:
            break
        failed = start + len(out.frames) - before  # the line that did not parse
        bad.append(failed + 1)
        start = failed + 1
        if len(bad) >= MAX_BAD_LINES:  # not a candump log, or one garbled throughout
            out.count("unreadable_rest")
            out.notes.append(f"{path.name}: {len(bad)} unreadable lines, the rest not read "
                             f"(is it a candump -L log?)")
            break
    if bad:
        out.count("unreadable_line", len(bad))
        shown = ", ".join(str(n) for n in bad[:3]) + (", ..." if len(bad) > 3 else "")
        out.notes.append(f"{len(bad)} unreadable line(s) of {path.name} skipped "
                         f"(non-empty line {shown})")


def audit_frames(log: LogFrames) -> None:
    """Count (in ``log.problems``, one note per kind) the frames that are not
    ionspark's: IDs the DBC does not have, lengths it does not give (a truncated
    frame), error and remote frames. They are still played: the node rejects and
    counts them as it would live (a frame its filters pass), or never hears them."""
    from dbc import load_contract

    lengths: dict[int, set[int]] = {}
    for m in load_contract(None).db.messages:
        lengths.setdefault(m.frame_id, set()).add(m.length)
    unknown: set[int] = set()
    counts = {"not_in_dbc": 0, "bad_length": 0, "error_or_remote": 0}
    for msg in log.frames:
        if msg.is_error_frame or msg.is_remote_frame:
            counts["error_or_remote"] += 1
        elif msg.is_extended_id or msg.arbitration_id not in lengths:
            counts["not_in_dbc"] += 1
            unknown.add(msg.arbitration_id)
        elif len(msg.data) not in lengths[msg.arbitration_id]:
            counts["bad_length"] += 1
    ids = ", ".join(f"0x{i:X}" for i in sorted(unknown)[:4]) + (", ..." if len(unknown) > 4
                                                                else "")
    said = {"not_in_dbc": f"frames with IDs the DBC does not have ({ids})",
            "bad_length": "frames of another length than the DBC's (truncated?)",
            "error_or_remote": "error or remote frames"}
    for reason, n in counts.items():
        if n:
            log.count(reason, n)
            log.notes.append(f"{n} {said[reason]}: the node hears them as it would live")

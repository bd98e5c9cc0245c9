"""The one error the launcher raises for what a user asked that it cannot do, and the
check of an output file shared with the command line."""

from __future__ import annotations

from pathlib import Path


class LaunchError(ValueError):
    """A run cannot start or did not finish: one line saying what, for the caller to show."""


def output_problem(option: str, given, target=None) -> str | None:
    """Why ``target`` (default ``given``, the path as the user gave it to ``option``)
    could not be written, in one line: it is a directory, or its directory does not
    exist; None when it can be. Checked before the work, not after an hour of it."""
    target = Path(given if target is None else target)
    if target.is_dir():
        return f"{option} {given}: {target} is a directory"
    if not target.parent.is_dir():
        return f"{option} {given}: no directory {target.parent}"
    return None

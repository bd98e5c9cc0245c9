"""What every ``ionspark`` subcommand shares: the one-line parser, argparse types, UsageError.

Only the command line raises :class:`UsageError`; the libraries under it raise
``ValueError`` (or their own errors), which the dispatcher also turns into an
exit-2 one-liner.
"""

from __future__ import annotations

import argparse
import math

EXIT_USAGE = 2


class UsageError(Exception):
    """A problem with what the user asked for; reported in one line, exit 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line ("ionspark cycle: error: ...")."""

    def error(self, message: str):  # noqa: D102 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def finite_float(text: str) -> float:
    """argparse type: a finite float (NaN and inf are refused with a clear message)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def check_output_file(option: str, given, target=None) -> None:
    """Refuse, before the work, an output the command could not write
    (:func:`ionspark.lab.errors.output_problem`)."""
    from ionspark.lab.errors import output_problem

    problem = output_problem(option, given, target)
    if problem:
        raise UsageError(problem)


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def seed_int(text: str) -> int:
    """argparse type: a random seed (numpy's generators take 0 and up)."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is negative (a seed is 0 or more)")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer of 1 or more."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not positive")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite float above 0."""
    value = finite_float(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not positive")
    return value


def int_at_least(minimum: int):
    """argparse type: an integer of ``minimum`` or more."""

    def parse(text: str) -> int:
        value = _int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{text!r} must be at least {minimum}")
        return value

    parse.__name__ = f"int_at_least_{minimum}"
    return parse


def float_list(text: str) -> tuple[float, ...]:
    """argparse type: a comma-separated list of finite numbers, at least one."""
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise argparse.ArgumentTypeError(f"{text!r}: need a comma-separated list of numbers")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of "
                                         f"numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: need finite numbers")
    return values


def write_atomically(path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file: never a half file under the
    real name, whatever stops the write."""
    from pathlib import Path

    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)

"""``ionspark``: the command line. A thin layer of subcommands over the packages.

Each package registers its own subcommands (``plant.cli``, ...). A handler
returns a JSON-able object, which is printed when the user asked for ``--json``,
or prints its own text. Every error a user can cause (bad option, value out of
the model's range, unreadable file) ends with exit status 2 and one line on
stderr saying what is wrong.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence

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
    """Refuse, before the work, an output the command could not write: ``target``
    (default ``given``, the path as the user gave it to ``option``) is a directory,
    or the directory it goes in does not exist."""
    from pathlib import Path

    target = Path(given if target is None else target)
    if target.is_dir():
        raise UsageError(f"{option} {given}: {target} is a directory")
    if not target.parent.is_dir():
        raise UsageError(f"{option} {given}: no directory {target.parent}")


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


def jsonable(obj):
    """Replace NaN/inf by None (JSON has no NaN), numpy scalars by Python ones
    and numpy arrays by (nested) lists of them."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist") and getattr(obj, "ndim", 0) > 0:  # an array: .item() raises
        return jsonable(obj.tolist())
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def print_json(obj) -> None:
    json.dump(jsonable(obj), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def build_parser() -> argparse.ArgumentParser:
    import ionspark_launch as launch
    from pc_host import cli as host_cli
    from pc_host import range_cli
    from pc_host import study as study_cli
    from plant import analysis_cli, optimal_spark_cli
    from plant import cli as plant_cli

    parser = OneLineParser(
        prog="ionspark",
        description="Closed-loop ion-sense spark-advance control over CAN (after Eriksson 1999).",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    plant_cli.register(sub)
    analysis_cli.register(sub)
    host_cli.register(sub)
    study = sub.add_parser("study", help="offline studies: the closed loop's efficiency, the "
                                         "descriptors at optimal spark (Publ. 7), the "
                                         "operating range")
    kinds = study.add_subparsers(dest="kind", required=True, metavar="KIND",
                                 parser_class=OneLineParser)
    study_cli.register(kinds)
    optimal_spark_cli.register(kinds)
    range_cli.register(kinds)
    launch.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.handler(args)
    except (UsageError, OSError) as exc:
        print(f"ionspark {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if result is not None and getattr(args, "json", False):
        try:
            print_json(result)
        except BrokenPipeError:  # `ionspark ... --json | head`: the reader left, fine
            sys.stderr.close()
    return 0


if __name__ == "__main__":
    # Run the imported module's main, not this __main__ copy, so that the
    # packages' command modules and this one share one UsageError class.
    import ionspark

    sys.exit(ionspark.main())

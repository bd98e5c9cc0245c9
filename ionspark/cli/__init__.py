"""``ionspark``: the command line, a thin layer of subcommands over the packages.

Each command group is one module of this package with ``add_subparser(sub)``
and ``_do_*`` handlers (the layout of cantools' command line). A handler returns
a JSON-able object, which is printed when the user asked for ``--json``, or
prints its own text. Every error a user can cause (bad option, value out of the
model's range, unreadable file) ends with exit status 2 and one line on stderr
saying what is wrong.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

from ionspark.cli.args import EXIT_USAGE, OneLineParser, UsageError
from ionspark.jsonable import jsonable


def print_json(obj) -> None:
    json.dump(jsonable(obj), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


#: The command groups, in the order ``ionspark --help`` lists them; each module has
#: ``add_subparser(subparsers)`` and imports its libraries only in its handlers.
GROUPS = ("engine", "traces", "estimate", "study", "run", "replay", "monitor", "busload",
          "adapter")


def build_parser() -> argparse.ArgumentParser:
    import importlib

    parser = OneLineParser(
        prog="ionspark",
        description="Closed-loop ion-sense spark-advance control over CAN (after Eriksson 1999).",
    )
    parser.add_argument("--version", action="version", version=f"ionspark {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    for group in GROUPS:
        importlib.import_module(f"ionspark.cli.{group}").add_subparser(sub)
    return parser


def _version() -> str:
    from ionspark import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.handler(args)
    except (UsageError, ValueError, OSError) as exc:
        # the libraries' own errors are ValueErrors (ScenarioError, LaunchError, ...);
        # IONSPARK_TRACEBACK=1 shows where one came from
        if os.environ.get("IONSPARK_TRACEBACK"):
            raise
        print(f"ionspark {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if result is not None and getattr(args, "json", False):
        try:
            print_json(result)
        except BrokenPipeError:  # `ionspark ... --json | head`: the reader left, fine
            sys.stderr.close()
    return 0

"""``ionspark study range``: the command line over :mod:`ionspark.studies.range_study`.

Progress goes to stderr, one line per finished point; the table (or, with
``--json``, the JSON alone) to stdout. The study's modules are imported only
when the command runs; its settings come from :mod:`ionspark.studies.settings`.
"""

from __future__ import annotations

import argparse
import sys

from ionspark.cli.args import UsageError, finite_float, float_list, positive_int, seed_int
from ionspark.studies.settings import (
    DEFAULT_BASE_OFFSET_DEG,
    DEFAULT_CYCLES,
    DEFAULT_LOOP_ON_CYCLE,
    DEFAULT_WINDOW,
    MAP_GRID_KPA,
    RPM_GRID,
    RangeConfig,
    RangeStudyError,
)


def _pct(x) -> str:
    return "   -" if x is None else f"{100 * x:4.0f}"


def _deg(x) -> str:
    return "    -" if x is None else f"{x:+5.2f}"


def _se(x) -> str:
    return "   -" if x is None else f"{x:4.2f}"


def _print_table(res: dict) -> None:
    p = res["protocol"]
    print(f"range study: {len(res['rows'])} points, {p['cycles']} cycles each, loop on at "
          f"cycle {p['loop_on_cycle']} from the base map {p['base_offset_deg']:+g} deg, "
          f"reference the MBT PPP, metrics over the last {p['window_cycles']} cycles; "
          f"{res['wall_s']:.0f} s on {res['jobs']} process(es)")
    print(f"{'rpm':>5s} {'MAP':>4s} {'ref':>5s} {'ok%':>4s} {'fm%':>4s} {'err':>5s} {'+-se':>4s} "
          f"{'SA sd':>5s} {'settle':>6s}  {'verdict':<10s} physics")
    for r in res["rows"]:
        miss = [g for g, ok in r["meets_goals"].items() if not ok]
        rules = ", ".join(x["rule"] for x in r["feasibility"]["reasons"]) or "-"
        settle = "-" if r["settle_cycles"] is None else str(r["settle_cycles"])
        fm = r["false_misfire_share"]
        sd = r["sa_sd_deg"]
        ref = "    -" if r["ppp_ref_deg"] is None else f"{r['ppp_ref_deg']:5.2f}"
        print(f"{r['rpm']:5.0f} {r['map_kpa']:4.0f} {ref} "
              f"{_pct(r['ok_share'])} {_pct(fm) if fm is None else f'{100 * fm:4.1f}'} "
              f"{_deg(r['ppp_error_deg'])} {_se(r.get('ppp_error_se_deg'))} "
              f"{'    -' if sd is None else f'{sd:5.2f}'} "
              f"{settle:>6s}  {r['verdict']:<10s} {rules}"
              + (f"  (missed: {', '.join(miss)})" if miss else ""))
    c = res["counts"]
    print(f"{c['meets']} meet every goal, {c['infeasible']} miss goals the physics rules out, "
          f"{c['defect']} defect(s), {c['incomplete']} incomplete")


SHORT_GOAL = {"ok_share": "ok", "false_misfire_share": "fm", "ppp_error_deg": "err",
              "sa_sd_deg": "SD"}


def _md(x, fmt: str, scale: float = 1.0) -> str:
    return "–" if x is None else fmt.format(scale * x)


def print_markdown(res: dict) -> None:
    """The rows as the Markdown table of docs/operating-range.md."""
    from ionspark.studies.range_feasibility import RULE_LETTER

    print("| rpm | MAP kPa | ref (MBT PPP) ° | ok % | false misfires % | PPP error ° (± se) "
          "| SA SD ° | settle cycles | physics | verdict (goals missed) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        miss = [SHORT_GOAL[g] for g, ok in r["meets_goals"].items() if not ok]
        v = r["verdict"] + (f" ({', '.join(miss)})" if miss else "")
        if r["verdict"] == "defect":
            why = ", ".join(SHORT_GOAL[g] for g in r["unexplained_goals"])
            v = f"**defect** ({', '.join(miss)}; unexplained: {why})"
        rules = ", ".join(RULE_LETTER.get(x["rule"], x["rule"])
                          for x in r["feasibility"]["reasons"]) or "–"
        err = (_md(r["ppp_error_deg"], "{:+.2f}")
               + ("" if r.get("ppp_error_se_deg") is None
                  else f" ± {r['ppp_error_se_deg']:.2f}"))
        print(f"| {r['rpm']:g} | {r['map_kpa']:g} | {_md(r['ppp_ref_deg'], '{:.2f}')} "
              f"| {_md(r['ok_share'], '{:.0f}', 100)} "
              f"| {_md(r['false_misfire_share'], '{:.1f}', 100)} | {err} "
              f"| {_md(r['sa_sd_deg'], '{:.2f}')} | {_md(r['settle_cycles'], '{:.0f}')} "
              f"| {rules} | {v} |")


def report_defects(res: dict) -> None:
    """One line on stderr per point that missed a goal with no physical reason,
    or that could not be run."""
    for d in res["defects"]:
        where = f"{d['rpm']:g} rpm, {d['map_kpa']:g} kPa"
        if d["verdict"] == "incomplete":
            why = "; ".join(f"{k}: {v}" for k, v in d["incomplete"].items()) or "rows missing"
            print(f"study range: INCOMPLETE at {where}: {why}", file=sys.stderr)
        else:
            print(f"study range: DEFECT at {where}: missed {', '.join(d['goals'])} with no "
                  f"physical reason", file=sys.stderr)


def _do_range(args: argparse.Namespace):
    from ionspark.studies.pool import default_jobs
    from ionspark.studies.range_study import range_study

    cfg = RangeConfig(
        rpm=args.rpm or RPM_GRID, map_kpa=args.map or MAP_GRID_KPA,
        cycles=args.cycles, loop_on_cycle=args.loop_on, base_offset_deg=args.base_offset,
        window_cycles=args.window,
        seed=args.seed, cylinders=args.cylinders)
    jobs = default_jobs() if args.jobs is None else args.jobs
    try:
        cfg.validate()
        _check_plot_dir(args.plot)
        if not args.quiet:
            print(f"study range: {len(cfg.points())} points x {cfg.cycles} cycles on {jobs} "
                  f"process(es)", file=sys.stderr, flush=True)
        res = range_study(cfg, jobs, out=args.out, progress=None if args.quiet else
                          lambda line: print(line, file=sys.stderr, flush=True))
    except RangeStudyError as exc:
        raise UsageError(str(exc)) from None
    if args.plot:
        from ionspark.studies.range_plots import plot_range

        path = plot_range(res, args.plot)
        if not args.quiet:
            print(f"  wrote {path}", file=sys.stderr)
    if not args.quiet:
        print(f"study range: done in {res['wall_s']:.1f} s", file=sys.stderr)
    report_defects(res)
    if args.markdown:
        print_markdown(res)
    elif not args.json:
        _print_table(res)
    return res


def _check_plot_dir(plot: str | None) -> None:
    from pathlib import Path

    if plot is not None and Path(plot).exists() and not Path(plot).is_dir():
        raise RangeStudyError(f"--plot {plot}: not a directory")




def add_kind(kinds) -> None:
    """Add ``range`` to the ``study`` kinds."""
    p = kinds.add_parser(
        "range", help="the closed loop over speed x load: a controller-on run per point "
                      "against the goals, with what the physics rules out")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print the result as JSON")
    out.add_argument("--markdown", action="store_true",
                     help="print the rows as the Markdown table of docs/operating-range.md")
    p.add_argument("--plot", metavar="DIR", help="write DIR/operating_range.png (heat maps)")
    p.add_argument("--jobs", type=positive_int, help="worker processes (default: all cores)")
    p.add_argument("--rpm", type=float_list, metavar="LIST",
                   help="speeds, e.g. 1500,4500 (default 1000,1500,2500,...,6500)")
    p.add_argument("--map", type=float_list, metavar="LIST",
                   help="manifold pressures, kPa (default 35,55,80,100)")
    p.add_argument("--cycles", type=positive_int, default=DEFAULT_CYCLES,
                   help=f"engine cycles per point (default {DEFAULT_CYCLES})")
    p.add_argument("--window", type=positive_int, default=DEFAULT_WINDOW, metavar="CYCLES",
                   help="metrics over the last CYCLES controller-on cycles (default "
                        f"{DEFAULT_WINDOW}; the shorter of it and the closed-loop run)")
    p.add_argument("--loop-on", type=positive_int, default=DEFAULT_LOOP_ON_CYCLE, metavar="CYCLE",
                   help=f"cycle the loop switches on (default {DEFAULT_LOOP_ON_CYCLE})")
    p.add_argument("--base-offset", type=finite_float, default=DEFAULT_BASE_OFFSET_DEG,
                   metavar="DEG", help="detune of the base map before the loop, deg "
                                       f"(default {DEFAULT_BASE_OFFSET_DEG:g})")
    p.add_argument("--seed", type=seed_int, default=0, help="random seed (default 0)")
    p.add_argument("--cylinders", type=positive_int, default=1,
                   help="monitored cylinders (default 1; the row shows the worst)")
    p.add_argument("--out", metavar="DIR",
                   help="keep each point's recording in DIR/<rpm>rpm-<map>kpa/ "
                        "(default: a temporary directory, removed)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(handler=_do_range)

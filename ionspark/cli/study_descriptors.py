"""``ionspark study descriptors``: the optimal-spark-advance study of Publ. 7 Sec. 6-9.

A thin layer over :func:`ionspark.studies.optimal_spark.descriptors_study`; the
study's modules are imported only when the command runs.
"""

from __future__ import annotations

import argparse
import sys
import time

from ionspark.cli.args import UsageError, int_at_least
from ionspark.studies.settings import (
    DEFAULT_CCV_ORDER,
    DEFAULT_POINTS,
    MAX_CCV_ORDER,
    MAX_POINTS,
    MIN_CCV_ORDER,
    MIN_POINTS,
)


def _print_table(res: dict) -> None:
    n = res["nominal_mbt"]
    print(f"optimal spark study, Table 3 nominal at {res['rpm']:g} rpm, {res['map_kpa']:g} kPa: "
          f"MBT {-n['theta_ig_deg']:.2f} deg BTDC, PPP {n['ppp_deg']:.2f}, "
          f"theta45 {n['mfb45_deg']:.2f}, theta50 {n['mfb50_deg']:.2f} deg ATDC "
          f"({res['points']} points per range)")
    print("Table 4, range (max - min) at MBT, deg: ours / thesis")
    print(f"{'parameter':>10s} {'range':>13s} {'theta_ig':>13s} {'PPP':>13s} "
          f"{'theta45':>13s} {'theta50':>13s}")
    for r in res["rows"]:
        cells = " ".join(f"{r[f'{d}_range_deg']:6.2f}/{r['thesis'][f'{d}_range_deg']:<6.2f}"
                         for d in ("theta_ig", "ppp", "mfb45", "mfb50"))
        span = f"{r['values'][0]:g}-{r['values'][-1]:g}"
        print(f"{r['parameter']:>10s} {span:>13s} {cells}")
    loss = res["loss_at_ppp14"]
    print(f"PPP held at {loss['ppp_held_deg']:g} deg, dtb {loss['dtb_range_deg'][0]:g}-"
          f"{loss['dtb_range_deg'][1]:g}: max loss {loss['max_loss_pct']:.3f} % "
          f"(dtd {loss['worst_dtd_deg']:g}, dtb {loss['worst_dtb_deg']:g}); thesis < "
          f"{loss['thesis_max_loss_pct']:g} %")
    ccv = res["ccv_shift"]
    for case in ("nominal", "largest"):
        s = ccv[case]["shift"]
        print(f"CCV shift ({case} spread): theta_ig {s['theta_ig_deg']:+.3f}, PPP "
              f"{s['ppp_deg']:+.3f}, theta45 {s['mfb45_deg']:+.3f}, theta50 "
              f"{s['mfb50_deg']:+.3f} deg; work -{ccv[case]['work_loss_from_ccv_pct']:.3f} %")
    t = ccv["thesis_shift_deg"]
    print(f"  thesis: theta_ig {t['theta_ig']:+.2f}, PPP {t['ppp']:+.2f}, theta45 "
          f"{t['mfb45']:+.2f}, theta50 {t['mfb50']:+.2f} deg")
    amb = res["ambiguity"]
    turns = ", ".join(f"dtb {k}: {v:g}" for k, v in amb["turn_theta_ig_deg"].items())
    print(f"PPP ambiguity (dtd {amb['dtd_deg']:g}): latest PPP at ignition (deg ATDC) {turns}")
    g = res["gains"]
    print(f"gains, eq. 5 at {g['rpm']:g} rpm: at MBT ({g['mbt_theta_ig_deg']:.1f} deg) PPP "
          f"{g['at_mbt']['ppp']:.2f}, theta45 {g['at_mbt']['mfb45']:.2f}, theta50 "
          f"{g['at_mbt']['mfb50']:.2f}; at {g['thesis_mbt_theta_ig_deg']:g} deg PPP "
          f"{g['at_thesis_mbt']['ppp']:.2f}, theta45 {g['at_thesis_mbt']['mfb45']:.2f}, "
          f"theta50 {g['at_thesis_mbt']['mfb50']:.2f} (thesis at MBT: 0.8, 1, 1)")


def _do_descriptors(args: argparse.Namespace):
    from ionspark.studies.optimal_spark import descriptors_study
    from ionspark.studies.pool import default_jobs

    if args.points > MAX_POINTS:
        raise UsageError(f"--points must be at most {MAX_POINTS}, got {args.points}")
    if args.ccv_order > MAX_CCV_ORDER:
        raise UsageError(f"--ccv-order must be at most {MAX_CCV_ORDER}, got {args.ccv_order}")
    jobs = default_jobs() if args.jobs is None else args.jobs
    if args.plot is not None:
        from pathlib import Path

        out = Path(args.plot)
        if out.exists() and not out.is_dir():
            raise UsageError(f"--plot {args.plot}: not a directory")
        out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    if not args.quiet:
        print(f"study descriptors: {args.points} points per range on {jobs} process(es)",
              file=sys.stderr, flush=True)
    res = descriptors_study(args.points, jobs, progress=None if args.quiet else
                            lambda line: print(line, file=sys.stderr, flush=True),
                            ccv_order=args.ccv_order)
    if args.plot is not None:
        from ionspark.studies.optimal_spark_plots import plot_all

        for path in plot_all(res, args.plot):
            if not args.quiet:
                print(f"  wrote {path}", file=sys.stderr)
    if not args.quiet:
        print(f"study descriptors: done in {time.monotonic() - t0:.1f} s", file=sys.stderr)
    if not args.json:
        _print_table(res)
    return res


def add_kind(kinds) -> None:
    """Add ``descriptors`` to the ``study`` kinds."""
    p = kinds.add_parser(
        "descriptors",
        help="MBT and PPP / theta45 / theta50 at MBT over the Table 3 parameters (Publ. 7 "
             "Sec. 6-9: Table 4, Fig. 30 loss, CCV shift, PPP ambiguity, gains)")
    p.add_argument("--jobs", type=int_at_least(1),
                   help="worker processes (default: all cores)")
    p.add_argument("--points", type=int_at_least(MIN_POINTS), default=DEFAULT_POINTS,
                   help=f"grid points per parameter range (default {DEFAULT_POINTS})")
    p.add_argument("--ccv-order", type=int_at_least(MIN_CCV_ORDER), default=DEFAULT_CCV_ORDER,
                   help="Gauss-Hermite nodes per burn angle for the CCV shift (eq. 11, "
                        f"default {DEFAULT_CCV_ORDER})")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="DIR", help="write Figs. 20-36 style figures to DIR")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(handler=_do_descriptors)

"""Subcommands of the host side: ``estimate`` and ``evaluate-estimator``.

``estimate`` runs an estimator offline on recorded buffers (a CSV file, see
:mod:`pc_host.estimate_io`), the way the host does live (one estimator per
cylinder, each cylinder's rows in one ``estimate_batch`` call: the same
estimates as cycle by cycle); ``--make-example``
writes such a file from the plant. ``evaluate-estimator`` measures every
method against the plant's true PPP over a spark sweep at several speeds and
loads (:mod:`ionspark.studies.estimator_accuracy`, Publ. 3 Figs. 8 and 10).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from ionspark.cli.args import UsageError, finite_float, seed_int
from ionspark.studies.settings import DEFAULT_EVERY, OPERATING_POINTS, SPARK_ADVANCES

# --make-example's defaults (the estimators and the studies are imported when a
# command runs: building the parser imports no numerics)
EXAMPLE_POINT = (2300.0, 50.0)
EXAMPLE = {"cycles": 200, "seed": 1, "cylinders": 1, "misfire_every": 0}
MAX_EXAMPLE_ROWS = 1_000_000


def _progress(quiet: bool):
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if not quiet:
            print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)
    return say


def _fmt(v: float, spec: str) -> str:
    return format(v, spec) if isinstance(v, (int, float)) and math.isfinite(v) else "-"


# --- estimate ------------------------------------------------------------------------

def make_example(args: argparse.Namespace) -> dict:
    from ionspark.studies import estimator_accuracy as ev
    from pc_host import estimate_io as eio

    for key, default in EXAMPLE.items():
        if getattr(args, key) is None:
            setattr(args, key, default)
    from plant.params import MAX_CYLINDERS

    if not (1 <= args.cycles <= MAX_EXAMPLE_ROWS and 1 <= args.cylinders <= MAX_CYLINDERS
            and args.misfire_every >= 0):
        raise UsageError(f"--cycles must be within 1..{MAX_EXAMPLE_ROWS}, --cylinders "
                         f"1..{MAX_CYLINDERS}, --misfire-every >= 0")
    rpm = EXAMPLE_POINT[0] if args.rpm is None else args.rpm
    map_kpa = EXAMPLE_POINT[1] if args.map_kpa is None else args.map_kpa
    per_point = math.ceil(args.cycles / len(SPARK_ADVANCES))
    try:
        buffers = ev.simulate_buffers([(rpm, map_kpa)], SPARK_ADVANCES, per_point, args.seed,
                                      cylinders=args.cylinders, misfire_every=args.misfire_every)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    buffers = buffers.select(slice(0, args.cycles))
    eio.write_buffers(args.make_example, buffers)
    out = {"example": args.make_example, "rows": len(buffers), "rpm": rpm, "map_kpa": map_kpa,
           "cylinders": args.cylinders, "seed": args.seed,
           "spark_advance_deg": sorted(set(buffers.spark_advance_deg.tolist()), reverse=True)}
    if not args.json:
        print(f"wrote {len(buffers)} plant buffers ({rpm:g} rpm, {map_kpa:g} kPa, SA "
              f"{out['spark_advance_deg'][0]:g}..{out['spark_advance_deg'][-1]:g} deg BTDC, "
              f"{args.cylinders} cylinder(s), with ppp_true_deg) to {args.make_example}")
    return out


def _check_method(name: str) -> None:
    from pc_host.estimators import available_estimators

    if name not in available_estimators():
        raise UsageError(f"unknown method {name!r} (known: {', '.join(available_estimators())})")


def _do_estimate(args: argparse.Namespace):
    import numpy as np

    from ionspark.studies import estimator_accuracy as ev
    from pc_host import estimate_io as eio
    from pc_host.estimators import STATUSES

    if args.make_example:
        return make_example(args)
    _check_method(args.method)
    given = [f"--{k.replace('_', '-')}" for k in (*EXAMPLE, "rpm", "map_kpa")
             if getattr(args, k) is not None]
    if given:
        raise UsageError(f"{', '.join(given)}: only with --make-example (--input is read "
                         f"as it is)")
    if args.output and Path(args.output).resolve() == Path(args.input).resolve():
        raise UsageError(f"--output {args.output} is the input file: it would be overwritten")
    try:
        buffers = eio.read_buffers(args.input)
    except eio.BufferFileError as exc:
        raise UsageError(str(exc)) from None
    estimates, seconds = eio.estimate_buffers(buffers, args.method, batch=True)
    rows = eio.estimate_rows(buffers, estimates)
    if args.output:
        with eio.atomic_open(args.output) as f:
            eio.write_estimates(f, rows)
    elif not args.json:
        eio.write_estimates(sys.stdout, rows)
    status = np.array([e.status for e in estimates])
    out = {"method": args.method, "input": args.input, "output": args.output,
           "rows": len(rows), "status_counts": {s: int(np.sum(status == s))
                                                for s in STATUSES if np.any(status == s)},
           "us_per_estimate": float(np.mean(seconds[:, 1]) * 1e6)}
    if buffers.ppp_true_deg is not None:
        run = ev.MethodRun(args.method, 1, np.arange(len(rows)),
                           np.array([e.ppp_deg for e in estimates], dtype=float), status, seconds)
        s = run.summary(buffers)
        out["figures"] = {"in_range": s["in_range"], "all": s["all"]}
    if args.json:
        out["estimates"] = rows
    else:
        counts = ", ".join(f"{k} {v}" for k, v in out["status_counts"].items())
        msg = f"{args.method}: {len(rows)} rows ({counts})"
        if "figures" in out:
            f = out["figures"]["in_range"]
            msg += (f"; vs ppp_true_deg 5-30 deg: bias {_fmt(f['bias_deg'], '+.2f')}, "
                    f"RMS {_fmt(f['rms_deg'], '.2f')} deg on {f['ok']} ok rows")
        print(msg + (f" -> {args.output}" if args.output else ""), file=sys.stderr)
    return out


# --- evaluate-estimator --------------------------------------------------------------

def _point(text: str) -> tuple[float, float]:
    try:
        rpm, map_kpa = (finite_float(t) for t in text.split("/"))
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(f"{text!r} is not RPM/KPA (e.g. 2300/50)") from None
    return rpm, map_kpa


def _every(text: str) -> tuple[str, int]:
    name, _, k = text.partition("=")
    if not k.isdigit() or int(k) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not METHOD=K with K >= 1 (e.g. lsq3=3)")
    return name, int(k)


def _table(summaries: dict) -> str:
    head = (f"{'method':13s} {'PPP range':9s} {'cycles':>6s} {'ok %':>5s} {'bias':>6s} "
            f"{'RMS':>5s} {'RMS10':>5s} {'corr':>5s} {'>5deg %':>7s} {'CPU us':>8s}")
    lines = [head, "-" * len(head)]
    for name, s in summaries.items():
        for key, label in (("in_range", "5-30 deg"), ("all", "all")):
            f = s[key]
            lines.append(
                f"{name if key == 'in_range' else '':13s} {label:9s} {f['cycles']:6d} "
                f"{_fmt(100 * f['frac_ok'], '5.1f')} {_fmt(f['bias_deg'], '+6.2f')} "
                f"{_fmt(f['rms_deg'], '5.2f')} {_fmt(f['rms10_deg'], '5.2f')} "
                f"{_fmt(f['corr'], '5.3f')} {_fmt(100 * f['outlier_rate'], '7.1f')} "
                f"{_fmt(s['us_per_estimate'], '8.0f') if key == 'in_range' else '':>8s}")
    return "\n".join(lines)


def _do_evaluate(args: argparse.Namespace):
    from ionspark.studies import estimator_accuracy as ev
    from pc_host.estimators import available_estimators

    methods = args.methods or list(available_estimators())
    for m in methods:
        _check_method(m)
    if args.cycles_per_point < 1:
        raise UsageError(f"--cycles-per-point must be >= 1, got {args.cycles_per_point}")
    every = dict(DEFAULT_EVERY)
    for name, k in args.every or []:
        if name not in methods:
            raise UsageError(f"--every {name}={k}: {name!r} is not among the methods run")
        every[name] = k
    points = args.operating_points or list(OPERATING_POINTS)
    sas = args.spark_advances or list(SPARK_ADVANCES)
    say = _progress(args.quiet)
    t0 = time.perf_counter()
    try:
        buffers = ev.simulate_buffers(points, sas, args.cycles_per_point, args.seed,
                                      progress=say)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    plant_s = time.perf_counter() - t0
    result, runs = ev.evaluate(buffers, methods, every, progress=say)
    grid = {"preset": "saab", "operating_points": [{"rpm": r, "map_kpa": m} for r, m in points],
            "spark_advance_deg": sas, "cycles_per_point": args.cycles_per_point,
            "cycles": len(buffers), "seed": args.seed, "ppp_range_deg": list(ev.PPP_RANGE_DEG),
            "outlier_deg": ev.OUTLIER_DEG, "mean_length": ev.MEAN_LENGTH,
            "moving_average_lengths": list(ev.AVERAGE_LENGTHS),
            "every": {m: every.get(m, 1) for m in methods}, "truth": "plant's noise-free PPP",
            "plant_seconds": plant_s, "seconds": time.perf_counter() - t0}
    result["grid"] = grid
    if args.plot:
        paths = ev.plot_figures(args.plot, buffers, runs, result["methods"])
        result["plots"] = [str(p) for p in paths]
        say("wrote " + ", ".join(result["plots"]))
    if not args.json:
        print(f"{len(buffers)} plant cycles (saab; {', '.join(f'{r:g}/{m:g}' for r, m in points)}"
              f" rpm/kPa; SA {sas[0]:g}..{sas[-1]:g} deg BTDC, {args.cycles_per_point} cycles "
              f"each; seed {args.seed}); error = estimate - true PPP on ok cycles, deg")
        print(_table(result["methods"]))
        print("RMS10: error of 10-cycle means; >5deg: outliers among the ok cycles; CPU us: "
              "mean CPU time of one estimate call")
        for m in methods:
            if every.get(m, 1) > 1:
                print(f"{m}: every {ev.ordinal(every[m])} cycle of each point "
                      f"({result['methods'][m]['estimates']} estimates); its RMS10 is over "
                      f"means of {ev.MEAN_LENGTH} of those")
    return result


def add_subparser(sub) -> None:
    p = sub.add_parser("estimate", help="estimate the PPP of recorded ion buffers (CSV)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--input", metavar="FILE.csv",
                     help="buffers: cycle, spark_advance_deg, rpm, i0..i127 "
                          "[, cylinder, ppp_true_deg]")
    src.add_argument("--make-example", metavar="FILE.csv",
                     help="write plant-generated buffers (with ppp_true_deg) to try it on")
    p.add_argument("--method", default="kullback",
                   help="estimator (default kullback; an unknown name is refused with the list)")
    p.add_argument("--output", metavar="OUT.csv",
                   help="write cycle, [cylinder], ppp_est_deg, status, fit, [ppp_true_deg] "
                        "(default: CSV on stdout)")
    p.add_argument("--json", action="store_true", help="print the estimates and figures as JSON")
    g = p.add_argument_group("--make-example")
    # defaults applied in make_example (None here: given with --input, they are refused)
    g.add_argument("--cycles", type=int, help=f"rows (default {EXAMPLE['cycles']})")
    g.add_argument("--seed", type=seed_int,
                   help=f"seed of the plant's variation (default {EXAMPLE['seed']})")
    g.add_argument("--cylinders", type=int, help="cylinders firing in turn (default 1)")
    g.add_argument("--misfire-every", type=int,
                   help="every K-th cycle of a cylinder misfires (default 0: none)")
    g.add_argument("--rpm", type=finite_float, help=f"engine speed (default {EXAMPLE_POINT[0]:g})")
    g.add_argument("--map-kpa", type=finite_float,
                   help=f"manifold pressure, kPa (default {EXAMPLE_POINT[1]:g})")
    p.set_defaults(handler=_do_estimate)

    p = sub.add_parser("evaluate-estimator",
                       help="accuracy and speed of every PPP estimator on plant cycles")
    p.add_argument("--methods", nargs="+", metavar="M",
                   help="estimators (default: every one the host has)")
    p.add_argument("--cycles-per-point", type=int, default=80,
                   help="cycles per speed, load and spark advance (default 80)")
    p.add_argument("--operating-points", nargs="+", type=_point, metavar="RPM/KPA",
                   help="default " + " ".join(f"{r:g}/{m:g}" for r, m in OPERATING_POINTS))
    p.add_argument("--spark-advances", nargs="+", type=finite_float, metavar="DEG",
                   help="spark advances, deg BTDC (default "
                        + " ".join(f"{s:g}" for s in SPARK_ADVANCES) + ")")
    p.add_argument("--every", action="append", type=_every, metavar="METHOD=K",
                   help="estimate every K-th cycle of each point with METHOD "
                        "(default lsq3=3: 20 ms per fit)")
    p.add_argument("--seed", type=seed_int, default=1)
    p.add_argument("--plot", metavar="DIR", help="write estimator_*.png figures to DIR")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(handler=_do_evaluate)

"""``ionspark replay``: a recorded CAN log into one node, its answers compared.

The work is :mod:`ionspark.replay`'s; here the flags become its arguments and its
summary a few lines on stderr (or ``--json``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ionspark.cli.args import UsageError, finite_float, int_at_least

# ionspark.canlog.LOG_FORMATS, the formats written whole (not imported here: ``--help``
# loads no python-can)
_FORMATS = ("log", "asc", "blf", "mf4")


def _open_bus(args: argparse.Namespace):
    """A function opening one connection to the bus ``--interface``/``--channel`` name."""
    from ionspark.lab.buses import bus_config, open_bus
    from ionspark.lab.options import RunOptions

    opts = RunOptions(interface=args.interface, channel=args.channel, classic=args.classic,
                      bitrate=args.bitrate, data_bitrate=args.data_bitrate)
    cfg = bus_config(opts)
    return lambda: open_bus(opts, cfg)


def _f(x, unit: str = " deg") -> str:
    return "-" if x is None else f"{x:.3g}{unit}"


def _report(s: dict) -> None:
    mode = "off-line" if s["mode"] == "offline" else "onto the bus"
    speed = f"{s['cycles_per_s']:.0f} cycles/s; " if s["cycles_per_s"] else ""
    counts = ", ".join(f"{name} {m['identical']}/{m['recorded']} identical"
                       + (f" ({m['replayed']} replayed)" if m["replayed"] != m["recorded"]
                          else "")
                       for name, m in s["messages"].items())
    where = f"; results in {s['files']['summary'].rsplit('/', 1)[0]}" if s.get("files") else ""
    print(f"ionspark replay: {s['log']} into the {s['node']} {mode} (settings: "
          f"{s['settings']['source']}): {s['cycles_answered']} cylinder-cycles in "
          f"{s['wall_s']:.2f} s ({speed}recorded in {s['recording_s']:.2f} s); {counts}{where}",
          file=sys.stderr)
    if s["what_if"]:
        what = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in s["what_if"].items())
        d = s["differences"]
        parts = [f"{k.removesuffix('_deg').replace('_', ' ')} max |diff| "
                 f"{_f(v['max_abs_diff'])} (rms {_f(v['rms_diff'])}, {v['cycles']} cycles)"
                 for k, v in d.items() if isinstance(v, dict) and "max_abs_diff" in v]
        print(f"ionspark replay: what-if {what}: {'; '.join(parts)}; status changed in "
              f"{d['status_changed']} cycle(s)", file=sys.stderr)
        truth = d.get("ppp_est_minus_true")
        if truth and truth["recorded"]["cycles"]:
            said = "; ".join(f"{side} mean {_f(t['mean_deg'])}, rms {_f(t['rms_deg'])} "
                             f"({t['cycles']} cycles)" for side, t in truth.items())
            print(f"ionspark replay: PPP estimate - true PPP: {said}", file=sys.stderr)


def _do_replay(args: argparse.Namespace):
    from ionspark.replay.session import run_replay

    bus_flags = [f for f, v in (("--interface", args.interface), ("--channel", args.channel),
                                ("--bitrate", args.bitrate),
                                ("--data-bitrate", args.data_bitrate)) if v]
    if bus_flags and not args.onto_bus:
        raise UsageError(f"{', '.join(bus_flags)}: only with --onto-bus (off-line, the node "
                         f"hears the log directly)")
    if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
        raise UsageError(f"--out {args.out}: not a directory")
    overrides = {k: getattr(args, k) for k in (
        "scenario", "pace", "cylinders", "firing_order", "pressure_cylinders", "controller",
        "gain", "trim_calibration")}
    overrides["classic"] = True if args.classic else None
    out = run_replay(args.log, args.node, overrides=overrides, estimator=args.estimator,
                     open_bus=_open_bus(args) if args.onto_bus else None, out_dir=args.out,
                     log_format=args.log_format, plots=not args.no_plots)
    s = out.summary
    if not args.quiet:
        for note in s["notes"]:
            print(f"ionspark replay: note: {note}", file=sys.stderr)
        if not args.json:
            _report(s)
    if args.check and not s["all_identical"]:
        bad = next((n, m) for n, m in s["messages"].items()
                   if m["identical"] != m["recorded"] or m["replayed"] != m["recorded"])
        first = bad[1]["first_difference"]
        at = f", first at cylinder {first['cylinder']} cycle {first['cycle']}" if first else ""
        raise UsageError(f"--check: the replayed {bad[0]} frames differ from the recording "
                         f"({bad[1]['identical']} of {bad[1]['recorded']} identical, "
                         f"{bad[1]['replayed']} replayed{at})")
    return s


def add_subparser(sub) -> None:
    """``replay``."""
    from ionspark.cli.run import add_bus_options

    p = sub.add_parser("replay", help="replay a recorded CAN log into the host or the ECU and "
                                      "compare its answers (bit for bit, per cycle; what-if)")
    p.add_argument("log", metavar="LOG",
                   help="a CAN log python-can reads: .log (candump -L, a run's can.log), .asc, "
                        ".blf, .mf4, .trc, .csv; a summary.json beside it gives the run's "
                        "settings")
    p.add_argument("--node", choices=("host", "ecu"), default="host",
                   help="the node to replay into (default host)")
    g = p.add_argument_group("the node (default: the run's, from summary.json and the log)")
    g.add_argument("--estimator", help="host PPP estimator (what-if), e.g. kullback, lsq2")
    g.add_argument("--controller", help="host controller (what-if), e.g. thesis, scheduled")
    g.add_argument("--gain", type=finite_float, help="controller gain C (what-if)")
    g.add_argument("--trim-calibration", metavar="FILE",
                   help="adaptive controller: thermal-trim calibration file")
    g.add_argument("--scenario", help="the run's scenario (name or .toml) when the log has "
                                      "no summary.json beside it")
    g.add_argument("--pace", choices=("lockstep", "realtime"), help="the run's pace")
    g.add_argument("--cylinders", type=int_at_least(1), metavar="1-8",
                   help="the run's cylinders (default: the log's)")
    g.add_argument("--firing-order", metavar="1-3-4-2", help="the run's firing order")
    g.add_argument("--pressure-cylinders", metavar="all|1,5",
                   help="the run's pressure cylinders (default: the log's)")
    add_bus_options(p)  # --classic: the node's buffers (default: the log's)
    g = p.add_argument_group("replay")
    g.add_argument("--onto-bus", action="store_true",
                   help="play the log onto --interface/--channel with its recorded timing "
                        "(the node's own recorded frames left out; it answers live) instead "
                        "of off-line on the log's clock")
    g.add_argument("--out", metavar="DIR",
                   help="write replayed.<format> (the node's frames), replay.csv (per cycle), "
                        "replay.json (summary) and replay.png there")
    g.add_argument("--log-format", choices=_FORMATS, default="log",
                   help="format of replayed.<format> (default log: candump -L)")
    g.add_argument("--no-plots", action="store_true", help="no replay.png")
    g.add_argument("--check", action="store_true",
                   help="exit 2 unless every compared frame is identical to the recording's")
    g.add_argument("--quiet", action="store_true", help="no notes, no summary lines")
    g.add_argument("--json", action="store_true", help="print replay.json's summary")
    p.set_defaults(handler=_do_replay)

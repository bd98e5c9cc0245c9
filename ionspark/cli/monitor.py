"""``ionspark monitor``: a live terminal view of a bus the nodes use, beside any run.

The work is :mod:`ionspark.monitor`'s: the bus is opened as a run opens it
(:func:`ionspark.lab.buses.open_bus`: a failure is one line, exit 2), read in a
thread, and the textual dashboard draws snapshots of what it heard. ``--snapshot S``
listens S seconds (or until interrupted) and prints one snapshot instead (text, or
JSON with ``--json``), for scripts and for a terminal that is not one.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time

from ionspark.cli.args import UsageError, positive_float, positive_int
from ionspark.cli.run import add_bus_options
from ionspark.scenario import PACES

#: Seconds between two redraws of the dashboard (``--period``).
DEFAULT_PERIOD_S = 0.25


def add_subparser(sub) -> None:
    p = sub.add_parser("monitor", help="live view of a bus: cylinders, nodes, faults, bus load")
    add_bus_options(p)
    p.add_argument("--plot", action="store_true",
                   help="a strip chart of one cylinder's PPP (reference, truth, estimate) "
                        "and spark advance over the last cycles (c: next cylinder)")
    p.add_argument("--period", type=positive_float, default=DEFAULT_PERIOD_S, metavar="S",
                   help=f"seconds between redraws (default {DEFAULT_PERIOD_S:g})")
    p.add_argument("--pace", choices=PACES, default="realtime",
                   help="the run's pacing: a node silent for its dead-peer time is shown "
                        "lost (realtime 2 s, the default; lockstep 30 s)")
    p.add_argument("--history", type=positive_int, default=200, metavar="N",
                   help="cycles per cylinder the strip chart keeps (default 200)")
    p.add_argument("--snapshot", type=positive_float, metavar="S",
                   help="no dashboard: listen S seconds (or until Ctrl-C/SIGINT), print "
                        "one snapshot, exit")
    p.add_argument("--json", action="store_true", help="with --snapshot: print it as JSON")
    p.set_defaults(handler=_do_monitor)


def _do_monitor(args: argparse.Namespace):
    if args.json and args.snapshot is None:
        raise UsageError("--json prints a snapshot: give --snapshot S too")
    if args.snapshot is None and not (sys.stdin.isatty() and sys.stdout.isatty()):
        raise UsageError("the dashboard needs a terminal; for a script use --snapshot S "
                         "[--json]")
    from ionspark.lab.buses import bus_config, describe_bus, known_bitrates, open_bus
    from ionspark.lab.options import RunOptions
    from ionspark.monitor.listen import BusListener
    from ionspark.monitor.state import MonitorState

    opts = RunOptions.from_namespace(args)
    cfg = bus_config(opts)
    if opts.interface is None:  # the in-process bus: a run elsewhere is never heard there
        print("ionspark monitor: note: no --interface: python-can's virtual bus of this "
              "process, which no run in another process reaches; give the run's bus, e.g. "
              "--interface socketcan --channel vcan0, or --interface udp_multicast",
              file=sys.stderr)
    rates = known_bitrates(cfg)
    state = MonitorState(classic=args.classic, bitrate=rates[0] if rates else None,
                         data_bitrate=rates[1] if rates else None, pace=args.pace,
                         history=args.history)
    listener = BusListener(open_bus(opts, cfg), state)
    try:
        listener.start()
        if args.snapshot is not None:
            print(f"ionspark monitor: listening on {describe_bus(cfg)} for {args.snapshot:g} s"
                  " (Ctrl-C: the snapshot now)", file=sys.stderr, flush=True)
            with contextlib.suppress(KeyboardInterrupt):  # an interrupt: the snapshot now
                time.sleep(args.snapshot)
            snap = listener.snapshot()
            if args.json:
                return snap
            from ionspark.monitor.view import snapshot_text

            print(f"{describe_bus(cfg)}, after {args.snapshot:g} s\n{snapshot_text(snap)}")
            return None
        from ionspark.monitor.app import MonitorApp

        MonitorApp(listener, period=args.period, plot=args.plot,
                   where=describe_bus(cfg)).run()
        return None
    except KeyboardInterrupt:
        return None
    finally:
        listener.close()

"""``ionspark run`` and the node commands (``plant``, ``ecu``, ``host``, ``testcell``,
``record``): a closed-loop experiment, or one of its nodes alone on a bus.

The work is :mod:`ionspark.lab`'s; here the flags become a
:class:`~ionspark.lab.options.RunOptions` and the summary a few lines on stderr.
"""

from __future__ import annotations

import argparse
import math
import sys

from ionspark.cli.args import UsageError, finite_float, positive_float, positive_int, seed_int
from ionspark.lab.options import (
    DEFAULT_SCENARIO,
    RESTARTABLE,
    SPAWN_MODES,
    RunOptions,
    parse_restart,
)
from ionspark.scenario import PACES


def add_bus_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("CAN bus (default: python-can's virtual bus, in one process)")
    g.add_argument("--interface", help="python-can interface: virtual, socketcan, pcan, kvaser, "
                                       "vector, gs_usb, slcan, ... or 'config' (python-can's "
                                       "own: CAN_INTERFACE/CAN_CHANNEL, ~/.canrc, ...)")
    g.add_argument("--channel", help="channel, e.g. vcan0 (default), can0, PCAN_USBBUS1, "
                                     "/dev/ttyACM0, a multicast group (udp_multicast: "
                                     "239.74.163.2 by default); with 'config', python-can's "
                                     "unless given")
    g.add_argument("--classic", action="store_true", help="8-byte classic CAN buffers (no FD)")
    g.add_argument("--bitrate", type=int, help="nominal bit rate for real adapters")
    g.add_argument("--data-bitrate", type=int, help="CAN FD data bit rate for real adapters")


def add_scenario_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("experiment")
    g.add_argument("--scenario", help="shipped scenario name or a .toml file "
                                      f"(default: {DEFAULT_SCENARIO})")
    g.add_argument("--pace", choices=PACES, help="override the scenario's")
    g.add_argument("--cylinders", type=int, metavar="1-8",
                   help="an engine of N SAAB cylinders, all monitored (override)")
    g.add_argument("--firing-order", metavar="1-3-4-2",
                   help="firing order (override; default: the usual one for the count)")
    g.add_argument("--pressure-cylinders", metavar="all|1,5",
                   help="cylinders with the validation pressure sensor (override; default all)")
    g.add_argument("--cycles", type=positive_int, help="engine cycles (override)")
    g.add_argument("--rpm", type=finite_float, help="engine speed (override)")
    g.add_argument("--controller", help="host controller (override), e.g. thesis")
    g.add_argument("--gain", type=finite_float, help="controller gain C (override)")
    g.add_argument("--trim-calibration", metavar="FILE",
                   help="adaptive controller: thermal-trim calibration file (default: the "
                        "package's; ionspark study trim-calibration --out FILE makes one)")
    g.add_argument("--seed", type=seed_int, help="random seed (override)")
    g.add_argument("--out", help="output directory (default: out/<scenario>)")


def log_name(text: str) -> str:
    """``--log``'s file name (argparse type)."""
    from ionspark.lab.options import check_log_option

    try:
        return check_log_option(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("log ")) from None


def add_log_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("logs (can.log, candump -L text, is always written)")
    g.add_argument("--log", type=log_name, action="append", default=[], metavar="NAME",
                   help="also log the traffic to NAME in the output directory, in the format "
                        "of its suffix: .log (candump -L), .asc or .blf (CANalyzer/CANoe), "
                        ".mf4 (CANape/INCA); may be repeated")
    g.add_argument("--log-channel", metavar="NAME",
                   help="the interface name the logs give the frames (default: the run's "
                        "channel, vcan0 on the virtual bus), so canplayer replays can.log "
                        "onto that interface as is")


def restart_roles(text: str) -> frozenset[str]:
    """``--restart``'s comma-separated node names (argparse type)."""
    try:
        return parse_restart(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _ms(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.2f}"


def _do_run(args: argparse.Namespace):
    from ionspark.lab.experiment import incomplete_reason, run

    summary, out_dir = run(RunOptions.from_namespace(args))
    if not args.json and not args.quiet:
        print(f"{summary['cycles']} cylinder-cycles in {summary['wall_s']:.1f} s, "
              f"deadline misses {summary['deadline_misses']}, host latency p50/p99 "
              f"{_ms(summary['host_latency_ms_p50'])}/{_ms(summary['host_latency_ms_p99'])} ms;"
              f" results in {out_dir}", file=sys.stderr)
        waits = summary["test_cell"]
        if waits.get("step_timeouts") or waits.get("late_steps"):
            print(f"test cell: {waits['late_steps']} step(s) late, {waits['step_timeouts']} "
                  f"wait(s) for it timed out ({waits['step_holds']} in all): a change landed "
                  f"after its cycle", file=sys.stderr)
    from ionspark.results.loop_report import warnings

    for warning in warnings(summary.get("loop_health", {})):  # even with --quiet and --json
        print(f"ionspark run: warning: {warning}", file=sys.stderr)
    if not summary["complete"]:
        raise UsageError(f"run incomplete ({incomplete_reason(summary)}); "
                         f"partial results in {out_dir}")
    return summary



def _do_node(args: argparse.Namespace):
    from ionspark.lab.nodes import run_node

    role = "recorder" if args.command == "record" else args.command
    return run_node(role, RunOptions.from_namespace(args))


def add_subparser(sub) -> None:
    """``run`` and one command per node."""
    p = sub.add_parser("run", help="closed-loop experiment: plant, ECU, host, test cell, recorder")
    add_scenario_options(p)
    add_bus_options(p)
    add_log_options(p)
    p.add_argument("--timeout", type=positive_float, metavar="S",
                   help="give up after S seconds (default: from the run's length: in real "
                        "time 1.5 x the engine's time at the scenario's speeds, in lockstep "
                        "0.05 s per cylinder-cycle, plus 120 s for start-up)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--json", action="store_true", help="print summary.json")
    p.add_argument("--status", metavar="FILE",
                   help="every --status-period s a JSON line in FILE: cylinder-cycles, RSS, "
                        "deadline misses, host latency of the interval, recorder, receive "
                        "backlogs (nodes as threads: the virtual bus or --spawn threads)")
    p.add_argument("--status-period", type=positive_float, default=RunOptions.status_period,
                   metavar="S",
                   help=f"seconds between --status lines (default {RunOptions.status_period:g})")
    p.add_argument("--spawn", choices=SPAWN_MODES,
                   help="how the nodes run on a real interface: fork (processes copied from "
                        "this one, nothing imported twice; the default on Linux on socketcan, "
                        "kvaser, vector, udp_multicast, socketcand), exec (each runs the "
                        "`ionspark <node> ...` command: the default there on macOS and "
                        "Windows), or threads (in this process, sharing one "
                        "connection: the default on adapters that one process at a time can "
                        "open, e.g. slcan, gs_usb, pcan)")
    p.add_argument("--node-bus", action="append", metavar="NODE=INTERFACE[:CHANNEL]",
                   help="run that node on an interface of its own, the others on --interface "
                        "(repeatable; nodes as processes), e.g. host=slcan:/dev/ttyACM0 or "
                        "ecu=pcan:PCAN_USBBUS1: one node on an adapter wired to the others' "
                        "bus (docs/hil.md)")
    g = p.add_argument_group("supervision (nodes as processes only)")
    g.add_argument("--keep-going", action="store_true",
                   help="a node that dies does not stop the run: the others go on without it "
                        "(the ECU falls back to its base map, the plant misfires without "
                        "sparks, the nodes keep the test cell's last commands); if the plant "
                        "dies, the others end by themselves once its heartbeat is silent")
    g.add_argument("--restart", type=restart_roles, metavar="NODES",
                   help="comma-separated nodes to start again when they die while the plant "
                        f"runs ({', '.join(RESTARTABLE)}); implies --keep-going. A restarted "
                        "node writes into DIR/<node>.<n>/")
    g.add_argument("--restart-delay", type=positive_float, default=RunOptions.restart_delay,
                   metavar="S", help="seconds between a node's death and its restart "
                                     f"(default {RunOptions.restart_delay:g})")
    p.set_defaults(handler=_do_run)
    for role, text in (("plant", "the engine + DAQ node"), ("ecu", "the ECU emulator node"),
                       ("host", "the PC host node (estimator + controller)"),
                       ("testcell", "the test-cell node (plays the scenario timeline)"),
                       ("record", "the recorder (can.log + cycles.csv)")):
        p = sub.add_parser(role, help=f"run {text} alone on a bus")
        add_scenario_options(p)
        add_bus_options(p)
        if role == "record":
            add_log_options(p)
        if role == "plant":
            p.add_argument("--no-wait-peers", dest="wait_peers", action="store_false",
                           help="start at once instead of waiting for the other nodes")
        p.set_defaults(handler=_do_node, wait_peers=True, json=False)

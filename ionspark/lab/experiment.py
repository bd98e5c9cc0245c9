"""One closed-loop experiment: scenario in, summary and results out."""

from __future__ import annotations

import sys
from pathlib import Path

from ionspark.lab.buses import bus_config, check_bus_capacity, describe_bus, open_bus
from ionspark.lab.config import load_run
from ionspark.lab.errors import LaunchError, output_problem
from ionspark.lab.options import RunOptions
from ionspark.lab.spawn import default_spawn
from ionspark.lab.summary import lacking_data, write_results
from ionspark.lab.supervise import run_processes
from ionspark.lab.threads import run_threads


def run(opts: RunOptions) -> tuple[dict, Path]:
    """Run the experiment ``opts`` names; return its summary and output directory.

    The results (``summary.json``, ``cycles.csv``, ``can.log``, figures) are in the
    directory; the summary's ``complete`` says whether the run did its whole job
    (:func:`incomplete_reason` says what is missing when not). Raises
    :class:`LaunchError` for a run that cannot start (bad scenario, bus, options)."""
    args = opts
    try:
        opts.validate()
    except ValueError as exc:
        raise LaunchError(str(exc)) from None
    sc, configs = load_run(args)
    out_dir = Path(args.out or Path("out") / sc.name).absolute()
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "cycles.csv", "can.log", "experiment.png"):
        (out_dir / stale).unlink(missing_ok=True)  # never leave an old result looking new
    timeout = args.timeout or max(120.0, 0.05 * sc.cycles * configs["plant"].cylinders)
    cfg = bus_config(args)
    check_bus_capacity(sc, configs, cfg, args.classic)  # before anything starts
    virtual = cfg["interface"] == "virtual"
    spawn = "threads" if virtual else (getattr(args, "spawn", None)
                                       or default_spawn(cfg["interface"]))
    status = {"status": Path(args.status), "status_period_s": args.status_period} \
        if getattr(args, "status", None) else {}
    if status and not (virtual or spawn == "threads"):
        raise LaunchError("--status reads the nodes in this process: it needs them as "
                          "threads (the virtual bus, or --spawn threads)")
    if status:
        problem = output_problem("--status", args.status)  # before the run, not after an hour
        if problem:
            raise LaunchError(problem)
    if not args.quiet:
        where = ("virtual bus, nodes as threads" if virtual
                 else f"{describe_bus(cfg)}, nodes as threads sharing one connection"
                 if spawn == "threads" else f"{describe_bus(cfg)}, nodes as processes ({spawn})")
        print(f"ionspark run: {sc.name} ({sc.pace}, {sc.cycles} cycles x "
              f"{configs['plant'].cylinders} cylinder(s)) on {where} -> {out_dir}",
              file=sys.stderr)
    if args.node_bus and spawn == "threads":
        raise LaunchError("a node on its own bus (--node-bus) runs as its own process: the "
                          "others need an interface that crosses processes (socketcan, "
                          "udp_multicast, ...) and --spawn fork or exec")
    if spawn == "threads" and (args.keep_going or args.restart):
        raise LaunchError("--keep-going and --restart supervise node processes; here the nodes "
                         "run as threads of one process (use --interface socketcan ... with "
                         "--spawn fork or exec)")
    if virtual:
        summary = run_threads(sc, configs, args.classic, out_dir, not args.quiet, timeout,
                              **status)
    elif spawn == "threads":
        bus = open_bus(args, cfg)
        try:
            summary = run_threads(sc, configs, args.classic, out_dir, not args.quiet, timeout,
                                  real_bus=bus,
                                  channel_name=str(cfg.get("channel", cfg["interface"])),
                                  **status)
        finally:
            bus.shutdown()
        summary["bus"] = {"interface": cfg["interface"], "channel": cfg.get("channel"),
                          "fd": cfg.get("fd"), "spawn": spawn}
    else:
        summary = run_processes(args, sc, out_dir, not args.quiet, timeout, configs)
    write_results(summary, out_dir, plots=not args.no_plots and summary["cycles"] > 0)
    return summary, out_dir


def incomplete_reason(summary: dict) -> str:
    """Why a run whose summary says ``complete: false`` is not whole, in one line."""
    why = "; ".join([f"{k}: {v}" for k, v in summary["errors"].items()]
                    + list(summary["incomplete"].values())
                    + ([lacking] if (lacking := lacking_data(summary)) else []))
    return why or "the plant did not finish"

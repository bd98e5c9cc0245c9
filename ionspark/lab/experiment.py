"""One closed-loop experiment: scenario in, summary and results out."""

from __future__ import annotations

import sys
from pathlib import Path

from ionspark.lab.buses import bus_config, check_bus_capacity, describe_bus, open_bus
from ionspark.lab.compile_notice import CompileNotice
from ionspark.lab.config import load_run
from ionspark.lab.errors import LaunchError, output_problem
from ionspark.lab.nodes import log_channel
from ionspark.lab.options import RunOptions
from ionspark.lab.spawn import default_spawn
from ionspark.lab.summary import lacking_data, run_settings, write_results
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
    timeout = args.timeout or default_timeout_s(sc, configs["plant"].cylinders)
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
    with CompileNotice(enabled=not args.quiet):
        summary = _run_nodes(args, sc, configs, cfg, spawn, out_dir, timeout, status)
    summary["settings"] = run_settings(opts, sc, configs, cfg)
    write_results(summary, out_dir, plots=not args.no_plots and summary["cycles"] > 0)
    return summary, out_dir


def _run_nodes(args: RunOptions, sc, configs: dict, cfg: dict, spawn: str, out_dir: Path,
               timeout: float, status: dict) -> dict:
    """The nodes' run, as threads or processes, into its summary (not yet written)."""
    virtual = cfg["interface"] == "virtual"
    # the bus opens (a real one is probed by run_processes) before the old results go
    logs = {"channel_name": log_channel(args, cfg), "logs": tuple(args.log)}
    if virtual:
        clear_results(out_dir, logs["logs"])
        summary = run_threads(sc, configs, args.classic, out_dir, not args.quiet, timeout,
                              **status, **logs)
    elif spawn == "threads":
        bus = open_bus(args, cfg)
        clear_results(out_dir, logs["logs"])
        try:
            summary = run_threads(sc, configs, args.classic, out_dir, not args.quiet, timeout,
                                  real_bus=bus, **status, **logs)
        finally:
            bus.shutdown()
        summary["bus"] = {"interface": cfg["interface"], "channel": cfg.get("channel"),
                          "fd": cfg.get("fd"), "spawn": spawn}
    else:
        summary = run_processes(args, sc, out_dir, not args.quiet, timeout, configs,
                                on_bus_open=lambda d: clear_results(d, logs["logs"]))
    return summary


#: What a run writes into its output directory, removed before a new run writes any
#: (an old figure beside a new table would pass for its result).
RESULT_FILES = ("summary.json", "cycles.csv", "can.log", "experiment.png")
#: Seconds a run may take beyond its own length: start-up (the first run of a
#: machine compiles the numba kernels: about a minute), nodes as processes, the drain.
START_ALLOWANCE_S = 120.0
#: Lockstep pace: wall seconds per cylinder-cycle allowed (a one-CPU guest runs
#: about 0.02; a PC 0.002).
LOCKSTEP_S_PER_CYLINDER_CYCLE = 0.05


def default_timeout_s(sc, cylinders: int) -> float:
    """How long a run may take before the launcher gives up on it, from what it is:
    in real time the engine's own time (two revolutions per cycle at each step's
    speed) half again, in lockstep :data:`LOCKSTEP_S_PER_CYLINDER_CYCLE` per
    cylinder-cycle; plus :data:`START_ALLOWANCE_S`."""
    from ionspark.scenario import states_after_steps

    if sc.pace != "realtime":
        return START_ALLOWANCE_S + LOCKSTEP_S_PER_CYLINDER_CYCLE * sc.cycles * cylinders
    changes = [(0, sc.testcell.rpm)] + [(sc.timeline[i].cycle, state.rpm)
                                        for i, state in states_after_steps(sc.testcell,
                                                                           sc.timeline)]
    engine_s = 0.0
    for (start, rpm), (end, _) in zip(changes, changes[1:] + [(sc.cycles, 0.0)], strict=True):
        engine_s += max(min(end, sc.cycles) - start, 0) * 120.0 / rpm
    return START_ALLOWANCE_S + 1.5 * engine_s


def clear_results(out_dir: Path, logs: tuple[str, ...] = ()) -> None:
    """Make ``out_dir`` and remove an earlier run's results from it
    (:data:`RESULT_FILES`, and the logs this run writes beside can.log)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in (*RESULT_FILES, *logs):
        (out_dir / stale).unlink(missing_ok=True)


def incomplete_reason(summary: dict) -> str:
    """Why a run whose summary says ``complete: false`` is not whole, in one line."""
    why = "; ".join([f"{k}: {v}" for k, v in summary["errors"].items()]
                    + list(summary["incomplete"].values())
                    + ([lacking] if (lacking := lacking_data(summary)) else []))
    return why or "the plant did not finish"

"""Building each node of a run, and running one node alone on a bus."""

from __future__ import annotations

import contextlib
import json
import signal
import threading
import time
from pathlib import Path

from ionspark.lab.buses import DEFAULT_CHANNEL, bus_config, check_bus_capacity, open_bus
from ionspark.lab.config import load_run
from ionspark.lab.errors import LaunchError
from ionspark.lab.options import ROLES, RunOptions


def make_node(role: str, sc, configs: dict, classic: bool, out_dir: Path | None,
              channel: str, peers: tuple[str, ...], logs: tuple[str, ...] = ()):
    """Node ``role`` of the run; ``channel`` and ``logs`` are the recorder's: the
    interface name its logs give the frames and the logs beside can.log."""
    # every node rejects frames about cylinders the run does not have
    cylinders = configs["plant"].monitored_cylinders()
    if role == "plant":
        from plant.node import PlantNode

        return PlantNode(configs["plant"], sc.pace, classic, peers=peers)
    if role == "ecu":
        from ecu.node import EcuNode

        return EcuNode(configs["ecu"], sc.pace, classic, cylinders=cylinders)
    if role == "host":
        from pc_host.node import HostNode

        return HostNode(configs["host"], classic, pace=sc.pace, cylinders=cylinders)
    if role == "testcell":
        from ionspark.testcell import TestCellNode

        return TestCellNode(sc.testcell, list(sc.timeline), classic, pace=sc.pace,
                            cylinders=cylinders)
    if role == "recorder":
        from ionspark.recorder import RecorderNode

        return RecorderNode(out_dir, classic, channel=channel, pace=sc.pace, cylinders=cylinders,
                            logs=logs)
    raise LaunchError(f"unknown node {role!r}")


def log_channel(opts: RunOptions, cfg: dict) -> str:
    """The interface name a run's logs give its frames: ``log_channel``, else the
    bus's channel (vcan0 on the virtual bus), so canplayer replays can.log as is."""
    return opts.log_channel or str(cfg.get("channel", cfg["interface"]))


PEER_NAMES = {"ecu": "ECU", "host": "Host", "testcell": "TestCell", "recorder": "Recorder"}


def warm_up_nodes(sc, configs: dict, classic: bool) -> None:
    """Before forking: build the plant, host and ECU once and start them (their
    ``start`` pays their one-off costs: imports, numba cache loads, the base
    map), then drop them. Every forked node inherits the loaded code instead of
    loading it again, five times, in parallel (an emulated guest takes a minute
    for that), and later runs of the same process start at once."""
    import ionspark.recorder  # noqa: F401
    import ionspark.testcell  # noqa: F401

    for role in ("plant", "host", "ecu"):
        make_node(role, sc, configs, classic, None, DEFAULT_CHANNEL, ()).start(time.monotonic())


def run_node(role: str, args: RunOptions) -> dict:
    """Node ``role`` alone in this process, until it finishes (plant, recorder) or
    SIGTERM/SIGINT; its summary.

    Whatever ends it (done, a signal, an exception in the node), it writes
    ``<node>.json`` in ``args.out`` (and the recorder its can.log and cycles.csv)."""
    from dbc.runtime import NodeRunner

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    sc, configs = load_run(args)
    out_dir = Path(args.out) if args.out else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    cfg = bus_config(args)
    if role == "plant":  # the node whose schedule fills the bus
        check_bus_capacity(sc, configs, cfg, args.classic)
    bus = open_bus(args, cfg)  # before the node: a bad interface fails at once, in one line
    try:
        peers = tuple(PEER_NAMES[r] for r in ROLES if r != "plant") if args.wait_peers else ()
        node = make_node(role, sc, configs, args.classic, out_dir, log_channel(args, cfg),
                         peers, tuple(args.log))
        runner = NodeRunner(node, bus, time.monotonic, stop)
    except BaseException:
        bus.shutdown()
        raise
    reporter = None
    if out_dir and node.name == "plant":
        reporter = threading.Thread(target=_report_progress, args=(node, out_dir, stop),
                                    daemon=True)
        reporter.start()
    error = None
    try:
        if not stop.is_set():
            runner.run()
    except Exception as exc:  # noqa: BLE001 - summarised below, then re-raised
        error = exc
    finally:
        stop.set()
        bus.shutdown()
        if reporter is not None:
            reporter.join(2.0)  # its last count written, no plant.progress.partial left
    summary = runner.summary()
    summary["finished"] = bool(node.finished)
    if error is not None:
        summary["error"] = f"{type(error).__name__}: {error}"
    if node.name == "recorder":
        node.write()
    if out_dir:
        path = out_dir / f"{node.name}.json"
        tmp = path.with_suffix(".json.partial")
        from ionspark.jsonable import jsonable

        tmp.write_text(json.dumps(jsonable(summary), indent=2))
        tmp.replace(path)
    if error is not None:
        raise error
    return summary


def _report_progress(node, out_dir: Path, stop: threading.Event) -> None:
    """The plant's published cylinder-cycles in ``plant.progress`` (for the launcher)."""
    path, tmp = out_dir / "plant.progress", out_dir / "plant.progress.partial"
    last = None
    while True:
        stopped = stop.wait(0.2)
        if node.published != last:
            last = node.published
            with contextlib.suppress(OSError):
                tmp.write_text(str(last))
                tmp.replace(path)
        if stopped:
            return


"""Every node of a run as a thread of this process (the embedded default bus)."""

from __future__ import annotations

import contextlib
import sys
import threading
import time
import uuid
from pathlib import Path

from ionspark.lab.buses import DEFAULT_CHANNEL, can
from ionspark.lab.gateway import Gateway, one_cpu
from ionspark.lab.nodes import PEER_NAMES, make_node
from ionspark.lab.options import ROLES
from ionspark.lab.progress import Progress, RunStatus
from ionspark.lab.summary import account_recordings, summarise


def run_threads(sc, configs, classic: bool, out_dir: Path, progress: bool,
                timeout_s: float, real_bus: can.BusABC | None = None,
                channel_name: str = DEFAULT_CHANNEL, status: Path | None = None,
                status_period_s: float = 10.0, logs: tuple[str, ...] = ()) -> dict:
    """All nodes as threads on one python-can virtual bus; with ``real_bus``, that
    bus is joined to it by a :class:`Gateway` (``--spawn threads``); with
    ``status``, a :class:`RunStatus` line there every ``status_period_s``.
    ``channel_name`` and ``logs`` are the recorder's (:func:`make_node`)."""
    from dbc.runtime import NodeRunner, SharedFrameVirtualBus, start_thread

    channel = f"ionspark-{uuid.uuid4().hex[:8]}"
    stop = threading.Event()
    switch = sys.getswitchinterval()
    if sc.pace == "realtime":
        # Five nodes share one interpreter: hand the GIL over every 0.5 ms
        # instead of 5 ms, or a node woken by a frame may wait longer than the
        # 210 deg (5.8 ms at 6000 rpm) between the crank trigger and the latch.
        sys.setswitchinterval(0.0005)
    peers = tuple(PEER_NAMES[r] for r in ROLES if r != "plant")
    nodes = {r: make_node(r, sc, configs, classic, out_dir, channel_name, peers, logs)
             for r in ROLES}
    buses = {r: SharedFrameVirtualBus(channel=channel, receive_own_messages=False)
             for r in ROLES}
    runners = {r: NodeRunner(nodes[r], buses[r], time.monotonic, stop) for r in ROLES}
    gateway = Gateway(real_bus, channel, stop) if real_bus is not None else None
    plant, host = nodes["plant"], nodes["host"]
    bar = Progress(plant.total, progress)
    monitor = RunStatus(status, status_period_s, nodes, buses) if status is not None else None
    pinned = contextlib.ExitStack()
    cpu = pinned.enter_context(one_cpu(sc.pace == "lockstep"))
    t0 = time.monotonic()
    if monitor is not None:
        monitor.start(t0)
    if gateway is not None:
        gateway.start()
    threads = {r: start_thread(runners[r]) for r in ROLES}
    timed_out = None
    try:
        while threads["plant"].is_alive() and not stop.is_set():
            threads["plant"].join(0.25)
            bar.update(plant.published, usable=(host.applied_ok, host.applied_estimates))
            if monitor is not None:
                monitor.poll(time.monotonic())
            if time.monotonic() - t0 > timeout_s:  # what was recorded is still written
                timed_out = f"run did not finish within {timeout_s:g} s"
                stop.set()
        threads["recorder"].join(2.0)  # it drains the last answers, then stops
    finally:
        stop.set()
        for t in threads.values():
            t.join(5.0)
        if monitor is not None:
            monitor.poll(time.monotonic(), end=True)
            monitor.close()
        for b in buses.values():
            b.shutdown()
        counts = gateway.close() if gateway is not None else None
        sys.setswitchinterval(switch)
        pinned.close()
        bar.close(plant.published)
    wall = time.monotonic() - t0
    errors = {r: repr(x.error) for r, x in runners.items() if x.error is not None}
    if timed_out is not None:
        errors["launcher"] = timed_out
    if gateway is not None and gateway.error is not None:
        errors["gateway"] = repr(gateway.error)
    nodes["recorder"].write()
    recording = account_recordings(out_dir, [out_dir], plant.published, tuple(plant.monitored))
    summary = summarise(sc, {r: runners[r].summary() for r in ROLES}, wall, errors,
                        complete=plant.finished and not errors and recording["complete"],
                        gateway=counts)
    summary["recording"] = recording
    if counts is not None:
        summary["gateway"] = counts
    summary["threads_cpu"] = cpu  # the CPU the node threads were pinned to, or None
    return summary


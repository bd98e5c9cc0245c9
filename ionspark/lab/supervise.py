"""Supervising a run whose nodes are processes: start, watch, restart, stop in order, merge."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ionspark.lab.buses import bus_config, open_bus
from ionspark.lab.config import load_run
from ionspark.lab.errors import LaunchError
from ionspark.lab.nodes import warm_up_nodes
from ionspark.lab.options import RESTARTABLE, ROLES, RunOptions, parse_node_bus
from ionspark.lab.progress import Progress, progress_from_file
from ionspark.lab.spawn import NODE_FILES, default_spawn, node_options, start_node
from ionspark.lab.summary import account_recordings, summarise


class _Signals:
    """SIGTERM (and SIGINT) to the launcher: remember it; the loop stops the nodes
    and still merges what they wrote. Only the main thread can set handlers."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._old: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame) -> None:
        self.received = signum

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _log_tail(out_dir: Path, role: str) -> str:
    """``": <last line of the node's stderr>"``, or nothing."""
    try:
        lines = (out_dir / f"{role}.stderr").read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return f": {lines[-1].strip()}" if lines else ""


def _exit_text(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit {code}"




#: How often ``--restart`` starts one node again before it lets it stay down.
MAX_RESTARTS = 5


#: After the plant died (``--keep-going``): what the others get beyond their dead-peer
#: time (dbc.peers) to notice it and write their files, before they are stopped.
END_GRACE_S = 15.0


@dataclass(frozen=True)
class Policy:
    """What the launcher does when a node dies while the plant runs (processes only).

    Default: stop every node (the run is incomplete). ``keep_going``: the others go on
    without it (the ECU's watchdog falls back, the plant misfires without sparks, the
    nodes keep the test cell's last commands); when the plant itself dies, the others
    end by themselves once its heartbeat has been silent for their dead-peer time.
    ``restart``: those nodes are started again ``restart_delay_s`` after they died,
    each at most :data:`MAX_RESTARTS` times; a restarted node writes into its own
    folder ``DIR/<node>.<n>/``."""

    keep_going: bool = False
    restart: frozenset[str] = frozenset()
    restart_delay_s: float = 1.0


def policy_of(args: RunOptions) -> Policy:
    restart = getattr(args, "restart", None) or frozenset()
    return Policy(keep_going=bool(getattr(args, "keep_going", False) or restart),
                  restart=frozenset(restart),
                  restart_delay_s=getattr(args, "restart_delay", None) or 1.0)


@dataclass
class _Instance:
    """One start of one node."""

    role: str
    n: int  # 0 the first start, then 1, 2, ... for each restart
    out_dir: Path
    proc: object
    started_s: float
    ended_s: float | None = None
    code: int | None = None
    stopped: bool = False  # stopped by the launcher (SIGTERM at the end of the run)

    def summary(self) -> dict | None:
        try:
            return json.loads((self.out_dir / f"{self.role}.json").read_text())
        except (OSError, ValueError):
            return None

    def report(self, top: Path) -> dict:
        s = self.summary()
        return {"out": os.path.relpath(self.out_dir, top), "pid": self.proc.pid,
                "started_s": round(self.started_s, 3),
                "ended_s": None if self.ended_s is None else round(self.ended_s, 3),
                "exit": _exit_text(self.code), "stopped_by_launcher": self.stopped,
                "summary": s is not None,
                "finished": bool(s and s.get("finished")),
                "stop_reason": (s or {}).get("stop_reason")}


class _Nodes:
    """The node processes of one run, each role's starts in order."""

    def __init__(self, args, out_dir: Path, spawn: str, t0: float):
        self.args, self.out_dir, self.spawn, self.t0 = args, out_dir, spawn, t0
        self.starts: dict[str, list[_Instance]] = {r: [] for r in ROLES}

    def start(self, role: str) -> _Instance:
        n = len(self.starts[role])
        where = self.out_dir if n == 0 else self.out_dir / f"{role}.{n}"
        where.mkdir(parents=True, exist_ok=True)
        proc = start_node(role, self.args, where, self.spawn)
        inst = _Instance(role, n, where, proc, time.monotonic() - self.t0)
        self.starts[role].append(inst)
        _write_pid(self.out_dir / f"{role}.pid", proc.pid)
        return inst

    def current(self, role: str) -> _Instance:
        return self.starts[role][-1]

    def ended(self, inst: _Instance, now: float) -> None:
        inst.code = inst.proc.returncode
        inst.ended_s = now - self.t0
        (self.out_dir / f"{inst.role}.pid").unlink(missing_ok=True)

    def running(self) -> list[_Instance]:
        return [self.current(r) for r in ROLES
                if self.starts[r] and self.current(r).proc.poll() is None]

    def stop_all(self) -> None:
        running = self.running()
        for inst in running:
            inst.stopped = True
        _stop_all({i.role: i.proc for i in running})
        now = time.monotonic()
        for r in ROLES:
            for inst in self.starts[r]:
                if inst.code is None and inst.proc.poll() is not None:
                    self.ended(inst, now)


def _write_pid(path: Path, pid: int) -> None:
    tmp = path.with_name(path.name + ".partial")
    with contextlib.suppress(OSError):
        tmp.write_text(f"{pid}\n")
        tmp.replace(path)


def _clean_outputs(out_dir: Path) -> None:
    """Nothing of an earlier run in ``out_dir`` is merged into this one."""
    import re
    import shutil

    for role in ROLES:
        for name in (*NODE_FILES, "{}.pid"):
            (out_dir / name.format(role)).unlink(missing_ok=True)
    for name in ("plant.progress", "plant.progress.partial", "can.log.partial"):
        (out_dir / name).unlink(missing_ok=True)
    pattern = re.compile(rf"({'|'.join(RESTARTABLE)})\.\d+")
    for d in out_dir.iterdir():
        if d.is_dir() and pattern.fullmatch(d.name):
            shutil.rmtree(d)


def run_processes(args, sc, out_dir: Path, progress: bool, timeout_s: float,
                  configs: dict | None = None, on_bus_open=None) -> dict:
    """Every node its own OS process on a real interface (vcan0, can0, an adapter).

    The plant waits for the others' heartbeats, runs the experiment and exits;
    the recorder stops by itself after the plant's last frames; the ECU, host and
    test cell are stopped with SIGTERM, and each node writes ``<node>.json``,
    merged here into one summary. A node that dies, a timeout or a SIGTERM /
    Ctrl-C to the launcher stops all of them, and whatever they wrote is still
    merged (the summary then says ``complete: false`` and why). ``on_bus_open(out_dir)``
    is called once the bus is known to open, before anything is written. With
    ``--keep-going`` / ``--restart`` (:class:`Policy`) a node's death does not stop
    the others. While a node runs, its process id is in ``DIR/<node>.pid``.
    """
    cfg = bus_config(args)
    open_bus(args, cfg).shutdown()  # a bad interface: one line now, not five node logs
    own = {role: bus_config(node_options(role, args)) for role in parse_node_bus(
        getattr(args, "node_bus", None) or ())}
    for role, node_cfg in own.items():
        try:
            open_bus(node_options(role, args), node_cfg).shutdown()
        except LaunchError as exc:
            raise LaunchError(f"{role}'s bus: {exc}") from None
    if on_bus_open is not None:
        on_bus_open(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    spawn = getattr(args, "spawn", None) or default_spawn(cfg["interface"])
    if spawn not in ("fork", "exec"):
        raise LaunchError(f"run_processes: --spawn {spawn} starts no processes")
    policy = policy_of(args)
    _clean_outputs(out_dir)
    # forked nodes inherit the loaded kernels; exec'd ones load the cache this writes
    # (five processes compiling the same kernels at once would race on it)
    if spawn in ("fork", "exec"):
        warm_up_nodes(sc, configs if configs is not None else load_run(args)[1], args.classic)
    failure = None
    bar = Progress(sc.cycles * sc.sections["plant"].cylinders, progress)
    done = 0
    t0 = time.monotonic()
    nodes = _Nodes(args, out_dir, spawn, t0)
    restart_at: dict[str, float] = {}
    plant_gone: float | None = None
    from dbc import load_contract
    from dbc.peers import dead_after_s, heartbeat_period_s

    end_bound = dead_after_s(heartbeat_period_s(load_contract(args.classic), "Plant"),
                             sc.pace) + END_GRACE_S
    with _Signals() as signals:
        try:
            for role in ROLES:
                nodes.start(role)
            while failure is None:
                time.sleep(0.1)
                now = time.monotonic()
                done = max(done, progress_from_file(out_dir))
                bar.update(done)
                for role in ROLES:
                    inst = nodes.current(role)
                    if inst.code is not None or inst.proc.poll() is None:
                        continue
                    nodes.ended(inst, now)
                    if role == "plant":
                        plant_gone = now
                    elif plant_gone is None:
                        failure = _node_ended(inst, policy, restart_at, now)
                        if failure:
                            break
                if failure is not None:
                    break
                for role, at in list(restart_at.items()):
                    if plant_gone is None and now >= at:
                        del restart_at[role]
                        nodes.start(role)
                if plant_gone is not None:
                    plant = nodes.current("plant")
                    if plant.code == 0:
                        break
                    if not policy.keep_going:
                        failure = f"plant {_exit_text(plant.code)}{_log_tail(out_dir, 'plant')}"
                        break
                    # the others end by themselves once the plant's heartbeat is silent
                    if not nodes.running() or now - plant_gone > end_bound:
                        break
                if signals.received is not None:
                    failure = f"stopped by {signal.Signals(signals.received).name}"
                elif now - t0 > timeout_s:
                    failure = f"run did not finish within {timeout_s:g} s"
            if failure is None and nodes.current("plant").code == 0:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    nodes.current("recorder").proc.wait(timeout=30.0)  # it stops by itself
        except KeyboardInterrupt:
            failure = "interrupted"
        finally:
            nodes.stop_all()
    done = max(done, progress_from_file(out_dir))
    bar.close(done)
    wall = time.monotonic() - t0
    summaries, errors = {}, {}
    for role in ROLES:
        starts = nodes.starts[role]
        found = [(i, s) for i in starts if (s := i.summary()) is not None]
        if found:
            summaries[role] = found[-1][1]
            if summaries[role].get("error"):
                errors[role] = summaries[role]["error"]
        elif starts and not (policy.keep_going and role != "plant" and _died(starts[-1])):
            last = starts[-1]
            errors[role] = (f"no summary ({_exit_text(last.code)})"
                            f"{_log_tail(last.out_dir, role)}")
        for inst in starts:
            log = inst.out_dir / f"{role}.stderr"
            with contextlib.suppress(OSError):
                if log.stat().st_size == 0:
                    log.unlink()
    for name in ("plant.progress", "plant.progress.partial"):  # a killed plant leaves them
        (out_dir / name).unlink(missing_ok=True)
    if failure is not None:
        errors["launcher"] = failure
    recording = account_recordings(
        out_dir, [i.out_dir for i in nodes.starts["recorder"]] or [out_dir],
        summaries.get("plant", {}).get("cylinder_cycles", done),
        sc.sections["plant"].monitored_cylinders())
    complete = (not errors and summaries.get("plant", {}).get("finished", False)
                and recording["complete"])
    summary = summarise(sc, summaries, wall, errors, complete)
    if "plant" not in summaries:  # it died: the cycles its progress and the recorders show
        summary["cycles"] = recording["cylinder_cycles"]
    summary["recording"] = recording
    summary["bus"] = {"interface": cfg["interface"], "channel": cfg.get("channel"),
                      "fd": cfg.get("fd"), "spawn": spawn}
    if own:
        summary["bus"]["nodes"] = {r: {"interface": c["interface"], "channel": c.get("channel")}
                                   for r, c in own.items()}
    summary["supervision"] = {
        "keep_going": policy.keep_going, "restart": sorted(policy.restart),
        "restart_delay_s": policy.restart_delay_s,
        "deaths": [{"node": i.role, "at_s": round(i.ended_s, 3), "exit": _exit_text(i.code)}
                   for r in ROLES for i in nodes.starts[r] if _died(i) and not i.stopped],
        "restarts": {r: len(nodes.starts[r]) - 1 for r in ROLES if len(nodes.starts[r]) > 1},
        "nodes": {r: [i.report(out_dir) for i in nodes.starts[r]] for r in ROLES},
    }
    return summary


#: The order in which :func:`_stop_all` stops the nodes: the source of every
#: cycle first, then the nodes that answer it, the recorder last.
STOP_ORDER = (("plant",), ("ecu", "host", "testcell"), ("recorder",))


def _died(inst: _Instance) -> bool:
    """Ended by a signal, an error exit, or without saying it finished (a SIGTERM)."""
    if inst.code is None:
        return False
    s = inst.summary()
    return inst.code != 0 or not (s and s.get("finished"))


def _node_ended(inst: _Instance, policy: Policy, restart_at: dict, now: float) -> str | None:
    """A node other than the plant ended while the plant runs: why that stops the run
    (None: it does not; with ``--restart``, it is started again later)."""
    s = inst.summary()
    by_itself = inst.code == 0 and (inst.role == "recorder" or bool(s and s.get("finished")))
    if not policy.keep_going:
        if by_itself:
            return None
        return (f"{inst.role} stopped before the plant finished "
                f"({_exit_text(inst.code)}){_log_tail(inst.out_dir, inst.role)}")
    if (inst.role in policy.restart and not (s and s.get("finished"))
            and inst.n < MAX_RESTARTS):
        restart_at[inst.role] = now + policy.restart_delay_s
    return None


def _stop_all(procs: dict, grace_s: float = 20.0) -> None:
    """SIGTERM to every node still running (each then writes its summary), group
    by group in :data:`STOP_ORDER`, each group waited for (SIGKILL to a node not
    exited within ``grace_s``) before the next is stopped: nothing is sent once
    the recorder stops, and it logs what was still queued (``drain_on_stop``),
    so it has every frame the others sent. Stopped at once, the recorder went
    first and the plant ran on for cycles it never saw."""
    for group in STOP_ORDER:
        group_procs = [procs[r] for r in group if r in procs]
        for p in group_procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in group_procs:
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


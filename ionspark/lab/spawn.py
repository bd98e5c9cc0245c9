"""Starting one node as its own OS process: forked from this one, or executed as
``ionspark <node> ...``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from ionspark.lab.options import RunOptions, parse_node_bus

# ------------------------------------------------------------------ processes
#: The subcommand that runs each role alone.
COMMANDS = {"plant": "plant", "ecu": "ecu", "host": "host", "testcell": "testcell",
            "recorder": "record"}




#: Interfaces that many processes can open at once (the nodes then run as
#: processes by default); any other runs them as threads sharing one connection.
SHARED_INTERFACES = frozenset({"socketcan", "socketcand", "udp_multicast", "kvaser", "vector"})


#: Per-node files a run in processes leaves in its output directory.
NODE_FILES = ("{}.json", "{}.stderr")


def default_spawn(interface: str = "socketcan") -> str:
    """Processes on an interface many processes can open, else threads sharing one
    connection through a :class:`~ionspark.lab.gateway.Gateway`. The processes are
    forked on Linux; elsewhere each runs the ``ionspark <node>`` command: Windows
    cannot fork, and on macOS a process that has loaded system frameworks (numpy's
    Accelerate, ...) is not safe to fork, which is why CPython's own
    :mod:`multiprocessing` stopped forking there (3.8)."""
    if interface not in SHARED_INTERFACES:
        return "threads"
    return "fork" if sys.platform.startswith("linux") and hasattr(os, "fork") else "exec"


def node_options(role: str, args: RunOptions) -> RunOptions:
    """The run's settings as node ``role`` takes them: on its own interface and channel
    where ``node_bus`` gives it one."""
    own = parse_node_bus(args.node_bus).get(role) if getattr(args, "node_bus", None) else None
    return args if own is None else replace(args, interface=own[0], channel=own[1])


def node_argv(role: str, args: RunOptions, out_dir: Path) -> list[str]:
    """The command line that runs ``role`` alone with the run's settings (on its own bus
    where ``node_bus`` gives it one)."""
    args = node_options(role, args)
    argv = [sys.executable, "-m", "ionspark", COMMANDS[role], "--out", str(out_dir)]
    for flag in ("scenario", "interface", "channel", "pace", "cycles", "rpm", "seed",
                 "controller", "gain", "trim_calibration", "cylinders", "firing_order",
                 "pressure_cylinders", "bitrate", "data_bitrate"):
        value = getattr(args, flag, None)
        if value is not None:
            argv += [f"--{flag.replace('_', '-')}", str(value)]
    if role == "recorder":  # the logs are its alone
        for name in args.log:
            argv += ["--log", name]
        if args.log_channel:
            argv += ["--log-channel", args.log_channel]
    if args.classic:
        argv.append("--classic")
    return argv


class ForkedNode:
    """``ionspark <node> ...`` in a forked copy of this process: the same
    :func:`~ionspark.lab.nodes.run_node` as the command, without exec'ing a new interpreter
    that imports numpy, scipy, numba and cantools again (seconds per node on a
    PC, over a minute in an emulated guest). The subset of
    :class:`subprocess.Popen` that :func:`~ionspark.lab.supervise.run_processes` uses."""

    def __init__(self, role: str, opts: RunOptions, argv: list[str], log: Path):
        self.args = argv  # the equivalent command, for messages
        self.returncode: int | None = None
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the node; never returns into the caller
            code = 1
            try:
                code = self._child(role, opts, log)
            finally:
                os._exit(code)
        self.pid = pid

    @staticmethod
    def _child(role: str, opts: RunOptions, log: Path) -> int:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, signal.SIG_DFL)  # run_node installs the node's own
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        null = os.open(os.devnull, os.O_RDWR)
        os.dup2(null, 0)
        os.dup2(null, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.close(null)
        # fresh stream objects: the parent's may hold locks of threads that are gone
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        try:
            from ionspark.lab.nodes import run_node

            run_node(role, opts)
            return 0
        except (ValueError, OSError) as exc:  # as the command says it: one line, exit 2
            print(f"ionspark {COMMANDS[role]}: error: {exc}", file=sys.stderr)
            return 2
        except SystemExit as exc:
            return exc.code if isinstance(exc.code, int) else 1
        except BaseException:  # noqa: BLE001 - reported in the node's log
            import traceback

            traceback.print_exc()
            return 1
        finally:
            sys.stdout.flush()
            sys.stderr.flush()

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere
                self.returncode = -1
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(0.02)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)  # still ours: a zombie until we wait for it

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def start_node(role: str, args: RunOptions, out_dir: Path, spawn: str):
    argv = node_argv(role, args, out_dir)
    log = out_dir / f"{role}.stderr"
    if spawn == "fork":
        return ForkedNode(role, replace(node_options(role, args), out=str(out_dir)), argv, log)
    with open(log, "w") as f:
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=f)


"""The launcher: wires plant, ECU, host, test cell and recorder to a CAN bus.

The only module besides the command line that knows every node. With
python-can's ``virtual`` interface the nodes run as threads of one process
(the embedded default bus, nothing to set up); with any other interface
(``socketcan`` on vcan0/can0, ``pcan``, ``kvaser``, ``vector``, ``gs_usb``,
``slcan``, or ``config`` for whatever python-can's own configuration names)
each node is its own OS process running ``ionspark <node> ...``: forked from
this one where the OS can fork (nothing is imported twice), or executed as that
command (``--spawn exec``), exactly as on separate machines.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, replace
from pathlib import Path


def _import_can():
    """``import can``, without its MF4 support when nothing imported python-can yet.

    ``can.io`` imports asammdf (and with it pandas, sympy, canmatrix...) for
    its MF4 reader and writer whenever asammdf is installed: measured 1.2-1.9 s
    of every ionspark process's start on a PC and 40 s in the emulated vcan
    guest, five times per run in processes. ionspark logs candump text and
    never reads or writes MF4, so asammdf is hidden while python-can imports
    (``can.MF4Reader``/``MF4Writer`` then say asammdf is missing) and is
    importable again afterwards.
    """
    if "can" in sys.modules or "asammdf" in sys.modules:
        import can
    else:
        sys.modules["asammdf"] = None  # type: ignore[assignment] - ImportError on import
        try:
            import can
        finally:
            if sys.modules.get("asammdf", 0) is None:
                del sys.modules["asammdf"]
    return can


can = _import_can()

from ionspark import (  # noqa: E402
    UsageError,
    check_output_file,
    finite_float,
    positive_float,
    positive_int,
    seed_int,
)

ROLES = ("recorder", "testcell", "host", "ecu", "plant")  # start order: plant last
#: [plant] keys that a scenario sets elsewhere (one place for each fact).
RESERVED = {"plant": {"cycles": "the top-level 'cycles'", "seed": "the top-level 'seed'",
                      "rpm": "[testcell] rpm", "map_kpa": "[testcell] map_kpa",
                      "water": "[testcell] water"}}


# ------------------------------------------------------------------ scenario
def section_types() -> dict:
    from ecu.config import EcuConfig
    from pc_host.node import HostConfig
    from plant.node import PlantNodeConfig

    return {"plant": PlantNodeConfig, "ecu": EcuConfig, "host": HostConfig}


def load(args: argparse.Namespace):
    """The scenario with the command line's overrides, as validated node configs."""
    from pc_host.scenario import ScenarioError, load_scenario, states_after_steps

    name = args.scenario or "water-injection"
    overrides = {"cycles": args.cycles, "seed": args.seed, "pace": args.pace,
                 "testcell.rpm": args.rpm, "host.controller": args.controller,
                 "host.gain": args.gain, "plant.cylinders": args.cylinders,
                 "plant.firing_order": args.firing_order,
                 "plant.pressure_cylinders": args.pressure_cylinders,
                 "host.trim_calibration": getattr(args, "trim_calibration", None)}
    try:
        sc = load_scenario(name, section_types(), overrides, reserved=RESERVED)
    except ScenarioError as exc:  # an unknown name already lists the shipped ones
        raise UsageError(str(exc)) from None
    cell = sc.testcell
    plant = replace(sc.sections["plant"], cycles=sc.cycles, seed=sc.seed, rpm=cell.rpm,
                    map_kpa=cell.map_kpa, water=cell.water)
    try:
        plant.validate()
    except ValueError as exc:
        raise UsageError(f"scenario {sc.name}: {exc}") from None
    for i, state in states_after_steps(cell, sc.timeline):  # the model covers every step
        try:
            replace(plant, rpm=state.rpm, map_kpa=state.map_kpa, water=state.water).validate()
        except ValueError as exc:
            raise UsageError(f"scenario {sc.name}: timeline step at cycle "
                             f"{sc.timeline[i].cycle}: {exc}") from None
    states = [cell] + [state for _, state in states_after_steps(cell, sc.timeline)]
    if plant.pressure_sensed() != plant.monitored_cylinders() and (
            sc.sections["host"].feedback == "pressure"
            or any(state.feedback == "pressure" for state in states)):
        raise UsageError(f"scenario {sc.name}: pressure feedback needs the pressure of every "
                         f"cylinder, not pressure_cylinders = {plant.pressure_cylinders!r}")
    return sc, {**sc.sections, "plant": plant}


def make_node(role: str, sc, configs: dict, classic: bool, out_dir: Path | None,
              channel: str, peers: tuple[str, ...]):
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
        from pc_host.testcell import TestCellNode

        return TestCellNode(sc.testcell, list(sc.timeline), classic, pace=sc.pace,
                            cylinders=cylinders)
    if role == "recorder":
        from pc_host.recorder import RecorderNode

        return RecorderNode(out_dir, classic, channel=channel, pace=sc.pace, cylinders=cylinders)
    raise UsageError(f"unknown node {role!r}")


PEER_NAMES = {"ecu": "ECU", "host": "Host", "testcell": "TestCell", "recorder": "Recorder"}


# ------------------------------------------------------------------ buses
DEFAULT_CHANNEL = "vcan0"
CANFD_MTU = 72


def bus_config(args: argparse.Namespace) -> dict:
    """The python-can keyword arguments of the bus the command line names.

    ``--interface config`` takes interface, channel and adapter settings from
    python-can's own configuration (``can.rc``, ``CAN_INTERFACE`` /
    ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG``, ``~/.canrc``,
    ``/etc/can.conf``); ``--channel``, ``--bitrate``, ``--data-bitrate`` and
    ``--classic`` given on the command line win over it.
    """
    iface = args.interface or "virtual"
    cfg: dict = {}
    if iface == "config":
        try:
            cfg = {k: v for k, v in can.util.load_config().items() if v is not None}
        except (can.CanError, ValueError) as exc:
            raise UsageError(f"python-can's configuration names no usable interface ({exc}); "
                             "set CAN_INTERFACE and CAN_CHANNEL, or write ~/.canrc "
                             "([default] interface = socketcan, channel = vcan0)") from None
        if not cfg.get("interface"):
            raise UsageError("python-can's configuration names no interface: set "
                             "CAN_INTERFACE and CAN_CHANNEL, or write ~/.canrc")
    else:
        cfg["interface"] = iface
    # vcan0 by default where the name means something; an adapter picks its own
    # (pcan: PCAN_USBBUS1, ...) when there is no channel at all
    default = DEFAULT_CHANNEL if cfg["interface"] in ("socketcan", "virtual") else None
    cfg["channel"] = args.channel or cfg.get("channel") or default
    if cfg["channel"] is None:
        del cfg["channel"]
    if cfg["interface"] != "virtual":
        cfg["fd"] = not args.classic
    if args.bitrate:
        cfg["bitrate"] = args.bitrate
    if args.data_bitrate:
        cfg["data_bitrate"] = args.data_bitrate
    return cfg


def _socketcan_problem(channel: str, fd: bool) -> str | None:
    """Why SocketCAN ``channel`` cannot carry this run, read from sysfs (None: no
    reason found, or not Linux). python-can alone would open a down interface or
    one whose MTU is too small for CAN FD and fail only at the first send."""
    net = Path("/sys/class/net")
    if not net.is_dir() or "/" in channel or channel in (".", ".."):
        return None
    dev = net / channel
    if not dev.exists():
        return (f"there is no network interface {channel!r} (a virtual one: sudo modprobe vcan"
                f" && sudo ip link add dev {channel} type vcan && sudo ip link set {channel}"
                f" mtu {CANFD_MTU} up)")
    try:
        flags = int((dev / "flags").read_text(), 16)
        mtu = int((dev / "mtu").read_text())
    except (OSError, ValueError):
        return None
    if not flags & 0x1:  # IFF_UP
        return f"{channel} is down (sudo ip link set {channel} up)"
    if fd and mtu < CANFD_MTU:
        return (f"{channel} has MTU {mtu}, CAN FD needs {CANFD_MTU} (sudo ip link set {channel}"
                f" down && sudo ip link set {channel} mtu {CANFD_MTU} up), or run with --classic")
    return None


def known_bitrates(cfg: dict) -> tuple[int, int | None] | None:
    """(nominal, data) bit rates of the bus ``cfg`` opens where they are known: given
    (command line, python-can's configuration) or, on a SocketCAN CAN interface, the
    kernel's. None on the virtual bus and vcan, which have no bit timing."""
    if cfg["interface"] == "virtual":
        return None
    if cfg.get("bitrate"):
        return int(cfg["bitrate"]), cfg.get("data_bitrate")
    if cfg["interface"] == "socketcan":
        from dbc.bus_capacity import socketcan_bitrates

        return socketcan_bitrates(cfg.get("channel", DEFAULT_CHANNEL))
    return None


def check_bus_capacity(sc, configs: dict, cfg: dict, classic: bool) -> None:
    """A real-time run on a bus of known bit rates that cannot carry its schedule at the
    scenario's top speed is refused in one line saying what would carry it."""
    rates = known_bitrates(cfg) if sc.pace == "realtime" else None
    if rates is None or (not classic and rates[1] is None):
        return
    from dbc.bus_capacity import verdict
    from pc_host.scenario import states_after_steps

    plant = configs["plant"]
    rpm = max([sc.testcell.rpm] + [s.rpm for _, s in states_after_steps(sc.testcell,
                                                                         sc.timeline)])
    problem = verdict(rpm, plant.cylinders, len(plant.pressure_sensed()), classic, *rates)
    if problem:
        raise UsageError(problem)


def _describe(cfg: dict) -> str:
    return (f"{cfg['interface']} {cfg.get('channel', '(its default channel)')}"
            + ("" if cfg.get("fd", True) else " (classic)"))


class _CanLogCapture(logging.Handler):
    """python-can's warnings while an interface opens ("... without the serial module
    installed!"): part of the one-line error if it fails, printed as usual if not."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def __enter__(self):
        self.logger = logging.getLogger("can")
        self.propagate = self.logger.propagate
        self.logger.addHandler(self)
        self.logger.propagate = False
        return self

    def __exit__(self, *exc) -> None:
        self.logger.removeHandler(self)
        self.logger.propagate = self.propagate

    def text(self) -> str:
        return "; ".join(r.getMessage().strip() for r in self.records)

    def replay(self) -> None:
        for r in self.records:
            logging.getLogger(r.name).handle(r)


def receive_buffer_size() -> int:
    """The SocketCAN receive buffer every node asks for: the DBC's busiest schedule
    (8 cylinders, classic CAN) at the plant model's top speed, for
    :data:`dbc.socketcan_rx.STALL_S` without reading
    (:func:`dbc.socketcan_rx.receive_buffer_bytes`: 12,575,232 bytes)."""
    from dbc.socketcan_rx import receive_buffer_bytes
    from plant.params import LIMITS

    return receive_buffer_bytes(LIMITS.rpm_max)


def _make_bus(cfg: dict) -> can.BusABC:
    """``can.Bus(**cfg)``; on SocketCAN the same arguments (python-can's
    configuration merged in as ``can.Bus`` does) open a
    :class:`dbc.socketcan_rx.SocketcanRxBus`, with its receive buffer sized
    (:func:`receive_buffer_size`) and the kernel's drops counted."""
    if cfg["interface"] != "socketcan":
        return can.Bus(**cfg)
    from dbc.socketcan_rx import SocketcanRxBus

    kwargs = can.util.load_config(config=cfg)
    del kwargs["interface"]
    channel = kwargs.pop("channel", "")
    kwargs.setdefault("receive_buffer_bytes", receive_buffer_size())
    return SocketcanRxBus(channel, **kwargs)


def rcvbuf_warning(bus: can.BusABC) -> str | None:
    """One line when the kernel granted ``bus`` a smaller receive buffer than it
    asked for (not root, ``net.core.rmem_max`` too small), saying how to raise it."""
    wanted, got = getattr(bus, "rcvbuf_wanted", None), getattr(bus, "rcvbuf_bytes", None)
    if wanted is None or got is None or got >= wanted:
        return None
    from dbc.socketcan_rx import SKB_TRUESIZE, STALL_S

    frames = -(-got // SKB_TRUESIZE)  # it takes a frame while it holds less than got
    return (f"ionspark: {bus.channel}: receive buffer {got} bytes ({frames} frames),"
            f" {wanted} wanted ({STALL_S:g} s of the busiest traffic): the kernel may drop"
            f" frames while a node is busy (counted in kernel_drops); run as root or raise"
            f" the limit: sudo sysctl -w net.core.rmem_max={bus.rmem_max_needed}")


def open_bus(args: argparse.Namespace, cfg: dict | None = None) -> can.BusABC:
    """A python-can bus from the command line (or python-can's own config); any
    failure is one line (a :class:`UsageError`, exit 2) saying what to do. On
    SocketCAN, a receive buffer smaller than needed is one line on stderr."""
    cfg = dict(cfg or bus_config(args))
    where = f"cannot open CAN interface {cfg['interface']!r}" + (
        f" channel {cfg['channel']!r}" if "channel" in cfg else "")
    if cfg["interface"] == "socketcan":
        problem = _socketcan_problem(cfg["channel"], cfg.get("fd", False))
        if problem:
            raise UsageError(f"{where}: {problem}")
    with _CanLogCapture() as said:
        try:
            bus = _make_bus(cfg)
        except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
            hint = ""
            if cfg["interface"] == "socketcan" and getattr(exc, "errno", None) == 97:
                hint = (" (this kernel has no SocketCAN: sudo modprobe can-raw, or run under "
                        ".ci/uml-vcan)")
            elif said.records:
                hint = f" (python-can: {said.text()})"
            error = f"{where}: {exc}{hint}"
        else:
            error = None
    if error is not None:
        raise UsageError(error)
    said.replay()
    warning = rcvbuf_warning(bus)
    if warning:
        print(warning, file=sys.stderr)
    return bus


# ------------------------------------------------------------------ one process
class Progress:
    """Progress on stderr: one line rewritten twice a second on a terminal; on a
    pipe or a log file a new line every ``log_period_s`` (no \\r soup in CI logs).
    With ``usable`` (the host's usable estimates and all its estimates while the ECU
    applied corrections), the share so far: a long run whose loop does not close
    shows it while it runs, not only at the end."""

    def __init__(self, total: int, enabled: bool, log_period_s: float = 10.0):
        self.total, self.enabled = total, enabled and total > 0
        self.tty = sys.stderr.isatty()
        self.period = 0.5 if self.tty else log_period_s
        self.t0 = time.monotonic()
        self._last = 0.0 if self.tty else self.t0
        self._shown = -1
        self._usable: tuple[int, int] | None = None

    def update(self, done: int, force: bool = False,
               usable: tuple[int, int] | None = None) -> None:
        now = time.monotonic()
        usable = self._usable = usable if usable is not None else self._usable
        if not self.enabled or (not force and now - self._last < self.period):
            return
        if not self.tty and done == self._shown:
            return
        self._last, self._shown = now, done
        rate = done / max(now - self.t0, 1e-9)
        eta = f"eta {(self.total - done) / rate:5.1f} s" if rate > 0 else "starting"
        line = f"  {done}/{self.total} cylinder-cycles  {rate:7.0f}/s  {eta} "
        if usable is not None and usable[1]:
            line += f" loop on: {100 * usable[0] / usable[1]:3.0f} % usable "
        sys.stderr.write(f"\r{line}" if self.tty else f"{line.rstrip()}\n")
        sys.stderr.flush()

    def close(self, done: int) -> None:
        if self.enabled:
            self.update(done, force=True)
            if self.tty:
                sys.stderr.write("\n")


class Gateway:
    """Joins the node threads' in-process virtual bus to one real bus: every frame a
    node sends goes out on the interface, every frame from it (other devices, a
    tester's injections) reaches every node. One connection for five nodes, for
    adapters that one process at a time can open (slcan, gs_usb, PCAN-USB...)."""

    def __init__(self, real: can.BusABC, channel: str, stop: threading.Event):
        from dbc.runtime import SharedFrameVirtualBus

        self.real, self.stop = real, stop
        self.virtual = SharedFrameVirtualBus(channel=channel, receive_own_messages=False)
        self.to_bus = self.from_bus = self.send_errors = self.echoes = 0
        # Frames sent in the last second, for interfaces that hand a sender its own
        # frames back (udp_multicast, adapters that echo TX): not a new frame.
        self._sent: dict[tuple, collections.deque] = {}
        self._sent_at: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self.error: BaseException | None = None
        self.threads = [threading.Thread(target=self._pump, args=(up,), daemon=True,
                                         name=f"gateway-{'up' if up else 'down'}")
                        for up in (True, False)]

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def _pump(self, up: bool) -> None:
        src, dst = (self.virtual, self.real) if up else (self.real, self.virtual)
        try:
            while True:
                msg = src.recv(timeout=0.05)
                if self._closing.is_set() and (msg is None or not up):
                    return  # up: all the nodes sent is out; down: nobody listens
                if msg is None or (not up and (msg.is_error_frame or self._echo(msg))):
                    continue
                if up:
                    self._remember(msg)  # before: the echo may be back before send() returns
                try:
                    dst.send(msg, timeout=0.1)
                except can.CanError:
                    self.send_errors += 1  # a full TX queue or bus-off: counted, not fatal
                    continue
                if up:
                    self.to_bus += 1
                else:
                    self.from_bus += 1
        except BaseException as exc:  # noqa: BLE001 - reported in the run's errors
            self.error = exc
            self.stop.set()

    @staticmethod
    def _key(msg: can.Message) -> tuple:
        return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)

    def _remember(self, msg: can.Message) -> None:
        now, key = time.monotonic(), self._key(msg)
        with self._lock:
            self._sent.setdefault(key, collections.deque()).append(now)
            self._sent_at.append((now, key))
            while self._sent_at and now - self._sent_at[0][0] > 1.0:
                t, old = self._sent_at.popleft()
                times = self._sent.get(old)
                if times and times[0] <= t:
                    times.popleft()  # never echoed: forget it
                if not times:
                    self._sent.pop(old, None)

    def _echo(self, msg: can.Message) -> bool:
        """Is ``msg`` (from the interface) one of our own frames coming back? Not
        ``is_rx``: SocketCAN clears it on every frame sent from this host."""
        key = self._key(msg)
        with self._lock:
            times = self._sent.get(key)
            if not times:
                return False
            times.popleft()
        self.echoes += 1
        return True

    def close(self) -> dict:
        """After the nodes stopped: send what they sent last, then let go of the bus."""
        self._closing.set()
        for t in self.threads:
            t.join(5.0)
        self.virtual.shutdown()
        return {"to_bus": self.to_bus, "from_bus": self.from_bus,
                "echoes_dropped": self.echoes, "send_errors": self.send_errors,
                # what the interface lost before the gateway read it (None: not told)
                "kernel_drops": getattr(self.real, "kernel_drops", None),
                "rcvbuf_bytes": getattr(self.real, "rcvbuf_bytes", None)}


@contextlib.contextmanager
def one_cpu(enabled: bool = True):
    """Threads started inside run on one CPU (Linux; elsewhere, or with one CPU, a no-op).

    The node threads share one GIL, so two cores never run them at once; what
    the second core adds is the threads migrating between cores, which moves
    every shared object's cache lines (reference counts) back and forth. Pinned,
    the same lockstep loop runs ~1.4x faster on this project's 2-core machine.
    Only lockstep is pinned: in real time the scheduler must stay free to move
    the loop off a core another process has taken."""
    get = getattr(os, "sched_getaffinity", None)
    allowed = get(0) if enabled and get is not None else set()
    if len(allowed) < 2:
        yield None
        return
    cpu = max(allowed)  # CPU 0 takes most interrupts
    os.sched_setaffinity(0, {cpu})  # this thread; the node threads inherit it
    try:
        yield cpu
    finally:
        os.sched_setaffinity(0, allowed)


def _rss_mb() -> float | None:
    """This process's resident set size now (Linux), in MB."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


class RunStatus:
    """``ionspark run --status FILE``: every ``period_s`` a JSON line with how the
    run is doing, read from the nodes' counters by the launcher's own thread
    (the nodes are not touched, nor slowed): elapsed time, cylinder-cycles,
    the process's RSS, deadline misses, missed spark latches and plant
    overruns (totals so far), the host's latency over the interval since the
    last line (from its histogram: p50/p99/max, within one bin), the
    recorder's open cycles, rows written and late frames, the frames
    waiting in each node's receive queue, and the host's estimates while the
    ECU applied corrections over the interval and the share of them usable
    (a long run whose loop stops closing shows it within one period). A last
    line with ``"end": true`` after the loop stopped. For soaks and long
    hardware-in-the-loop runs."""

    def __init__(self, path: Path, period_s: float, nodes: dict, buses: dict):
        self.path = path
        self.file = open(path, "w", buffering=1)  # noqa: SIM115 - closed in close()
        self.period_s, self.nodes, self.buses = period_s, nodes, buses
        self.start(time.monotonic())
        self._latency = nodes["host"].latency_ms.snapshot()
        self._loop = (0, 0)  # the host's (usable, all) estimates with the loop on, so far

    def start(self, t0: float) -> None:
        self.t0, self.next = t0, t0 + self.period_s

    def poll(self, now: float, end: bool = False) -> None:
        if self.file is None or (not end and now < self.next):
            return
        try:
            self._write(now, end)
        except OSError as exc:  # a full disk ends the status lines, not the run
            print(f"ionspark run: --status {self.path}: {exc}; no more status lines",
                  file=sys.stderr)
            self.close()

    def _write(self, now: float, end: bool) -> None:
        self.next = now + self.period_s
        plant, ecu, host, rec = (self.nodes[r] for r in ("plant", "ecu", "host", "recorder"))
        counts, bounds = host.latency_ms.since(self._latency)
        self._latency = [a + b for a, b in zip(self._latency, counts, strict=True)]
        loop = (host.applied_ok, host.applied_estimates)
        usable, estimates = (a - b for a, b in zip(loop, self._loop, strict=True))
        self._loop = loop

        def ms(x: float) -> float | None:
            return x if math.isfinite(x) else None

        line = {
            "t_s": round(now - self.t0, 3), "cylinder_cycles": plant.published,
            "rss_mb": _rss_mb(), "deadline_misses": ecu.deadline_misses,
            "spark_missing": plant.spark_missing, "plant_overruns": plant.overruns,
            "host_latency_ms": {"n": sum(counts),
                                **{k: ms(host.latency_ms.percentile(q, counts, bounds))
                                   for k, q in (("p50", 50), ("p99", 99), ("max", 100))}},
            "recorder_open_cycles": len(rec.open_rows), "recorder_rows": rec.written_rows,
            "late_frames": rec.late_frames,
            "rx_backlog": {r: b.queue.qsize() for r, b in self.buses.items()},
            "loop_on_estimates": estimates,
            "loop_on_usable_share": usable / estimates if estimates else None,
        }
        if end:
            line["end"] = True
        self.file.write(json.dumps(line) + "\n")

    def close(self) -> None:
        if self.file is not None:
            with contextlib.suppress(OSError):
                self.file.close()
            self.file = None


def run_threads(sc, configs, classic: bool, out_dir: Path, progress: bool,
                timeout_s: float, real_bus: can.BusABC | None = None,
                channel_name: str = DEFAULT_CHANNEL, status: Path | None = None,
                status_period_s: float = 10.0) -> dict:
    """All nodes as threads on one python-can virtual bus; with ``real_bus``, that
    bus is joined to it by a :class:`Gateway` (``--spawn threads``); with
    ``status``, a :class:`RunStatus` line there every ``status_period_s``."""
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
    nodes = {r: make_node(r, sc, configs, classic, out_dir, channel_name, peers)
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
    try:
        while threads["plant"].is_alive() and not stop.is_set():
            threads["plant"].join(0.25)
            bar.update(plant.published, usable=(host.applied_ok, host.applied_estimates))
            if monitor is not None:
                monitor.poll(time.monotonic())
            if time.monotonic() - t0 > timeout_s:
                stop.set()
                raise UsageError(f"run did not finish within {timeout_s:g} s")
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


# ------------------------------------------------------------------ processes
#: The subcommand that runs each role alone.
COMMANDS = {"plant": "plant", "ecu": "ecu", "host": "host", "testcell": "testcell",
            "recorder": "record"}
SPAWN_MODES = ("fork", "exec", "threads")
#: Interfaces that many processes can open at once (the nodes then run as
#: processes by default); any other runs them as threads sharing one connection.
SHARED_INTERFACES = frozenset({"socketcan", "socketcand", "udp_multicast", "kvaser", "vector"})
#: Per-node files a run in processes leaves in its output directory.
NODE_FILES = ("{}.json", "{}.stderr")


def default_spawn(interface: str = "socketcan") -> str:
    """Processes (forked where the OS can) on an interface many processes can open,
    else threads sharing one connection through a :class:`Gateway`."""
    if interface not in SHARED_INTERFACES:
        return "threads"
    return "fork" if hasattr(os, "fork") else "exec"


def node_argv(role: str, args: argparse.Namespace, out_dir: Path) -> list[str]:
    """The command line that runs ``role`` alone with the run's settings."""
    argv = [sys.executable, "-m", "ionspark", COMMANDS[role], "--out", str(out_dir)]
    for flag in ("scenario", "interface", "channel", "pace", "cycles", "rpm", "seed",
                 "controller", "gain", "trim_calibration", "cylinders", "firing_order",
                 "pressure_cylinders", "bitrate", "data_bitrate"):
        value = getattr(args, flag, None)
        if value is not None:
            argv += [f"--{flag.replace('_', '-')}", str(value)]
    if args.classic:
        argv.append("--classic")
    return argv


class ForkedNode:
    """``ionspark <node> ...`` in a forked copy of this process: the same parser
    and :func:`cmd_node` as the command, without exec'ing a new interpreter
    that imports numpy, scipy, numba and cantools again (seconds per node on a
    PC, over a minute in an emulated guest). The subset of
    :class:`subprocess.Popen` that :func:`run_processes` uses."""

    def __init__(self, argv: list[str], log: Path):
        self.args = argv
        self.returncode: int | None = None
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the node; never returns into the caller
            code = 1
            try:
                code = self._child(argv[3:], log)
            finally:
                os._exit(code)
        self.pid = pid

    @staticmethod
    def _child(argv: list[str], log: Path) -> int:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, signal.SIG_DFL)  # cmd_node installs the node's own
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
            import ionspark

            return ionspark.main(argv)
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


def start_node(role: str, args: argparse.Namespace, out_dir: Path, spawn: str):
    argv = node_argv(role, args, out_dir)
    log = out_dir / f"{role}.stderr"
    if spawn == "fork":
        return ForkedNode(argv, log)
    with open(log, "w") as f:
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=f)


def warm_up_nodes(sc, configs: dict, classic: bool) -> None:
    """Before forking: build the plant, host and ECU once and start them (their
    ``start`` pays their one-off costs: imports, numba cache loads, the base
    map), then drop them. Every forked node inherits the loaded code instead of
    loading it again, five times, in parallel (an emulated guest takes a minute
    for that), and later runs of the same process start at once."""
    import pc_host.recorder  # noqa: F401
    import pc_host.testcell  # noqa: F401

    for role in ("plant", "host", "ecu"):
        make_node(role, sc, configs, classic, None, DEFAULT_CHANNEL, ()).start(time.monotonic())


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


#: Nodes ``--restart`` may start again (a new plant would be a new experiment).
RESTARTABLE = ("ecu", "host", "testcell", "recorder")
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


def restart_roles(text: str) -> frozenset[str]:
    """``--restart``'s comma-separated node names (argparse type)."""
    names = {n.strip() for n in text.split(",") if n.strip()}
    names = {"recorder" if n == "record" else n for n in names}
    unknown = sorted(names - set(RESTARTABLE))
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"{', '.join(unknown) or text!r}: the nodes that can be restarted are "
            f"{', '.join(RESTARTABLE)} (a new plant would be a new experiment)")
    return frozenset(names)


def policy_of(args: argparse.Namespace) -> Policy:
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
                  configs: dict | None = None) -> dict:
    """Every node its own OS process on a real interface (vcan0, can0, an adapter).

    The plant waits for the others' heartbeats, runs the experiment and exits;
    the recorder stops by itself after the plant's last frames; the ECU, host and
    test cell are stopped with SIGTERM, and each node writes ``<node>.json``,
    merged here into one summary. A node that dies, a timeout or a SIGTERM /
    Ctrl-C to the launcher stops all of them, and whatever they wrote is still
    merged (the summary then says ``complete: false`` and why). With
    ``--keep-going`` / ``--restart`` (:class:`Policy`) a node's death does not stop
    the others. While a node runs, its process id is in ``DIR/<node>.pid``.
    """
    cfg = bus_config(args)
    open_bus(args, cfg).shutdown()  # a bad interface: one line now, not five node logs
    spawn = getattr(args, "spawn", None) or default_spawn(cfg["interface"])
    if spawn not in ("fork", "exec"):
        raise UsageError(f"run_processes: --spawn {spawn} starts no processes")
    policy = policy_of(args)
    _clean_outputs(out_dir)
    if spawn == "fork":
        warm_up_nodes(sc, configs if configs is not None else load(args)[1], args.classic)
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
                done = max(done, _progress_from_file(out_dir))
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
    done = max(done, _progress_from_file(out_dir))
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


def _progress_from_file(out_dir: Path) -> int:
    try:
        return int((out_dir / "plant.progress").read_text() or 0)
    except (OSError, ValueError):
        return 0


# ------------------------------------------------------------------ results
def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _drop_reason(who: str, drops: int, rcvbuf: int | None) -> str:
    from dbc.socketcan_rx import SKB_TRUESIZE

    text = f"{who} lost {_plural(drops, 'frame')} in the kernel's receive queue"
    if rcvbuf is None:
        return text
    wanted = receive_buffer_size()
    if rcvbuf < wanted:
        return (f"{text} (receive buffer {rcvbuf} bytes of the {wanted} wanted: run as root "
                f"or sudo sysctl -w net.core.rmem_max={-(-wanted // 2)})")
    frames = -(-rcvbuf // SKB_TRUESIZE)
    return (f"{text} (receive buffer {rcvbuf} bytes, {frames} frames: the node did not read"
            f" for longer than that)")


def losses(summaries: dict, gateway: dict | None = None) -> tuple[int | None, int, dict]:
    """What the run lost: ``(kernel drops, controller overruns, reasons)``.

    Kernel drops are summed over the nodes' (and the gateway's) sockets, None when
    no interface reports them (python-can's virtual bus drops nothing); the
    reasons, one line per node (``{role: text}``), name every drop, every
    controller overrun and every cylinder-cycle missing from cycles.csv or
    missing a frame there. Any reason makes a run incomplete."""
    reasons: dict[str, list[str]] = {}
    reported = [(role, s) for role, s in summaries.items() if s.get("kernel_drops") is not None]
    if gateway is not None and gateway.get("kernel_drops") is not None:
        reported.append(("gateway", gateway))
    drops = sum(s["kernel_drops"] for _, s in reported) if reported else None
    for role, s in reported:
        if s["kernel_drops"]:
            reasons.setdefault(role, []).append(
                _drop_reason(role, s["kernel_drops"], s.get("rcvbuf_bytes")))
    overruns = 0
    for role, s in summaries.items():
        n = s.get("controller_overruns") or 0
        overruns += n
        if n:
            reasons.setdefault(role, []).append(
                f"{role}: the CAN controller reported {_plural(n, 'overrun')} (frames lost "
                f"in the adapter)")
    recorder, plant = summaries.get("recorder"), summaries.get("plant", {})
    if recorder is not None and "rows" in recorder:
        published = plant.get("cylinder_cycles")
        if published is not None and recorder["rows"] < published:
            reasons.setdefault("recorder", []).append(
                f"recorder: cycles.csv has {recorder['rows']} rows for the plant's "
                f"{published} cylinder-cycles")
        if recorder.get("incomplete_rows"):
            reasons.setdefault("recorder", []).append(
                f"recorder: cycles.csv has "
                f"{_plural(recorder['incomplete_rows'], 'incomplete row')} (a frame missing)")
    return drops, overruns, {role: "; ".join(texts) for role, texts in reasons.items()}


def account_recordings(out_dir: Path, folders: list[Path], published: int,
                       cylinders: tuple[int, ...]) -> dict:
    """``DIR/cycles.csv`` with a row for every cylinder-cycle the plant ran, and what
    the recordings lack (summary.json's ``recording``).

    ``folders``: where each recorder wrote, in order (``DIR`` first, then each
    restarted one's ``DIR/recorder.<n>``). A killed recorder's log is salvaged up to
    its last whole line and its table rebuilt from it (:mod:`pc_host.recording`);
    the tables are merged with an empty row for each of the plant's first
    ``published`` cylinder-cycles that no recorder heard (``cylinders``: the
    engine's, in the order they fire)."""
    from pc_host import recording

    segments, tables, rewrite = [], [], len(folders) > 1
    for folder in folders:
        salvaged = recording.salvage_log(folder)
        rows, source = recording.segment_table(folder)
        rewrite = rewrite or source != recording.TABLE
        tables.append(rows)
        cycles = [int(r["cycle"]) for r in rows]
        segments.append({"out": os.path.relpath(folder, out_dir),
                         "log": (folder / recording.LOG).exists(), "log_salvaged": salvaged,
                         "table_from": source or None, "rows": len(rows),
                         "cycles": [min(cycles), max(cycles)] if cycles else None})
    n = len(cylinders)
    expected = [(i // n, cylinders[i % n]) for i in range(published)]
    rows = recording.merge_tables(tables, expected)
    if out_dir.is_dir() and (rewrite or len(rows) != len(tables[0])):
        recording.write_table(out_dir / recording.TABLE, rows)
    return {**recording.shortfall(rows), "segments": segments}


def summarise(sc, summaries: dict, wall_s: float, errors: dict, complete: bool,
              gateway: dict | None = None) -> dict:
    """The run's summary.json from the nodes' summaries. ``complete`` is false when
    the caller says so (a node failed, the plant did not finish) and wherever
    frames or rows were lost (:func:`losses`); ``incomplete`` says why."""
    plant = summaries.get("plant", {})
    ecu = summaries.get("ecu", {})
    host = summaries.get("host", {})
    cycles = plant.get("cylinder_cycles", 0)
    loop_s = plant.get("loop_s")
    drops, overruns, lost = losses(summaries, gateway)
    return {
        "scenario": sc.name,
        "pace": sc.pace,
        "complete": complete and not lost,
        # why results are missing (node failures are in "errors")
        "incomplete": lost,
        # frames the kernel dropped from full receive queues, over all nodes (None:
        # the interface does not say) and the adapters' overruns (error frames)
        "kernel_drops": drops,
        "controller_overruns": overruns,
        "cycles": cycles,
        "engine_cycles": sc.cycles,
        "deadline_misses": ecu.get("deadline_misses"),
        # the plant's waits for the test cell (lockstep) and steps that came too late
        "test_cell": {k: plant.get(k) for k in ("step_holds", "step_timeouts", "late_steps")},
        "host_latency_ms_p50": host.get("host_latency_ms_p50"),
        "host_latency_ms_p99": host.get("host_latency_ms_p99"),
        "wall_s": wall_s,  # the whole run: start-up, the loop, the recorder's drain
        "loop_s": loop_s,  # the plant's first trigger to its last cycle
        # closed-loop throughput: cylinder-cycles over the loop's own time
        "cylinder_cycles_per_s": cycles / loop_s if loop_s else None,
        "wall_cylinder_cycles_per_s": cycles / wall_s if wall_s > 0 else None,
        "faults": {role: s.get("faults", {}) for role, s in summaries.items()},
        "errors": errors,
        "nodes": summaries,
    }


#: The columns of cycles.csv that :func:`control_figures` reads.
CONTROL_COLUMNS = ("cycle", "cylinder", "misfire", "ppp_true_deg", "ppp_ref_deg",
                   "ppp_ref_used_deg", "spark_advance_deg", "controller_on")


def control_figures(cycles_csv: Path | dict) -> dict:
    """Step response and settled-window figures per cylinder (pc_host.analysis), from
    cycles.csv or its columns as read."""
    import numpy as np

    from pc_host.analysis import read_cycles, step_metrics

    c = (read_cycles(cycles_csv, CONTROL_COLUMNS) if isinstance(cycles_csv, Path)
         else cycles_csv)  # column-wise, only these columns
    if not c:
        return {}
    out = {}
    for cyl in np.unique(c["cylinder"]).astype(int).tolist():
        sel = c["cylinder"] == cyl
        true = np.where(c["misfire"][sel] == 1, np.nan, c["ppp_true_deg"][sel])
        used = c["ppp_ref_used_deg"][sel] if "ppp_ref_used_deg" in c else None
        out[f"cylinder_{cyl}"] = step_metrics(c["cycle"][sel], c["ppp_ref_deg"][sel], true,
                                              c["spark_advance_deg"][sel],
                                              c["controller_on"][sel], ppp_ref_used=used)
    return out


def write_results(summary: dict, out_dir: Path, plots: bool) -> None:
    if (out_dir / "cycles.csv").exists() and summary["cycles"]:
        from pc_host.analysis import HEALTH_COLUMNS, loop_health, read_cycles
        from pc_host.loop_report import overall_effective

        c = read_cycles(out_dir / "cycles.csv", CONTROL_COLUMNS + HEALTH_COLUMNS)
        summary["control"] = control_figures(c)
        summary["loop_health"] = loop_health(c)
        # True: every cylinder's loop closed; None: the controller was never on
        summary["closed_loop_effective"] = overall_effective(summary["loop_health"])
    tmp = out_dir / "summary.json.partial"
    from ionspark import jsonable

    tmp.write_text(json.dumps(jsonable(summary), indent=2, allow_nan=False) + "\n")
    tmp.replace(out_dir / "summary.json")
    if plots and (out_dir / "cycles.csv").exists():
        from pc_host.plots import plot_experiment

        plot_experiment(out_dir / "cycles.csv", out_dir, title=summary["scenario"])


# ------------------------------------------------------------------ commands
def add_bus_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("CAN bus (default: python-can's virtual bus, in one process)")
    g.add_argument("--interface", help="python-can interface: virtual, socketcan, pcan, kvaser, "
                                       "vector, gs_usb, slcan, ... or 'config' (python-can's "
                                       "own: CAN_INTERFACE/CAN_CHANNEL, ~/.canrc, ...)")
    g.add_argument("--channel", help="channel, e.g. vcan0 (default), can0, PCAN_USBBUS1; "
                                     "with 'config', python-can's unless given")
    g.add_argument("--classic", action="store_true", help="8-byte classic CAN buffers (no FD)")
    g.add_argument("--bitrate", type=int, help="nominal bit rate for real adapters")
    g.add_argument("--data-bitrate", type=int, help="CAN FD data bit rate for real adapters")


def add_scenario_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("experiment")
    g.add_argument("--scenario", help="shipped scenario name or a .toml file "
                                      "(default: water-injection)")
    g.add_argument("--pace", choices=["lockstep", "realtime"], help="override the scenario's")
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
                        "package's; python -m pc_host.trim_calibration --out FILE makes one)")
    g.add_argument("--seed", type=seed_int, help="random seed (override)")
    g.add_argument("--out", help="output directory (default: out/<scenario>)")


def cmd_run(args: argparse.Namespace):
    sc, configs = load(args)
    out_dir = Path(args.out or Path("out") / sc.name).absolute()
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "cycles.csv", "can.log"):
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
        raise UsageError("--status reads the nodes in this process: it needs them as "
                         "threads (the virtual bus, or --spawn threads)")
    if status:
        check_output_file("--status", args.status)  # before the run, not after an hour
    if not args.quiet:
        where = ("virtual bus, nodes as threads" if virtual
                 else f"{_describe(cfg)}, nodes as threads sharing one connection"
                 if spawn == "threads" else f"{_describe(cfg)}, nodes as processes ({spawn})")
        print(f"ionspark run: {sc.name} ({sc.pace}, {sc.cycles} cycles x "
              f"{configs['plant'].cylinders} cylinder(s)) on {where} -> {out_dir}",
              file=sys.stderr)
    if spawn == "threads" and (args.keep_going or args.restart):
        raise UsageError("--keep-going and --restart supervise node processes; here the nodes "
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
    from pc_host.loop_report import warnings

    for warning in warnings(summary.get("loop_health", {})):  # even with --quiet and --json
        print(f"ionspark run: warning: {warning}", file=sys.stderr)
    if not summary["complete"]:
        why = "; ".join([f"{k}: {v}" for k, v in summary["errors"].items()]
                        + list(summary["incomplete"].values())
                        + ([lacking] if (lacking := _lacking(summary)) else []))
        raise UsageError(f"run incomplete ({why or 'the plant did not finish'}); "
                         f"partial results in {out_dir}")
    return summary


def _lacking(summary: dict) -> str:
    """What cycles.csv lacks, in a few words (empty: nothing)."""
    rec = summary.get("recording") or {}
    if not rec.get("rows_incomplete"):
        return ""
    parts = []
    if rec["rows_missing"]:
        gaps = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in rec["gaps"][:3])
        more = ", ..." if len(rec["gaps"]) > 3 else ""
        parts.append(f"{rec['rows_missing']} not recorded (cycles {gaps}{more})")
    parts += [f"{n} without {m}" for m, n in rec["rows_lacking"].items()
              if n and n != rec["rows_missing"]]
    return (f"{rec['rows_incomplete']} of {rec['cylinder_cycles']} cylinder-cycles lack data: "
            + ", ".join(parts))


def _ms(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.2f}"


def cmd_node(args: argparse.Namespace):
    """One node in this process, until it finishes (plant, recorder) or SIGTERM/SIGINT.

    Whatever ends it (done, a signal, an exception in the node), it writes
    ``<node>.json`` in ``--out`` (and the recorder its can.log and cycles.csv)."""
    from dbc.runtime import NodeRunner

    role = "recorder" if args.command == "record" else args.command
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    sc, configs = load(args)
    out_dir = Path(args.out) if args.out else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    cfg = bus_config(args)
    if role == "plant":  # the node whose schedule fills the bus
        check_bus_capacity(sc, configs, cfg, args.classic)
    bus = open_bus(args, cfg)  # before the node: a bad interface fails at once, in one line
    try:
        peers = tuple(PEER_NAMES[r] for r in ROLES if r != "plant") if args.wait_peers else ()
        node = make_node(role, sc, configs, args.classic, out_dir,
                         str(cfg.get("channel", cfg["interface"])), peers)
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
        from ionspark import jsonable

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


def cmd_busload(args: argparse.Namespace):
    from dbc import bus_load, busload_report

    kwargs = {"classic": args.classic, "bitrate": args.bitrate or 500_000,
              "data_bitrate": args.data_bitrate or 2_000_000}
    one_bus = args.classic or args.bitrate or args.data_bitrate
    plain = args.pressure_cylinders is None
    if args.rpm is None and args.cylinders is None and not args.json and not one_bus and plain:
        print(busload_report())  # the README's table: FD and classic, 1, 4, 6 and 8 cylinders
        return None
    if args.classic and args.data_bitrate:
        raise UsageError("--data-bitrate is for CAN FD; a classic bus has one bit rate")
    label = ("classic " if args.classic else "FD ") + f"{kwargs['bitrate'] / 1e3:g}k" + (
        "" if args.classic else f"/{kwargs['data_bitrate'] / 1e6:g}M")
    bus = [(label, args.classic, kwargs["bitrate"], kwargs["data_bitrate"])]
    cylinders = (1, 4, 6, 8) if args.cylinders is None else (args.cylinders,)
    pressure = args.pressure_cylinders
    if pressure is not None and not 0 <= pressure <= min(cylinders):
        raise UsageError(f"--pressure-cylinders must be within 0..{min(cylinders)} "
                         f"(the cylinders), not {pressure}")
    if not args.json:  # the table's speeds and cylinders where not given
        rpms = (1000, 3000, 6000) if args.rpm is None else (args.rpm,)
        print(busload_report(rpms, cylinders, bus, pressure_cylinders=pressure))
        return None
    return bus_load(6000.0 if args.rpm is None else args.rpm,
                    4 if args.cylinders is None else args.cylinders, **kwargs,
                    pressure_cylinders=pressure)


def _presets() -> list[str]:
    from plant.params import PRESETS

    return list(PRESETS)


def cmd_calibrate_map(args: argparse.Namespace):
    from ecu.calibrate import DEFAULT_MAP_KPA, DEFAULT_RPM, calibrate_map, check_request

    check_request(args.preset, args.margin)  # before the progress bar and the searches

    out = Path(args.out)
    check_output_file("--out", out)  # before minutes of MBT searches

    bar = Progress(len(DEFAULT_RPM) * len(DEFAULT_MAP_KPA), not args.json)
    table = calibrate_map(preset=args.preset, margin_deg=args.margin,
                          progress=lambda i, n: bar.update(i))
    bar.close(len(DEFAULT_RPM) * len(DEFAULT_MAP_KPA))
    tmp = out.with_name(f".{out.name}.partial")
    try:
        table.save(tmp)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)  # never a half map, under either name
    if not args.json:
        print(out.read_text())
    return {"file": str(out), "rpm": table.rpm.tolist(), "map_kpa": table.map_kpa.tolist(),
            "spark_advance_deg": table.spark_advance_deg.round(2).tolist()}


def register(sub) -> None:
    p = sub.add_parser("run", help="closed-loop experiment: plant, ECU, host, test cell, recorder")
    add_scenario_options(p)
    add_bus_options(p)
    p.add_argument("--timeout", type=positive_float, help="give up after this many seconds")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--json", action="store_true", help="print summary.json")
    p.add_argument("--status", metavar="FILE",
                   help="every --status-period s a JSON line in FILE: cylinder-cycles, RSS, "
                        "deadline misses, host latency of the interval, recorder, receive "
                        "backlogs (nodes as threads: the virtual bus or --spawn threads)")
    p.add_argument("--status-period", type=positive_float, default=10.0, metavar="S",
                   help="seconds between --status lines (default 10)")
    p.add_argument("--spawn", choices=SPAWN_MODES,
                   help="how the nodes run on a real interface: fork (processes copied from "
                        "this one, nothing imported twice; the default on socketcan, kvaser, "
                        "vector, udp_multicast, socketcand), exec (each runs the `ionspark "
                        "<node> ...` command), or threads (in this process, sharing one "
                        "connection: the default on adapters that one process at a time can "
                        "open, e.g. slcan, gs_usb, pcan)")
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
    g.add_argument("--restart-delay", type=positive_float, default=1.0, metavar="S",
                   help="seconds between a node's death and its restart (default 1)")
    p.set_defaults(handler=cmd_run)
    for role, text in (("plant", "the engine + DAQ node"), ("ecu", "the ECU emulator node"),
                       ("host", "the PC host node (estimator + controller)"),
                       ("testcell", "the test-cell node (plays the scenario timeline)"),
                       ("record", "the recorder (can.log + cycles.csv)")):
        p = sub.add_parser(role, help=f"run {text} alone on a bus")
        add_scenario_options(p)
        add_bus_options(p)
        if role == "plant":
            p.add_argument("--no-wait-peers", dest="wait_peers", action="store_false",
                           help="start at once instead of waiting for the other nodes")
        p.set_defaults(handler=cmd_node, wait_peers=True, json=False)
    p = sub.add_parser("busload", help="CAN bus load of the per-cycle schedule, from the DBC")
    p.add_argument("--rpm", type=positive_float, help="engine speed (default: a table)")
    p.add_argument("--cylinders", type=int, choices=range(1, 9), metavar="1-8",
                   help="cylinders (default: a table)")
    p.add_argument("--pressure-cylinders", type=int, metavar="N",
                   help="of them, how many publish the pressure buffer (default: all)")
    p.add_argument("--classic", action="store_true", help="classic CAN (default: CAN FD)")
    p.add_argument("--bitrate", type=positive_int, help="nominal bit rate, bit/s (500000)")
    p.add_argument("--data-bitrate", type=positive_int,
                   help="CAN FD data-phase bit rate, bit/s (2000000)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_busload)
    p = sub.add_parser("calibrate-map", help="ECU base spark map from the plant's MBT")
    p.add_argument("--preset", default="saab", choices=_presets())
    p.add_argument("--margin", type=finite_float, default=2.0, help="retard from MBT, deg")
    p.add_argument("--out", default="base_map.csv")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_calibrate_map)


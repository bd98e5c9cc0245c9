"""Opening the CAN bus a run names: python-can's interfaces, SocketCAN checked first, every
failure one line."""

from __future__ import annotations

import errno
import logging
import sys
from pathlib import Path

from ionspark.canlog import can  # noqa: E402 - python-can without asammdf (see there)
from ionspark.lab.adapters import (
    EXTRAS,
    channel_needed,
    install_hint,
    missing_module,
    missing_option,
    multicast_problem,
    related_warnings,
    socketcan_missing,
)
from ionspark.lab.errors import LaunchError
from ionspark.lab.options import RunOptions

# ------------------------------------------------------------------ buses
DEFAULT_CHANNEL = "vcan0"

#: The multicast group of ``--interface udp_multicast`` when no channel is given:
#: python-can's IPv4 group (administratively scoped, 239.0.0.0/8). Its own default
#: is an IPv6 group, which a host or container without IPv6 multicast cannot join.
UDP_MULTICAST_GROUP = "239.74.163.2"

#: The multicast TTL (python-can's ``hop_limit``) of ``--interface udp_multicast`` unless
#: python-can's configuration gives one: 0, datagrams delivered on this host only and sent
#: on no network (python-can's own default, 1, puts every frame on the LAN). Nodes on
#: several machines: ``CAN_CONFIG='{"hop_limit": 1}'`` or ``hop_limit = 1`` in ~/.canrc.
UDP_MULTICAST_TTL = 0



CANFD_MTU = 72


def bus_config(args: RunOptions) -> dict:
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
            raise LaunchError(f"python-can's configuration names no usable interface ({exc}); "
                             "set CAN_INTERFACE and CAN_CHANNEL, or write ~/.canrc "
                             "([default] interface = socketcan, channel = vcan0)") from None
        if not cfg.get("interface"):
            raise LaunchError("python-can's configuration names no interface: set "
                             "CAN_INTERFACE and CAN_CHANNEL, or write ~/.canrc")
    else:
        cfg["interface"] = iface
    # vcan0 by default where the name means something; an adapter picks its own
    # (pcan: PCAN_USBBUS1, ...) when there is no channel at all
    default = {"socketcan": DEFAULT_CHANNEL, "virtual": DEFAULT_CHANNEL,
               "udp_multicast": UDP_MULTICAST_GROUP}.get(cfg["interface"])
    cfg["channel"] = args.channel or cfg.get("channel") or default
    if cfg["channel"] is None:
        del cfg["channel"]
    if cfg["interface"] != "virtual":
        cfg["fd"] = not args.classic
    if cfg["interface"] == "udp_multicast" and "hop_limit" not in cfg:
        try:
            users = can.util.load_config(config={"interface": "udp_multicast"})
        except (can.CanError, ValueError):
            users = {}
        if "hop_limit" not in users:
            cfg["hop_limit"] = UDP_MULTICAST_TTL
    if args.bitrate:
        cfg["bitrate"] = args.bitrate
    if args.data_bitrate:
        cfg["data_bitrate"] = args.data_bitrate
    fd_timing = fd_bit_timing(cfg)
    if fd_timing is not None:
        cfg["timing"] = fd_timing
    return cfg


#: Interfaces whose python-can driver takes CAN FD bit rates only as a ``can.BitTimingFd``
#: (``timing``), and the CAN clock to compute it for: PCAN-Basic's ``InitializeFD``
#: needs the clock and segments (``bitrate``/``data_bitrate`` alone open nothing), and
#: slcan sends the data rate (``Y2``/``Y5``) only from a timing.
FD_TIMING_CLOCKS = {"pcan": 80_000_000, "slcan": 80_000_000}
#: Sample points, in %, of the timing :func:`fd_bit_timing` makes (nominal, data).
FD_SAMPLE_POINTS = (80.0, 80.0)


def fd_bit_timing(cfg: dict):
    """The ``can.BitTimingFd`` for a CAN FD bus of ``cfg``'s ``bitrate`` and
    ``data_bitrate`` on an interface of :data:`FD_TIMING_CLOCKS` (sample points
    :data:`FD_SAMPLE_POINTS`); None where the interface takes the rates as they are,
    the bus is classic, a rate is missing, or the configuration has a timing of its own
    (``timing``, ``f_clock``, ``nom_brp`` ... from python-can's configuration)."""
    clock = FD_TIMING_CLOCKS.get(cfg["interface"])
    own = {"timing", "f_clock", "f_clock_mhz", "nom_brp", "nom_tseg1", "data_brp"}
    if (clock is None or not cfg.get("fd") or not cfg.get("bitrate")
            or not cfg.get("data_bitrate") or own & set(cfg)):
        return None
    try:  # segments in python-can's configuration (~/.canrc, CAN_CONFIG) win
        if own & set(can.util.load_config(config={"interface": cfg["interface"]})):
            return None
    except (can.CanError, ValueError, TypeError):
        pass
    try:
        return can.BitTimingFd.from_sample_point(
            f_clock=clock, nom_bitrate=int(cfg["bitrate"]), nom_sample_point=FD_SAMPLE_POINTS[0],
            data_bitrate=int(cfg["data_bitrate"]), data_sample_point=FD_SAMPLE_POINTS[1])
    except ValueError as exc:
        raise LaunchError(f"no CAN FD bit timing for {cfg['bitrate']} / {cfg['data_bitrate']} "
                          f"bit/s at a {clock / 1e6:g} MHz clock ({exc}); give one in "
                          "python-can's configuration (f_clock, nom_brp, ...)") from None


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
    from ionspark.scenario import states_after_steps

    plant = configs["plant"]
    rpm = max([sc.testcell.rpm] + [s.rpm for _, s in states_after_steps(sc.testcell,
                                                                         sc.timeline)])
    problem = verdict(rpm, plant.cylinders, len(plant.pressure_sensed()), classic, *rates)
    if problem:
        raise LaunchError(problem)


def describe_bus(cfg: dict) -> str:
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

    def messages(self) -> list[str]:
        return [r.getMessage().strip() for r in self.records]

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
    """``can.Bus(**cfg)``; on SocketCAN and udp_multicast the same arguments
    (python-can's configuration merged in as ``can.Bus`` does) open a
    :class:`dbc.socketcan_rx.SocketcanRxBus` or :class:`dbc.udp_rx.UdpMulticastRxBus`,
    with its receive buffer sized (:func:`receive_buffer_size`) and the kernel's drops
    counted; on slcan a :class:`dbc.slcan_rx.SlcanRxBus`, which reads the serial port in
    chunks instead of a byte at a time."""
    sized = True  # a kernel receive queue to size (not a serial line's)
    if cfg["interface"] == "socketcan":
        from dbc.socketcan_rx import SocketcanRxBus as RxBus
    elif cfg["interface"] == "udp_multicast":
        from dbc.udp_rx import UdpMulticastRxBus as RxBus
    elif cfg["interface"] == "slcan":
        from dbc.slcan_rx import SlcanRxBus as RxBus

        sized = False
    else:
        return can.Bus(**cfg)
    kwargs = can.util.load_config(config=cfg)
    del kwargs["interface"]
    channel = kwargs.pop("channel", "")
    if sized:
        kwargs.setdefault("receive_buffer_bytes", receive_buffer_size())
    return RxBus(channel, **kwargs)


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


def _open_error(where: str, interface: str, channel: str | None, exc: BaseException,
                said: list[str]) -> str:
    """The one line for an interface that did not open: the option it lacks, else
    python-can's reason with its warnings, or what the adapter needs installed."""
    missing = missing_option(interface, exc)
    if missing:
        return f"{where}: {missing}"
    if interface == "socketcan" and getattr(exc, "errno", None) == errno.EAFNOSUPPORT:
        return f"{where}: {socketcan_missing() or exc}"
    if missing_module(interface, exc):
        _, package, extra = EXTRAS[interface]
        return f"{where}: {exc} ({package} is missing: pip install 'ionspark[{extra}]')"
    if interface == "udp_multicast" and isinstance(exc.__cause__, OSError):
        return f"{where}: {exc} ({multicast_problem(channel, exc.__cause__)})"
    notes = [f"python-can: {'; '.join(said)}"] if said else []
    # a driver or module that is not there (pcan says so with an OSError, kvaser with
    # a warning and then a NameError)
    text = " ".join([str(exc), *said]).lower()
    if isinstance(exc, ImportError | can.CanInterfaceNotImplementedError) or any(
            w in text for w in ("not found", "unavailable", "could not import", "no module")):
        need = install_hint(interface)
        notes += [f"it needs {need}"] if need else []
    return f"{where}: {exc}" + (f" ({'; '.join(notes)})" if notes else "")


def open_bus(args: RunOptions, cfg: dict | None = None) -> can.BusABC:
    """A python-can bus from the command line (or python-can's own config); any
    failure is one line (a :class:`LaunchError`, exit 2) saying what to do. On
    SocketCAN, a receive buffer smaller than needed is one line on stderr."""
    cfg = dict(cfg or bus_config(args))
    where = f"cannot open CAN interface {cfg['interface']!r}" + (
        f" channel {cfg['channel']!r}" if "channel" in cfg else "")
    problem = channel_needed(cfg["interface"], cfg.get("channel"))
    if problem:
        raise LaunchError(f"{where}: {problem}")
    if cfg["interface"] == "socketcan":
        # a kernel without CAN at all first: its missing vcan0 is not the problem
        problem = socketcan_missing() or _socketcan_problem(cfg["channel"], cfg.get("fd", False))
        if problem:
            raise LaunchError(f"{where}: {problem}")
    with _CanLogCapture() as said:
        try:
            bus = _make_bus(cfg)
        except Exception as exc:  # noqa: BLE001 - drivers fail in any way (kvaser without
            # canlib: a NameError); each is one line saying so, never a traceback
            error = _open_error(where, cfg["interface"], cfg.get("channel"), exc,
                                related_warnings(said.messages()))
        else:
            error = None
    if error is not None:
        raise LaunchError(error)
    said.replay()
    warning = rcvbuf_warning(bus)
    if warning:
        print(warning, file=sys.stderr)
    return bus


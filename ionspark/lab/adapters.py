"""What a user must give or install for each CAN adapter python-can drives: the
hints of the one-line errors when an interface does not open."""

from __future__ import annotations

import errno
import re
import socket

from ionspark.canlog import can

#: interface -> (an example --channel, what it needs installed, and the usual
#: alternative). Adapters with a Linux kernel driver show up as SocketCAN can0.
ADAPTERS = {
    "socketcan": ("can0", "a kernel with SocketCAN"),
    "pcan": ("PCAN_USBBUS1", "PEAK's PCAN-Basic library (on Linux the peak_usb kernel "
                             "driver is usual: --interface socketcan --channel can0)"),
    "kvaser": ("0", "Kvaser's CANlib (on Linux the kvaser_usb kernel driver is usual: "
                    "--interface socketcan --channel can0)"),
    "vector": ("0", "Vector's XL Driver Library (Windows); the channel is the "
                    "application channel set in Vector Hardware Config"),
    "gs_usb": ("0", "pyusb and libusb (on Linux the gs_usb kernel driver is usual: "
                    "--interface socketcan --channel can0)"),
    "slcan": ("/dev/ttyACM0 (COM3 on Windows)", "pyserial: pip install 'ionspark[serial]'"),
    "serial": ("/dev/ttyUSB0 (COM3 on Windows)", "pyserial: pip install 'ionspark[serial]'"),
    "udp_multicast": ("239.74.163.2", "msgpack: pip install 'ionspark[udp]'"),
    # (the extras' packages, as python-can's errors name their modules: EXTRAS)
    "ixxat": ("0", "HMS's IXXAT VCI driver"),
}

#: The package an interface needs, as python-can's error names its module, and the extra
#: that installs it (python-can says only that a module is missing).
EXTRAS = {"udp_multicast": ("msgpack", "msgpack", "udp"),
          **{i: ("serial", "pyserial", "serial")
             for i in ("slcan", "serial", "robotell", "seeedstudio")}}


def missing_module(interface: str, exc: BaseException) -> bool:
    """Did opening ``interface`` fail for lack of the module its extra installs?"""
    if interface not in EXTRAS:
        return False
    return (isinstance(exc, can.CanInterfaceNotImplementedError)
            and EXTRAS[interface][0] in str(exc))


def multicast_problem(group: str | None, cause: OSError) -> str:
    """What the socket error under python-can's "could not create or configure
    socket" means for a multicast group, and what to do."""
    text = f"{cause.strerror or cause}"
    if cause.errno == errno.ENODEV:  # joining the group found no interface to join it on
        return (f"{text}: no network interface routes multicast group {group}; give one a "
                f"route (Linux: ip route add 224.0.0.0/4 dev lo keeps it on this machine) "
                f"or name a group that is routed with --channel")
    return text


#: python-can warnings at an interface's import that say nothing about why it failed
#: (pcan without the optional uptime package: its timestamps start at boot).
UNRELATED_WARNINGS = (re.compile(r"uptime library not available"),)


def related_warnings(messages: list[str]) -> list[str]:
    """python-can's warnings that may explain a failure (not :data:`UNRELATED_WARNINGS`)."""
    return [m for m in messages if not any(p.search(m) for p in UNRELATED_WARNINGS)]


#: Interfaces that open nothing without a channel (a serial port, an adapter's number).
NEEDS_CHANNEL = ("kvaser", "vector", "slcan", "serial", "ixxat")


def channel_needed(interface: str, channel: str | None) -> str | None:
    """The one line for an interface of :data:`NEEDS_CHANNEL` given no channel."""
    if interface in NEEDS_CHANNEL and not channel:
        return f"--interface {interface} needs --channel (e.g. {ADAPTERS[interface][0]})"
    return None


def missing_option(interface: str, exc: BaseException) -> str | None:
    """The option the user must give, when an interface refused to open without it
    ("KvaserBus.__init__() missing 1 required positional argument: 'channel'")."""
    m = re.search(r"missing \d+ required (?:positional|keyword-only) argument[s]?: '(\w+)'",
                  str(exc))
    if not isinstance(exc, TypeError) or m is None:
        return None
    name = m.group(1)
    example = ADAPTERS.get(interface, ("...", ""))[0] if name == "channel" else "..."
    return f"--interface {interface} needs --{name.replace('_', '-')} (e.g. {example})"


def install_hint(interface: str) -> str:
    """What ``interface`` needs installed (empty if not known here)."""
    return ADAPTERS.get(interface, ("", ""))[1]


def socketcan_missing() -> str | None:
    """Why this kernel cannot open any SocketCAN socket (None: it can, or not Linux)."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return "this system has no SocketCAN (Linux only): use --interface udp_multicast"
    try:
        socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return ("this kernel has no SocketCAN (CAN_RAW: "
                    f"{exc.strerror}): sudo modprobe can-raw vcan, or where the kernel has "
                    "no CAN modules (WSL, a container, some CI) run the nodes over "
                    "--interface udp_multicast")
    return None

"""What one run is asked to do: the scenario's overrides, the bus, the supervision.

The one place these settings and their defaults are written. The command line
(``ionspark run``, ``ionspark plant`` ...) fills a :class:`RunOptions` from its
flags, the Python API (``ionspark.run_experiment``) from keywords, and a node
started as its own process gets them back as flags (:func:`ionspark.lab.spawn.node_argv`).
``None`` means "the scenario's value" (or the interface's default).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from dataclasses import dataclass, fields

#: The scenario a run plays when none is named.
DEFAULT_SCENARIO = "water-injection"
#: The nodes of a run, in start order (the plant last: it waits for the others).
ROLES = ("recorder", "testcell", "host", "ecu", "plant")
#: How nodes run on a real interface (``spawn``).
SPAWN_MODES = ("fork", "exec", "threads")
#: Nodes ``restart`` may start again (a new plant would be a new experiment).
RESTARTABLE = ("ecu", "host", "testcell", "recorder")
#: The settings that decide how a run's nodes are built: summary.json keeps them
#: in ``settings`` (:func:`ionspark.lab.summary.run_settings`, as resolved from the
#: scenario), so that :mod:`ionspark.replay` builds a node as the run did.
NODE_SETTINGS = ("scenario", "pace", "cycles", "rpm", "seed", "controller", "gain",
                 "trim_calibration", "cylinders", "firing_order", "pressure_cylinders",
                 "classic")


@dataclass
class RunOptions:
    # the experiment: overrides of the scenario file
    scenario: str | None = None  # a shipped name or a .toml path; None: DEFAULT_SCENARIO
    pace: str | None = None  # "lockstep" | "realtime"
    cycles: int | None = None
    rpm: float | None = None
    seed: int | None = None
    controller: str | None = None
    gain: float | None = None
    trim_calibration: str | None = None  # adaptive controller's thermal-trim file
    cylinders: int | None = None
    firing_order: str | None = None  # "1-3-4-2"
    pressure_cylinders: str | None = None  # "all" | "1,5"
    out: str | None = None  # output directory; None: out/<scenario>
    log: tuple[str, ...] = ()  # more logs beside can.log, by file name (format: suffix)
    log_channel: str | None = None  # the interface name in the logs; None: the channel
    # the bus
    interface: str | None = None  # python-can interface; None: the in-process virtual bus
    channel: str | None = None
    classic: bool = False  # 8-byte classic CAN instead of CAN FD
    bitrate: int | None = None
    data_bitrate: int | None = None
    # nodes on interfaces of their own ("host=slcan:/dev/ttyACM0"; processes only)
    node_bus: tuple[str, ...] | None = None
    # how it runs
    timeout: float | None = None  # seconds; None: from the run's length
    spawn: str | None = None  # "fork" | "exec" | "threads"; None: the interface's default
    status: str | None = None  # a file for the --status JSON lines
    status_period: float = 10.0
    quiet: bool = False
    no_plots: bool = False
    keep_going: bool = False
    restart: frozenset[str] | None = None
    restart_delay: float = 1.0
    wait_peers: bool = True  # a lone plant node waits for the others' heartbeats

    def validate(self) -> None:
        """``ValueError`` naming the first setting a run cannot take (the scenario's own
        overrides are checked where the scenario is loaded)."""
        for key in ("timeout", "status_period", "restart_delay"):
            value = getattr(self, key)
            if value is not None and not (isinstance(value, numbers.Real)
                                          and math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a positive number of seconds, not {value!r}")
        if self.spawn is not None and self.spawn not in SPAWN_MODES:
            raise ValueError(f"spawn {self.spawn!r} is not one of {', '.join(SPAWN_MODES)}")
        if self.restart is not None:
            parse_restart(self.restart)
        for name in self.log or ():
            check_log_option(name)
        if self.node_bus:
            parse_node_bus(self.node_bus)

    @classmethod
    def from_namespace(cls, ns) -> RunOptions:
        """The options an ``argparse.Namespace`` (or any object) carries; the rest default."""
        return cls(**{f.name: getattr(ns, f.name) for f in fields(cls) if hasattr(ns, f.name)})


def parse_restart(value: str | Iterable[str]) -> frozenset[str]:
    """The nodes of a ``restart`` setting ("host,ecu" or names; "record" is the
    recorder); ``ValueError`` for an empty one or a node that cannot be restarted."""
    items = value.split(",") if isinstance(value, str) else value
    names = {str(n).strip() for n in items if str(n).strip()}
    names = {"recorder" if n == "record" else n for n in names}
    unknown = sorted(names - set(RESTARTABLE))
    if unknown or not names:
        raise ValueError(f"{', '.join(unknown) or repr(value)}: the nodes that can be "
                         f"restarted are {', '.join(RESTARTABLE)} (a new plant would be a "
                         f"new experiment)")
    return frozenset(names)


def check_log_option(name: str) -> str:
    """``name`` if it can be a ``log`` setting (a file name in the output directory,
    in a format of :data:`ionspark.canlog.LOG_FORMATS`), else ``ValueError``."""
    from ionspark.canlog import check_log_name

    if not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ValueError(f"log {name!r}: a file name, written in the output directory")
    if name == "can.log":
        raise ValueError("log can.log: every run writes it; name another file")
    problem = check_log_name(name)
    if problem:
        raise ValueError(f"log {problem}")
    return name


def parse_node_bus(items: str | Iterable[str]) -> dict[str, tuple[str, str | None]]:
    """``node_bus``'s ``NODE=INTERFACE[:CHANNEL]`` items (e.g. ``host=slcan:/dev/ttyACM0``,
    ``ecu=pcan:PCAN_USBBUS1``, ``recorder=socketcan``) as {node: (interface, channel)};
    ``ValueError`` for a malformed one, an unknown node, a node named twice, or the
    virtual bus (which does not cross processes)."""
    out: dict[str, tuple[str, str | None]] = {}
    for item in [items] if isinstance(items, str) else items:
        role, eq, bus = str(item).partition("=")
        role = "recorder" if role.strip() == "record" else role.strip()
        interface, _, channel = bus.partition(":")
        interface, channel = interface.strip(), channel.strip() or None
        if not eq or not interface:
            raise ValueError(f"node bus {item!r}: give it as NODE=INTERFACE[:CHANNEL], e.g. "
                             "host=slcan:/dev/ttyACM0")
        if role not in ROLES:
            raise ValueError(f"node bus {item!r}: {role!r} is not a node ({', '.join(ROLES)})")
        if role in out:
            raise ValueError(f"node bus {item!r}: {role} is given a bus twice")
        if interface in ("virtual", "config"):
            raise ValueError(f"node bus {item!r}: a node on its own bus needs a real "
                             f"interface ({interface} does not name one)")
        out[role] = (interface, channel)
    return out

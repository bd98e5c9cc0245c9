"""What one run is asked to do: the scenario's overrides, the bus, the supervision.

The one place these settings and their defaults are written. The command line
(``ionspark run``, ``ionspark plant`` ...) fills a :class:`RunOptions` from its
flags, the Python API (``ionspark.run_experiment``) from keywords, and a node
started as its own process gets them back as flags (:func:`ionspark.lab.spawn.node_argv`).
``None`` means "the scenario's value" (or the interface's default).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

#: The scenario a run plays when none is named.
DEFAULT_SCENARIO = "water-injection"
#: The nodes of a run, in start order (the plant last: it waits for the others).
ROLES = ("recorder", "testcell", "host", "ecu", "plant")
#: How nodes run on a real interface (``spawn``).
SPAWN_MODES = ("fork", "exec", "threads")
#: Nodes ``restart`` may start again (a new plant would be a new experiment).
RESTARTABLE = ("ecu", "host", "testcell", "recorder")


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
    # the bus
    interface: str | None = None  # python-can interface; None: the in-process virtual bus
    channel: str | None = None
    classic: bool = False  # 8-byte classic CAN instead of CAN FD
    bitrate: int | None = None
    data_bitrate: int | None = None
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

    @classmethod
    def from_namespace(cls, ns) -> RunOptions:
        """The options an ``RunOptions`` (or any object) carries; the rest default."""
        return cls(**{f.name: getattr(ns, f.name) for f in fields(cls) if hasattr(ns, f.name)})

    @classmethod
    def of(cls, scenario: str | None = None, **overrides) -> RunOptions:
        """``RunOptions(scenario, **overrides)`` that names an unknown keyword in one line."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise TypeError(f"unknown run option(s) {', '.join(unknown)}; "
                            f"known: {', '.join(sorted(known))}")
        return cls(scenario=scenario, **overrides)

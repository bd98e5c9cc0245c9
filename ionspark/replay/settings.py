"""Which node a replay builds: the run's settings, found next to its log, with overrides.

A run's output directory has ``summary.json`` next to ``can.log``; its ``settings``
(:func:`ionspark.lab.summary.run_settings`) are what the run's nodes
were built from. An older summary has only the scenario and the pace; without a
summary there is only the scenario's. What the log itself says wins where it says
it (classic or FD buffers, the cylinders), then the caller's overrides. The node
is built by :func:`ionspark.lab.nodes.make_node`, as in a run.

A setting of the replayed node that differs from the recording's (another
estimator, controller or gain) makes the replay a what-if: ``what_if`` lists them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace

from ionspark.lab.config import load_run
from ionspark.lab.options import NODE_SETTINGS, RunOptions
from ionspark.replay.logs import LogFrames, ReplayError

#: The nodes a log can be replayed into (the ones that answer the plant's frames).
REPLAY_NODES = ("host", "ecu")
#: The settings of each node's config whose change makes a replay a what-if.
WHAT_IF_KEYS = {"host": ("estimator", "controller", "gain", "trim_calibration", "feedback",
                         "fallback", "fallback_after_cycles"),
                "ecu": ("base_map", "base_offset_deg", "correction_min_deg",
                        "correction_max_deg", "spark_min_deg", "spark_max_deg",
                        "rate_limit_deg", "watchdog_cycles")}


@dataclass
class NodeSetup:
    """The replayed node's role, the scenario and configs it is built from, and how
    they were found (``source``, ``notes``: one line each)."""

    role: str
    sc: object
    configs: dict
    classic: bool
    options: RunOptions
    source: str
    notes: list[str] = field(default_factory=list)
    what_if: dict[str, list] = field(default_factory=dict)  # setting -> [recorded, replayed]

    def make(self):
        """A new node of ``role``, as :func:`~ionspark.lab.nodes.make_node` builds a run's."""
        from ionspark.lab.nodes import make_node

        return make_node(self.role, self.sc, self.configs, self.classic, None, "replay", ())


def _recorded_options(log: LogFrames, notes: list[str]) -> tuple[RunOptions, str]:
    path = log.path.parent / "summary.json"
    if not path.is_file():
        notes.append(f"no summary.json next to {log.path.name}: the node is built from the "
                     f"scenario's settings (give --scenario, --controller, --gain ... as the "
                     f"run had them)")
        return RunOptions(), "defaults"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        notes.append(f"{path} unreadable ({exc}): the node is built from the scenario's "
                     f"settings")
        return RunOptions(), "defaults"
    settings = summary.get("settings") if isinstance(summary, dict) else None
    if isinstance(settings, dict):
        known = {f.name for f in fields(RunOptions)}
        return RunOptions(**{k: settings[k] for k in NODE_SETTINGS
                             if k in settings and k in known}), "summary.json"
    if isinstance(summary, dict) and isinstance(summary.get("scenario"), str):
        notes.append(f"{path} names only scenario {summary['scenario']!r} and its pace (an "
                     f"older run): a --controller, --gain, --cylinders ... the run overrode "
                     f"must be given again")
        return RunOptions(scenario=summary["scenario"], pace=summary.get("pace")), \
            "summary.json (scenario only)"
    notes.append(f"{path} is not a run's summary: the node is built from the scenario's "
                 f"settings")
    return RunOptions(), "defaults"


def _from_log(log: LogFrames) -> dict:
    """What the frames say of the run: classic or FD buffers, the cylinders."""
    from dbc import load_contract

    contract = load_contract(None)
    ion = {spec.message.frame_id: spec.classic for spec in contract.buffers
           if spec.kind == "ion"}
    engine = contract.message("EngineState")
    classic, cylinders, pressure = set(), set(), set()
    pressure_ids = {spec.message.frame_id for spec in contract.buffers
                    if spec.kind == "pressure"}
    for msg in log.frames:
        i = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            continue
        if i in ion:
            classic.add(ion[i])
        elif i == engine.frame_id and len(msg.data) == engine.length:
            try:
                cylinders.add(int(engine.decode(bytes(msg.data), decode_choices=False)
                                  ["Cylinder"]))
            except Exception:  # noqa: BLE001, S112 - a garbled frame says nothing
                continue
        if i in pressure_ids and len(msg.data) > 0:
            spec = contract.buffer_for_id(i)
            try:
                pressure.add(int(spec.codec.header(bytes(msg.data))[1]))
            except Exception:  # noqa: BLE001, S112 - counted by the node, not here
                continue
    out: dict = {}
    if len(classic) == 1:
        out["classic"] = classic.pop()
    if cylinders and cylinders == set(range(1, max(cylinders) + 1)):
        out["cylinders"] = max(cylinders)
        if pressure and pressure != cylinders:
            out["pressure_cylinders"] = ",".join(str(c) for c in sorted(pressure))
    return out


def _build(opts: RunOptions, role: str, estimator: str | None):
    sc, configs = load_run(opts)
    if estimator is not None and role == "host":
        host = replace(configs["host"], estimator=estimator)
        host.validate()  # an unknown name: one line listing the known ones
        configs = {**configs, "host": host}
    return sc, configs


def node_setup(log: LogFrames, role: str = "host", overrides: dict | None = None,
               estimator: str | None = None) -> NodeSetup:
    """The node ``role`` for replaying ``log``: the recording's settings
    (summary.json, the log), then ``overrides`` (fields of
    :data:`~ionspark.lab.options.NODE_SETTINGS`; None: keep) and ``estimator``
    (the host's). A ``ReplayError``/``LaunchError`` (one line) if it cannot be built."""
    if role not in REPLAY_NODES:
        raise ReplayError(f"cannot replay into {role!r}: the nodes are "
                          f"{', '.join(REPLAY_NODES)}")
    if estimator is not None and role != "host":
        raise ReplayError(f"--estimator is the host's; the {role} has none")
    notes: list[str] = []
    recorded, source = _recorded_options(log, notes)
    seen = _from_log(log)
    for key, value in seen.items():  # the log is the run's own word
        if getattr(recorded, key) is None or key == "classic":
            setattr(recorded, key, value)
    unknown = sorted(set(overrides or {}) - set(NODE_SETTINGS))
    if unknown:
        raise ReplayError(f"unknown setting(s) {', '.join(unknown)} (known: "
                          f"{', '.join(NODE_SETTINGS)})")
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    if "classic" in given and "classic" in seen and given["classic"] != seen["classic"]:
        notes.append(f"the log's buffers are {'classic' if seen['classic'] else 'CAN FD'}; "
                     f"the node is built {'classic' if given['classic'] else 'CAN FD'} as asked")
    wanted = replace(recorded, **given)
    sc, configs = _build(wanted, role, estimator)
    what_if: dict[str, list] = {}
    if given or estimator is not None:
        try:
            _, before = _build(recorded, role, None)
        except ValueError as exc:  # the recording's own settings no longer load
            notes.append(f"the recording's settings do not load ({exc}): no what-if "
                         f"comparison of settings")
        else:
            for key in WHAT_IF_KEYS[role]:
                a, b = getattr(before[role], key, None), getattr(configs[role], key, None)
                if a != b:
                    what_if[key] = [a, b]
    return NodeSetup(role, sc, configs, bool(wanted.classic), wanted, source, notes, what_if)

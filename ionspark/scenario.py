"""Scenario files: a validated TOML description of one experiment.

    description = "..."
    cycles = 750            # engine cycles (each monitored cylinder fires once per cycle)
    pace = "lockstep"       # or "realtime"
    seed = 0
    [testcell]              # initial state the test cell commands (CellState)
    [plant] [ecu] [host]    # node settings (their config dataclasses)
    [[timeline]]            # steps: cycle = N plus the fields that change (Step)

Every section is checked against the dataclass that defines its defaults (the
one config schema): an unknown key or a value of the wrong type is a one-line
``ScenarioError`` naming the file, the section and the key. The shipped
scenarios live in ``ionspark/scenarios``.
"""

from __future__ import annotations

import math
import tomllib
import types
import typing
from dataclasses import MISSING, dataclass, fields
from importlib import resources
from pathlib import Path


@dataclass(frozen=True)
class CellState:
    """What the test cell commands (the scenario's initial values and each step)."""

    controller: bool = False
    ppp_ref_deg: float = 16.0
    water: float = 0.0
    rpm: float = 1500.0
    map_kpa: float = 55.0
    feedback: str = "ion"

    def validate(self) -> None:
        """What the test cell can command, in the scenario's own keys (ValueError
        naming the key). The ranges are those of the DBC's signals; whether the
        engine model covers a speed and load is the plant's to say."""
        sources = _choices("TestCellCommand", "FeedbackSource")
        if self.feedback not in sources:
            raise ValueError(f"feedback {self.feedback!r} is not one of {', '.join(sources)}")
        for key, value, lo, hi in (
                ("water", self.water, 0.0, 1.0),
                ("ppp_ref_deg", self.ppp_ref_deg, *_range("TestCellCommand", "PppReference")),
                ("rpm", self.rpm, *_range("TestCellOperatingPoint", "SpeedDemand")),
                ("map_kpa", self.map_kpa,
                 *_range("TestCellOperatingPoint", "ManifoldPressureDemand"))):
            if not lo <= value <= hi:  # also False for NaN
                raise ValueError(f"{key} = {value!r} is outside {lo:g}..{hi:g}")


def _range(message: str, signal: str) -> tuple[float, float]:
    from dbc import load_contract

    return load_contract(None).signal_range(message, signal)


def _choices(message: str, signal: str) -> list[str]:
    from dbc import load_contract

    sig = load_contract(None).message(message).get_signal_by_name(signal)
    return [str(v) for v in sig.choices.values()]


@dataclass(frozen=True)
class Step:
    """A timeline entry: from ``cycle`` on, the given fields change."""

    cycle: int
    controller: bool | None = None
    ppp_ref_deg: float | None = None
    water: float | None = None
    rpm: float | None = None
    map_kpa: float | None = None
    feedback: str | None = None

    def apply(self, state: CellState) -> CellState:
        changes = {f.name: getattr(self, f.name) for f in fields(CellState)
                   if getattr(self, f.name) is not None}
        return CellState(**{**state.__dict__, **changes})


TOP_LEVEL = {"description": str, "cycles": int, "pace": str, "seed": int}
PACES = ("lockstep", "realtime")


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message is one line."""


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    cycles: int
    pace: str
    seed: int
    testcell: CellState
    timeline: tuple[Step, ...]
    sections: dict  # section name -> validated config instance
    #: where it was read, for messages: "scenario file path/x.toml" or "scenario NAME"
    where: str = ""


def shipped() -> list[str]:
    files = resources.files("ionspark").joinpath("scenarios")
    return sorted(p.name.removesuffix(".toml") for p in files.iterdir()
                  if p.name.endswith(".toml"))


def _read(name_or_path: str) -> tuple[str, str, dict]:
    """(name, where it is for messages, its TOML) of a shipped scenario or a file."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ScenarioError(f"scenario file {name_or_path} does not exist")
        try:
            text, name = path.read_text(encoding="utf-8"), path.stem
            where = f"scenario file {name_or_path}"
        except (OSError, UnicodeDecodeError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            raise ScenarioError(f"scenario file {name_or_path}: cannot read it ({why})") from None
    else:
        res = resources.files("ionspark").joinpath("scenarios", f"{name_or_path}.toml")
        if not res.is_file():
            raise ScenarioError(f"unknown scenario {name_or_path!r} "
                                f"(shipped: {', '.join(shipped())}; or give a .toml file)")
        text, name = res.read_text(), name_or_path
        where = f"scenario {name}"
    try:
        return name, where, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML ({exc})") from None


def _types(cls) -> dict[str, tuple[type, ...]]:
    hints = typing.get_type_hints(cls)
    out = {}
    for f in fields(cls):
        t = hints[f.name]
        args = typing.get_args(t) if isinstance(t, types.UnionType) else (t,)
        allowed = tuple(a for a in args if a is not type(None))
        if float in allowed:
            allowed += (int,)
        out[f.name] = allowed
    return out


def build(cls, values: dict, where: str):
    """An instance of dataclass ``cls`` from ``values``, every key and type checked."""
    if not isinstance(values, dict):
        raise ScenarioError(f"{where}: expected a table, got {type(values).__name__}")
    allowed = _types(cls)
    for key, value in values.items():
        if key not in allowed:
            raise ScenarioError(f"{where}: unknown key {key!r} "
                                f"(known: {', '.join(sorted(allowed))})")
        ok = isinstance(value, allowed[key]) and not (
            isinstance(value, bool) and bool not in allowed[key])
        if not ok:
            names = "/".join(t.__name__ for t in allowed[key])
            raise ScenarioError(f"{where}: {key} = {value!r} should be {names}")
        # two rules for every section, so no config can forget them: numbers are
        # finite, and a duration (a key ending in _s) is positive
        if isinstance(value, float) and not math.isfinite(value):
            raise ScenarioError(f"{where}: {key} = {value!r} is not a finite number")
        if key.endswith("_s") and isinstance(value, int | float) and not value > 0:
            raise ScenarioError(f"{where}: {key} = {value!r} must be positive (a duration, s)")
    required = [f.name for f in fields(cls)
                if f.default is MISSING and f.default_factory is MISSING and f.name not in values]
    if required:
        raise ScenarioError(f"{where}: missing {', '.join(required)}")
    try:
        obj = cls(**values)
        if hasattr(obj, "validate"):
            obj.validate()
    except ValueError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    return obj


def states_after_steps(initial: CellState, timeline) -> list[tuple[int, CellState]]:
    """(index in ``timeline``, the test cell's state after that step), in the order
    the steps take effect (by cycle; a tie in file order)."""
    out, state = [], initial
    for i, step in sorted(enumerate(timeline), key=lambda e: e[1].cycle):
        state = step.apply(state)
        out.append((i, state))
    return out


def load_scenario(name_or_path: str, section_types: dict[str, type],
                  overrides: dict | None = None,
                  reserved: dict[str, dict[str, str]] | None = None) -> Scenario:
    """Read and validate a scenario; ``overrides`` (cycles, seed, pace, and
    ``section.key`` entries such as ``host.gain``) win over the file.
    ``reserved`` names section keys that the file must not set because another
    key is their one place (``{"plant": {"rpm": "[testcell] rpm"}}``)."""
    name, where, data = _read(name_or_path)
    for section, keys in (reserved or {}).items():
        for key, its_place in keys.items():
            if isinstance(data.get(section), dict) and key in data[section]:
                raise ScenarioError(f"{where}: [{section}] {key} is set by {its_place}, "
                                    f"not here")
    data = dict(data)
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        if "." in key:
            section, field = key.split(".", 1)
            data.setdefault(section, {})
            data[section] = {**data[section], field: value}
        else:
            data[key] = value
    known = set(TOP_LEVEL) | set(section_types) | {"testcell", "timeline"}
    for key in data:
        if key not in known:
            raise ScenarioError(f"{where}: unknown key {key!r} "
                                f"(known: {', '.join(sorted(known))})")
    for key, typ in TOP_LEVEL.items():
        if key in data and (not isinstance(data[key], typ) or isinstance(data[key], bool)):
            raise ScenarioError(f"{where}: {key} = {data[key]!r} should be "
                                f"{typ.__name__}")
    pace = data.get("pace", "lockstep")
    if pace not in PACES:
        raise ScenarioError(f"{where}: pace {pace!r} is not one of {', '.join(PACES)}")
    cycles = data.get("cycles", 200)
    if not 1 <= cycles <= 1_000_000:
        raise ScenarioError(f"{where}: cycles must be within 1..1000000")
    if data.get("seed", 0) < 0:
        raise ScenarioError(f"{where}: seed = {data['seed']} is negative "
                            f"(a seed is 0 or more)")
    timeline_raw = data.get("timeline", [])
    if not isinstance(timeline_raw, list):
        raise ScenarioError(f"{where}: timeline must be an array of tables")
    timeline = tuple(build(Step, step, f"{where}: timeline[{i}]")
                     for i, step in enumerate(timeline_raw))
    shortened = (overrides or {}).get("cycles") is not None
    for i, step in enumerate(timeline):
        if step.cycle < 0 or (step.cycle >= cycles and not shortened):
            raise ScenarioError(f"{where}: timeline[{i}] cycle {step.cycle} is outside "
                                f"0..{cycles - 1}")
    testcell = build(CellState, data.get("testcell", {}), f"{where}: [testcell]")
    for i, state in states_after_steps(testcell, timeline):
        try:
            state.validate()
        except ValueError as exc:
            raise ScenarioError(f"{where}: timeline[{i}] (cycle "
                                f"{timeline[i].cycle}): {exc}") from None
    # A run shortened on the command line simply ends before its later steps.
    timeline = tuple(step for step in timeline if step.cycle < cycles)
    sections = {sec: build(cls, data.get(sec, {}), f"{where}: [{sec}]")
                for sec, cls in section_types.items()}
    return Scenario(
        name=name,
        description=data.get("description", ""),
        cycles=cycles,
        pace=pace,
        seed=data.get("seed", 0),
        testcell=testcell,
        timeline=timeline,
        sections=sections,
        where=where,
    )

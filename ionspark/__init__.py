"""ionspark: closed-loop ion-sense spark-advance control over CAN (after Eriksson 1999).

The Python API (:mod:`ionspark.api`) is here at the top: ``ionspark.run_experiment``,
``ionspark.simulate_cycle``, ``ionspark.estimate``, ``ionspark.study_range`` ...
(``dir(ionspark)`` lists them). They are imported on first use, so that
``import ionspark`` and ``ionspark --help`` load no numerics.
"""

from importlib import metadata as _metadata
from typing import TYPE_CHECKING as _TYPE_CHECKING

try:
    __version__ = _metadata.version("ionspark")
except _metadata.PackageNotFoundError:  # a source tree on sys.path, not installed
    __version__ = "0+unknown"

if _TYPE_CHECKING:  # for type checkers and editors; at run time __getattr__ loads them
    from ionspark.api import (
        IncompleteRun,
        LaunchError,
        LoopWarning,
        ReplayResult,
        Result,
        ScenarioError,
        SimulatedCycle,
        estimate,
        estimator_names,
        replay_log,
        run_experiment,
        scenario_names,
        simulate_cycle,
        study_descriptors,
        study_efficiency,
        study_range,
    )

__all__ = [
    "IncompleteRun",
    "LaunchError",
    "LoopWarning",
    "ReplayResult",
    "Result",
    "ScenarioError",
    "SimulatedCycle",
    "estimate",
    "estimator_names",
    "replay_log",
    "run_experiment",
    "scenario_names",
    "simulate_cycle",
    "study_descriptors",
    "study_efficiency",
    "study_range",
]


def __getattr__(name: str):
    """The API's names, from :mod:`ionspark.api` on first use (PEP 562)."""
    if name in __all__:
        from ionspark import api

        value = getattr(api, name)
        globals()[name] = value  # the next lookup is an ordinary attribute
        return value
    # AttributeError also lets ``from ionspark import lab`` go on to import the submodule
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

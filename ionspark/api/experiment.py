"""A closed-loop experiment from Python: :func:`run_experiment` and its :class:`Result`.

The same code path as ``ionspark run``: the keywords fill a
:class:`~ionspark.lab.options.RunOptions` and :func:`ionspark.lab.experiment.run`
plays the scenario, so a run from here and one from the command line with the same
options write the same ``cycles.csv``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import cached_property
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ionspark.api._keywords import settings_of
from ionspark.jsonable import jsonable
from ionspark.lab.errors import LaunchError
from ionspark.lab.options import DEFAULT_SCENARIO, RunOptions, parse_restart

if TYPE_CHECKING:  # annotations only: numpy is imported when the table is read
    import numpy as np


class LoopWarning(UserWarning):
    """The run finished, but its closed loop did not do its job on some cylinder
    (it did not close, or it fell back to pressure feedback): the lines
    ``ionspark run`` prints as ``warning: ...``."""


class IncompleteRun(LaunchError):
    """A run that did not do its whole job (its summary says ``complete: false``).

    ``result`` is the partial :class:`Result` (what the recorder kept is in its
    ``out_dir``); the message says what is missing."""

    def __init__(self, message: str, result: Result) -> None:
        super().__init__(message)
        self.result = result


@dataclass(frozen=True, eq=False)
class Result:
    """What one run left: its summary and the paths of its files.

    Attributes
    ----------
    summary : dict
        What ``summary.json`` holds (JSON's types: a figure that has no value is
        None): ``cycles``, ``complete``, ``deadline_misses``,
        ``host_latency_ms_p50``/``_p99`` (ms), ``loop_health`` per cylinder, ``nodes`` ...
    out_dir : pathlib.Path
        The output directory (absolute).
    cycles_csv : pathlib.Path
        The per-cylinder-cycle table, one row per cylinder-cycle.
    log_path : pathlib.Path
        The CAN log (candump -L text).
    complete : bool
        Whether the run did its whole job.
    problem : str or None
        Why not, in one line (None when complete).
    loop_warnings : tuple of str
        The loop-health warnings of the run (also issued as :class:`LoopWarning`).
    figures : tuple of pathlib.Path
        The figures the run wrote (``experiment.png``; none with ``plots=False``).
    """

    summary: dict = field(repr=False)
    out_dir: Path
    cycles_csv: Path = field(repr=False)
    log_path: Path = field(repr=False)
    complete: bool
    problem: str | None
    loop_warnings: tuple[str, ...] = field(default=(), repr=False)
    figures: tuple[Path, ...] = field(default=(), repr=False)

    @cached_property
    def cycles(self) -> dict[str, np.ndarray]:
        """The columns of ``cycles.csv`` by name, read once.

        Numeric columns are float arrays (an empty cell is NaN: e.g. ``ppp_est_deg``
        of a cycle without an estimate); text columns (``estimate_status``,
        ``ecu_status``, ``loop_state``) are str arrays. Angles are deg (spark advance
        BTDC, PPP and MFB50 ATDC), ``torque_nm`` N m, ``imep_bar`` bar, ``map_kpa``
        kPa. A table without rows gives an empty dict."""
        import numpy as np

        from ionspark.results.analysis import read_cycles

        if not self.cycles_csv.is_file():
            return {}
        return {k: (v if v.dtype.kind == "f" else np.asarray(v, dtype=str))
                for k, v in read_cycles(self.cycles_csv).items()}


def scenario_names() -> list[str]:
    """The names of the shipped scenarios (``ionspark/scenarios/*.toml``).

    Returns
    -------
    list of str
        Names :func:`run_experiment` takes, e.g. ``"controller-on"``.
    """
    from ionspark.scenario import shipped

    return shipped()


def run_experiment(scenario: str | PathLike[str] | None = DEFAULT_SCENARIO, *,
                   check: bool = True, plots: bool = True, quiet: bool = True,
                   **overrides: Any) -> Result:
    """Run a closed-loop experiment: plant, ECU, host, test cell and recorder on CAN.

    Parameters
    ----------
    scenario : str or path-like, default "water-injection"
        A shipped scenario's name (:func:`scenario_names`) or a ``.toml`` file
        (``examples/scenario_template.toml`` shows every key).
    check : bool, default True
        Raise :class:`IncompleteRun` when the run did not do its whole job; with
        False, return the :class:`Result` with ``complete`` False and ``problem`` set.
    plots : bool, default True
        Write ``experiment.png`` into the output directory.
    quiet : bool, default True
        No progress line on stderr (False: the line ``ionspark run`` shows).
    **overrides
        Fields of :class:`~ionspark.lab.options.RunOptions`, the flags of
        ``ionspark run`` with ``_`` for ``-``: ``cycles``, ``rpm``, ``seed``, ``pace``
        ("lockstep" or "realtime"), ``controller``, ``gain``, ``cylinders``,
        ``firing_order`` ("1-3-4-2"), ``pressure_cylinders`` ("all", "1,5"),
        ``trim_calibration``, ``out`` (the output directory; default
        ``out/<scenario>`` under the working directory, as the command line),
        ``interface`` (python-can's; default its in-process virtual bus),
        ``channel``, ``classic``, ``bitrate``, ``data_bitrate``, ``timeout`` (s),
        ``spawn``, ``status``, ``status_period`` (s), ``keep_going``, ``restart``
        (node names), ``restart_delay`` (s). None means the scenario's value.

    Returns
    -------
    Result
        The summary and the paths of ``cycles.csv``, ``can.log`` and the figures.

    Raises
    ------
    TypeError
        An unknown keyword (the message names it and the known ones).
    LaunchError
        A run that cannot start: a bad scenario, override, bus or option (a
        ``ValueError``; a scenario's own error is a ``ScenarioError``'s message).
    IncompleteRun
        With ``check=True``, a run that did not do its whole job; ``.result`` holds
        the partial result.

    Warns
    -----
    LoopWarning
        For each loop-health warning: the loop did not close, or fell back to the
        pressure, on some cylinder (even when the run is complete).

    Examples
    --------
    >>> import ionspark
    >>> r = ionspark.run_experiment("controller-on", cycles=100, seed=1,
    ...                             out="out/demo", plots=False)  # doctest: +SKIP
    >>> r.summary["cycles"], r.cycles["ppp_est_deg"][-5:]  # doctest: +SKIP
    """
    if "no_plots" in overrides:  # one spelling for one thing
        raise TypeError("run_experiment: give plots=False, not no_plots=True")
    options = settings_of(RunOptions, {"quiet": quiet, "no_plots": not plots, **overrides},
                          "run_experiment")
    if options.get("restart") is not None:
        try:
            options["restart"] = parse_restart(options["restart"])
        except ValueError as exc:
            raise LaunchError(f"restart {exc}") from None
    opts = RunOptions(scenario=None if scenario is None else str(scenario), **options)

    from ionspark.lab.experiment import incomplete_reason, run
    from ionspark.results.loop_report import warnings as loop_warnings

    summary, out_dir = run(opts)
    summary = jsonable(summary)  # what summary.json holds: JSON's types, None for NaN
    said = tuple(loop_warnings(summary.get("loop_health", {})))
    for text in said:
        warnings.warn(text, LoopWarning, stacklevel=2)
    figure = out_dir / "experiment.png"
    result = Result(
        summary=summary, out_dir=out_dir, cycles_csv=out_dir / "cycles.csv",
        log_path=out_dir / "can.log", complete=bool(summary["complete"]),
        problem=None if summary["complete"] else incomplete_reason(summary),
        loop_warnings=said,
        # run() removes an older figure first and writes one with plots on and rows to plot
        figures=(figure,) if figure.is_file() else ())
    if check and not result.complete:
        raise IncompleteRun(f"run incomplete ({result.problem}); partial results in "
                            f"{out_dir}", result)
    return result

"""The offline studies from Python: thin wrappers over :mod:`ionspark.studies` taking
their settings dataclasses' field names as keywords (the ``ionspark study KIND``
commands' work, without the printing)."""

from __future__ import annotations

import numbers
from collections.abc import Callable
from os import PathLike
from typing import Any

from ionspark.api._keywords import settings_of
from ionspark.studies.settings import (
    DEFAULT_CCV_ORDER,
    DEFAULT_POINTS,
    RangeConfig,
    StudyConfig,
)

Progress = Callable[[str], None]


def _jobs(jobs: int | None) -> int:
    if jobs is None:
        from ionspark.studies.pool import default_jobs

        return default_jobs()
    if isinstance(jobs, bool) or not isinstance(jobs, numbers.Integral) or jobs < 1:
        raise ValueError(f"jobs must be a whole number of at least 1, not {jobs!r}")
    return int(jobs)


def study_efficiency(*, progress: Progress | None = None, **settings: Any) -> dict:
    """What the closed loop is worth in work: losses against MBT under disturbances.

    Parameters
    ----------
    progress : callable, optional
        Called with one line per finished disturbance.
    **settings
        Fields of :class:`ionspark.studies.settings.StudyConfig`: ``controller``
        (default "scheduled"), ``gain`` (0.1), ``ppp_ref_deg`` (deg ATDC, or
        "calibrated"; default the nominal MBT PPP), ``rpm`` (1500), ``map_kpa``
        (55), ``preset`` ("saab"), ``cycles`` (500, averaged after ``warmup``,
        100), ``seed`` (0), and the grid's levels ``water`` ((0, 1)),
        ``burn_scale`` ((0.85, 1, 1.15)) and ``c1_scale`` ((0.5, 1, 2)).

    Returns
    -------
    dict
        What ``ionspark study efficiency --json`` prints: ``closed_loop_loss_pct``,
        ``open_loop_loss_pct`` (means over the grid, % of the MBT work), their
        maxima, ``means_by`` factor, ``rows`` (one per disturbance), the reference.

    Raises
    ------
    TypeError
        An unknown setting.
    ValueError
        A setting the study cannot run (the study's own message).

    Examples
    --------
    >>> import ionspark
    >>> res = ionspark.study_efficiency(water=[0.0], burn_scale=[1.0], c1_scale=[1.0],
    ...                                 cycles=100, warmup=20)  # doctest: +SKIP
    >>> res["closed_loop_loss_pct"]  # doctest: +SKIP
    """
    from ionspark.studies.efficiency import check_config, efficiency

    cfg = StudyConfig(**settings_of(StudyConfig, settings, "study_efficiency"))
    check_config(cfg)
    return efficiency(cfg, progress)


def study_range(*, jobs: int | None = None, out: str | PathLike[str] | None = None,
                progress: Progress | None = None, **settings: Any) -> dict:
    """The closed loop over the operating range: a controller-on run per grid point.

    Parameters
    ----------
    jobs : int, optional
        Worker processes (default: every CPU this process may use).
    out : str or path-like, optional
        Keep each point's recording in ``out/<rpm>rpm-<map>kpa/`` (default: a
        temporary directory, removed).
    progress : callable, optional
        Called with one line per finished point.
    **settings
        Fields of :class:`ionspark.studies.settings.RangeConfig`: ``rpm`` and
        ``map_kpa`` (the grid's speeds, rpm, and manifold pressures, kPa),
        ``cycles`` (per point, default 600), ``loop_on_cycle`` (50),
        ``window_cycles`` (400), ``base_offset_deg`` (-6), ``seed`` (0),
        ``cylinders`` (1).

    Returns
    -------
    dict
        What ``ionspark study range --json`` prints: ``rows`` (one per point, with
        its ``verdict``), ``counts`` of the verdicts, ``defects``, ``protocol``.

    Raises
    ------
    TypeError
        An unknown setting.
    ValueError
        A setting the study cannot run (a ``RangeStudyError``).

    Examples
    --------
    >>> import ionspark
    >>> res = ionspark.study_range(rpm=[1500], map_kpa=[55], cycles=200,
    ...                            window_cycles=100, jobs=1)  # doctest: +SKIP
    >>> res["rows"][0]["verdict"]  # doctest: +SKIP
    """
    from ionspark.studies.range_study import range_study

    cfg = RangeConfig(**settings_of(RangeConfig, settings, "study_range"))
    cfg.validate()  # before the jobs are counted: the grid's error first, as the CLI
    return range_study(cfg, _jobs(jobs), out=out, progress=progress)


def study_descriptors(points: int = DEFAULT_POINTS, *, jobs: int | None = None,
                      progress: Progress | None = None,
                      ccv_order: int = DEFAULT_CCV_ORDER) -> dict:
    """Optimal spark and the combustion descriptors at MBT (Publ. 7 Sec. 6-9).

    Parameters
    ----------
    points : int, default 31
        Grid points per parameter range (2 to 401).
    jobs : int, optional
        Worker processes (default: every CPU this process may use).
    progress : callable, optional
        Called with one line per finished task.
    ccv_order : int, default 9
        Gauss-Hermite nodes per burn angle for the CCV shift (3 to 21).

    Returns
    -------
    dict
        What ``ionspark study descriptors --json`` prints: ``nominal_mbt``, ``rows``
        (Table 4), ``figures``, ``loss_at_ppp14``, ``ccv_shift``, ``ambiguity``,
        ``gains``.

    Raises
    ------
    ValueError
        ``points``, ``ccv_order`` or ``jobs`` out of range.

    Examples
    --------
    >>> import ionspark
    >>> res = ionspark.study_descriptors(points=5, jobs=2)  # doctest: +SKIP
    >>> res["nominal_mbt"]["ppp_deg"]  # doctest: +SKIP
    """
    from ionspark.studies.optimal_spark import descriptors_study

    for name, value in (("points", points), ("ccv_order", ccv_order)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ValueError(f"{name} must be a whole number, not {value!r}")
    return descriptors_study(int(points), _jobs(jobs), progress=progress,
                             ccv_order=int(ccv_order))

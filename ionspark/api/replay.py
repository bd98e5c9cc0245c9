"""Replaying a recorded CAN log into one node from Python: :func:`replay_log`.

The same code path as ``ionspark replay``: :func:`ionspark.replay.session.run_replay`
reads the log, builds the node as the run built it and compares its answers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

from ionspark.api._keywords import settings_of
from ionspark.lab.options import RunOptions


@dataclass(frozen=True, eq=False)
class ReplayResult:
    """What one replay gave.

    Attributes
    ----------
    summary : dict
        What ``replay.json`` holds: ``messages`` (per compared message: recorded,
        replayed and identical frames), ``identical_frames``, ``all_identical``,
        ``cycles_compared``, ``differences`` (per value: max |diff|, mean, RMS, in
        deg; ``status_changed``), ``what_if``, ``notes``, ``cycles_per_s`` ...
    rows : tuple of dict
        The per-cycle table (``replay.csv``): ``cycle``, ``cylinder``,
        ``recorded_<value>``, ``replayed_<value>``, ``<value>_diff_deg``, the
        statuses, ``ppp_true_deg`` (NaN where the log has no truth) and ``identical``.
    files : dict of str to pathlib.Path
        The files written (``frames``, ``table``, ``figure``, ``summary``); empty
        without ``out``.
    """

    summary: dict = field(repr=False)
    rows: tuple[dict, ...] = field(repr=False)
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def identical(self) -> bool:
        """Every compared frame of the replay is bit for bit the recorded one."""
        return bool(self.summary["all_identical"])


def replay_log(log: str | PathLike[str], *, node: str = "host", estimator: str | None = None,
               out: str | PathLike[str] | None = None, onto_bus: bool = False,
               interface: str | None = None, channel: str | None = None,
               log_format: str = "log", plots: bool = True, **settings: Any) -> ReplayResult:
    """Replay a recorded CAN log into the host (or the ECU) and compare its answers.

    Parameters
    ----------
    log : str or path-like
        A log python-can reads (``.log`` candump -L, ``.asc``, ``.blf``, ``.mf4``,
        ``.trc``, ``.csv``); a run's ``summary.json`` beside it gives the run's settings.
    node : {"host", "ecu"}
        The node to replay into.
    estimator : str, optional
        The host's PPP estimator (a what-if when it is not the recording's).
    out : str or path-like, optional
        A directory for ``replayed.<log_format>``, ``replay.csv``, ``replay.json``
        and (``plots``) ``replay.png``.
    onto_bus : bool, default False
        Play the log onto ``interface``/``channel`` with its recorded timing (the
        node answering live) instead of off-line on the log's clock.
    **settings
        The run's settings to override (:data:`~ionspark.lab.options.NODE_SETTINGS`):
        ``scenario``, ``pace``, ``cylinders``, ``classic``, ``controller``, ``gain`` ...

    Raises
    ------
    TypeError
        An unknown keyword.
    ValueError
        Nothing could be replayed, or a bad setting (one line: a ``ReplayError``,
        ``LaunchError``).

    Examples
    --------
    >>> r = ionspark.replay_log("out/demo/can.log", estimator="lsq2")  # doctest: +SKIP
    >>> r.summary["differences"]["ppp_est_deg"]["rms_diff"]  # doctest: +SKIP
    """
    from ionspark.lab.options import NODE_SETTINGS
    from ionspark.replay.session import run_replay

    unknown = sorted(set(settings) - set(NODE_SETTINGS))
    if unknown:
        raise TypeError(f"replay_log: unknown keyword argument(s) {', '.join(unknown)}; "
                        f"known: {', '.join(sorted(NODE_SETTINGS))}")
    overrides = settings_of(RunOptions, settings, "replay_log")
    opener = None
    if onto_bus:
        from ionspark.lab.buses import bus_config, open_bus

        opts = RunOptions(interface=interface, channel=channel,
                          classic=bool(settings.get("classic")))
        cfg = bus_config(opts)

        def opener():
            return open_bus(opts, cfg)

    elif interface is not None or channel is not None:
        raise TypeError("replay_log: interface and channel are for onto_bus=True")
    r = run_replay(log, node, overrides=overrides, estimator=estimator, open_bus=opener,
                   out_dir=None if out is None else Path(out), log_format=log_format,
                   plots=plots)
    return ReplayResult(r.summary, tuple(r.rows), dict(r.files))

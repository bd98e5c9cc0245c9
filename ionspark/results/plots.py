"""Experiment figures in the style of the thesis (Publ. 2 Fig. 4, Publ. 5 Figs. 14-16).

From ``cycles.csv`` alone, one column of panels per cylinder present (a grid
of up to four columns, in blocks of rows beyond four cylinders): PPP
reference (dash-dot), true PPP (solid) and estimated PPP (dashed), both
through the first-order LP filter of Publ. 5 Sec. 6.2; the spark advance; the
brake torque through the zero-phase 3rd-order Butterworth filter (cut-off
0.3) used for Fig. 16. The panels of one quantity share their scale, so the
cylinders compare at a glance.

Shaded: controller off (grey), water on (blue), and the stretches where the
loop had no usable ion estimate: the host's ``holding`` (orange: the
correction held, the map runs on) and ``pressure_fallback`` (purple: the
pressure fed back instead), from cycles.csv's ``loop_state``; a table without
that column gets the same rule from ``estimate_status``. A misfired cycle
has no torque of the engine's making (the dynamometer motors it,
-30 to -50 Nm): it is left out of the torque trace and marked by a red tick.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.signal import butter, filtfilt  # noqa: E402

from ionspark.results.analysis import read_cycles  # noqa: E402
from ionspark.results.figure_io import save_figure  # noqa: E402
from pc_host.controller import lp_filter  # noqa: E402

MAX_COLUMNS = 4
#: Unusable estimates in a row that make a stretch, in a table without ``loop_state``
#: (the host's default ``fallback_after_cycles``).
UNUSABLE_RUN = 10
#: Shaded stretches: (colour, legend label), by loop state.
STRETCHES = {
    "holding": ("tab:orange", "no usable estimate: correction held"),
    "pressure_fallback": ("tab:purple", "no usable ion estimate: pressure fed back"),
}

#: Under the legend: what its abbreviations and shadings mean.
LEGEND_NOTE = ("LP: the thesis's first-order low-pass filter of the PPP (Publ. 5 Sec. 6.2), "
               "for display. Shaded stretches may overlap (the controller off while water "
               "is on, say): their colours then mix.")
#: The columns of cycles.csv that :func:`plot_experiment` reads.
PLOT_COLUMNS = ("cycle", "cylinder", "ppp_ref_deg", "ppp_true_deg", "ppp_est_deg", "misfire",
                "spark_advance_deg", "torque_nm", "controller_on", "water_on",
                "estimate_status", "loop_state")


def _spans(ax, x, mask, color, label, alpha=0.12):
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    for i, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        # half a cycle either side: a one-cycle stretch is visible too
        ax.axvspan(x[a] - 0.5, x[b - 1] + 0.5, color=color, alpha=alpha, lw=0,
                   label=label if i == 0 else None)


def smooth_for_display(y: np.ndarray) -> np.ndarray:
    """A display smoother for the figures' torque lines: 3rd-order Butterworth
    at 0.3 of Nyquist, forward and backward over the finite samples (NaN where
    y is NaN). Not the thesis's LP filter of the analysis
    (:func:`ionspark.results.analysis.zero_phase_lp`), whose figures it must not feed."""
    good = np.isfinite(y)
    out = np.full_like(y, np.nan)
    if good.sum() > 12:
        b, a = butter(3, 0.3)
        out[good] = filtfilt(b, a, y[good])
    return out


def unusable_stretches(c: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per loop state of :data:`STRETCHES`, the mask of one cylinder's rows in it:
    from ``loop_state`` when the table has it, else the rows that close a run of
    :data:`UNUSABLE_RUN` or more unusable estimates while the controller was on."""
    n = len(c["cycle"])
    if "loop_state" in c:
        state = c["loop_state"].astype(str)
        return {s: state == s for s in STRETCHES}
    status = c.get("estimate_status", np.full(n, "", dtype=object))
    bad = np.array([s != "ok" for s in status]) & (np.nan_to_num(c["controller_on"]) > 0)
    run = np.zeros(n, int)
    for k in range(n):  # unusable estimates in a row up to k
        run[k] = run[k - 1] + 1 if bad[k] and k else int(bad[k])
    return {"holding": run >= UNUSABLE_RUN, "pressure_fallback": np.zeros(n, bool)}


def _cylinder(c: dict[str, np.ndarray], cylinder: int) -> dict[str, np.ndarray]:
    sel = np.flatnonzero(c["cylinder"] == cylinder)
    sel = sel[np.argsort(c["cycle"][sel], kind="stable")]
    return {k: v[sel] for k, v in c.items()}


def _draw(axes, c: dict[str, np.ndarray]) -> None:
    """One cylinder's PPP, spark and torque panels."""
    cyc = c["cycle"]
    misfire = c["misfire"] == 1
    true = np.where(misfire, np.nan, c["ppp_true_deg"])
    ppp, sa, tq = axes
    ppp.plot(cyc, true, ".", ms=2, color="0.75", label="PPP, each cycle (pressure)")
    ppp.plot(cyc, c["ppp_ref_deg"], "-.", color="k", lw=1.2, label="reference")
    ppp.plot(cyc, lp_filter(true), "-", color="tab:red", lw=1.4, label="PPP (pressure), LP")
    # where the pressure was fed back, ppp_est_deg is the pressure's: not drawn as ion
    state = c.get("loop_state", np.full(cyc.size, "", dtype=object)).astype(str)
    fed_pressure = np.isin(state, ("pressure", "pressure_fallback"))
    est_lp = np.array(lp_filter(np.where(fed_pressure, np.nan, c["ppp_est_deg"])))
    est_lp[fed_pressure] = np.nan
    ppp.plot(cyc, est_lp, "--", color="tab:blue", lw=1.4, label="PPP estimate (ion), LP")
    sa.plot(cyc, c["spark_advance_deg"], color="k", lw=1)
    torque = np.where(misfire, np.nan, c["torque_nm"])
    tq.plot(cyc, torque, ".", ms=2, color="0.75", label="torque, each cycle")
    tq.plot(cyc, smooth_for_display(torque), color="k", lw=1.4, label="torque, zero-phase LP")
    if misfire.any():  # at the foot of the panel, in axes coordinates
        tq.plot(cyc[misfire], np.full(misfire.sum(), 0.04), "|", color="tab:red", ms=8,
                transform=tq.get_xaxis_transform(), label="misfire (no torque drawn)")
    stretches = unusable_stretches(c)
    for ax in axes:
        _spans(ax, cyc, c["controller_on"] == 0, "k", "controller off")
        _spans(ax, cyc, c["water_on"] == 1, "tab:blue", "water on")
        for name, (color, label) in STRETCHES.items():
            _spans(ax, cyc, stretches[name], color, label, alpha=0.25)


def _ppp_limits(ax, c: dict[str, np.ndarray]) -> None:
    true = c["ppp_true_deg"][(c["misfire"] != 1) & np.isfinite(c["ppp_true_deg"])]
    ref = c["ppp_ref_deg"][np.isfinite(c["ppp_ref_deg"])]
    if true.size:
        lo, hi = np.percentile(true, [1, 99])
        if ref.size:
            lo, hi = min(lo, ref.min()), max(hi, ref.max())
        ax.set_ylim(lo - 3, hi + 3)


def plot_experiment(csv_path: str | Path, out_dir: str | Path, title: str = "",
                    cylinders: list[int] | None = None) -> Path:
    """``experiment.png`` in ``out_dir``: every cylinder of the table (or ``cylinders``)."""
    fig = experiment_figure(read_cycles(csv_path, PLOT_COLUMNS), title, cylinders)
    return save_figure(fig, Path(out_dir) / "experiment.png", dpi=110)


def experiment_figure(c: dict[str, np.ndarray], title: str = "",
                      cylinders: list[int] | None = None):
    """The figure of :func:`plot_experiment`, from the table's columns."""
    present = sorted({int(v) for v in c.get("cylinder", []) if np.isfinite(v)})
    chosen = present if cylinders is None else [k for k in cylinders if k in present]
    if not chosen:
        raise ValueError("no rows of cylinder(s) "
                         f"{', '.join(map(str, cylinders or [])) or 'any'} to plot")
    ncols = min(len(chosen), MAX_COLUMNS)
    blocks = -(-len(chosen) // MAX_COLUMNS)
    fig = plt.figure(figsize=(9, 8) if ncols == 1 else (3.9 * ncols, 7.2 * blocks))
    # the last row holds the legend (an axes, so that the layout makes room for it)
    grid = fig.add_gridspec(3 * blocks + 1, ncols,
                            height_ratios=[1.5, 1, 1] * blocks + [0.5 if ncols == 1 else 0.4])
    rows: list[list] = [[], [], []]  # the panels of each quantity, to share their scales
    for i, cylinder in enumerate(chosen):
        block, col = divmod(i, MAX_COLUMNS)
        first = rows[0][0] if rows[0] else None
        axes = []
        for q in range(3):
            share = rows[q][0] if rows[q] else None
            ax = fig.add_subplot(grid[3 * block + q, col], sharex=first, sharey=share)
            rows[q].append(ax)
            axes.append(ax)
        cyl = _cylinder(c, cylinder)
        _draw(axes, cyl)
        axes[0].set_title(f"cylinder {cylinder}", fontsize=9)
        for ax in axes[:2]:
            ax.tick_params(labelbottom=False)
        if block == blocks - 1 or i + MAX_COLUMNS >= len(chosen):
            axes[2].set_xlabel("engine cycle")
        if col == 0:
            axes[0].set_ylabel("PPP [° ATDC]")
            axes[1].set_ylabel("spark advance [° BTDC]")
            axes[2].set_ylabel("brake torque [Nm]")
        else:
            for ax in axes:
                ax.tick_params(labelleft=False)
    _ppp_limits(rows[0][0], c)  # shared by every cylinder's PPP panel
    _legend(fig.add_subplot(grid[-1, :]), [ax for row in rows for ax in row], ncols)
    fig.suptitle(title, fontsize=11)
    return fig


def _legend(where, axes, ncols: int) -> None:
    """One legend for the figure, in the axes ``where``: every label once, in the
    order first drawn."""
    seen: dict[str, object] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(label, handle)
    where.axis("off")
    where.legend(list(seen.values()), list(seen), loc="upper center", fontsize=7,
                 ncol=min(len(seen), 3 if ncols == 1 else 5), frameon=False)
    where.text(0.5, 0.0, LEGEND_NOTE, transform=where.transAxes, ha="center", va="bottom",
               fontsize=6.5, color="0.3", wrap=True)

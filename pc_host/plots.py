"""Experiment figures in the style of the thesis (Publ. 5 Figs. 14 and 16).

From ``cycles.csv`` alone: PPP reference (dash-dot), true PPP (solid) and
estimated PPP (dashed), both through the first-order LP filter of Publ. 5
Sec. 6.2; the spark advance; the torque through the zero-phase 3rd-order
Butterworth filter (cut-off 0.3) used for Fig. 16. Shaded: controller off
(grey), water on (blue).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.signal import butter, filtfilt  # noqa: E402

from pc_host.analysis import read_cycles  # noqa: E402
from pc_host.controller import lp_filter  # noqa: E402
from plant.figure_io import save_figure  # noqa: E402


def _spans(ax, x, mask, color, label):
    first = True
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(x[a], x[b - 1], color=color, alpha=0.12, lw=0,
                   label=label if first else None)
        first = False


def zero_phase_lp(y: np.ndarray) -> np.ndarray:
    good = np.isfinite(y)
    out = np.full_like(y, np.nan)
    if good.sum() > 12:
        b, a = butter(3, 0.3)
        out[good] = filtfilt(b, a, y[good])
    return out


#: The columns of cycles.csv that :func:`plot_experiment` reads.
PLOT_COLUMNS = ("cycle", "cylinder", "ppp_ref_deg", "ppp_true_deg", "ppp_est_deg", "misfire",
                "spark_advance_deg", "torque_nm", "controller_on", "water_on")


def plot_experiment(csv_path: str | Path, out_dir: str | Path, title: str = "",
                    cylinder: int = 1) -> Path:
    c = read_cycles(csv_path, PLOT_COLUMNS)
    sel = c["cylinder"] == cylinder
    cyc = c["cycle"][sel]
    ref, true, est = c["ppp_ref_deg"][sel], c["ppp_true_deg"][sel], c["ppp_est_deg"][sel]
    misfire = c["misfire"][sel] == 1
    true = np.where(misfire, np.nan, true)
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    ax = axes[0]
    ax.plot(cyc, true, ".", ms=2, color="0.75", label="PPP, each cycle (pressure)")
    ax.plot(cyc, ref, "-.", color="k", lw=1.2, label="reference")
    ax.plot(cyc, lp_filter(true), "-", color="tab:red", lw=1.4, label="PPP (pressure), LP")
    ax.plot(cyc, lp_filter(est), "--", color="tab:blue", lw=1.4, label="PPP estimate (ion), LP")
    ax.set_ylabel("PPP [° ATDC]")
    finite = true[np.isfinite(true)]
    if finite.size:
        lo, hi = np.percentile(finite, [1, 99])
        ax.set_ylim(min(lo, np.nanmin(ref)) - 3, max(hi, np.nanmax(ref)) + 3)
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    ax.set_title(f"{title}  (cylinder {cylinder})", fontsize=10)
    axes[1].plot(cyc, c["spark_advance_deg"][sel], color="k", lw=1)
    axes[1].set_ylabel("spark advance [° BTDC]")
    torque = c["torque_nm"][sel]
    axes[2].plot(cyc, torque, ".", ms=2, color="0.75", label="each cycle")
    axes[2].plot(cyc, zero_phase_lp(torque), color="k", lw=1.4, label="zero-phase LP")
    axes[2].set_ylabel("brake torque [Nm]")
    axes[2].set_xlabel("engine cycle")
    axes[2].legend(fontsize=7, loc="lower right")
    for ax in axes:
        _spans(ax, cyc, c["controller_on"][sel] == 0, "k", "controller off")
        _spans(ax, cyc, c["water_on"][sel] == 1, "tab:blue", "water on")
    if axes[1].get_legend_handles_labels()[0]:
        axes[1].legend(fontsize=7, loc="upper right")
    out = save_figure(fig, Path(out_dir) / "experiment.png", dpi=110)
    return out

"""The replay's figure: recorded against replayed answers over the cycles, and the
difference, in the style of the thesis's loop figures (Publ. 5 Fig. 16)."""

from __future__ import annotations

import math
from pathlib import Path

from ionspark.replay.compare import ANSWERS

LABELS = {"correction_deg": "correction [deg]", "ppp_est_deg": "PPP [deg ATDC]",
          "spark_advance_deg": "spark advance [deg BTDC]"}


def replay_figure(role: str, rows: list[dict], path: str | Path, title: str = "") -> Path:
    """One panel per compared value (recorded, replayed; the true PPP from the log's
    PlantTruth frames on the PPP panel), one of the differences; the first
    cylinder of the table only (the others are in the CSV). Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ionspark.results.figure_io import save_figure

    values = [c for c, _ in ANSWERS[role].values]
    cylinder = min(r["cylinder"] for r in rows)
    rows = [r for r in rows if r["cylinder"] == cylinder]
    cycles = [r["cycle"] for r in rows]
    fig, axes = plt.subplots(len(values) + 1, 1, figsize=(8, 2.2 * (len(values) + 1)),
                             sharex=True)
    for ax, column in zip(axes, values, strict=False):
        if column == "ppp_est_deg" and any(math.isfinite(r["ppp_true_deg"]) for r in rows):
            ax.plot(cycles, [r["ppp_true_deg"] for r in rows], ".", color="0.6", ms=3,
                    label="true PPP (PlantTruth)")
        ax.plot(cycles, [r[f"recorded_{column}"] for r in rows], "o-", color="tab:red", lw=1.0,
                ms=3, label="recorded")
        ax.plot(cycles, [r[f"replayed_{column}"] for r in rows], "x--", color="tab:blue",
                lw=1.0, ms=4, label="replayed")
        ax.set_ylabel(LABELS.get(column, column))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    ax = axes[-1]
    for column, color in zip(values, ("tab:green", "tab:purple"), strict=False):
        key = f"{column.removesuffix('_deg')}_diff_deg"
        ax.plot(cycles, [r[key] for r in rows], ".-", color=color, ms=3, lw=0.8,
                label=f"{LABELS.get(column, column).split(' [')[0]}: replayed - recorded")
    ax.axhline(0.0, color="0.3", lw=0.6)
    ax.set_ylabel("difference [deg]")
    ax.set_xlabel(f"cycle (cylinder {cylinder})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    if title:
        axes[0].set_title(title, fontsize=9)
    return save_figure(fig, path)

"""Heat maps of ``ionspark study range``: one panel per metric over speed x load.

A cell that misses the metric's goal is hatched; its outline says why: red,
a defect (no physical reason rules the goal out), grey, the physics rules it
out (letters: R the ringing window, P a weak post flame, C the ECU's clamps).
The last panel is each point's verdict.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ionspark.studies.range_feasibility import RULE_LETTER, ruled_out
from ionspark.studies.range_goals import GOAL_TEXT

ERROR_SPAN_DEG = 3.0  # colour range of the PPP error panel, +- deg (six goal widths)
COLOUR_SPAN_MIN = {"false_misfire_share": 2.0, "sa_sd_deg": 2.0}  # twice the goals
#: per panel: row key, title, unit scale, text format, colour map, goal key (None: no goal)
RANGE_PANELS = (
    ("ok_share", "usable (ok) estimates [%]", 100.0, "{:.0f}", "viridis", "ok_share"),
    ("false_misfire_share", "false misfires [%]", 100.0, "{:.1f}", "magma_r",
     "false_misfire_share"),
    ("ppp_error_deg", "mean PPP error [deg]", 1.0, "{:+.2f}", "RdBu_r", "ppp_error_deg"),
    ("sa_sd_deg", "SA standard deviation [deg]", 1.0, "{:.2f}", "viridis_r", "sa_sd_deg"),
    ("settle_cycles", "settle after switch-on [cycles]", 1.0, "{:.0f}", "viridis_r", None),
)
VERDICT_COLOUR = {"meets": "#4daf4a", "infeasible": "#bdbdbd", "defect": "#e41a1c",
                  "incomplete": "#000000"}


def _grid(res: dict, key: str, scale: float) -> np.ndarray:
    rpms, maps = res["grid"]["rpm"], res["grid"]["map_kpa"]
    z = np.full((len(maps), len(rpms)), np.nan)
    for r in res["rows"]:
        v = r.get(key)
        if isinstance(v, (int, float)) and math.isfinite(v):
            z[maps.index(r["map_kpa"]), rpms.index(r["rpm"])] = scale * v
    return z


def _mark_cells(ax, res: dict, goal: str | None) -> None:
    """Hatch and outline the cells that miss ``goal``; the rules' letters."""
    from matplotlib.patches import Rectangle

    rpms, maps = res["grid"]["rpm"], res["grid"]["map_kpa"]
    for r in res["rows"]:
        x, y = rpms.index(r["rpm"]), maps.index(r["map_kpa"])
        letters = "".join(RULE_LETTER.get(x["rule"], "?") for x in r["feasibility"]["reasons"])
        if letters:
            ax.text(x + 0.45, y + 0.42, letters, ha="right", va="top", fontsize=7,
                    color="0.1", fontweight="bold",
                    bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none",
                          "alpha": 0.7})
        if goal is None or r["meets_goals"].get(goal, True):
            continue
        explained = goal in ruled_out(r["feasibility"])
        ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, fill=False, hatch="///",
                               edgecolor="0.35" if explained else "#e41a1c",
                               lw=1.0 if explained else 2.2))


def _panel(fig, ax, res: dict, key: str, title: str, scale: float, fmt: str, cmap: str,
           goal: str | None) -> None:
    import matplotlib

    z = _grid(res, key, scale)
    finite = z[np.isfinite(z)]
    extend = "neither"
    if cmap == "RdBu_r":
        # the error: symmetric about 0 and at most +-ERROR_SPAN_DEG, so that the
        # goal's +-0.5 deg stays visible next to a point many degrees off (its
        # number is in the cell)
        big = float(np.max(np.abs(finite))) if finite.size else 1.0
        lim = min(max(1.0, big), ERROR_SPAN_DEG)
        vmin, vmax = -lim, lim
        extend = "both" if big > lim else "neither"
    else:
        # at least twice the goal's bound: an all-zero panel (no false
        # misfire anywhere) reads as zero against the 1 % goal, not as a
        # colour scale of 1e-9
        vmin = 0.0
        vmax = max(float(finite.max()) if finite.size else 1.0, COLOUR_SPAN_MIN.get(key, 1.0))
        if key == "ok_share":
            vmax = 100.0
    cm = matplotlib.colormaps[cmap].with_extremes(bad="0.85")
    im = ax.imshow(np.ma.masked_invalid(z), origin="lower", cmap=cm, vmin=vmin, vmax=vmax,
                   aspect="auto")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, extend=extend)
    for (y, x), v in np.ndenumerate(z):
        text = "-" if not math.isfinite(v) else fmt.format(v)
        # dark text on the light half of the map, white on the dark half
        light = math.isfinite(v) and _is_light(cm, (v - vmin) / (vmax - vmin or 1.0))
        ax.text(x, y, text, ha="center", va="center", fontsize=8,
                color="black" if light or not math.isfinite(v) else "white")
    _mark_cells(ax, res, goal)
    _axes(ax, res)
    ax.set_title(f"{title}" + (f"\ngoal {GOAL_TEXT[goal]}" if goal else "\n(no goal)"),
                 fontsize=9)


def _is_light(cm, frac: float) -> bool:
    r, g, b, _ = cm(min(max(frac, 0.0), 1.0))
    return 0.299 * r + 0.587 * g + 0.114 * b > 0.5


def _axes(ax, res: dict) -> None:
    rpms, maps = res["grid"]["rpm"], res["grid"]["map_kpa"]
    ax.set_xticks(range(len(rpms)), [f"{r:g}" for r in rpms], fontsize=8)
    ax.set_yticks(range(len(maps)), [f"{m:g}" for m in maps], fontsize=8)
    ax.set_xlabel("engine speed [rpm]", fontsize=8)
    ax.set_ylabel("MAP [kPa]", fontsize=8)


def _verdict_panel(ax, res: dict) -> None:
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    names = list(VERDICT_COLOUR)
    rpms, maps = res["grid"]["rpm"], res["grid"]["map_kpa"]
    z = np.full((len(maps), len(rpms)), np.nan)
    for r in res["rows"]:
        z[maps.index(r["map_kpa"]), rpms.index(r["rpm"])] = names.index(r["verdict"])
    ax.imshow(np.ma.masked_invalid(z), origin="lower", aspect="auto", vmin=-0.5,
              vmax=len(names) - 0.5, cmap=ListedColormap([VERDICT_COLOUR[n] for n in names]))
    _mark_cells(ax, res, None)
    _axes(ax, res)
    ax.legend(handles=[Patch(color=VERDICT_COLOUR[n], label=n) for n in names], fontsize=7,
              loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=4, frameon=False)
    ax.set_title("verdict (R ringing window, P weak post flame,\nC ECU clamps: the physics)",
                 fontsize=9)


def plot_range(res: dict, out_dir) -> Path:
    """``operating_range.png`` in ``out_dir``: the heat maps and the verdicts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ionspark.results.figure_io import save_figure

    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    for ax, panel in zip(axes.flat, RANGE_PANELS, strict=False):
        _panel(fig, ax, res, *panel)
    _verdict_panel(axes.flat[-1], res)
    p, c = res["protocol"], res["counts"]
    fig.suptitle(f"study range: closed loop at the MBT PPP, {p['cycles']} cycles per point, "
                 f"metrics over the last {p['window_cycles']}: {c['meets']} points meet every "
                 f"goal, {c['infeasible']} infeasible, {c['defect']} "
                 f"{'defect' if c['defect'] == 1 else 'defects'}\nhatched: goal "
                 f"missed (red outline: a defect, no physical reason; grey: ruled out by the "
                 f"physics, letters)", fontsize=10)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return save_figure(fig, out / "operating_range.png")

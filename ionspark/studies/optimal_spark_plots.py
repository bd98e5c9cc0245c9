"""Figures of the optimal-spark study in the style of Publ. 7 Figs. 20-36 (matplotlib, Agg).

Everything is drawn from the JSON-able result of
:func:`ionspark.studies.optimal_spark.descriptors_study`, so a saved ``--json``
could be plotted again without re-running the study.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ionspark.results.figure_io import save_figure  # noqa: E402

DPI = 90
DESCRIPTOR_PANELS = (("theta_ig_deg", "MBT ignition θ_ig [° ATDC]"),
                     ("ppp_deg", "PPP at MBT [° ATDC]"),
                     ("mfb45_deg", "θ45 % at MBT [° ATDC]"), ("mfb50_deg", "θ50 % at MBT [° ATDC]"))
X_LABELS = {"dtd": "Δθd [°]", "dtb": "Δθb [°]", "dtd_dtb": "Δθd [°] (Δθb by eq. 8)",
            "c1": "C1", "c2": "C2", "vcr": "V_cr [% of V_c]", "qin": "Q_in [J]",
            "gamma300": "γ300"}
LINE_LABELS = {"dtd": "Δθd {:g}°", "c1": "C1 {:g}", "vcr": "V_cr {:g} %"}


def _save(fig, path: Path) -> Path:
    return save_figure(fig, path, dpi=DPI)


def _column(points: list[dict], key: str) -> np.ndarray:
    return np.array([p[key] for p in points], dtype=float)


def plot_grid(grid: dict, title: str, path: Path) -> Path:
    """Figs. 20-21, 23-24 (x Δθb, lines Δθd) or 25-27 (x eq. 8, lines C1):
    the four descriptors at MBT, one line per value of the second parameter."""
    fig, axes = plt.subplots(2, 2, figsize=(8.5, 6.4), sharex=True)
    for ax, (key, label) in zip(axes.flat, DESCRIPTOR_PANELS, strict=True):
        for line in grid["lines"]:
            ax.plot(line["values"], _column(line["at_mbt"], key), "o-", ms=2.5, lw=1,
                    label=LINE_LABELS[grid["line"]].format(line["line_value"]))
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel(X_LABELS[grid["x"]])
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def plot_c2_vcr(grid: dict, path: Path) -> Path:
    """Fig. 28: PPP (and θ45 %) at MBT against C2, one line per crevice volume."""
    fig, axes = plt.subplots(1, 2, figsize=(8.5, 3.4), sharex=True)
    for ax, (key, label) in zip(axes, (DESCRIPTOR_PANELS[1], DESCRIPTOR_PANELS[2]), strict=True):
        for line in grid["lines"]:
            ax.plot(line["values"], _column(line["at_mbt"], key), "o-", ms=2.5, lw=1,
                    label=LINE_LABELS["vcr"].format(line["line_value"]))
        ax.set_ylabel(label, fontsize=8)
        ax.set_xlabel(X_LABELS["c2"])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("descriptors at MBT against C2 and V_cr (Publ. 7 Fig. 28)", fontsize=9)
    return _save(fig, path)


def plot_rows(rows: list[dict], path: Path) -> Path:
    """Table 4 as curves: each descriptor at MBT against each parameter, the
    descriptor's value at the parameter's first value subtracted so the spans compare."""
    fig, axes = plt.subplots(2, 4, figsize=(11, 5.2))
    for ax, row in zip(axes.flat, rows, strict=True):
        for key, label in DESCRIPTOR_PANELS:
            y = _column(row["at_mbt"], key)
            ax.plot(row["values"], y - y[0], lw=1.2, label=label.split(" [")[0])
        ax.set_xlabel(X_LABELS[row["parameter"]], fontsize=8)
        ax.set_title(f"{row['parameter']}: θ_ig {row['theta_ig_range_deg']:.1f}°, PPP "
                     f"{row['ppp_range_deg']:.1f}°, θ45 {row['mfb45_range_deg']:.1f}°",
                     fontsize=7)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    axes[0, 0].set_ylabel("change at MBT [°]", fontsize=8)
    axes[1, 0].set_ylabel("change at MBT [°]", fontsize=8)
    axes[0, 0].legend(fontsize=6)
    fig.suptitle("Table 4: how each Table 3 parameter moves the descriptors at MBT", fontsize=9)
    return _save(fig, path)


def plot_loss(loss: dict, path: Path) -> Path:
    """Fig. 30: work lost with the PPP held at 14° ATDC instead of MBT."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for line in loss["lines"]:
        ax.plot(line["dtb_deg"], line["loss_pct"], lw=1.2, label=f"Δθd {line['dtd_deg']:g}°")
    ax.axhline(loss["thesis_max_loss_pct"], color="0.5", ls="--", lw=0.8,
               label=f"thesis bound {loss['thesis_max_loss_pct']:g} %")
    ax.set_xlabel("Δθb [°]")
    ax.set_ylabel("loss of work against MBT [%]")
    ax.set_title(f"PPP held at {loss['ppp_held_deg']:g}° ATDC (Publ. 7 Fig. 30): max "
                 f"{loss['max_loss_pct']:.2f} %", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_ambiguity(amb: dict, path: Path) -> Path:
    """Fig. 35: carpet of torque against PPP, one curve per Δθb as the spark moves
    from 60° BTDC to 10° ATDC, with lines of equal ignition angle across them."""
    fig, ax = plt.subplots(figsize=(6.5, 4.4))
    series = amb["series"]
    for s in series:
        ax.plot(s["ppp_deg"], s["torque_nm"], lw=1.2, label=f"Δθb {s['dtb_deg']:g}°")
    igs = np.array(series[0]["theta_ig_deg"])
    for ig in igs[::10]:
        k = int(np.flatnonzero(igs == ig)[0])
        ax.plot([s["ppp_deg"][k] for s in series], [s["torque_nm"][k] for s in series],
                color="0.6", lw=0.6, ls=":")
        ax.annotate(f"{ig:g}°", (series[0]["ppp_deg"][k], series[0]["torque_nm"][k]),
                    fontsize=6, color="0.4")
    ax.set_xlabel("PPP [° ATDC]")
    ax.set_ylabel("brake torque [Nm]")
    ax.set_title(f"PPP ambiguity at late spark, Δθd {amb['dtd_deg']:g}° (Publ. 7 Fig. 35); "
                 "dotted: equal ignition angle", fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_gains(g: dict, path: Path) -> Path:
    """Fig. 36: dPPP/dθ_ig, dθ45/dθ_ig, dθ50/dθ_ig against the ignition angle (eq. 5)."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ig = g["theta_ig_deg"]
    ax.plot(ig, g["mfb50_gain"], lw=1.2, label="xb50")
    ax.plot(ig, g["mfb45_gain"], lw=1.2, ls="--", label="xb45")
    ax.plot(ig, g["ppp_gain"], lw=1.2, label="PPP")
    ax.axvline(g["mbt_theta_ig_deg"], color="tab:red", lw=0.8,
               label=f"our MBT {g['mbt_theta_ig_deg']:.1f}°")
    ax.axvline(g["thesis_mbt_theta_ig_deg"], color="0.5", lw=0.8, ls=":",
               label=f"thesis MBT {g['thesis_mbt_theta_ig_deg']:g}°")
    ax.set_ylim(-0.2, 2.5)
    ax.set_xlabel("ignition angle θ_ig [° ATDC]")
    ax.set_ylabel("gain [°/°]")
    ax.set_title(f"gain from ignition to descriptor, eq. 5 at {g['rpm']:g} rpm "
                 "(Publ. 7 Fig. 36)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_all(res: dict, out_dir: str | Path) -> list[Path]:
    """Every figure of the study into ``out_dir``; returns the paths written."""
    out = Path(out_dir)
    figs = res["figures"]
    return [
        plot_grid(figs["fig20_24"], "descriptors at MBT against the burn angles "
                  "(Publ. 7 Figs. 20, 21, 23, 24)", out / "descriptors_burn_angles.png"),
        plot_grid(figs["fig25_27"], "descriptors at MBT against heat transfer C1 and the burn "
                  "rate by eq. 8 (Publ. 7 Figs. 25-27)", out / "descriptors_c1_eq8.png"),
        plot_c2_vcr(figs["fig28"], out / "descriptors_c2_vcr.png"),
        plot_rows(res["rows"], out / "descriptors_table4.png"),
        plot_loss(res["loss_at_ppp14"], out / "loss_ppp14.png"),
        plot_ambiguity(res["ambiguity"], out / "ppp_ambiguity.png"),
        plot_gains(res["gains"], out / "descriptor_gains.png"),
    ]

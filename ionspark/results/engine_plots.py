"""Figures of the simulated engine in the style of the thesis (matplotlib, Agg)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ionspark.results.figure_io import save_figure  # noqa: E402
from plant.descriptors import CycleResult  # noqa: E402


def plot_cycle(path: str, cycle, channels=None) -> None:
    """Pressure (with its motored companion), MFB and ion current against crank angle."""
    tr, r = cycle.trace, cycle.result
    panels = 3 if channels is not None else 2
    fig, axes = plt.subplots(panels, 1, figsize=(7, 2.6 * panels), sharex=True)
    ax = axes[0]
    ax.plot(tr.theta_deg, tr.pressure_pa * 1e-5, "k", label="cylinder pressure")
    ax.plot(tr.theta_deg, tr.motored_pressure_pa * 1e-5, "k--", lw=0.8, label="motored")
    ax.axvline(r.ppp_deg, color="tab:red", lw=0.8, label=f"PPP {r.ppp_deg:.1f}°")
    ax.set_ylabel("pressure [bar]")
    title = "misfire (no combustion)" if r.misfire else (
        f"SA {r.spark_advance_deg:.1f}° BTDC, Δθd {r.dtd_deg:.1f}°, Δθb {r.dtb_deg:.1f}°, "
        f"IMEP {r.imep_bar:.2f} bar")
    ax.set_title(f"{tr.rpm:.0f} rpm: {title}", fontsize=9)
    ax.legend(fontsize=8)
    ax = axes[1]
    ax.plot(tr.theta_deg, tr.xb, "k")
    if not r.misfire:
        for level, angle in ((0.1, r.mfb10_deg), (0.5, r.mfb50_deg), (0.85, r.mfb85_deg)):
            ax.plot([angle], [level], "o", ms=4, color="tab:blue")
    ax.set_ylabel("mass fraction burned")
    if channels is not None:
        ax = axes[2]
        ax.step(channels.theta_deg, channels.ion_adc_ua, where="mid", color="tab:green",
                label="ion current (DAQ: 1°, 12 bit)")
        ax.axvline(r.ppp_deg, color="tab:red", lw=0.8)
        ax.set_ylabel("ion current [µA]")
        ax.legend(fontsize=8)
    save_crank_angle_figure(fig, axes, path)


def save_crank_angle_figure(fig, axes, path: str) -> None:
    """The shared x axis of the crank-angle figures, then save and close."""
    axes[-1].set_xlabel("crank angle [° ATDC]")
    axes[-1].set_xlim(-60, 100)
    save_figure(fig, path, dpi=110)


def plot_sweep(path: str, results: list[CycleResult], config) -> None:
    """Work (as net indicated efficiency, Publ. 7 Fig. 29) and PPP against spark advance."""
    sa = np.array([r.spark_advance_deg for r in results])
    work = np.array([r.work_j for r in results])
    ppp = np.array([r.ppp_deg for r in results])
    qin = config.cycle_heat_release().qin_j
    k = int(np.argmax(work))
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    a1.plot(sa, 100 * work / qin, "k")
    a1.plot(sa[k], 100 * work[k] / qin, "o", color="tab:red",
            label=f"best of sweep: SA {sa[k]:.1f}° BTDC")
    a1.set_ylabel("net indicated efficiency IVC-EVO [%]")
    a1.legend(fontsize=8)
    op = config.operating_point
    a1.set_title(f"spark sweep, {op.rpm:.0f} rpm, {op.map_kpa:.0f} kPa", fontsize=9)
    a2.plot(sa, ppp, "k", label="PPP")
    a2.plot(sa, [r.mfb50_deg for r in results], "k--", lw=0.8, label="MFB 50 %")
    a2.axhline(14.0, color="0.6", lw=0.6)
    a2.set_ylabel("PPP [° ATDC]")
    a2.set_xlabel("spark advance [° BTDC]")
    a2.legend(fontsize=8)
    save_figure(fig, path, dpi=110)

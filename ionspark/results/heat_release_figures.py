"""Figures of the heat-release analysis: one analysed cycle, the round trip through the
plant's sensor chain, and the identification of Publ. 6 (Sec. 4.3, the elimination).

``ionspark heat-release --plot`` draws :func:`plot_heat_release`; ``ionspark study
heat-release --plot FILE`` and ``ionspark study identification --plot FILE`` draw
the two validation figures.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from plant.heat_release import HeatReleaseResult, SensorModel, analyse, measured_plant_trace
from plant.identify import IDENTIFIABLE, MotoredModel, Residual, fit, systematic


def plot_heat_release(path: str, result: HeatReleaseResult, truth: dict | None = None,
                      title: str = "") -> None:
    """Pressure, gross heat release and MFB of an analysis; ``truth`` (optional)
    holds ``theta_deg`` and any of ``qch_j``, ``xb``, ``pressure_pa``, ``mfb_deg``
    to draw the known answer beside it, and then a panel of the differences."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = result
    diff = truth is not None and "xb" in truth
    fig, axes = plt.subplots(4 if diff else 3, 1, figsize=(7, 10 if diff else 8), sharex=True)
    ax = axes[0]
    ax.plot(r.theta_deg, r.pressure_pa * 1e-5, "k", lw=1, label="corrected measured p")
    if truth and "pressure_pa" in truth:
        ax.plot(truth["theta_deg"], truth["pressure_pa"] * 1e-5, "--", color="tab:red",
                lw=0.9, label="true p")
    ax.set_ylabel("pressure [bar]")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=8)
    ax = axes[1]
    ax.plot(r.theta_deg, r.qch_j, "k", lw=1, label=f"recovered Q_ch (max {r.qch_total_j:.0f} J)")
    if truth and "qch_j" in truth:
        ax.plot(truth["theta_deg"], truth["qch_j"], "--", color="tab:red", lw=0.9,
                label="true Q_ch")
    ax.set_ylabel("gross heat release [J]")
    ax.legend(fontsize=8)
    ax = axes[2]
    ax.plot(r.theta_deg, r.xb, "k", lw=1, label="recovered x_b")
    if truth and "xb" in truth:
        ax.plot(truth["theta_deg"], truth["xb"], "--", color="tab:red", lw=0.9,
                label="true x_b")
    for level, angle in r.mfb_deg.items():
        if math.isfinite(angle):
            ax.plot([angle], [level], "o", ms=4, color="k")
    if truth and "mfb_deg" in truth:
        for level, angle in truth["mfb_deg"].items():
            ax.plot([angle], [level], "x", ms=6, color="tab:red")
    text = f"recovered: Δθd {r.dtd_deg:.2f}°, Δθb {r.dtb_deg:.2f}°, MFB50 {r.mfb_deg[0.5]:.2f}°"
    if truth and "dtd_deg" in truth:
        text += (f"\ntrue:        Δθd {truth['dtd_deg']:.2f}°, Δθb {truth['dtb_deg']:.2f}°, "
                 f"MFB50 {truth['mfb_deg'][0.5]:.2f}°")
    ax.text(0.02, 0.95, text, transform=ax.transAxes, fontsize=8, va="top")
    ax.set_ylabel("mass fraction burned")
    ax.legend(fontsize=8, loc="lower right")
    if diff:
        ax = axes[3]
        xb_true = np.interp(r.theta_deg, truth["theta_deg"], truth["xb"])
        ax.plot(r.theta_deg, 100.0 * (r.xb - xb_true), "k", lw=0.8,
                label="x_b recovered - true")
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_ylabel("x_b error [%]")
        ax.legend(fontsize=8)
    from ionspark.results.engine_plots import save_crank_angle_figure

    save_crank_angle_figure(fig, axes, path)


def roundtrip_figure(path: str, spark_advance_deg: float = 22.0, seed: int = 3) -> dict:
    """The README/bench figure: a plant cycle (Table 3, CCV) through the plant's sensor
    chain with a 0.5 deg phasing error, analysed back; returns the errors."""
    from plant.engine import EngineConfig

    cfg = EngineConfig.from_preset("table3")
    m = measured_plant_trace(cfg, spark_advance_deg, np.random.default_rng(seed),
                             theta0_deg=0.5)
    r = analyse(m.trace, cfg.geometry, cfg.cycle_heat_release(), cfg.operating_point.rpm,
                SensorModel(theta0_deg=0.5), ignition_deg=-spark_advance_deg)
    tr, res = m.cycle.trace, m.cycle.result
    truth = {"theta_deg": tr.theta_deg, "pressure_pa": tr.pressure_pa, "qch_j": tr.chemical_j,
             "xb": tr.xb, "dtd_deg": res.dtd_deg, "dtb_deg": res.dtb_deg,
             "mfb_deg": {0.10: res.mfb10_deg, 0.45: res.mfb45_deg, 0.50: res.mfb50_deg,
                         0.85: res.mfb85_deg}}
    plot_heat_release(path, r, truth, title=(
        f"plant cycle (Table 3, CCV), 2300 rpm, SA {spark_advance_deg:g}° BTDC, recorded at "
        f"1°/sample\nsensor: offset {m.offset_pa * 1e-5:+.3f} bar (pegged), 0.01 bar noise, "
        f"leakage τc 2.2 s, phasing θ0 0.5° (given)"))
    return {"dtd_err_deg": r.dtd_deg - res.dtd_deg, "dtb_err_deg": r.dtb_deg - res.dtb_deg,
            "mfb50_err_deg": r.mfb_deg[0.5] - res.mfb50_deg,
            "p0_err_pa": r.offset_pa - m.offset_pa}


def identification_figure(path: str, seed: int = 0) -> list[dict]:
    """The bench figure: a plant motored cycle (gamma300 1.36 against the preset's 1.34,
    theta0 0.5 deg, the plant's sensor chain) fitted with the identifiable set, its
    pressure residual with the static and the dynamic sensor model, and κ⁻¹ and
    V_N along the elimination procedure of Sec. 4.3. Returns the steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ionspark.results.figure_io import save_figure
    from plant.engine import EngineConfig
    from plant.heat_release import measured_plant_trace

    base = EngineConfig.from_preset("table3")
    cfg = replace(base, heat_release=replace(base.heat_release, gamma300=1.36))
    m = measured_plant_trace(cfg, None, np.random.default_rng(seed), theta0_deg=0.5)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 7.5))
    for tau, color, label in ((None, "k", "static sensor model (eq. 8)"),
                              (2.2, "tab:blue", "with leakage, τc 2.2 s (eq. 9)")):
        model = MotoredModel(cfg.geometry, base.cycle_heat_release(), 2300.0, tau_c_s=tau)
        f = fit(model, m.trace, IDENTIFIABLE)
        r = Residual(model, m.trace, "pressure")
        res = r(f.estimates)
        e = f.estimates
        th = r.theta_rec + e["theta0_deg"]
        a1.plot(th, res * 1e-5, color=color, lw=0.5, alpha=0.3)
        smooth = np.convolve(res, np.ones(15) / 15.0, mode="same")[7:-7]
        a1.plot(th[7:-7], smooth * 1e-5, color=color, lw=1.6,
                label=f"{label}: γ300 {e['gamma300']:.4f}, θ0 {e['theta0_deg']:.3f}°, "
                      f"p_ivc {e['pivc_pa'] * 1e-5:.4f} bar")
    a1.axhline(0.0, color="0.6", lw=0.6)
    a1.set_ylabel("residual C p(θ+θ0) + p0 − p_m [bar]\n(thin: per sample, bold: 15° mean)",
                  fontsize=8)
    a1.set_xlabel("crank angle [° ATDC]")
    a1.set_title("motored plant cycle, 2300 rpm, 0.5 bar: truth γ300 1.36, θ0 0.5°, "
                 "p_ivc 0.5 bar;\nfree γ300, θ0, p0, p_ivc (C known), noise 0.01 bar",
                 fontsize=8)
    a1.legend(fontsize=7, loc="upper left")
    model = MotoredModel(cfg.geometry, base.cycle_heat_release(), 2300.0)
    steps = systematic(model, [m.trace])
    k = np.arange(len(steps))
    a2.semilogy(k, [s.rcond for s in steps], "ko-", ms=4, label="κ⁻¹ of H = J_xᵀJ_x")
    for i, s in enumerate(steps):
        if s.removed:
            a2.annotate(f"−{s.removed}", (i, s.rcond), textcoords="offset points",
                        xytext=(4, -10), fontsize=7)
    a2.set_xticks(k, [str(len(s.free)) for s in steps])
    a2.set_xlabel("free parameters (elimination procedure, Publ. 6 Sec. 4.3)")
    a2.set_ylabel("reciprocal condition number")
    b2 = a2.twinx()
    b2.semilogy(k, [s.loss for s in steps], "s--", color="tab:red", ms=3, lw=0.8)
    b2.set_ylabel("loss V_N [Pa²]", color="tab:red")
    a2.legend(fontsize=8, loc="lower right")
    save_figure(fig, path, dpi=110)
    return [s.to_dict() for s in steps]

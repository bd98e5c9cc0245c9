"""Optimal spark advance and the combustion descriptors at it (Publ. 7 Sec. 6-9).

Pure functions over :mod:`plant.engine`; the study that runs them over the
thesis's ranges is :mod:`ionspark.studies.optimal_spark`.

* MBT (Publ. 7 Sec. 6): the ignition angle that maximises the work IVC->EVO,
  ``plant.engine.mbt`` (golden section to 0.01 deg), with *fixed* burn angles:
  the parametric study of Sec. 6 varies the burn angles as parameters, not as
  functions of the spark.
* The parameters of Table 3 and the ranges they are varied over (Sec. 6.1-6.4:
  eq. 7 for the burn angles, eq. 8 for the correlated pair, C1, C2, V_cr, Q_in,
  gamma300), with the thesis's Table 4 beside them: :data:`PARAMETERS`.
* The loss when PPP is held at 14 deg ATDC instead of MBT (Sec. 6.5, Fig. 30).
* The shift of the optimum under cycle-to-cycle variation (Sec. 8, eqs. 9-11):
  the expected work is the integral of the work over the pdf of the burn
  angles, done here by Gauss-Hermite quadrature over the plant's bivariate
  normal CCV model (``plant.combustion.ccv_spread``).
* The PPP ambiguity at very late spark (Sec. 9.1, Fig. 35) and the gains
  dPPP/dtheta_ig, dtheta45/dtheta_ig, dtheta50/dtheta_ig with the eq. 5 burn
  model (Sec. 9.3, Fig. 36).

Angles: theta_ig is the ignition angle in deg ATDC (negative before TDC), the
spark advance is -theta_ig; descriptors are in deg ATDC.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy import optimize

from plant.combustion import MIN_BURN_ANGLE_DEG, ccv_spread
from plant.descriptors import CycleResult
from plant.engine import (
    MBT_STEP_DEG,
    MBT_TOL_DEG,
    EngineConfig,
    maximise_over_ignition,
    mbt,
    run_cycle,
)

# ------------------------------------------------------------------ the study's facts
PPP_HELD_DEG = 14.0  # Sec. 6.5: the PPP reference whose loss Fig. 30 shows
LOSS_DTB_RANGE_DEG = (10.0, 35.0)  # Sec. 6.5: the rapid-burn range Fig. 30 covers
THESIS_PPP_HELD_LOSS_PCT = 0.4  # Fig. 30: "the loss is less than 0.4 %"
AMBIGUITY_DTD_DEG = 25.0  # Fig. 35: flame development fixed to 25 deg
AMBIGUITY_DTB_DEG = (20.0, 30.0, 37.0, 45.0, 55.0)  # Fig. 35: "very large" rapid-burn angles
AMBIGUITY_IGNITION_DEG = (-60.0, 10.0)  # Fig. 35: 60 deg BTDC to 10 deg ATDC
AMBIGUITY_STEP_DEG = 1.0
GAIN_PRESET = "saab"  # eq. 5 burn angles; at 2300 rpm / 50 kPa its trend factors are 1
GAIN_RPM = 2300.0  # Sec. 9.3: "2300 rpm and 50 Nm, Equation 5"
GAIN_IGNITION_DEG = (-40.0, 0.0)  # Fig. 36's ignition range
GAIN_STEP_DEG = 1.0
GAIN_HALF_STEP_DEG = 0.5  # central difference half step
THESIS_GAINS_AT_MBT = {"ppp": 0.8, "mfb45": 1.0, "mfb50": 1.0}  # Sec. 9.3
CCV_QUADRATURE_ORDER = 9  # Gauss-Hermite nodes per burn angle in eq. 11
# Sec. 8 uses "the operating condition with the largest cycle-to-cycle
# variations"; the engine data span ignition 35 deg BTDC to TDC and the spread
# grows with later ignition (Fig. 10), so the largest is the plant's spread at TDC.
CCV_LARGEST_AT_IGNITION_DEG = 0.0
THESIS_CCV_SHIFT_DEG = {"theta_ig": 0.28, "ppp": -0.29, "mfb45": 0.26, "mfb50": 0.27}  # Sec. 8.2
DESCRIPTORS = ("theta_ig", "ppp", "mfb45", "mfb50")


def eq8_dtb_deg(dtd_deg: float) -> float:
    """Rapid-burn angle on the line through (15, 12) and (35, 38) deg, Publ. 7 eq. 8."""
    return 12.0 + (dtd_deg - 15.0) * (38.0 - 12.0) / (35.0 - 15.0)


@dataclass(frozen=True)
class Parameter:
    """One row of Publ. 7 Table 4: a Table 3 parameter and the range it is varied over.

    ``thesis_ranges_deg`` are Table 4's max - min of (theta_ig, PPP, theta45,
    theta50) at MBT over that range.
    """

    name: str
    label: str
    unit: str
    lo: float
    hi: float
    source: str
    thesis_ranges_deg: tuple[float, float, float, float]


# Ranges: Sec. 6.1 eq. 7 (burn angles), 6.2 (C1, eq. 8 with dtd in [10, 40]),
# 6.3 (C2, V_cr), 6.4 (Q_in, gamma300). One parameter varied, the rest at Table 3.
PARAMETERS: tuple[Parameter, ...] = (
    Parameter("dtd", "Δθd", "deg", 15.0, 45.0, "Sec. 6.1 eq. 7", (30.0, 2.0, 1.5, 1.5)),
    Parameter("dtb", "Δθb", "deg", 5.0, 45.0, "Sec. 6.1 eq. 7", (18.0, 7.5, 1.2, 1.3)),
    Parameter("c1", "C1", "", 0.0, 3.2, "Sec. 6.2", (19.0, 18.0, 20.0, 21.0)),
    Parameter("dtd_dtb", "Δθd & Δθb (eq. 8)", "deg", 10.0, 40.0, "Sec. 6.2 eq. 8",
              (50.0, 15.0, 1.0, 3.0)),
    Parameter("c2", "C2", "", 0.0, 1.5, "Sec. 6.3", (15.0, 13.0, 15.0, 15.0)),
    Parameter("vcr", "V_cr", "% of V_c", 0.0, 1.5, "Sec. 6.3", (1.6, 1.5, 1.6, 1.6)),
    Parameter("qin", "Q_in", "J", 500.0, 600.0, "Sec. 6.4", (0.4, 0.45, 0.4, 0.4)),
    Parameter("gamma300", "γ300", "", 1.3, 1.4, "Sec. 6.4", (2.2, 1.7, 2.2, 2.2)),
)
PARAMETER_NAMES = tuple(p.name for p in PARAMETERS)

# Lines of the Figs. 20-28 / 30 style plots (x over the parameter's range).
FIGURE_GRIDS = {
    "fig20_24": ("dtb", "dtd", (15.0, 25.0, 35.0, 45.0)),  # x dtb, lines of constant dtd
    "fig25_27": ("dtd_dtb", "c1", (0.0, 0.8, 1.6, 2.4, 3.2)),  # x eq. 8 pair, lines of C1
    "fig28": ("c2", "vcr", (0.0, 0.5, 1.0, 1.5)),  # x C2, lines of V_cr
}
LOSS_DTD_LINES_DEG = (15.0, 25.0, 35.0, 45.0)


def get_parameter(name: str) -> Parameter:
    for p in PARAMETERS:
        if p.name == name:
            return p
    raise ValueError(f"unknown parameter {name!r} (known: {', '.join(PARAMETER_NAMES)})")


def nominal_config() -> EngineConfig:
    """Table 3 at 2300 rpm, 50 kPa, fixed burn angles 23/17 deg, no CCV (Publ. 7 Sec. 5.7)."""
    cfg = EngineConfig.from_preset("table3")
    return replace(cfg, burn=replace(cfg.burn, mode="fixed", ccv=False))


def with_parameter(config: EngineConfig, name: str, value: float) -> EngineConfig:
    """``config`` with one Table 3 parameter set; the burn angles stay fixed
    (not eq. 5), as in the parametric study of Publ. 7 Sec. 6."""
    burn, hr = config.burn, config.heat_release
    if name == "dtd":
        return replace(config, burn=replace(burn, mode="fixed", dtd_deg=value))
    if name == "dtb":
        return replace(config, burn=replace(burn, mode="fixed", dtb_deg=value))
    if name == "dtd_dtb":
        return replace(config, burn=replace(burn, mode="fixed", dtd_deg=value,
                                            dtb_deg=eq8_dtb_deg(value)))
    fields = {"c1": "c1", "c2": "c2", "qin": "qin_j", "gamma300": "gamma300"}
    if name in fields:
        return replace(config, heat_release=replace(hr, **{fields[name]: value}))
    if name == "vcr":  # given in % of the clearance volume, as Table 3
        return replace(config, heat_release=replace(hr, vcr_frac=value / 100.0))
    raise ValueError(f"unknown parameter {name!r} (known: {', '.join(PARAMETER_NAMES)})")


# ------------------------------------------------------------------ MBT and descriptors
@dataclass(frozen=True)
class MbtPoint:
    """The descriptors at MBT (deg ATDC) and the work there."""

    theta_ig_deg: float
    ppp_deg: float
    mfb45_deg: float
    mfb50_deg: float
    work_j: float

    @classmethod
    def from_result(cls, r: CycleResult) -> MbtPoint:
        return cls(-r.spark_advance_deg, r.ppp_deg, r.mfb45_deg, r.mfb50_deg, r.work_j)

    def descriptor(self, name: str) -> float:
        return getattr(self, f"{name}_deg")

    def to_dict(self) -> dict:
        return asdict(self)


def mbt_point(config: EngineConfig) -> MbtPoint:
    """Descriptors at the optimal spark of ``config`` (Publ. 7 Sec. 6, Fig. 16)."""
    return MbtPoint.from_result(mbt(config))


def descriptor_ranges(points: list[MbtPoint]) -> dict[str, float]:
    """Table 4's measure: max - min of each descriptor at MBT over the points."""
    out = {}
    for name in DESCRIPTORS:
        values = np.array([p.descriptor(name) for p in points])
        out[f"{name}_range_deg"] = float(values.max() - values.min())
        out[f"{name}_min_deg"] = float(values.min())
        out[f"{name}_max_deg"] = float(values.max())
    return out


def parameter_values(name: str, points: int) -> np.ndarray:
    p = get_parameter(name)
    return np.linspace(p.lo, p.hi, points)


def parameter_series(name: str, values, base: EngineConfig | None = None) -> list[MbtPoint]:
    """MBT and its descriptors for each value of one parameter, the others as ``base``."""
    base = nominal_config() if base is None else base
    return [mbt_point(with_parameter(base, name, float(v))) for v in values]


# ------------------------------------------------------------------ Sec. 6.5, Fig. 30
def _cycle(config: EngineConfig, ignition_deg: float, burn_angles=None) -> CycleResult:
    return run_cycle(config, -ignition_deg, step_deg=MBT_STEP_DEG, burn_angles=burn_angles).result


def ignition_for_ppp(config: EngineConfig, ppp_deg: float, near_ig_deg: float,
                     span_deg: float = 15.0) -> float:
    """Ignition angle at which the PPP is ``ppp_deg`` (Brent, 1e-4 deg), searched
    within ``span_deg`` of ``near_ig_deg`` where PPP rises with the ignition angle."""
    def miss(ig: float) -> float:
        return _cycle(config, ig).ppp_deg - ppp_deg

    return float(optimize.brentq(miss, near_ig_deg - span_deg, near_ig_deg + span_deg,
                                 xtol=1e-4))


def loss_at_held_ppp(config: EngineConfig, ppp_deg: float = PPP_HELD_DEG) -> dict:
    """Loss of work (per cent of the MBT work) when the spark puts the PPP at
    ``ppp_deg`` instead of at MBT (Publ. 7 Sec. 6.5, Fig. 30)."""
    best = mbt(config)
    ig_mbt = -best.spark_advance_deg
    ig = ignition_for_ppp(config, ppp_deg, ig_mbt)
    w = _cycle(config, ig).work_j
    return {"theta_ig_mbt_deg": ig_mbt, "ppp_mbt_deg": best.ppp_deg,
            "theta_ig_held_deg": ig, "loss_pct": 100.0 * (1.0 - w / best.work_j)}


# ------------------------------------------------------------------ Sec. 8, eq. 11
@dataclass(frozen=True)
class BurnPdf:
    """Bivariate normal pdf of (dtd, dtb) (the plant's CCV model, Publ. 7 Sec. 5.2, 8)."""

    mean_dtd_deg: float
    mean_dtb_deg: float
    sd_dtd_deg: float
    sd_dtb_deg: float
    rho: float

    def nodes(self, order: int = CCV_QUADRATURE_ORDER) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dtd, dtb, weight) of the tensor Gauss-Hermite rule for E[g(dtd, dtb)].

        With z1, z2 standard normal, dtd = m_d + s_d z1 and
        dtb = m_b + s_b (rho z1 + sqrt(1 - rho^2) z2): the double integral of
        eq. 11 becomes sum_ij w_i w_j g(...) / pi over the nodes sqrt(2) x_i.
        Nodes are floored at the plant's minimum burn angle, as its draws are.
        """
        x, w = np.polynomial.hermite.hermgauss(order)
        z1, z2 = np.meshgrid(math.sqrt(2.0) * x, math.sqrt(2.0) * x, indexing="ij")
        weight = np.outer(w, w) / math.pi
        dtd = self.mean_dtd_deg + self.sd_dtd_deg * z1
        dtb = self.mean_dtb_deg + self.sd_dtb_deg * (
            self.rho * z1 + math.sqrt(1.0 - self.rho**2) * z2)
        floor = MIN_BURN_ANGLE_DEG
        return (np.maximum(dtd, floor).ravel(), np.maximum(dtb, floor).ravel(), weight.ravel())


def plant_pdf(config: EngineConfig, ignition_deg: float) -> BurnPdf:
    """The plant's CCV pdf of the burn angles at ``ignition_deg`` around the
    configured (fixed) mean burn angles."""
    sd_d, sd_b, rho = ccv_spread(config.burn, ignition_deg)
    return BurnPdf(config.burn.dtd_deg, config.burn.dtb_deg, sd_d, sd_b, rho)


def expected_descriptors(config: EngineConfig, ignition_deg: float, pdf: BurnPdf,
                         order: int = CCV_QUADRATURE_ORDER) -> dict[str, float]:
    """E[work] (eq. 11) and E[PPP], E[theta45], E[theta50] ("calculated in the
    same manner", Sec. 8.2) at one ignition angle."""
    dtd, dtb, weight = pdf.nodes(order)
    rows = np.array([[r.work_j, r.ppp_deg, r.mfb45_deg, r.mfb50_deg]
                     for r in (_cycle(config, ignition_deg, (float(d), float(b)))
                               for d, b in zip(dtd, dtb, strict=True))])
    mean = weight @ rows
    return {"work_j": float(mean[0]), "ppp_deg": float(mean[1]),
            "mfb45_deg": float(mean[2]), "mfb50_deg": float(mean[3])}


def ccv_optimum(config: EngineConfig, pdf: BurnPdf, order: int = CCV_QUADRATURE_ORDER,
                tol_deg: float = MBT_TOL_DEG) -> dict:
    """theta*_ig = argmax E[w(Theta_d, Theta_b, theta_ig)] (eq. 9 with eq. 11)
    against theta°_ig = argmax w(E[Theta_d], E[Theta_b], theta_ig) (eq. 10).

    The pdf is held fixed over the search, as the thesis's one measured pdf is.
    Shifts are (with CCV) - (without): theta_ig in deg ATDC (positive = later
    spark), each descriptor as its expectation at theta*_ig minus its value at
    theta°_ig.
    """
    det = mbt_point(replace(config, burn=replace(config.burn, dtd_deg=pdf.mean_dtd_deg,
                                                 dtb_deg=pdf.mean_dtb_deg)))

    def expected_work(ig: float) -> float:
        return expected_descriptors(config, ig, pdf, order)["work_j"]

    ig_star = maximise_over_ignition(expected_work, tol_deg)
    stoch = expected_descriptors(config, ig_star, pdf, order)
    shift = {"theta_ig_deg": ig_star - det.theta_ig_deg}
    for name in ("ppp", "mfb45", "mfb50"):
        shift[f"{name}_deg"] = stoch[f"{name}_deg"] - det.descriptor(name)
    return {
        "pdf": asdict(pdf),
        "quadrature_order": order,
        "deterministic": det.to_dict(),
        "with_ccv": {"theta_ig_deg": ig_star, **stoch},
        "shift": shift,
        "work_loss_from_ccv_pct": 100.0 * (1.0 - stoch["work_j"] / det.work_j),
    }


# ------------------------------------------------------------------ Sec. 9.1, Fig. 35
def ignition_grid(span: tuple[float, float], step_deg: float) -> np.ndarray:
    lo, hi = span
    return np.round(np.arange(lo, hi + 1e-9, step_deg), 9)


def ambiguity_sweep(dtb_deg: float, dtd_deg: float = AMBIGUITY_DTD_DEG,
                    ignitions_deg=None, base: EngineConfig | None = None) -> dict:
    """PPP and brake torque over a spark sweep at fixed burn angles (Fig. 35).

    ``turn_theta_ig_deg`` is the ignition angle of the latest PPP: later spark
    than that moves the PPP *earlier* again, back toward TDC, so one PPP value
    belongs to two ignition angles (the ambiguity of Sec. 9.1).
    """
    base = nominal_config() if base is None else base
    cfg = with_parameter(with_parameter(base, "dtd", dtd_deg), "dtb", dtb_deg)
    igs = ignition_grid(AMBIGUITY_IGNITION_DEG, AMBIGUITY_STEP_DEG) if ignitions_deg is None \
        else np.asarray(ignitions_deg, dtype=float)
    results = [_cycle(cfg, float(ig)) for ig in igs]
    ppp = np.array([r.ppp_deg for r in results])
    k = int(np.argmax(ppp))
    return {
        "dtd_deg": dtd_deg,
        "dtb_deg": dtb_deg,
        "theta_ig_deg": igs.tolist(),
        "ppp_deg": ppp.tolist(),
        "torque_nm": [r.torque_nm for r in results],
        "turn_theta_ig_deg": float(igs[k]),
        "ppp_max_deg": float(ppp[k]),
        "ppp_at_latest_deg": float(ppp[-1]),
        "ambiguous": bool(k < len(igs) - 1),
    }


# ------------------------------------------------------------------ Sec. 9.3, Fig. 36
def gain_config() -> EngineConfig:
    """eq. 5 burn angles against the ignition angle at 2300 rpm, 50 kPa, no CCV."""
    cfg = EngineConfig.from_preset(GAIN_PRESET).with_operating_point(rpm=GAIN_RPM)
    return replace(cfg, burn=replace(cfg.burn, mode="eq5", ccv=False))


def gains_at(config: EngineConfig, ignition_deg: float,
             half_step_deg: float = GAIN_HALF_STEP_DEG) -> dict[str, float]:
    """gain = Delta descriptor / Delta theta_ig by a central difference (Sec. 9.3)."""
    lo = _cycle(config, ignition_deg - half_step_deg)
    hi = _cycle(config, ignition_deg + half_step_deg)
    h2 = 2.0 * half_step_deg
    return {"ppp": (hi.ppp_deg - lo.ppp_deg) / h2,
            "mfb45": (hi.mfb45_deg - lo.mfb45_deg) / h2,
            "mfb50": (hi.mfb50_deg - lo.mfb50_deg) / h2}


def gain_curve(ignitions_deg=None) -> dict:
    """Fig. 36: the three gains against the ignition angle, and at MBT."""
    cfg = gain_config()
    igs = ignition_grid(GAIN_IGNITION_DEG, GAIN_STEP_DEG) if ignitions_deg is None \
        else np.asarray(ignitions_deg, dtype=float)
    curve = [gains_at(cfg, float(ig)) for ig in igs]
    best = mbt_point(cfg)
    return {
        "preset": GAIN_PRESET,
        "rpm": cfg.operating_point.rpm,
        "map_kpa": cfg.operating_point.map_kpa,
        "burn_model": "Publ. 7 eq. 5",
        "half_step_deg": GAIN_HALF_STEP_DEG,
        "theta_ig_deg": igs.tolist(),
        **{f"{k}_gain": [g[k] for g in curve] for k in ("ppp", "mfb45", "mfb50")},
        "mbt_theta_ig_deg": best.theta_ig_deg,
        "at_mbt": gains_at(cfg, best.theta_ig_deg),
        "thesis_at_mbt": dict(THESIS_GAINS_AT_MBT),
        "thesis_mbt_theta_ig_deg": -21.0,
    }

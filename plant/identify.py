"""Identification of heat-release model parameters from motored cycles (Publ. 6 Sec. 4).

The parameter vector Θ (Publ. 6 Table 2) is a subset of

    gamma300, theta0_deg, p0_pa, pivc_pa, gain, c1, tw_k, tivc_k, vc_m3, vcr_m3

(γ300; crank-angle phasing θ0, true angle = θ_rec + θ0; sensor offset p0 and gain C
of Publ. 6 eq. 8; IVC pressure; Woschni scale C1; wall and IVC temperatures;
clearance and aggregate crevice volumes). The parameters not free are fixed at
their nominal values (the preset's, p0 and p_ivc from a polytropic pegging of
the trace), or at values the caller sets.

Residuals (Publ. 6 Sec. 4.1), on a motored cycle (b = b_motored):

* ``pressure`` (eq. 12): r_i = C p_i(Θ) + p0 - p_m,i, p_i(Θ) the model pressure
  at the true angle θ_i + θ0: the plant's :func:`plant.pressure.simulate_pressure_cycle`
  from p_ivc with Q_ch = 0, read between its nodes with the cubic Hermite
  interpolant of (p, dp/dθ);
* ``heat-release`` (eqs. 10-11): r_i = Q_i(Θ), the gross heat release of
  :mod:`plant.heat_release` from the corrected measured pressure, which should
  be zero for a motored cycle (zero start, mean over the first 80 deg removed,
  Publ. 6 Sec. 2.7). Its temperature datum is the corrected trace at IVC, so
  p_ivc is not one of its parameters (Publ. 6 Sec. 5.2).

Minimisation (Publ. 6 Sec. 4.2): V_N = ½ Σ r_i², Levenberg-Marquardt
(``scipy.optimize.least_squares(method="lm")``, MINPACK) on scaled parameters
x = D Θ: ``x_scale`` is |Θ_i| of the starting point for the multiplicative
parameters (D_ii = 1/Θ_i, the thesis's choice) and the Table 2 size for the
additive ones whose nominal value is zero (θ0: 1 deg, p0: 0.1 bar). The
Jacobian is a central difference in the scaled variables.

Evaluation (Publ. 6 Sec. 4.3): with J_x the N x n Jacobian of r in x, the
Gauss-Newton Hessian is H = J_xᵀ J_x (the thesis writes J Jᵀ with its J =
[∇r_1 ... ∇r_N], n x N: the same n x n matrix). ``rcond`` is κ⁻¹ = λ_min/λ_max
of H (from the singular values of J_x, so it is accurate down to ~1e-30), and
the eigenvector of λ_min is the direction in which V_N changes least.
:func:`systematic` is the elimination procedure of Sec. 4.3.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares

from plant.heat_release import (
    cumulative,
    hermite,
    pivc_from_trace,
    polytropic_offset,
    rate_terms,
    undo_leakage,
    with_clearance,
)
from plant.params import (
    COMPRESSION_RATIO_RANGE,
    IDENTIFY_PARAMETERS,
    IDENTIFY_RESIDUALS,
    IDENTIFY_VALUE_RANGES,
    EngineGeometry,
    HeatReleaseParams,
)
from plant.pressure import simulate_pressure_cycle
from plant.sensors import leakage_drift_pa
from plant.traces import PressureTrace, check_coverage

# Approximate sizes, Publ. 6 Table 2 (V_cr: 0.5 % of V_c)
SIZES = {"gamma300": 1.35, "c1": 1.0, "theta0_deg": 1.0, "vc_m3": 6.3e-5,
         "vcr_m3": 0.005 * 6.3e-5, "p0_pa": 0.1e5, "gain": 1.0, "tw_k": 450.0,
         "tivc_k": 300.0, "pivc_pa": 0.5e5}
ADDITIVE = ("theta0_deg", "p0_pa")  # nominal zero: scaled by their Table 2 size
# Publ. 6 Sec. 6: identifiable without numerical difficulties
IDENTIFIABLE = ("gamma300", "theta0_deg", "p0_pa", "pivc_pa")
# The order in which Publ. 6 Sec. 5.1 removed them; used to break near-ties
REMOVAL_ORDER = ("gain", "tivc_k", "vcr_m3", "c1", "p0_pa", "tw_k", "theta0_deg", "vc_m3",
                 "pivc_pa", "gamma300")
EDGE_MARGIN_DEG = 3.0  # samples kept inside [IVC, EVO] by this much: room for theta0
TIE_FRACTION = 0.8  # components within 20 % of the largest count as a tie
PENALTY = 1e9  # residual of a parameter point where the model is undefined
TEMP_RANGE_K = (150.0, 2000.0)  # T_w, T_ivc outside this are not the model's gas and walls
MAX_NFEV_PER_PARAMETER = 25
VCR_FRACTION_RANGE = (0.0, 0.10)  # of V_c: the range of vcr_m3


def residual_parameters(residual: str) -> tuple[str, ...]:
    """The parameters a residual depends on."""
    if residual not in IDENTIFY_RESIDUALS:
        raise ValueError(f"unknown residual {residual!r} ({', '.join(IDENTIFY_RESIDUALS)})")
    return IDENTIFY_PARAMETERS if residual == "pressure" else tuple(n for n in IDENTIFY_PARAMETERS
                                                            if n != "pivc_pa")


@dataclass(frozen=True)
class MotoredModel:
    """The known part of the model: geometry, fixed heat-release constants, speed.

    The motored γ slope ``heat_release.b_motored`` is used (Publ. 6 Sec. 2.2);
    C2 does not enter a motored cycle. ``step_deg`` is the RK4 step of the
    pressure prediction. ``tau_c_s``: the sensor is the dynamic model of Publ. 6
    eq. 9 with this (calibrated) leakage time constant, else the static eq. 8."""

    geometry: EngineGeometry
    heat_release: HeatReleaseParams
    rpm: float
    step_deg: float = 1.0
    tau_c_s: float | None = None

    def records(self, th: Mapping[str, float]) -> tuple[EngineGeometry, HeatReleaseParams]:
        """Geometry and heat-release parameters at the parameter point ``th``."""
        g = with_clearance(self.geometry, th["vc_m3"])
        hr = replace(self.heat_release, gamma300=th["gamma300"], c1=th["c1"], t_w_k=th["tw_k"],
                     t_ivc_k=th["tivc_k"], p_ivc_pa=th["pivc_pa"],
                     vcr_frac=th["vcr_m3"] / th["vc_m3"])
        return g, hr


def nominal_parameters(model: MotoredModel, trace: PressureTrace,
                       fixed: Mapping[str, float] | None = None) -> dict[str, float]:
    """The starting point: the model's values, θ0 = 0, C = 1 (or as ``fixed`` says),
    p0 from a polytropic pegging (κ = γ300) over the first 80 deg after IVC and
    p_ivc from the corrected trace at IVC."""
    fixed = dict(fixed or {})
    unknown = set(fixed) - set(IDENTIFY_PARAMETERS)
    if unknown:
        raise ValueError(f"unknown parameter(s) {sorted(unknown)} "
                         f"(known: {', '.join(IDENTIFY_PARAMETERS)})")
    g, hr = model.geometry, model.heat_release
    th = {"gamma300": hr.gamma300, "theta0_deg": 0.0, "gain": 1.0, "c1": hr.c1,
          "tw_k": hr.t_w_k, "tivc_k": hr.t_ivc_k, "vc_m3": g.clearance_m3,
          "vcr_m3": hr.vcr_frac * g.clearance_m3}
    th.update({k: v for k, v in fixed.items() if k not in ("p0_pa", "pivc_pa")})
    geo = with_clearance(g, th["vc_m3"])
    theta = trace.theta_deg + th["theta0_deg"]
    p0 = fixed.get("p0_pa")
    if p0 is None:
        p0 = polytropic_offset(theta, trace.pressure_pa, geo, th["gamma300"], g.ivc_deg + 80.0)
    th["p0_pa"] = p0
    pivc = fixed.get("pivc_pa")
    if pivc is None:
        p = (trace.pressure_pa - p0) / th["gain"]
        pivc = pivc_from_trace(theta, p, g.ivc_deg)
    th["pivc_pa"] = pivc
    return {n: float(th[n]) for n in IDENTIFY_PARAMETERS}


def sample_window(model: MotoredModel, trace: PressureTrace, theta0_deg: float) -> np.ndarray:
    """Indices of the samples used: true angle inside [IVC, EVO] by ``EDGE_MARGIN_DEG``."""
    g = model.geometry
    check_coverage(trace, g.ivc_deg, g.evo_deg, theta0_deg)
    th = trace.theta_deg + theta0_deg
    return np.flatnonzero((th >= g.ivc_deg + EDGE_MARGIN_DEG) & (th <= g.evo_deg - EDGE_MARGIN_DEG))


def predicted_pressure(model: MotoredModel, theta_rec: np.ndarray,
                       th: Mapping[str, float]) -> np.ndarray:
    """C p(θ_rec + θ0; Θ) + p0: the measured pressure the model predicts (Publ. 6 eq. 12)."""
    g, hr = model.records(th)
    tr = simulate_pressure_cycle(g, hr, model.rpm, None, step_deg=model.step_deg)
    p, dp = tr.pressure_pa, tr.dpdtheta_pa_per_deg
    if model.tau_c_s is not None:  # Publ. 6 eq. 9: C (p - Δp) + p0
        drift = leakage_drift_pa(tr.theta_deg, p, model.rpm, model.tau_c_s)
        p, dp = p - drift, dp - np.gradient(drift, tr.theta_deg)
    return th["gain"] * hermite(tr.theta_deg, p, dp, theta_rec + th["theta0_deg"]) + th["p0_pa"]


def value_range(name: str, model: MotoredModel) -> tuple[float, float, str]:
    """(low, high, unit) of a value given for parameter ``name`` (see IDENTIFY_VALUE_RANGES);
    the volumes' follow the model's displacement and clearance volume."""
    if name == "vc_m3":
        vd = model.geometry.displacement_m3
        lo_r, hi_r = COMPRESSION_RATIO_RANGE
        return vd / (hi_r - 1.0), vd / (lo_r - 1.0), f"m^3 (compression ratio {lo_r:g}-{hi_r:g})"
    if name == "vcr_m3":
        vc = model.geometry.clearance_m3
        lo_f, hi_f = VCR_FRACTION_RANGE
        return lo_f * vc, hi_f * vc, f"m^3 ({100 * lo_f:g}-{100 * hi_f:g} % of V_c)"
    if name not in IDENTIFY_VALUE_RANGES:
        raise ValueError(f"unknown parameter {name!r} (known: {', '.join(IDENTIFY_PARAMETERS)})")
    return IDENTIFY_VALUE_RANGES[name]


def outside_domain(th: Mapping[str, float]) -> list[str]:
    """The parameters of ``th`` outside the physical domain of the model; there r
    is a flat penalty, which LM backs away from. (Without it an over-parameterised
    fit can slide down the T_ivc-T_w-C1 valley to gas temperatures of a few
    kelvin.) V_cr may go negative, as the thesis saw (Sec. 5.1)."""
    ok = {"gain": 0.1 < th["gain"] < 10.0, "c1": 0.0 <= th["c1"] < 50.0,
          "tw_k": TEMP_RANGE_K[0] < th["tw_k"] < TEMP_RANGE_K[1],
          "tivc_k": TEMP_RANGE_K[0] < th["tivc_k"] < TEMP_RANGE_K[1],
          "vc_m3": th["vc_m3"] > 0.0, "pivc_pa": th["pivc_pa"] > 0.0,
          "gamma300": 1.05 < th["gamma300"] < 1.8,
          "theta0_deg": abs(th["theta0_deg"]) < EDGE_MARGIN_DEG}
    return [n for n, good in ok.items() if not good]  # NaN fails every test: outside


def _valid(th: Mapping[str, float]) -> bool:
    """Inside the model's domain (:func:`outside_domain` is empty)."""
    return not outside_domain(th)


class Residual:
    """r(Θ) of one motored trace on a fixed set of samples (Publ. 6 eqs. 11-12)."""

    def __init__(self, model: MotoredModel, trace: PressureTrace, kind: str,
                 theta0_deg: float = 0.0):
        residual_parameters(kind)
        self.model, self.trace, self.kind = model, trace, kind
        self.idx = sample_window(model, trace, theta0_deg)
        self.theta_rec = trace.theta_deg[self.idx]
        self.p_meas = trace.pressure_pa[self.idx]
        self.dpm = np.gradient(trace.pressure_pa, trace.theta_deg)[self.idx]

    def __len__(self) -> int:
        return len(self.idx)

    def __call__(self, th: Mapping[str, float]) -> np.ndarray:
        if not _valid(th):
            return np.full(len(self), PENALTY)
        if self.kind == "pressure":
            r = predicted_pressure(self.model, self.theta_rec, th) - self.p_meas
        else:
            r = self.heat_release(th)
        return r if np.all(np.isfinite(r)) else np.full(len(self), PENALTY)

    def heat_release(self, th: Mapping[str, float]) -> np.ndarray:
        """Q_i(Θ) from the corrected measured pressure (Publ. 6 eqs. 10, 6; Sec. 2.7)."""
        g, hr = self.model.records(th)
        theta = self.theta_rec + th["theta0_deg"]
        p = (self.p_meas - th["p0_pa"]) / th["gain"]
        dp = self.dpm / th["gain"]
        if self.model.tau_c_s is not None:
            p = undo_leakage(theta, p, self.model.rpm, self.model.tau_c_s)
            dp = np.gradient(p, self.theta_rec)
        datum = pivc_from_trace(theta, p, g.ivc_deg)
        if not datum > 0.0:
            return np.full(len(self), PENALTY)
        terms = rate_terms(theta, p, dp, g, hr, self.model.rpm, hr.b_motored, datum)
        return cumulative(theta, terms.dqch)


def hessian_analysis(jac_scaled: np.ndarray, names: Sequence[str]
                     ) -> tuple[float, np.ndarray, dict[str, float]]:
    """(κ⁻¹, eigenvalues of H = J_xᵀ J_x descending, weakest eigenvector by name).

    The eigenvector's sign is chosen so that its largest component is positive."""
    _, s, vt = np.linalg.svd(jac_scaled, full_matrices=False)
    lam = s * s
    rcond = float(lam[-1] / lam[0]) if lam[0] > 0.0 else 0.0
    v = vt[-1]
    if v[np.argmax(np.abs(v))] < 0.0:
        v = -v
    return rcond, lam, {n: float(c) for n, c in zip(names, v, strict=True)}


@dataclass(frozen=True)
class FitResult:
    """The outcome of one Levenberg-Marquardt fit."""

    estimates: dict[str, float]  # all parameters: the free ones estimated, the rest fixed
    free: tuple[str, ...]
    loss: float  # V_N = ½ Σ r²  (Pa² for the pressure residual, J² for heat release)
    rms: float  # sqrt(mean r²)
    rcond: float  # κ⁻¹ of H = J_xᵀ J_x in scaled variables
    eigenvalues: np.ndarray
    weakest: dict[str, float]
    jac_scaled: np.ndarray
    scale: dict[str, float]
    nfev: int
    status: int  # least_squares status: 0 = stopped at max_nfev (not converged)
    residual: str
    n_samples: int

    @property
    def converged(self) -> bool:
        return self.status > 0

    def to_dict(self) -> dict:
        return {"estimates": {n: self.estimates[n] for n in self.free},
                "fixed": {n: v for n, v in self.estimates.items() if n not in self.free},
                "loss": self.loss, "rms": self.rms, "rcond": self.rcond,
                "weakest_eigenvector": self.weakest, "nfev": self.nfev,
                "converged": self.converged}


def _scales(start: Mapping[str, float], free: Sequence[str]) -> np.ndarray:
    return np.array([SIZES[n] if n in ADDITIVE or start[n] == 0.0 else abs(start[n])
                     for n in free])


def fit(model: MotoredModel, trace: PressureTrace, free: Sequence[str],
        start: Mapping[str, float] | None = None, residual: str = "pressure",
        rel_step: float = 1e-4) -> FitResult:
    """Levenberg-Marquardt fit of the ``free`` parameters to one motored trace.

    ``start`` is the full parameter point to start from (the fixed parameters
    stay at its values); default :func:`nominal_parameters`."""
    allowed = residual_parameters(residual)
    free = tuple(free)
    bad = [n for n in free if n not in allowed]
    if bad:
        why = (" (the heat-release residual takes p_ivc from the trace, Publ. 6 Sec. 5.2)"
               if "pivc_pa" in bad and residual == "heat-release" else "")
        raise ValueError(f"{bad[0]!r} is not a parameter of the {residual} residual{why}")
    if not free:
        raise ValueError("no free parameters")
    if len(set(free)) != len(free):
        raise ValueError("a free parameter is listed twice")
    start = dict(start or nominal_parameters(model, trace))
    r = Residual(model, trace, residual, start["theta0_deg"])
    scale = _scales(start, free)

    def point(x: np.ndarray) -> dict[str, float]:
        th = dict(start)
        th.update(zip(free, (float(v) for v in x), strict=True))
        return th

    def fun(x: np.ndarray) -> np.ndarray:
        return r(point(x))

    def jac(x: np.ndarray) -> np.ndarray:
        """Central differences; one-sided on the edge of the physical domain."""
        out = np.empty((len(r), len(free)))
        f0 = None
        for j in range(len(free)):
            h = rel_step * scale[j]
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            up, down = _valid(point(xp)), _valid(point(xm))
            if up and down or not (up or down):
                out[:, j] = (fun(xp) - fun(xm)) / (2.0 * h)
                continue
            f0 = fun(x) if f0 is None else f0
            out[:, j] = (fun(xp) - f0) / h if up else (f0 - fun(xm)) / h
        return out

    x0 = np.array([start[n] for n in free])
    res = least_squares(fun, x0, jac=jac, method="lm", x_scale=scale, ftol=1e-12, xtol=1e-12,
                        gtol=1e-12, max_nfev=MAX_NFEV_PER_PARAMETER * (len(free) + 1))
    est = point(res.x)
    js = res.jac * scale[None, :]
    rcond, lam, weakest = hessian_analysis(js, free)
    return FitResult(
        estimates=est, free=free, loss=float(res.cost), rms=float(np.sqrt(np.mean(res.fun**2))),
        rcond=rcond, eigenvalues=lam, weakest=weakest, jac_scaled=js,
        scale=dict(zip(free, scale.tolist(), strict=True)), nfev=int(res.nfev),
        status=int(res.status), residual=residual, n_samples=len(r))


@dataclass(frozen=True)
class Identification:
    """Fits of several motored cycles of one operating point and their average (Sec. 5.5)."""

    fits: list[FitResult]
    free: tuple[str, ...]
    estimates: dict[str, float]  # mean over cycles
    std: dict[str, float]  # sample standard deviation over cycles (0 for one cycle)
    loss: float  # mean V_N per cycle
    rcond: float  # of the summed Hessian Σ_k H_k
    weakest: dict[str, float]
    eigenvalues: np.ndarray = field(repr=False)

    def to_dict(self) -> dict:
        return {
            "estimates": {n: self.estimates[n] for n in self.free},
            "std": {n: self.std[n] for n in self.free},
            "fixed": {n: v for n, v in self.estimates.items() if n not in self.free},
            "loss": self.loss,
            "rcond": self.rcond,
            "hessian": "J^T J of the N x n Jacobian in scaled parameters, summed over cycles",
            "weakest_eigenvector": self.weakest,
            "residual": self.fits[0].residual,
            "cycles": len(self.fits),
            "per_cycle": [{"estimates": {n: f.estimates[n] for n in self.free},
                           "loss": f.loss, "rcond": f.rcond, "converged": f.converged}
                          for f in self.fits],
        }


def identify(model: MotoredModel, traces: Sequence[PressureTrace], free: Sequence[str],
             residual: str = "pressure", fixed: Mapping[str, float] | None = None
             ) -> Identification:
    """Fit every cycle from its own nominal start, then average (Publ. 6 Sec. 5.5).

    The Hessian reported is Σ_k J_kᵀ J_k with every cycle's Jacobian in the same
    scaled variables (the mean of the cycles' scales): the Hessian of a joint fit."""
    if not traces:
        raise ValueError("no cycles to identify")
    free = tuple(free)
    fits = []
    for tr in traces:
        start = nominal_parameters(model, tr, fixed)
        bad = outside_domain(start)
        if bad:  # every residual would be the penalty: a "fit" of nothing
            label = f"{tr.source} cycle {tr.cycle}" if tr.cycle else tr.source
            shown = ", ".join(f"{n} {start[n]:.4g}" for n in bad)
            raise ValueError(f"{label}: the starting point is outside the model's domain "
                             f"({shown}); give other values (--set)")
        fits.append(fit(model, tr, free, start, residual))
    names = list(IDENTIFY_PARAMETERS)
    est = {n: float(np.mean([f.estimates[n] for f in fits])) for n in names}
    std = {n: float(np.std([f.estimates[n] for f in fits], ddof=1)) if len(fits) > 1 else 0.0
           for n in names}
    common = np.mean([[f.scale[n] for n in free] for f in fits], axis=0)
    h = sum((f.jac_scaled / np.array([f.scale[n] for n in free]) * common).T
            @ (f.jac_scaled / np.array([f.scale[n] for n in free]) * common) for f in fits)
    lam, vec = np.linalg.eigh(h)
    # eigh is accurate to ~1e-16 relative; for one cycle use the SVD figures
    if len(fits) == 1:
        rcond, lam_desc, weakest = fits[0].rcond, fits[0].eigenvalues, fits[0].weakest
    else:
        lam_desc = lam[::-1]
        rcond = float(max(lam[0], 0.0) / lam[-1]) if lam[-1] > 0.0 else 0.0
        v = vec[:, 0]
        if v[np.argmax(np.abs(v))] < 0.0:
            v = -v
        weakest = {n: float(c) for n, c in zip(free, v, strict=True)}
    return Identification(fits=fits, free=free, estimates=est, std=std,
                          loss=float(np.mean([f.loss for f in fits])), rcond=rcond,
                          weakest=weakest, eigenvalues=lam_desc)


@dataclass(frozen=True)
class EliminationStep:
    """One pass of Publ. 6 Sec. 4.3: the fit with ``free``, and what was removed."""

    free: tuple[str, ...]
    identification: Identification
    removed: str | None

    @property
    def rcond(self) -> float:
        return self.identification.rcond

    @property
    def loss(self) -> float:
        return self.identification.loss

    def to_dict(self) -> dict:
        ident = self.identification
        return {"free": list(self.free), "rcond": ident.rcond, "loss": ident.loss,
                "removed": self.removed, "weakest_eigenvector": ident.weakest,
                "converged": all(f.converged for f in ident.fits),
                "estimates": {n: ident.estimates[n] for n in self.free}}


def choose_removal(weakest: Mapping[str, float]) -> str:
    """The parameter with least influence on V_N: the largest component of the weakest
    eigenvector; components within 20 % of it are a tie, broken by the order in
    which Publ. 6 Sec. 5.1 removed parameters (measurable-by-other-means first)."""
    top = max(abs(v) for v in weakest.values())
    tied = [n for n, v in weakest.items() if abs(v) >= TIE_FRACTION * top]
    return min(tied, key=REMOVAL_ORDER.index)


def systematic(model: MotoredModel, traces: Sequence[PressureTrace],
               free: Sequence[str] | None = None, residual: str = "pressure",
               fixed: Mapping[str, float] | None = None) -> list[EliminationStep]:
    """The elimination procedure of Publ. 6 Sec. 4.3.

    1. start with all parameters (or ``free``) free; 2. fit; 3. κ⁻¹ and the
    weakest eigenvector of H; 4. fix the parameter with least influence on V_N
    (:func:`choose_removal`) at its nominal value; 5. repeat while any is free.
    Every fit starts from the nominal point, so the steps are comparable."""
    current = list(free or residual_parameters(residual))
    steps = []
    while current:
        ident = identify(model, traces, current, residual, fixed)
        removed = choose_removal(ident.weakest) if len(current) > 1 else None
        steps.append(EliminationStep(tuple(current), ident, removed))
        if removed is None:
            break
        current.remove(removed)
    return steps





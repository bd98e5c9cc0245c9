"""The single-zone model run backwards: gross heat release from a measured pressure.

Publ. 6 eq. 6 (= Publ. 7 eq. 1, Publ. 6 eq. 2 written per degree):

    dQch/dθ = γ/(γ-1) p dV/dθ + 1/(γ-1) V dp/dθ + dQht/dθ
              + dp/dθ V_cr/T_w (T/(γ-1) - ln((γ-1)/(γ'-1))/b + T')

with the same sub-models as the plant's forward model (:mod:`plant.pressure`):

* γ(T) = γ300 + b (T - 300), b = b_firing for a firing trace and b_motored for a
  motored one (Publ. 6 Sec. 2.2);
* T from the IVC datum, p V = (p_ivc V_ivc / T_ivc) T (Publ. 6 Sec. 2.3); p_ivc
  is given or read off the corrected trace at IVC;
* Woschni (Publ. 6 eqs. 3-5) with p in bar and B^-0.2, dt/dθ = 1/(6 n) s per
  degree; the combustion term (p - p_m) uses the model's own motored pressure
  for the same IVC state (zero before ignition, where the cycle is motored);
* crevice primes by flow direction (Publ. 6 Sec. 2.4): into the crevice
  (dp >= 0) T' = T, γ' = γ (the log term vanishes); out of it T' = T_w,
  γ' = γ(T_w).

The measurement chain is undone first (Publ. 6 eq. 10): p = (p_m - p0)/C,
dp/dθ = (dp_m/dθ)/C with the central difference of Publ. 6 Sec. 3.3, and the
volume is taken at the true crank angle θ + θ0 (Publ. 6 Sec. 3.2). The offset
p0 is given or found by pegging (:func:`peg_offset`).

Initial value (Publ. 6 Sec. 2.7): Q_ch starts at zero and the mean over the
first 80 deg is subtracted. The MFB profile is x_b = Q_ch / max Q_ch
(Publ. 7 Sec. 4.1); the 10/45/50/85 % angles are the last upward crossings
before the maximum, Δθ_d = θ10 - θ_ig and Δθ_b = θ85 - θ10 (Publ. 7 Sec. 4.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from plant.geometry import dvolume, volume, wall_area_m2
from plant.params import MFB_LEVELS, PEG_METHODS, EngineGeometry, HeatReleaseParams
from plant.pressure import simulate_pressure_cycle
from plant.traces import PressureTrace, TraceError, check_coverage

ZERO_WINDOW_DEG = 80.0  # Publ. 6 Sec. 2.7
PIVC_FIT_DEG = 10.0  # the IVC datum: quadratic fit of the first 10 deg of the trace


@dataclass(frozen=True)
class SensorModel:
    """The measurement chain to undo (Publ. 6 eq. 8 and Sec. 3.2).

    ``gain`` C, ``offset_pa`` p0 (None: pegged with ``peg``), and the phasing
    ``theta0_deg``: the true crank angle of a sample is θ_rec + θ0. With
    ``tau_c_s`` the charge-amplifier leakage of Publ. 6 eq. 9 is undone too
    (:func:`undo_leakage`); None is the static model, eq. 8.
    """

    gain: float = 1.0
    offset_pa: float | None = None
    theta0_deg: float = 0.0
    peg: str = "model"
    tau_c_s: float | None = None


@dataclass(frozen=True)
class HeatReleaseTerms:
    """The right-hand side of Publ. 6 eq. 6 at each sample, per degree (J/deg)."""

    dqch: np.ndarray
    work: np.ndarray  # γ/(γ-1) p dV
    internal: np.ndarray  # V dp/(γ-1)
    heat_transfer: np.ndarray
    crevice: np.ndarray
    temperature_k: np.ndarray
    gamma: np.ndarray
    volume_m3: np.ndarray


def with_clearance(geometry: EngineGeometry, vc_m3: float | None) -> EngineGeometry:
    """The geometry with clearance volume V_c (the compression ratio follows)."""
    if vc_m3 is None:
        return geometry
    if not vc_m3 > 0.0:
        raise ValueError(f"clearance volume must be positive, got {vc_m3:g} m^3")
    return replace(geometry, compression_ratio=1.0 + geometry.displacement_m3 / vc_m3)


def hermite(nodes: np.ndarray, y: np.ndarray, dy: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolant of (y, dy/dx) on a uniform grid ``nodes`` at ``x``
    (the end cubics extrapolate a little past the grid)."""
    h = (nodes[-1] - nodes[0]) / (len(nodes) - 1)
    k = np.clip(np.floor((x - nodes[0]) / h).astype(np.int64), 0, len(nodes) - 2)
    s = (x - nodes[k]) / h
    s2, s3 = s * s, s * s * s
    return ((2 * s3 - 3 * s2 + 1) * y[k] + (s3 - 2 * s2 + s) * h * dy[k]
            + (-2 * s3 + 3 * s2) * y[k + 1] + (s3 - s2) * h * dy[k + 1])


def rate_terms(theta_deg: np.ndarray, p: np.ndarray, dp: np.ndarray, geometry: EngineGeometry,
               hr: HeatReleaseParams, rpm: float, b: float, pivc_pa: float,
               motored_pa: np.ndarray | None = None) -> HeatReleaseTerms:
    """Publ. 6 eq. 6 evaluated sample by sample (numpy; θ are true crank angles).

    ``motored_pa`` is p_m of Woschni's combustion term (None: motored, w = 2.28 U_p).
    Pressures are clipped at 1 Pa inside the heat-transfer law so that a badly
    pegged trace gives a wrong heat release, not NaN."""
    g = geometry
    V = volume(g, theta_deg)
    dV = dvolume(g, theta_deg)
    v_ivc = float(volume(g, g.ivc_deg))
    cmass = pivc_pa * v_ivc / hr.t_ivc_k
    T = p * V / cmass
    gam = hr.gamma300 + b * (T - 300.0)
    gm1 = gam - 1.0
    # Woschni, Publ. 6 eqs. 3-5: h = C1 130 B^-0.2 p^0.8 T^-0.53 w^0.8, p in bar
    up = 2.0 * g.stroke_m * rpm / 60.0
    w = np.full_like(p, up)
    if motored_pa is not None and hr.c2 != 0.0:
        w = up + 3.4e-3 * hr.c2 * g.displacement_m3 / v_ivc * (p - motored_pa) / pivc_pa \
            * hr.t_ivc_k
        w = np.maximum(w, 0.0)
    w = 2.28 * w
    pc = np.maximum(p, 1.0)
    tc = np.maximum(T, 1.0)
    h = hr.c1 * 130.0 * g.bore_m**-0.2 * (pc * 1e-5 * w) ** 0.8 * tc**-0.53
    dqht = h * wall_area_m2(V, g.bore_m) * (T - hr.t_w_k) / (6.0 * rpm)
    # Crevice at wall temperature, primes by flow direction (Publ. 6 Sec. 2.4)
    vcr = hr.vcr_frac * g.clearance_m3
    gw = hr.gamma300 + b * (hr.t_w_k - 300.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out_of = T / gm1 - np.log(gm1 / (gw - 1.0)) / b + hr.t_w_k
    brack = np.where(dp >= 0.0, T / gm1 + T, out_of)
    crevice = dp * vcr / hr.t_w_k * brack
    work = gam / gm1 * p * dV
    internal = V * dp / gm1
    return HeatReleaseTerms(work + internal + dqht + crevice, work, internal, dqht, crevice,
                            T, gam, V)


def cumulative(theta_deg: np.ndarray, rate: np.ndarray,
               zero_window_deg: float = ZERO_WINDOW_DEG) -> np.ndarray:
    """Q(θ) by the trapezoidal rule from Q = 0 at the first sample, less its mean
    over the first ``zero_window_deg`` (Publ. 6 Sec. 2.7)."""
    q = np.r_[0.0, np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(theta_deg))]
    window = theta_deg <= theta_deg[0] + zero_window_deg
    return q - float(np.mean(q[window]))


def undo_leakage(theta_deg: np.ndarray, u: np.ndarray, rpm: float, tau_c_s: float
                 ) -> np.ndarray:
    """Invert the leaking charge amplifier of Publ. 6 eq. 9 (as :mod:`plant.sensors`
    models it): given u = (p_m - p0)/C = p - Δp, return p.

    With G p = p - z and dz/dt = (p - z)/τ_c, p - z = u - z(0), so the drift is
    explicit: Δp(t) = z - z(0) = ∫ (u - z(0))/τ_c dt, with dt = dθ/(6 n). z(0) is
    the amplifier's steady state, the long-run mean of p
    (:func:`plant.sensors.leak_reference_pa`), which needs p: two fixed-point
    passes (Δp is a fraction of a per cent of p)."""
    from plant.sensors import leak_reference_pa

    p = np.asarray(u, dtype=float)
    dt = np.diff(theta_deg) / (6.0 * rpm)
    for _ in range(3):
        z0 = leak_reference_pa(theta_deg, p)
        f = (u - z0) / tau_c_s
        drift = np.r_[0.0, np.cumsum(0.5 * (f[1:] + f[:-1]) * dt)]
        p = u + drift
    return p


def pivc_from_trace(theta_deg: np.ndarray, p: np.ndarray, ivc_deg: float) -> float:
    """The IVC datum read off the corrected trace: a quadratic fitted to the first
    ``PIVC_FIT_DEG`` degrees, evaluated at IVC (noise averaged over ~10 samples)."""
    sel = theta_deg <= theta_deg[0] + PIVC_FIT_DEG
    if np.count_nonzero(sel) < 4:
        sel = slice(0, min(len(p), 4))
    x = theta_deg[sel] - ivc_deg
    coef = np.polyfit(x, p[sel], 2 if len(x) > 4 else 1)
    return float(np.polyval(coef, 0.0))


def polytropic_offset(theta_deg: np.ndarray, p_meas: np.ndarray, geometry: EngineGeometry,
                      kappa: float, end_deg: float) -> float:
    """Pegging by a polytropic compression with a fixed exponent (Randolph's method 1,
    Publ. 6 Sec. 5.4): p_m = a V^-κ + p0 fitted over the samples up to ``end_deg``
    (linear least squares in a and p0); returns p0 in measured units."""
    sel = theta_deg <= end_deg
    if np.count_nonzero(sel) < 3:
        raise TraceError(f"pegging needs samples before {end_deg:g} deg")
    x = volume(geometry, theta_deg[sel]) ** -kappa
    a = np.vstack([x, np.ones_like(x)]).T
    (_, p0), *_ = np.linalg.lstsq(a, p_meas[sel], rcond=None)
    return float(p0)


@dataclass(frozen=True)
class HeatReleaseResult:
    """A heat-release analysis of one trace (true crank angles, SI units)."""

    theta_deg: np.ndarray
    pressure_pa: np.ndarray  # corrected: (p_m - p0)/C
    dpdtheta_pa_per_deg: np.ndarray
    terms: HeatReleaseTerms
    qch_j: np.ndarray  # cumulative gross heat release, zeroed per Publ. 6 Sec. 2.7
    xb: np.ndarray
    qch_total_j: float  # max Q_ch, the normaliser of x_b
    mfb_deg: dict[float, float]
    ignition_deg: float | None
    offset_pa: float
    gain: float
    theta0_deg: float
    pivc_pa: float
    peg: str

    @property
    def dtd_deg(self) -> float:
        """Flame-development angle: ignition to 10 % burned (NaN without an ignition angle)."""
        if self.ignition_deg is None:
            return math.nan
        return self.mfb_deg[0.10] - self.ignition_deg

    @property
    def dtb_deg(self) -> float:
        """Rapid-burn angle: 10 % to 85 % burned."""
        return self.mfb_deg[0.85] - self.mfb_deg[0.10]

    def summary(self) -> dict:
        return {
            "mfb10_deg": self.mfb_deg[0.10],
            "mfb45_deg": self.mfb_deg[0.45],
            "mfb50_deg": self.mfb_deg[0.50],
            "mfb85_deg": self.mfb_deg[0.85],
            "dtd_deg": self.dtd_deg,
            "dtb_deg": self.dtb_deg,
            "qch_total_j": self.qch_total_j,
            "spark_advance_deg": None if self.ignition_deg is None else -self.ignition_deg,
            "p0_pa": self.offset_pa,
            "gain": self.gain,
            "theta0_deg": self.theta0_deg,
            "pivc_pa": self.pivc_pa,
            "peg": self.peg,
        }


def mfb_angles(theta_deg: np.ndarray, xb: np.ndarray,
               levels: tuple[float, ...] = MFB_LEVELS) -> dict[float, float]:
    """Crank angle of each MFB level: the last upward crossing before the maximum
    (linear interpolation), so noise before the burn or after it cannot win."""
    k = int(np.argmax(xb))
    out = {}
    for level in levels:
        below = np.flatnonzero(xb[: k + 1] < level)
        if len(below) == 0 or below[-1] >= k:
            out[level] = math.nan
            continue
        j = int(below[-1])
        y0, y1 = xb[j], xb[j + 1]
        out[level] = float(theta_deg[j] + (level - y0) / (y1 - y0) * (theta_deg[j + 1]
                                                                       - theta_deg[j]))
    return out


def _window_end(geometry: EngineGeometry, ignition_deg: float | None) -> float:
    """End of the pre-combustion window used for pegging and the zero level."""
    end = geometry.ivc_deg + ZERO_WINDOW_DEG
    if ignition_deg is not None:
        end = min(end, ignition_deg - 2.0)
    return end


def peg_offset(theta_rec: np.ndarray, p_meas: np.ndarray, geometry: EngineGeometry,
               hr: HeatReleaseParams, rpm: float, b: float, sensor: SensorModel,
               ignition_deg: float | None = None, pivc_pa: float | None = None) -> float:
    """The sensor offset p0 (measured units) of one cycle.

    ``polytropic``: :func:`polytropic_offset` with κ = γ300. ``model`` (default):
    the offset for which the model's heat release over the compression before
    the spark (IVC to IVC + 80 deg, or to 2 deg before ignition) is flattest,
    i.e. the heat-release residual of Publ. 6 eq. 11 over that window, with
    p0 the only free parameter (started from the polytropic value)."""
    theta = theta_rec + sensor.theta0_deg
    end = _window_end(geometry, ignition_deg)
    p0 = polytropic_offset(theta, p_meas, geometry, hr.gamma300, end)
    if sensor.peg == "polytropic":
        return p0
    if sensor.peg != "model":
        raise ValueError(f"unknown pegging method {sensor.peg!r} ({', '.join(PEG_METHODS)})")
    sel = theta <= end
    th_r, th, pm = theta_rec[sel], theta[sel], p_meas[sel]
    dpm = np.gradient(p_meas, theta_rec)[sel] / sensor.gain

    def resid(x: np.ndarray) -> np.ndarray:
        p = (pm - x[0]) / sensor.gain
        datum = pivc_pa if pivc_pa is not None else pivc_from_trace(th, p, geometry.ivc_deg)
        terms = rate_terms(th, p, dpm, geometry, hr, rpm, b, max(datum, 1.0))
        q = cumulative(th_r, terms.dqch, zero_window_deg=math.inf)
        return q

    fit = least_squares(resid, [p0], method="lm", x_scale=[1e4])
    return float(fit.x[0])


def motored_companion(theta_deg: np.ndarray, geometry: EngineGeometry, hr: HeatReleaseParams,
                      rpm: float, b: float, pivc_pa: float, step_deg: float = 0.5
                      ) -> np.ndarray:
    """The model's motored pressure at ``theta_deg`` for the same IVC state and the
    same γ slope as the firing analysis (the companion of Woschni's p_f - p_m)."""
    tr = simulate_pressure_cycle(geometry, replace(hr, b_motored=b, p_ivc_pa=pivc_pa), rpm, None,
                        step_deg=step_deg)
    return hermite(tr.theta_deg, tr.pressure_pa, tr.dpdtheta_pa_per_deg, theta_deg)


def analyse(trace: PressureTrace, geometry: EngineGeometry, hr: HeatReleaseParams, rpm: float,
            sensor: SensorModel | None = None, ignition_deg: float | None = None,
            motored: bool = False, pivc_pa: float | None = None) -> HeatReleaseResult:
    """Heat-release analysis of one measured trace (see the module docstring).

    ``ignition_deg`` (= -SA) gives Δθ_d and bounds the pegging window; without
    it Δθ_d is NaN. ``motored`` analyses a motored cycle (b_motored, no
    combustion term). ``pivc_pa`` fixes the temperature datum (else read off
    the corrected trace at IVC). A motored cycle's Q_ch is returned (it should be
    zero) but its MFB angles are NaN."""
    sensor = sensor or SensorModel()
    if not sensor.gain > 0.0:
        raise ValueError(f"sensor gain must be positive, got {sensor.gain:g}")
    check_coverage(trace, geometry.ivc_deg, geometry.evo_deg, sensor.theta0_deg)
    theta_all = trace.theta_deg + sensor.theta0_deg
    keep = (theta_all >= geometry.ivc_deg - 1e-9) & (theta_all <= geometry.evo_deg + 1e-9)
    # the derivative is taken on the whole trace, then cropped: no end effects at IVC/EVO
    dpm_all = np.gradient(trace.pressure_pa, trace.theta_deg)
    theta_rec, p_meas = trace.theta_deg[keep], trace.pressure_pa[keep]
    theta = theta_all[keep]
    b = hr.b_motored if motored else hr.b_firing
    if sensor.offset_pa is None:
        p0 = peg_offset(theta_rec, p_meas, geometry, hr, rpm, b, sensor,
                        None if motored else ignition_deg, pivc_pa)
    else:
        p0 = sensor.offset_pa
    p = (p_meas - p0) / sensor.gain
    dp = dpm_all[keep] / sensor.gain
    if sensor.tau_c_s is not None:
        p = undo_leakage(theta, p, rpm, sensor.tau_c_s)
        dp = np.gradient(p, theta_rec)
    datum = pivc_pa if pivc_pa is not None else pivc_from_trace(theta, p, geometry.ivc_deg)
    if not datum > 0.0:
        raise TraceError(f"{trace.source}: the corrected pressure at IVC is {datum:.3g} Pa; "
                         "check --p0, --gain and --unit")
    pm = None
    if not motored and hr.c2 != 0.0:
        pm = motored_companion(theta, geometry, hr, rpm, b, datum)
        if ignition_deg is not None:
            pm = np.where(theta > ignition_deg, pm, p)
    terms = rate_terms(theta, p, dp, geometry, hr, rpm, b, datum, pm)
    zero = ZERO_WINDOW_DEG
    if ignition_deg is not None and not motored:
        zero = max(min(zero, ignition_deg - theta[0]), 10.0)
    q = cumulative(theta, terms.dqch, zero)
    qmax = float(np.max(q))
    burned = qmax > 0.0 and not motored  # a motored cycle has no MFB profile
    xb = q / qmax if burned else np.full_like(q, math.nan)
    mfb = mfb_angles(theta, xb) if burned else dict.fromkeys(MFB_LEVELS, math.nan)
    return HeatReleaseResult(
        theta_deg=theta, pressure_pa=p, dpdtheta_pa_per_deg=dp, terms=terms, qch_j=q, xb=xb,
        qch_total_j=qmax, mfb_deg=mfb, ignition_deg=None if motored else ignition_deg,
        offset_pa=float(p0), gain=sensor.gain, theta0_deg=sensor.theta0_deg,
        pivc_pa=float(datum), peg="given" if sensor.offset_pa is not None else sensor.peg)




@dataclass(frozen=True)
class PlantMeasurement:
    """A plant cycle as recorded (``trace``) and what was done to it (the answer)."""

    trace: PressureTrace
    cycle: object  # plant.engine.Cycle: the true trace and descriptors
    offset_pa: float  # the sensor offset p0 drawn for this cycle
    gain: float
    theta0_deg: float


def measured_plant_trace(config, spark_advance_deg: float | None, rng: np.random.Generator,
                         sensor=None, theta0_deg: float = 0.0,
                         burn_angles: tuple[float, float] | None = None,
                         fine_step_deg: float = 0.25, sample_step_deg: float = 1.0
                         ) -> PlantMeasurement:
    """A plant cycle as a lab's indicating system would record it.

    The cycle is simulated on a fine grid (``fine_step_deg``), the measurement
    chain of :mod:`plant.sensors` applied there (gain, per-cycle offset, charge
    leakage), sampled at recorded angles θ_rec on a ``sample_step_deg`` grid
    whose true angles are θ_rec + θ0 (cubic spline of the fine trace), and the
    white noise added per sample. ``config`` is a :class:`plant.engine.EngineConfig`,
    ``sensor`` a :class:`plant.sensors.PressureSensorParams` (default: the plant's)."""
    from scipy.interpolate import CubicSpline

    from plant.engine import run_cycle
    from plant.sensors import PressureSensorParams, SensorDraws, measure_pressure

    sensor = sensor or PressureSensorParams()
    cycle = run_cycle(config, spark_advance_deg, rng, step_deg=fine_step_deg,
                      burn_angles=burn_angles)
    tr = cycle.trace
    offset = float(sensor.offset_mean_pa + sensor.offset_std_pa * rng.standard_normal())
    clean = measure_pressure(tr.theta_deg, tr.pressure_pa, tr.rpm, sensor,
                             SensorDraws(offset, None))
    g = config.geometry
    h = sample_step_deg
    theta_rec = np.arange(math.ceil((g.ivc_deg - theta0_deg) / h - 1e-9),
                          math.floor((g.evo_deg - theta0_deg) / h + 1e-9) + 1) * h
    p_meas = CubicSpline(tr.theta_deg, clean)(theta_rec + theta0_deg)
    p_meas = p_meas + sensor.noise_std_pa * rng.standard_normal(len(theta_rec))
    return PlantMeasurement(PressureTrace(theta_rec, p_meas, "plant"), cycle, offset,
                            sensor.gain, theta0_deg)





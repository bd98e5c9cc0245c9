"""Combustion descriptors of one simulated cycle (Publ. 7 Sec. 3).

* PPP: position of the pressure maximum, located between solver nodes with the
  cubic Hermite interpolant of p and dp/dtheta (both known at every node), so
  it is not quantised to the solver step.
* MFB levels: exact inverse of the Wiebe function the cycle burned with.
* PR = 0.5: normalised pressure ratio PR_N = (p_f/p_m - 1)/max(...) crossing 0.5.
* Work IVC->EVO, IMEP, indicated and brake torque (friction model in params).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit

from plant.params import MFB_LEVELS, EngineGeometry, FrictionModel
from plant.pressure import CycleTrace


@njit(cache=True)
def _hermite_peak(theta, p, dp):
    """:func:`hermite_peak` (numba): (PPP, p at the largest node)."""
    k = np.argmax(p)
    n = len(p)
    if k == 0 or k == n - 1:
        return theta[k], p[k]
    # The derivative changes sign either in [k-1, k] or in [k, k+1].
    i = k - 1 if dp[k] < 0.0 else k
    h = theta[i + 1] - theta[i]
    p0, p1 = p[i], p[i + 1]
    m0, m1 = dp[i] * h, dp[i + 1] * h
    # p(s) = h00 p0 + h10 m0 + h01 p1 + h11 m1, s in [0, 1]; p'(s) = A s^2 + B s + C
    a = 6.0 * p0 + 3.0 * m0 - 6.0 * p1 + 3.0 * m1
    b = -6.0 * p0 - 4.0 * m0 + 6.0 * p1 - 2.0 * m1
    c = m0
    if abs(a) < 1e-12 * (abs(b) + abs(c) + 1e-300):
        s = -c / b if b != 0.0 else 0.5
    else:
        disc = max(b * b - 4.0 * a * c, 0.0)
        roots = ((-b - math.sqrt(disc)) / (2.0 * a), (-b + math.sqrt(disc)) / (2.0 * a))
        # Roots inside [0, 1]; the maximum is where p' goes from + to -, i.e.
        # p'' = 2 A s + B < 0: the first such root, else the first inside.
        first_inside, first_max = -1, -1
        for j in range(2):
            r = roots[j]
            if -1e-9 <= r <= 1.0 + 1e-9:
                if first_inside < 0:
                    first_inside = j
                if first_max < 0 and 2.0 * a * r + b <= 0.0:
                    first_max = j
        if first_max >= 0:
            s = roots[first_max]
        elif first_inside >= 0:
            s = roots[first_inside]
        else:
            s = 0.0 if dp[k] < 0.0 else 1.0
    return theta[i] + min(max(s, 0.0), 1.0) * h, p[k]


@njit(cache=True)
def _level_crossing(theta, y, level, scale):
    """:func:`level_crossing` of y / scale."""
    for j in range(len(y)):
        if y[j] / scale >= level:
            if j == 0:
                return theta[0]
            y0, y1 = y[j - 1] / scale, y[j] / scale
            return theta[j - 1] + (level - y0) / (y1 - y0) * (theta[j] - theta[j - 1])
    return math.nan


@njit(cache=True)
def _pr50(theta, p, pm):
    """:func:`pr50_deg` on arrays."""
    pr = np.empty(len(p))
    for j in range(len(p)):
        pr[j] = p[j] / pm[j] - 1.0
    peak = np.max(pr)
    if peak <= 1e-6:
        return math.nan
    return _level_crossing(theta, pr, 0.5, peak)


@njit(cache=True)
def _trace_peaks(theta, p, dp, pm, firing):
    """(PPP, p_max, PR50) of one trace in one call: :func:`_hermite_peak`, and
    :func:`_pr50` for a firing cycle (NaN for a motored one)."""
    ppp, pmax = _hermite_peak(theta, p, dp)
    return ppp, pmax, _pr50(theta, p, pm) if firing else math.nan


def _floats(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def hermite_peak(theta: np.ndarray, p: np.ndarray, dp: np.ndarray) -> float:
    """Crank angle of the global maximum of p, from the cubic Hermite interpolant.

    On the interval around the largest node where dp changes sign, the
    interpolant's derivative is a quadratic in the local coordinate; its root
    in [0, 1] is the peak. Falls back to the node at the ends of the grid.
    """
    return float(_hermite_peak(_floats(theta), _floats(p), _floats(dp))[0])


def level_crossing(theta: np.ndarray, y: np.ndarray, level: float) -> float:
    """First angle where y rises through ``level`` (linear interpolation); NaN if never."""
    return float(_level_crossing(_floats(theta), _floats(y), float(level), 1.0))


def pr50_deg(trace: CycleTrace) -> float:
    """Where the normalised pressure ratio reaches 0.5 (Publ. 7 Sec. 3)."""
    return float(_pr50(_floats(trace.theta_deg), _floats(trace.pressure_pa),
                       _floats(trace.motored_pressure_pa)))


@dataclass(frozen=True)
class CycleResult:
    """What the plant knows of one cycle (the truth, published for validation)."""

    ppp_deg: float
    mfb10_deg: float
    mfb45_deg: float
    mfb50_deg: float
    mfb85_deg: float
    pr50_deg: float
    work_j: float
    imep_bar: float
    torque_nm: float  # brake torque of the whole engine if every cylinder did this
    indicated_torque_nm: float
    pmax_bar: float
    dtd_deg: float
    dtb_deg: float
    spark_advance_deg: float
    misfire: bool

    def to_dict(self) -> dict:
        return asdict(self)


def brake_torque_nm(
    work_j: float, rpm: float, map_kpa: float, geometry: EngineGeometry, friction: FrictionModel
) -> tuple[float, float]:
    """(indicated, brake) torque of the engine from the closed-cycle work.

    Four-stroke: one cycle per 4 pi rad. Brake = indicated - (FMEP + PMEP) V_d,tot / 4 pi.
    """
    vd_total = geometry.displacement_m3 * geometry.cylinders
    indicated = geometry.cylinders * work_j / (4.0 * math.pi)
    n = rpm / 1000.0
    fmep = friction.fmep0_pa + friction.fmep1_pa * n + friction.fmep2_pa * n * n
    pmep = friction.p_exhaust_pa - map_kpa * 1e3
    return indicated, indicated - (fmep + pmep) * vd_total / (4.0 * math.pi)


def describe(
    trace: CycleTrace,
    geometry: EngineGeometry,
    friction: FrictionModel,
    map_kpa: float,
    dtd_deg: float,
    dtb_deg: float,
) -> CycleResult:
    work = float(trace.work_j[-1])
    indicated, brake = brake_torque_nm(work, trace.rpm, map_kpa, geometry, friction)
    firing = trace.wiebe is not None
    ppp, pmax, pr50 = _trace_peaks(_floats(trace.theta_deg), _floats(trace.pressure_pa),
                                   _floats(trace.dpdtheta_pa_per_deg),
                                   _floats(trace.motored_pressure_pa), firing)
    if not firing:
        mfb = [math.nan] * len(MFB_LEVELS)
        pr50 = math.nan
        sa = math.nan
    else:
        mfb = [trace.wiebe.angle_at(level) for level in MFB_LEVELS]
        pr50 = float(pr50)
        sa = -trace.wiebe.ignition_deg
    return CycleResult(
        ppp_deg=float(ppp),
        mfb10_deg=mfb[0],
        mfb45_deg=mfb[1],
        mfb50_deg=mfb[2],
        mfb85_deg=mfb[3],
        pr50_deg=pr50,
        work_j=work,
        imep_bar=work / geometry.displacement_m3 * 1e-5,
        torque_nm=brake,
        indicated_torque_nm=indicated,
        pmax_bar=float(pmax) * 1e-5,
        dtd_deg=dtd_deg if trace.wiebe is not None else math.nan,
        dtb_deg=dtb_deg if trace.wiebe is not None else math.nan,
        spark_advance_deg=sa,
        misfire=trace.wiebe is None,
    )

"""Reference solution of the single-zone pressure model with scipy's solve_ivp.

The same equations as the numba plant (``plant.pressure``), written out plainly
in Python/NumPy and integrated with an adaptive Runge-Kutta (RK45) instead of a
fixed-step RK4. It is what the plant kernel is measured against, for
correctness (tests/test_bench_reference.py) and speed (bench/plant_speed.py).
Nothing of the kernel is reused: geometry, Wiebe parameters and the right-hand
side are re-derived here from the thesis (Publ. 7 eq. 2 and 3, Appendix A).

Model, per degree of crank angle theta, state y = [p, p_m, W, Q_ht, Q_cr, Q_ch]:

    dp/dtheta = (dQch - g/(g-1) p dV - dQht) / (V/(g-1) + Vcr/Tw * bracket)
    bracket   = T/(g-1) - ln((g-1)/(g'-1))/b + T'              (A.3)

* g = gamma(T) = gamma300 + b (T - 300)                          (A.2)
* T = p V / (p_ivc V_ivc / T_ivc)                                 (A.4)
* Woschni (A.5), with the bore exponent -0.2 (the thesis prints +0.2):
  h = C1 130 B^-0.2 (p/1e5)^0.8 T^-0.53 w^0.8,
  w = 2.28 max(U_p + 3.4e-3 C2 (V_d/V_ivc) (p - p_m)/p_ivc T_ivc, 0),
  dQht/dtheta = h A (T - Tw) / (6 n)  (n in rpm: 1/(6n) s per degree).
* Crevice primes: flow into the crevice (dp >= 0): T' = T, g' = g, so the log
  term vanishes; out of it (dp < 0): T' = Tw, g' = gamma(Tw). The denominator
  is positive, so the sign of dp is the sign of the numerator.
* Wiebe (Publ. 7 eq. 3): x_b = 1 - exp(-a u^(m+1)), u = (theta - theta_ig)/dtheta,
  dtheta = dtd + dtb, m and a such that x_b(theta_ig + dtd) = 0.10 and
  x_b(theta_ig + dtd + dtb) = 0.85; dQch/dtheta = Q_in dx_b/dtheta.
* p_m is the motored companion of the same cycle (no heat release, w = 2.28 U_p,
  same gamma slope b as the cycle), needed by Woschni's combustion term. A
  motored cycle uses b_motored (A.2) and then p = p_m throughout.

The accumulators integrate dW = p dV, dQht, the crevice term
dQcr = dp Vcr/Tw bracket and dQch, so that the energy balance
Q_ch = dU + W + Q_ht + Q_cr can be checked as for the plant.

PPP and peak pressure come from the dense output: solve_ivp locates the
zero crossings of dp/dtheta (from + to -) as events, and the highest of those
maxima is the peak. No grid quantisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

# Tolerances of the reference. RK45's local error control is on every state;
# the pressure (1e4..1e7 Pa) and the energy accumulators (J) get absolute
# tolerances on their own scale. Against a solution at rtol 1e-11, RTOL = 1e-7
# leaves PPP within 3e-7 deg, peak pressure within 1e-7 and work within 1e-7
# (firing) / 1.1e-5 (motored, net work -0.39 J): at least as accurate as the
# plant's RK4 at its default 1 deg step on every figure (1.3e-3 deg, 8e-7, 1.2e-5),
# so agreement tests measure the plant's error. rtol 1e-5 still passes the
# agreement bounds (motored work 2.4e-4), with less margin.
RTOL = 1e-7
ATOL_PA = 1e-3
ATOL_J = 1e-7


# --- geometry (slider crank, Publ. 6 Sec. 2.6), scalar: the solver asks one angle at a time --

def cylinder_volume(geometry, theta_deg):
    """V = V_c + (pi B^2/4) (l + a - a cos(theta) - sqrt(l^2 - a^2 sin^2(theta)))."""
    th = math.radians(theta_deg)
    a, l_rod = geometry.stroke_m / 2.0, geometry.conrod_m
    area = math.pi * geometry.bore_m**2 / 4.0
    v_c = area * geometry.stroke_m / (geometry.compression_ratio - 1.0)
    return v_c + area * (l_rod + a - a * math.cos(th) - math.sqrt(l_rod**2 - (a * math.sin(th))**2))


def cylinder_dvolume(geometry, theta_deg):
    """dV/dtheta in m^3 per degree."""
    th = math.radians(theta_deg)
    a, l_rod = geometry.stroke_m / 2.0, geometry.conrod_m
    area = math.pi * geometry.bore_m**2 / 4.0
    s, c = math.sin(th), math.cos(th)
    return area * a * s * (1.0 + a * c / math.sqrt(l_rod**2 - (a * s) ** 2)) * math.pi / 180.0


def wall_area(geometry, volume):
    """Head + flat piston crown + exposed liner (height V / (pi B^2/4))."""
    return math.pi * geometry.bore_m**2 / 2.0 + 4.0 * volume / geometry.bore_m


# --- Wiebe ---------------------------------------------------------------------------

def wiebe_parameters(dtd_deg, dtb_deg):
    """(m, a, duration) of x_b = 1 - exp(-a u^(m+1)), u = (theta - theta_ig) / duration,
    duration = dtd + dtb, pinned at x_b = 0.10 at u = dtd/duration and 0.85 at u = 1:
    a = -ln 0.15 and (dtd/duration)^(m+1) = ln 0.9 / ln 0.15."""
    duration = dtd_deg + dtb_deg
    m_plus_1 = math.log(math.log(0.90) / math.log(0.15)) / math.log(dtd_deg / duration)
    return m_plus_1 - 1.0, -math.log(0.15), duration


@dataclass(frozen=True)
class ReferenceCycle:
    """The reference solution on the requested grid plus its exact peak."""

    theta_deg: np.ndarray
    pressure_pa: np.ndarray
    motored_pressure_pa: np.ndarray
    dpdtheta_pa_per_deg: np.ndarray | None  # only with with_dpdtheta=True
    work_j: np.ndarray
    heat_transfer_j: np.ndarray
    crevice_j: np.ndarray
    chemical_j: np.ndarray
    ppp_deg: float  # position of the pressure maximum (from the dense output)
    pmax_pa: float  # the maximum itself
    n_rhs: int  # right-hand-side evaluations of the solver (sol.nfev)


class ReferenceModel:
    """Right-hand side of the single-zone model for one cycle."""

    def __init__(self, geometry, heat_release, rpm, ignition_deg, dtd_deg=23.0, dtb_deg=17.0):
        g, hr = geometry, heat_release
        self.geometry = g
        self.motored = ignition_deg is None
        self.b = hr.b_motored if self.motored else hr.b_firing
        self.gamma300 = hr.gamma300
        self.t_w = hr.t_w_k
        self.c1, self.c2 = hr.c1, hr.c2
        self.p_ivc, self.t_ivc = hr.p_ivc_pa, hr.t_ivc_k
        v_ivc = cylinder_volume(g, g.ivc_deg)
        v_d = math.pi * g.bore_m**2 / 4.0 * g.stroke_m
        self.v_ivc = v_ivc
        self.vd_over_vivc = v_d / v_ivc
        self.mass_r = hr.p_ivc_pa * v_ivc / hr.t_ivc_k  # m R = p_ivc V_ivc / T_ivc
        self.v_cr = hr.vcr_frac * v_d / (g.compression_ratio - 1.0)
        self.u_p = 2.0 * g.stroke_m * rpm / 60.0  # mean piston speed, m/s
        self.s_per_deg = 1.0 / (6.0 * rpm)
        self.woschni = 130.0 * g.bore_m**-0.2
        self.q_in = 0.0 if self.motored else hr.qin_j
        self.ignition = ignition_deg
        if not self.motored:
            self.wiebe_m, self.wiebe_a, self.wiebe_dur = wiebe_parameters(dtd_deg, dtb_deg)

    def gamma(self, temperature):
        return self.gamma300 + self.b * (temperature - 300.0)

    def heat_release_rate(self, theta):
        """dQch/dtheta = Q_in dx_b/dtheta (J/deg); zero before ignition."""
        if self.motored or theta <= self.ignition:
            return 0.0
        m, a, dur = self.wiebe_m, self.wiebe_a, self.wiebe_dur
        u = (theta - self.ignition) / dur
        return self.q_in * a * (m + 1.0) / dur * u**m * math.exp(-a * u ** (m + 1.0))

    def pressure_rate(self, p, p_motored, volume, dvolume, area, dqch, firing):
        """(dp, dQht, dQcr) per degree for pressure p (eq. 2 of Publ. 7)."""
        temp = p * volume / self.mass_r
        gam = self.gamma(temp)
        w = self.u_p
        if firing:
            w += 3.4e-3 * self.c2 * self.vd_over_vivc * (p - p_motored) / self.p_ivc * self.t_ivc
        w = 2.28 * max(w, 0.0)
        h = self.c1 * self.woschni * (p * 1e-5) ** 0.8 * temp**-0.53 * w**0.8
        dqht = h * area * (temp - self.t_w) * self.s_per_deg
        numerator = dqch - gam / (gam - 1.0) * p * dvolume - dqht
        if numerator >= 0.0:  # dp >= 0: gas flows into the crevice, cylinder conditions
            bracket = temp / (gam - 1.0) + temp
        else:  # dp < 0: out of the crevice, crevice (wall) conditions
            gam_w = self.gamma(self.t_w)
            bracket = temp / (gam - 1.0) - math.log((gam - 1.0) / (gam_w - 1.0)) / self.b + self.t_w
        dp = numerator / (volume / (gam - 1.0) + self.v_cr / self.t_w * bracket)
        return dp, dqht, dp * self.v_cr / self.t_w * bracket

    def rhs(self, theta, y):
        g = self.geometry
        volume = cylinder_volume(g, theta)
        dvolume = cylinder_dvolume(g, theta)
        area = wall_area(g, volume)
        p, p_m = y[0], y[1]
        dqch = self.heat_release_rate(theta)
        dp, dqht, dqcr = self.pressure_rate(p, p_m, volume, dvolume, area, dqch, firing=True)
        dp_m, _, _ = self.pressure_rate(p_m, p_m, volume, dvolume, area, 0.0, firing=False)
        return np.array([dp, dp_m, p * dvolume, dqht, dqcr, dqch])


def solve_reference(
    geometry,
    heat_release,
    rpm,
    ignition_deg,
    dtd_deg=23.0,
    dtb_deg=17.0,
    step_deg=1.0,
    rtol=RTOL,
    atol_pa=ATOL_PA,
    atol_j=ATOL_J,
    with_dpdtheta=False,
) -> ReferenceCycle:
    """One closed cycle IVC -> EVO with solve_ivp (RK45), reported on the plant's grid.

    The grid is the one ``plant.pressure.simulate_pressure_cycle`` uses for ``step_deg``
    (the span divided into round(span / step_deg) equal steps). ``with_dpdtheta``
    also evaluates dp/dtheta on the grid (one more right-hand side per node)."""
    model = ReferenceModel(geometry, heat_release, rpm, ignition_deg, dtd_deg, dtb_deg)
    span = geometry.evo_deg - geometry.ivc_deg
    n_steps = int(round(span / step_deg))
    grid = np.linspace(geometry.ivc_deg, geometry.evo_deg, n_steps + 1)
    y0 = np.array([heat_release.p_ivc_pa, heat_release.p_ivc_pa, 0.0, 0.0, 0.0, 0.0])
    atol = np.array([atol_pa, atol_pa, atol_j, atol_j, atol_j, atol_j])

    def pressure_peak(theta, y):  # dp/dtheta; a maximum where it falls through 0
        return model.rhs(theta, y)[0]

    pressure_peak.direction = -1.0
    sol = solve_ivp(model.rhs, (grid[0], grid[-1]), y0, method="RK45", t_eval=grid,
                    rtol=rtol, atol=atol, events=pressure_peak)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    y = sol.y
    dp = None
    if with_dpdtheta:
        dp = np.array([model.rhs(t, y[:, i])[0] for i, t in enumerate(grid)])
    if len(sol.t_events[0]):
        k = int(np.argmax(sol.y_events[0][:, 0]))
        ppp, pmax = float(sol.t_events[0][k]), float(sol.y_events[0][k, 0])
    else:  # monotonic trace: the peak is at an end of the interval
        k = int(np.argmax(y[0]))
        ppp, pmax = float(grid[k]), float(y[0, k])
    return ReferenceCycle(
        theta_deg=grid,
        pressure_pa=y[0],
        motored_pressure_pa=y[1],
        dpdtheta_pa_per_deg=dp,
        work_j=y[2],
        heat_transfer_j=y[3],
        crevice_j=y[4],
        chemical_j=y[5],
        ppp_deg=ppp,
        pmax_pa=pmax,
        n_rhs=int(sol.nfev),
    )

"""Single-zone cylinder-pressure model, IVC to EVO (Publ. 7 eq. 2, Appendix A).

    dp = (dQch - g/(g-1) p dV - dQht) / (V/(g-1) + Vcr/Tw (T/(g-1) - ln((g-1)/(g'-1))/b + T'))

* gamma(T) = gamma300 + b (T - 300), b for firing or motored cycles (A.2).
* T from the IVC datum: p V = (p_ivc V_ivc / T_ivc) T (A.4).
* Woschni heat transfer (A.5), with the exponent of the bore restored:
  h = C1 130 B^-0.2 p^0.8 T^-0.53 w^0.8 (p in bar, B in m), and
  w = 2.28 (U_p + 3.4e-3 C2 (V_d/V_ivc) (p - p_m)/p_ivc T_ivc). The motored
  pressure p_m of the same cycle is integrated alongside as a companion state.
  dQht/dtheta = Qdot_ht dt/dtheta with dt/dtheta = 1/(6 n) s per degree.
* Aggregate crevice at wall temperature: primed quantities are cylinder
  conditions when gas flows into the crevice (dp > 0: T' = T, g' = g, the log
  term vanishes) and crevice conditions when it flows out (T' = Tw, g' = g(Tw)).
  The sign of dp equals that of the numerator because the denominator is > 0.
* Wiebe heat release dQch/dtheta = Q_in dx_b/dtheta (Publ. 7 eq. 3).

Integration is fixed-step classical Runge-Kutta in crank angle (numba). Along
with p and p_m the kernel integrates the work, heat-transfer and crevice terms
so that the energy balance of every cycle can be checked (see
``CycleTrace.energy_residual_j``).

The plant runs many cycles at one operating point, and until ignition a firing
cycle is its motored companion. So the motored cycle of each parameter set and
grid is integrated once (a bounded cache) with every Runge-Kutta stage of p
kept; a firing cycle starts from it one node before ignition and reads p_m from
it instead of integrating it. That gives the numbers of integrating the whole
cycle and its companion (:func:`_integrate`, kept as the reference kernel) bit
for bit, in less than half the time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit

from plant.combustion import Wiebe
from plant.geometry import dvolume_m3_per_deg, volume_m3, wall_area_m2
from plant.params import EngineGeometry, HeatReleaseParams, SolverParams

# Column layout of the kernel's output matrix (and row layout of the split
# kernel's, which adds the temperature, gamma and burned fraction).
P, PM, DP, W, QHT, QCR, QCH = range(7)
N_COLS = 7
TEMP, GAMMA, XB = range(7, 10)
N_ROWS = 10
N_STATE = 6  # p, p_m, W, Qht, Qcr, Qch


@njit(cache=True, error_model="numpy", inline="always")
def _heat_release(theta, c):
    """Wiebe dQch/dtheta: zero before ignition, and for a motored cycle."""
    ig, wm, wa, wdur, qin = c[0], c[1], c[2], c[3], c[4]
    if qin > 0.0 and theta > ig:
        u = (theta - ig) / wdur
        um = u**wm
        return qin * wa * (wm + 1.0) / wdur * um * math.exp(-wa * um * u)
    return 0.0


@njit(cache=True, error_model="numpy", inline="always")
def _gas_rates(p, pm, firing, V, dV, area, heat, g):
    """(dp, dQht, crevice bracket) per degree of one gas state at pressure ``p``.

    ``firing``: the cycle itself, whose combustion-induced gas velocity uses
    p - p_m (``pm`` its motored companion); otherwise the motored companion."""
    vd_over_vivc, pivc, tivc, cmass = g[4], g[5], g[6], g[7]
    g300, b, c1, c2, vcr, tw = g[8], g[9], g[10], g[11], g[12], g[13]
    up, inv6n, coef = g[14], g[15], g[16]
    gw = g300 + b * (tw - 300.0)
    T = p * V / cmass
    gam = g300 + b * (T - 300.0)
    w = up
    if firing:
        w = up + 3.4e-3 * c2 * vd_over_vivc * (p - pm) / pivc * tivc
        w = max(w, 0.0)
    w *= 2.28
    # h = C1 130 B^-0.2 p^0.8 T^-0.53 w^0.8 with one exp and two logs
    h = c1 * coef * math.exp(0.8 * math.log(p * 1e-5 * w + 1e-300) - 0.53 * math.log(T))
    dqht = h * area * (T - tw) * inv6n
    num = heat - gam / (gam - 1.0) * p * dV - dqht
    if num >= 0.0:  # into the crevice: cylinder conditions
        brack = T / (gam - 1.0) + T
    else:  # out of the crevice: crevice (wall) conditions
        brack = T / (gam - 1.0) - math.log((gam - 1.0) / (gw - 1.0)) / b + tw
    den = V / (gam - 1.0) + vcr / tw * brack
    return num / den, dqht, brack


@njit(cache=True, error_model="numpy")
def _rhs(theta, V, dV, area, y, dy, g, c):
    """Right-hand side for the state y = [p, p_m, W, Qht, Qcr, Qch] (per degree).

    V, dV, area are the geometry at ``theta``; ``g`` holds the parameters and
    ``c`` the combustion (see _pack)."""
    vcr, tw = g[12], g[13]
    dqch = _heat_release(theta, c)
    dp, dqht, brack = _gas_rates(y[0], y[1], True, V, dV, area, dqch, g)
    dy[0] = dp
    dy[2] = y[0] * dV
    dy[3] = dqht
    dy[4] = dp * vcr / tw * brack
    dy[5] = dqch
    # k = 1: the motored companion. Before ignition the two are the same
    # solution, so the companion is copied instead of solved.
    if c[4] > 0.0 and theta > c[0]:
        dy[1] = _gas_rates(y[1], y[1], False, V, dV, area, 0.0, g)[0]
    else:
        dy[1] = dy[0]


@njit(cache=True, error_model="numpy", nogil=True)
def _integrate(theta0, step, n_steps, y0, g, c, vol, dvol, area):
    """Classical RK4 on a uniform crank-angle grid; returns an (n+1, N_COLS) matrix.

    ``vol``, ``dvol``, ``area`` are tabulated on the half-step grid (2 n + 1 points)."""
    out = np.empty((n_steps + 1, N_COLS))
    y = y0.copy()
    k1 = np.empty(N_STATE)
    k2 = np.empty(N_STATE)
    k3 = np.empty(N_STATE)
    k4 = np.empty(N_STATE)
    tmp = np.empty(N_STATE)
    half = 0.5 * step
    for i in range(n_steps + 1):
        th = theta0 + i * step
        j0 = 2 * i
        _rhs(th, vol[j0], dvol[j0], area[j0], y, k1, g, c)
        for j in range(N_STATE):
            out[i, j if j < 2 else j + 1] = y[j]
        out[i, DP] = k1[0]
        if i == n_steps:
            break
        for j in range(N_STATE):
            tmp[j] = y[j] + half * k1[j]
        _rhs(th + half, vol[j0 + 1], dvol[j0 + 1], area[j0 + 1], tmp, k2, g, c)
        for j in range(N_STATE):
            tmp[j] = y[j] + half * k2[j]
        _rhs(th + half, vol[j0 + 1], dvol[j0 + 1], area[j0 + 1], tmp, k3, g, c)
        for j in range(N_STATE):
            tmp[j] = y[j] + step * k3[j]
        _rhs(th + step, vol[j0 + 2], dvol[j0 + 2], area[j0 + 2], tmp, k4, g, c)
        for j in range(N_STATE):
            y[j] += step / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def _integrate_split(theta0, step, i0, n_steps, g, c, vol, dvol, area, out, pm_stages, record):
    """RK4 of :func:`_integrate` for the cycle alone, its motored companion read from a table.

    ``out`` is series-major, (N_ROWS, n + 1): rows P..QCH as the columns of
    _integrate, then T, gamma and (firing) x_b. Fills nodes i0..n_steps from the
    state at node i0 (the nodes before are the caller's). With ``record`` the
    cycle is motored (c[4] = 0) and is its own companion: p at every stage is
    written to ``pm_stages`` (n + 1, 4: the node and the three later stages of
    the step from it, the arguments _rhs sees); otherwise p_m is read from it. Both give
    _integrate's numbers bit for bit: before ignition the companion equals the
    cycle, after it the companion's stages depend on nothing but themselves.
    """
    cmass, g300, b, vcr, tw = g[7], g[8], g[9], g[12], g[13]
    y = np.empty(5)  # p, W, Qht, Qcr, Qch
    y[0], y[1], y[2], y[3], y[4] = out[P, i0], out[W, i0], out[QHT, i0], out[QCR, i0], out[QCH, i0]
    tmp = np.empty(5)
    k = np.empty((4, 5))
    half = 0.5 * step
    # The heat release depends on the angle alone: the two half-step stages share
    # it, and so do a step's last stage and the next step's first when their
    # angles agree to the bit.
    last_ts, last_dqch = math.nan, 0.0
    for i in range(i0, n_steps + 1):
        th = theta0 + i * step
        j0 = 2 * i
        for s in range(4):
            if s == 0:
                ts, jj = th, j0
                for j in range(5):
                    tmp[j] = y[j]
            elif s < 3:
                ts, jj = th + half, j0 + 1
                for j in range(5):
                    tmp[j] = y[j] + half * k[s - 1, j]
            else:
                ts, jj = th + step, j0 + 2
                for j in range(5):
                    tmp[j] = y[j] + step * k[2, j]
            if record:
                pm = tmp[0]
                pm_stages[i, s] = pm
            else:
                pm = pm_stages[i, s]
            if ts != last_ts:
                last_ts, last_dqch = ts, _heat_release(ts, c)
            dqch = last_dqch
            dp, dqht, brack = _gas_rates(tmp[0], pm, True, vol[jj], dvol[jj], area[jj], dqch, g)
            k[s, 0] = dp
            k[s, 1] = tmp[0] * dvol[jj]
            k[s, 2] = dqht
            k[s, 3] = dp * vcr / tw * brack
            k[s, 4] = dqch
            if s == 0:
                temp = y[0] * vol[j0] / cmass
                out[P, i] = y[0]
                out[PM, i] = pm
                out[DP, i] = dp
                out[W, i] = y[1]
                out[QHT, i] = y[2]
                out[QCR, i] = y[3]
                out[QCH, i] = y[4]
                out[TEMP, i] = temp
                out[GAMMA, i] = g300 + b * (temp - 300.0)
                if i == n_steps:
                    break
        if i == n_steps:
            break
        for j in range(5):
            y[j] += step / 6.0 * (k[0, j] + 2.0 * k[1, j] + 2.0 * k[2, j] + k[3, j])
    if not record:
        for i in range(n_steps + 1):
            out[XB, i] = out[QCH, i] / c[4]


@dataclass(frozen=True)
class CycleTrace:
    """One simulated closed cycle on the solver's crank-angle grid (SI units)."""

    theta_deg: np.ndarray
    pressure_pa: np.ndarray
    motored_pressure_pa: np.ndarray
    dpdtheta_pa_per_deg: np.ndarray
    temperature_k: np.ndarray
    gamma: np.ndarray
    xb: np.ndarray
    work_j: np.ndarray  # cumulative int p dV
    heat_transfer_j: np.ndarray  # cumulative heat to the walls
    crevice_j: np.ndarray  # cumulative crevice term of eq. 2
    chemical_j: np.ndarray  # cumulative gross heat release
    volume_m3: np.ndarray
    ignition_deg: float | None
    wiebe: Wiebe | None
    rpm: float
    b: float
    cmass: float  # p_ivc V_ivc / T_ivc = m R, J/K
    gamma300: float

    @property
    def internal_energy_change_j(self) -> float:
        """Delta U from IVC to EVO as a state function of the linear-gamma model:
        dU = m c_v dT = c dT / (gamma(T) - 1), hence (c/b) ln((g_end - 1)/(g_start - 1))."""
        return self.cmass / self.b * math.log((self.gamma[-1] - 1.0) / (self.gamma[0] - 1.0))

    @property
    def energy_residual_j(self) -> float:
        """Q_ch - (Delta U + W + Q_ht + crevice term): zero for an exact solution."""
        return float(
            self.chemical_j[-1]
            - self.internal_energy_change_j
            - self.work_j[-1]
            - self.heat_transfer_j[-1]
            - self.crevice_j[-1]
        )


@lru_cache(maxsize=64)
def _geometry_tables(geometry: EngineGeometry, n_steps: int):
    """V, dV/dtheta and wall area on the half-step grid, computed once per grid."""
    theta = np.linspace(geometry.ivc_deg, geometry.evo_deg, 2 * n_steps + 1)
    g = geometry
    vol = volume_m3(theta, g.bore_m, g.crank_radius_m, g.conrod_m, g.clearance_m3)
    dvol = dvolume_m3_per_deg(theta, g.bore_m, g.crank_radius_m, g.conrod_m)
    area = wall_area_m2(vol, g.bore_m)
    for arr in (theta, vol, dvol, area):
        arr.setflags(write=False)
    return theta, vol, dvol, area


@lru_cache(maxsize=64)
def _node_grid(geometry: EngineGeometry, n_steps: int):
    """Crank angle and volume at the solver nodes (contiguous, read-only)."""
    theta, vol, _, _ = _geometry_tables(geometry, n_steps)
    theta, vol = theta[::2].copy(), vol[::2].copy()
    for arr in (theta, vol):
        arr.setflags(write=False)
    return theta, vol


def _pack(geometry: EngineGeometry, hr: HeatReleaseParams, rpm: float, b: float) -> np.ndarray:
    v_ivc = float(volume_m3(geometry.ivc_deg, geometry.bore_m, geometry.crank_radius_m,
                            geometry.conrod_m, geometry.clearance_m3))
    return np.array([
        geometry.bore_m,
        geometry.crank_radius_m,
        geometry.conrod_m,
        geometry.clearance_m3,
        geometry.displacement_m3 / v_ivc,
        hr.p_ivc_pa,
        hr.t_ivc_k,
        hr.p_ivc_pa * v_ivc / hr.t_ivc_k,
        hr.gamma300,
        b,
        hr.c1,
        hr.c2,
        hr.vcr_frac * geometry.clearance_m3,
        hr.t_w_k,
        2.0 * geometry.stroke_m * rpm / 60.0,  # mean piston speed, m/s
        1.0 / (6.0 * rpm),  # s per degree
        130.0 * geometry.bore_m**-0.2,  # Woschni with p in bar, B in m
    ])


_MOTORED = np.array([0.0, 0.0, 0.0, 1.0, 0.0])  # combustion vector of a motored cycle
_MOTORED.setflags(write=False)


@lru_cache(maxsize=32)
def _motored_table(geometry: EngineGeometry, n_steps: int, packed: bytes):
    """The motored cycle of the packed parameters on the n-step grid: its output
    matrix (read-only) and the stage table of p. Until ignition a firing cycle
    is this cycle, and after it this is the firing cycle's motored companion."""
    g = np.frombuffer(packed)
    span = geometry.evo_deg - geometry.ivc_deg
    _, vol, dvol, area = _geometry_tables(geometry, n_steps)
    out = np.zeros((N_ROWS, n_steps + 1))
    out[P, 0] = g[5]  # p_ivc
    stages = np.empty((n_steps + 1, 4))
    _integrate_split(geometry.ivc_deg, span / n_steps, 0, n_steps, g, _MOTORED, vol, dvol, area,
                     out, stages, True)
    out.setflags(write=False)  # (``stages`` stays writable for numba's typing; never handed out)
    return out, stages


@lru_cache(maxsize=32)
def _setup(geometry: EngineGeometry, hr: HeatReleaseParams, rpm: float, b: float, n_steps: int):
    """Everything a cycle needs besides its combustion, once per parameter set:
    the packed parameters (read-only), the motored table and its stages, the
    half-step geometry and the node grid (theta, V)."""
    g = _pack(geometry, hr, rpm, b)
    g.setflags(write=False)
    table, stages = _motored_table(geometry, n_steps, g.tobytes())
    _, vol_half, dvol_half, area_half = _geometry_tables(geometry, n_steps)
    return (g, table, stages, vol_half, dvol_half, area_half) + _node_grid(geometry, n_steps)


def _first_burning_node(theta0: float, step: float, ignition_deg: float, n_steps: int) -> int:
    """A node from which integrating gives the same numbers as integrating from
    IVC: one step before the last node at or before ignition, so that every
    right-hand side evaluated until then is a motored one, rounding included."""
    if not math.isfinite(ignition_deg):
        return 0
    last = math.floor((ignition_deg - theta0) / step)
    return min(max(last - 1, 0), n_steps)


@dataclass(frozen=True)
class CycleSetup:
    """Everything :func:`simulate_pressure_cycle` needs besides the spark and the burn
    angles, for one engine, parameter set, speed, gamma slope and grid (see
    :func:`cycle_setup`). A caller that runs many cycles at one condition keeps
    it and calls :func:`simulate_prepared`, skipping the per-call cache lookup
    (hashing the parameter records) and the grid arithmetic."""

    ivc_deg: float
    step: float  # deg, span / n_steps exactly as simulate_pressure_cycle computes it
    n_steps: int
    rpm: float
    b: float
    gamma300: float
    qin_j: float
    cmass: float
    packed: np.ndarray
    table: np.ndarray
    stages: np.ndarray
    vol_half: np.ndarray
    dvol_half: np.ndarray
    area_half: np.ndarray
    theta: np.ndarray
    vol: np.ndarray


def cycle_setup(geometry: EngineGeometry, heat_release: HeatReleaseParams, rpm: float,
                motored: bool, step_deg: float = SolverParams.step_deg) -> CycleSetup:
    """The :class:`CycleSetup` of a motored (no spark) or firing cycle."""
    span = geometry.evo_deg - geometry.ivc_deg
    n_steps = int(round(span / step_deg))
    b = heat_release.b_motored if motored else heat_release.b_firing
    return _cycle_setup(geometry, heat_release, rpm, b, n_steps)


@lru_cache(maxsize=32)
def _cycle_setup(geometry: EngineGeometry, hr: HeatReleaseParams, rpm: float, b: float,
                 n_steps: int) -> CycleSetup:
    span = geometry.evo_deg - geometry.ivc_deg
    g, table, stages, vol_half, dvol_half, area_half, theta, vol = _setup(geometry, hr, rpm, b,
                                                                          n_steps)
    return CycleSetup(geometry.ivc_deg, span / n_steps, n_steps, rpm, b, hr.gamma300, hr.qin_j,
                      float(g[7]), g, table, stages, vol_half, dvol_half, area_half, theta, vol)


def simulate_pressure_cycle(
    geometry: EngineGeometry,
    heat_release: HeatReleaseParams,
    rpm: float,
    ignition_deg: float | None,
    dtd_deg: float = 23.0,
    dtb_deg: float = 17.0,
    step_deg: float = SolverParams.step_deg,
) -> CycleTrace:
    """Integrate one closed cycle from IVC to EVO.

    ``ignition_deg`` is the ignition angle theta_ig = -SA; ``None`` gives a
    motored (misfire) cycle, simulated with the motored gamma slope.

    The motored part is computed once per parameter set and grid (a bounded
    cache): a firing cycle starts from it just before ignition and reads its
    motored companion from it, which gives the numbers of integrating the whole
    cycle with :func:`_integrate`, bit for bit.
    """
    setup = cycle_setup(geometry, heat_release, rpm, ignition_deg is None, step_deg)
    return simulate_prepared(setup, ignition_deg, dtd_deg, dtb_deg)


def simulate_prepared(setup: CycleSetup, ignition_deg: float | None, dtd_deg: float = 23.0,
                      dtb_deg: float = 17.0) -> CycleTrace:
    """:func:`simulate_pressure_cycle` from its :class:`CycleSetup` (which says motored or
    firing: ``ignition_deg`` None needs a motored one, a number a firing one)."""
    s = setup
    out = s.table.copy()
    if ignition_deg is None:
        wiebe = None
    else:
        wiebe = Wiebe.from_burn_angles(ignition_deg, dtd_deg, dtb_deg)
        c = np.array([ignition_deg, wiebe.m, wiebe.a, wiebe.duration_deg, s.qin_j])
        i0 = _first_burning_node(s.ivc_deg, s.step, ignition_deg, s.n_steps)
        _integrate_split(s.ivc_deg, s.step, i0, s.n_steps, s.packed, c, s.vol_half, s.dvol_half,
                         s.area_half, out, s.stages, False)
    return CycleTrace(
        theta_deg=s.theta,
        pressure_pa=out[P],
        motored_pressure_pa=out[PM],
        dpdtheta_pa_per_deg=out[DP],
        temperature_k=out[TEMP],
        gamma=out[GAMMA],
        xb=out[XB],
        work_j=out[W],
        heat_transfer_j=out[QHT],
        crevice_j=out[QCR],
        chemical_j=out[QCH],
        volume_m3=s.vol,
        ignition_deg=ignition_deg,
        wiebe=wiebe,
        rpm=s.rpm,
        b=s.b,
        cmass=s.cmass,
        gamma300=s.gamma300,
    )

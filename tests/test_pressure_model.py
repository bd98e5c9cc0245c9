"""The single-zone pressure model against physical laws and its own numerics."""

import math

import numpy as np
import pytest

from plant.descriptors import hermite_peak, level_crossing
from plant.geometry import dvolume, volume
from plant.params import SAAB_23, HeatReleaseParams, SolverParams
from plant.pressure import simulate_pressure_cycle

HR = HeatReleaseParams()


def test_geometry_matches_the_engine_data():
    g = SAAB_23
    assert volume(g, 0.0) == pytest.approx(g.clearance_m3, rel=1e-12)
    assert volume(g, 180.0) - volume(g, 0.0) == pytest.approx(2290e-6 / 4, rel=0.01)
    assert g.clearance_m3 == pytest.approx(6.3e-5, rel=0.01)  # Publ. 6 Table 2
    theta = np.linspace(-170, 170, 6801)
    assert np.allclose(np.gradient(volume(g, theta), theta), dvolume(g, theta), atol=1e-8)


@pytest.mark.parametrize("ignition", [None, -45.0, -25.0, -10.0, 5.0])
def test_energy_closes_every_cycle(ignition):
    """Q_ch = dU + W + Q_ht + crevice term, with dU a state function of T (A.2, A.4)."""
    tr = simulate_pressure_cycle(SAAB_23, HR, 2300.0, ignition)
    assert abs(tr.energy_residual_j) < 0.005 * HR.qin_j
    if ignition is not None:
        assert tr.chemical_j[-1] == pytest.approx(HR.qin_j, rel=1e-3)  # burn complete by EVO
        assert tr.heat_transfer_j[-1] > 0.0


def test_energy_closure_detects_a_wrong_model():
    """The residual is not trivially zero: a wrong gamma slope breaks the balance."""
    tr = simulate_pressure_cycle(SAAB_23, HR, 2300.0, -25.0)
    wrong_du = tr.cmass / (2 * tr.b) * math.log((tr.gamma[-1] - 1) / (tr.gamma[0] - 1))
    residual = tr.chemical_j[-1] - wrong_du - tr.work_j[-1] - tr.heat_transfer_j[-1] \
        - tr.crevice_j[-1]
    assert abs(residual) > 0.05 * HR.qin_j


def test_motored_peak_is_just_before_tdc():
    tr = simulate_pressure_cycle(SAAB_23, HR, 2300.0, None)
    ppp = hermite_peak(tr.theta_deg, tr.pressure_pa, tr.dpdtheta_pa_per_deg)
    assert -1.5 < ppp < 0.0  # heat transfer and crevice losses move it before TDC
    assert tr.work_j[-1] < 0.0  # a motored closed cycle loses work to the walls
    assert np.allclose(tr.pressure_pa, tr.motored_pressure_pa)


@pytest.mark.parametrize("dtd,dtb", [(23.0, 17.0), (15.0, 40.0), (35.0, 10.0)])
def test_wiebe_crosses_10_and_85_percent_at_the_requested_angles(dtd, dtb):
    ig = -20.0
    tr = simulate_pressure_cycle(SAAB_23, HR, 2300.0, ig, dtd, dtb, step_deg=0.25)
    assert level_crossing(tr.theta_deg, tr.xb, 0.10) == pytest.approx(ig + dtd, abs=0.05)
    assert level_crossing(tr.theta_deg, tr.xb, 0.85) == pytest.approx(ig + dtd + dtb, abs=0.05)


def test_later_spark_gives_later_ppp():
    ppp = []
    for ig in np.arange(-40.0, -4.0, 3.0):
        tr = simulate_pressure_cycle(SAAB_23, HR, 2300.0, ig)
        ppp.append(hermite_peak(tr.theta_deg, tr.pressure_pa, tr.dpdtheta_pa_per_deg))
    assert np.all(np.diff(ppp) > 0.5)


@pytest.mark.parametrize("ignition", [None, -40.0, -23.0, -8.0])
def test_solver_step_is_converged(ignition):
    """The default step passes the convergence test: halving it changes PPP by
    < 0.01 deg and work by < 0.05 %."""
    step = SolverParams().step_deg
    a = simulate_pressure_cycle(SAAB_23, HR, 2300.0, ignition, step_deg=step)
    b = simulate_pressure_cycle(SAAB_23, HR, 2300.0, ignition, step_deg=step / 2)
    ppp_a = hermite_peak(a.theta_deg, a.pressure_pa, a.dpdtheta_pa_per_deg)
    ppp_b = hermite_peak(b.theta_deg, b.pressure_pa, b.dpdtheta_pa_per_deg)
    assert abs(ppp_a - ppp_b) < 0.01
    assert abs(a.work_j[-1] - b.work_j[-1]) < 5e-4 * abs(b.work_j[-1]) + 1e-3


def test_ppp_is_interpolated_not_the_grid_maximum():
    tr = simulate_pressure_cycle(SAAB_23, HR, 2300.0, -22.0, step_deg=1.0)
    ppp = hermite_peak(tr.theta_deg, tr.pressure_pa, tr.dpdtheta_pa_per_deg)
    fine = simulate_pressure_cycle(SAAB_23, HR, 2300.0, -22.0, step_deg=0.01)
    assert ppp == pytest.approx(fine.theta_deg[np.argmax(fine.pressure_pa)], abs=0.01)
    assert abs(ppp - round(ppp)) > 1e-3  # not on the 1-degree grid


def test_heat_transfer_lowers_work_and_peak():
    from dataclasses import replace

    cold = simulate_pressure_cycle(SAAB_23, replace(HR, c1=2.0), 2300.0, -22.0)
    base = simulate_pressure_cycle(SAAB_23, HR, 2300.0, -22.0)
    adiabatic = simulate_pressure_cycle(SAAB_23, replace(HR, c1=0.0, vcr_frac=0.0), 2300.0, -22.0)
    assert cold.work_j[-1] < base.work_j[-1] < adiabatic.work_j[-1]
    assert adiabatic.heat_transfer_j[-1] == pytest.approx(0.0, abs=1e-9)

"""The numba plant kernel against the independent solve_ivp reference (bench/).

Both implement Publ. 7 eq. 2 with Appendix A; they share no code. Agreement at the
plant's default step checks both: a wrong term in either one shows up here.
PPP of the plant comes from its Hermite interpolant (plant.descriptors), that of
the reference from solve_ivp's event location on its dense output.
"""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from plant.descriptors import hermite_peak
from plant.params import SAAB_23, HeatReleaseParams, SolverParams
from plant.pressure import simulate_pressure_cycle

HR = HeatReleaseParams()
STEP = SolverParams().step_deg
RPM = 2300.0


def _load_reference():
    """bench/ is not an installed package: load the reference module by path."""
    name = "ionspark_bench_reference_solve_ivp"
    if name in sys.modules:
        return sys.modules[name]
    path = Path(__file__).resolve().parents[1] / "bench" / "reference_solve_ivp.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look the module up while it executes
    spec.loader.exec_module(module)
    return module


ref = _load_reference()


def hermite_peak_value(theta, p, dp, ppp):
    """Pressure at ``ppp`` from the plant's cubic Hermite interpolant of (p, dp)."""
    i = min(max(int(np.searchsorted(theta, ppp)) - 1, 0), len(theta) - 2)
    h = theta[i + 1] - theta[i]
    s = (ppp - theta[i]) / h
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * p[i] + h10 * h * dp[i] + h01 * p[i + 1] + h11 * h * dp[i + 1]


@pytest.fixture(scope="module", params=[None, -40.0, -25.0, -10.0, 5.0],
                ids=lambda ig: "motored" if ig is None else f"ig{ig:+g}")
def pair(request):
    ig = request.param
    plant = simulate_pressure_cycle(SAAB_23, HR, RPM, ig, step_deg=STEP)
    reference = ref.solve_reference(SAAB_23, HR, RPM, ig, step_deg=STEP)
    return ig, plant, reference


def test_peak_pressure_position_agrees(pair):
    _, plant, reference = pair
    ppp = hermite_peak(plant.theta_deg, plant.pressure_pa, plant.dpdtheta_pa_per_deg)
    assert abs(ppp - reference.ppp_deg) < 0.02


def test_work_agrees(pair):
    _, plant, reference = pair
    w_plant, w_ref = plant.work_j[-1], reference.work_j[-1]
    # relative bound, plus 1 mJ for the motored cycle whose net work is ~ -0.4 J
    assert abs(w_plant - w_ref) < 5e-4 * abs(w_ref) + 1e-3


def test_peak_pressure_agrees(pair):
    _, plant, reference = pair
    # on the same grid (what the plant publishes as pmax) ...
    assert np.max(plant.pressure_pa) == pytest.approx(np.max(reference.pressure_pa), rel=1e-3)
    # ... and between the nodes: the plant's interpolated peak against the exact one
    ppp = hermite_peak(plant.theta_deg, plant.pressure_pa, plant.dpdtheta_pa_per_deg)
    pmax = hermite_peak_value(plant.theta_deg, plant.pressure_pa, plant.dpdtheta_pa_per_deg, ppp)
    assert pmax == pytest.approx(reference.pmax_pa, rel=1e-3)


def test_whole_trace_and_energy_terms_agree(pair):
    """Beyond the three descriptors: p, p_m and every accumulator along the cycle."""
    ig, plant, reference = pair
    assert np.array_equal(plant.theta_deg, reference.theta_deg)
    assert np.allclose(plant.pressure_pa, reference.pressure_pa, rtol=1e-4)
    assert np.allclose(plant.motored_pressure_pa, reference.motored_pressure_pa, rtol=1e-4)
    for name in ("work_j", "heat_transfer_j", "crevice_j", "chemical_j"):
        ours, theirs = getattr(plant, name), getattr(reference, name)
        assert np.allclose(ours, theirs, rtol=1e-3, atol=2e-3), name
    if ig is None:
        assert np.array_equal(reference.pressure_pa, reference.motored_pressure_pa)
    else:
        assert reference.chemical_j[-1] == pytest.approx(HR.qin_j, rel=1e-6)


def test_reference_is_converged():
    """The reference's own error is far inside the agreement budget: tightening its
    tolerances 100-fold moves PPP, work and peak pressure much less than the bounds."""
    a = ref.solve_reference(SAAB_23, HR, RPM, -25.0, step_deg=STEP)
    b = ref.solve_reference(SAAB_23, HR, RPM, -25.0, step_deg=STEP, rtol=ref.RTOL / 100,
                            atol_pa=ref.ATOL_PA / 100, atol_j=ref.ATOL_J / 100)
    assert abs(a.ppp_deg - b.ppp_deg) < 0.002
    assert abs(a.work_j[-1] - b.work_j[-1]) < 5e-5 * abs(b.work_j[-1])
    assert a.pmax_pa == pytest.approx(b.pmax_pa, rel=1e-5)

"""Pressure measurement chain (plant/sensors.py) and the DAQ (plant/daq.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.daq import DAQ_THETA_DEG, AdcScale, from_counts, sample, to_counts
from plant.params import SAAB_23, HeatReleaseParams
from plant.pressure import simulate_pressure_cycle
from plant.sensors import (
    PressureSensorParams,
    SensorDraws,
    leak_reference_pa,
    leakage_drift_pa,
    measure_pressure,
)

ION = AdcScale(lsb=0.025, offset=-5.0, bits=12)
PRESSURE = AdcScale(lsb=2500.0, offset=-1.0e5, bits=12)


@pytest.fixture(scope="module")
def cycle_1000rpm():
    return simulate_pressure_cycle(SAAB_23, HeatReleaseParams(), 1000.0, -20.0, 23.0, 17.0)


# --- sensor --------------------------------------------------------------------------


def test_static_gain_and_offset_recovered_by_regression(cycle_1000rpm):
    """Publ. 6 eq. 8: p_m = C p + p_0, the offset new every cycle."""
    tr = cycle_1000rpm
    params = PressureSensorParams(gain=0.97, offset_std_pa=0.3e5, noise_std_pa=2000.0,
                                  tau_c_s=None)
    rng = np.random.default_rng(11)
    offsets = []
    for _ in range(5):
        pm = measure_pressure(tr.theta_deg, tr.pressure_pa, 1000.0, params, rng)
        c, p0 = np.polyfit(tr.pressure_pa, pm, 1)
        assert c == pytest.approx(0.97, abs=2e-3)
        offsets.append(p0)
        resid = pm - (c * tr.pressure_pa + p0)
        assert resid.std() == pytest.approx(2000.0, rel=0.15)
    assert np.std(offsets) > 0.05e5  # p_0 changes from cycle to cycle


def test_given_draws_are_used_verbatim(cycle_1000rpm):
    tr = cycle_1000rpm
    params = PressureSensorParams(gain=1.0, tau_c_s=None)
    draws = SensorDraws(offset_pa=1234.0, noise_pa=np.zeros(len(tr.theta_deg)))
    pm = measure_pressure(tr.theta_deg, tr.pressure_pa, 1000.0, params, draws)
    np.testing.assert_allclose(pm, tr.pressure_pa + 1234.0)
    with pytest.raises(ValueError):
        measure_pressure(tr.theta_deg, tr.pressure_pa, 1000.0, params,
                         SensorDraws(0.0, np.zeros(3)))


def test_leakage_discretisation_is_exact_for_a_ramp():
    """dz/dt = (p - z)/tau with p = alpha t: z = alpha (t - tau) + (z0 + alpha tau) e^(-t/tau)."""
    rpm, tau, alpha, z0 = 1000.0, 0.01, 3e6, 1e5
    theta = np.linspace(0.0, 180.0, 37)  # coarse: 5 deg = 0.83 ms steps
    t = theta / (6.0 * rpm)
    drift = leakage_drift_pa(theta, alpha * t, rpm, tau, z0_pa=z0)
    z = alpha * (t - tau) + (z0 + alpha * tau) * np.exp(-t / tau)
    np.testing.assert_allclose(drift, z - z0, rtol=1e-9, atol=1e-6)


def test_leakage_of_the_steady_mean_is_zero():
    theta = np.linspace(-127.0, 130.0, 515)
    p = np.full_like(theta, 3e5)
    assert leak_reference_pa(theta, p) == pytest.approx(3e5)
    np.testing.assert_allclose(leakage_drift_pa(theta, p, 1000.0, 2.2), 0.0, atol=1e-6)


def test_leakage_drift_follows_publ6_table1(cycle_1000rpm):
    """Peak-to-peak drift over max pressure at 1000 rpm falls ~10x per 10x of
    tau_c; the thesis has 0.36 % at tau_c = 2.2 s (this model: ~0.33 %)."""
    tr = cycle_1000rpm
    rel = {}
    for tau in (0.22, 0.70, 2.2, 6.96, 22.0):
        ideal = measure_pressure(tr.theta_deg, tr.pressure_pa, 1000.0,
                                 PressureSensorParams(tau_c_s=None), SensorDraws(0.0))
        leaky = measure_pressure(tr.theta_deg, tr.pressure_pa, 1000.0,
                                 PressureSensorParams(tau_c_s=tau), SensorDraws(0.0))
        rel[tau] = np.ptp(ideal - leaky) / tr.pressure_pa.max()
    assert 0.002 < rel[2.2] < 0.005
    assert rel[0.22] / rel[2.2] == pytest.approx(10.0, rel=0.05)
    assert rel[2.2] / rel[22.0] == pytest.approx(10.0, rel=0.05)
    assert rel[0.70] / rel[6.96] == pytest.approx(6.96 / 0.70, rel=0.05)
    # The effect is smaller at higher speed (less time per cycle).
    fast = simulate_pressure_cycle(SAAB_23, HeatReleaseParams(), 3000.0, -20.0, 23.0, 17.0)
    d = leakage_drift_pa(fast.theta_deg, fast.pressure_pa, 3000.0, 2.2)
    assert np.ptp(d) / fast.pressure_pa.max() < rel[2.2] / 2.0


def test_leakage_needs_a_uniform_grid():
    with pytest.raises(ValueError):
        leakage_drift_pa(np.array([0.0, 1.0, 3.0]), np.ones(3), 1000.0, 2.2)


# --- DAQ -----------------------------------------------------------------------------


def test_daq_angles():
    assert len(DAQ_THETA_DEG) == 128
    assert DAQ_THETA_DEG[0] == -33.0 and DAQ_THETA_DEG[-1] == 94.0
    np.testing.assert_array_equal(np.diff(DAQ_THETA_DEG), 1.0)
    np.testing.assert_array_equal(DAQ_THETA_DEG, np.arange(-33, 95))


def test_sample_interpolates_at_the_trigger_angles(cycle_1000rpm):
    tr = cycle_1000rpm
    s = sample(tr.theta_deg, tr.pressure_pa)
    assert s.shape == (128,)
    on_grid = np.searchsorted(tr.theta_deg, DAQ_THETA_DEG)  # 0.5 deg grid holds the integers
    np.testing.assert_allclose(s, tr.pressure_pa[on_grid])
    lin = sample(np.array([0.0, 10.0]), np.array([0.0, 100.0]), np.array([2.5, 7.0]))
    np.testing.assert_allclose(lin, [25.0, 70.0])
    with pytest.raises(ValueError):
        sample(np.array([-20.0, 20.0]), np.array([0.0, 1.0]))


@pytest.mark.parametrize("scale", [ION, PRESSURE])
def test_counts_round_trip_within_half_an_lsb(scale):
    rng = np.random.default_rng(0)
    v = rng.uniform(scale.min_value, scale.max_value, 10000)
    counts = to_counts(v, scale)
    assert counts.dtype == np.uint16
    assert np.abs(from_counts(counts, scale) - v).max() <= 0.5 * scale.lsb * (1 + 1e-9)


def test_counts_clip_at_the_ends_of_the_range():
    assert ION.max_value == pytest.approx(-5.0 + 4095 * 0.025)  # 97.375 uA
    counts = to_counts(np.array([-80.0, -5.0, -4.99, 0.0, 97.375, 500.0, math.inf]), ION)
    np.testing.assert_array_equal(counts, [0, 0, 0, 200, 4095, 4095, 4095])
    assert to_counts(np.array([-2e5]), PRESSURE)[0] == 0
    assert to_counts(np.array([1.0e5]), PRESSURE)[0] == 80
    with pytest.raises(ValueError):
        to_counts(np.array([np.nan]), ION)
    with pytest.raises(ValueError):
        AdcScale(lsb=0.0, offset=0.0, bits=12)

"""Ion-current model (plant/ion.py) against the shape the thesis describes."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from scipy.signal import find_peaks

from plant.daq import DAQ_THETA_DEG, AdcScale, sample, to_counts
from plant.descriptors import hermite_peak
from plant.ion import (
    DEFAULT_ION_PARAMS,
    IonModelParams,
    deterministic_shape,
    draw_ion_shape,
    ion_components_ua,
    ion_current_ua,
    postflame_weak_probability,
    ringing_end_deg,
    saha_current_ratio,
    saitzkoff_ratio,
)
from plant.params import SAAB_23, HeatReleaseParams
from plant.pressure import simulate_pressure_cycle

RPM = 2300.0
DTD = 23.0
DTB = 17.0
SPARK_ADVANCES = (10.0, 15.0, 20.0, 25.0, 30.0, 35.0)


@cache
def trace(sa: float | None, rpm: float = RPM, p_ivc_pa: float = 0.5e5, qin_j: float = 600.0):
    hr = replace(HeatReleaseParams(), p_ivc_pa=p_ivc_pa, qin_j=qin_j)
    return simulate_pressure_cycle(SAAB_23, hr, rpm, None if sa is None else -sa, DTD, DTB)


def components(tr, shape=None, ignition=None, rpm=RPM, params=DEFAULT_ION_PARAMS, **kw):
    ig = tr.ignition_deg if ignition is None else ignition
    return ion_components_ua(tr.theta_deg, tr.pressure_pa, tr.temperature_k, tr.gamma, ig, rpm,
                             DTD, shape or deterministic_shape(params), params, **kw)


def ppp(tr) -> float:
    return hermite_peak(tr.theta_deg, tr.pressure_pa, tr.dpdtheta_pa_per_deg)


def peak_deg(theta, y) -> float:
    """Parabola-refined location of the maximum."""
    i = int(np.argmax(y))
    y0, y1, y2 = y[i - 1], y[i], y[i + 1]
    return float(theta[i] + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2) * (theta[1] - theta[0]))


# --- post flame: Publ. 1 eq. 1 -------------------------------------------------------


def test_saitzkoff_is_the_saha_law_along_an_adiabat():
    """Publ. 1 eq. 1 equals I ~ p^-1/2 T^3/4 exp(-E_i/2kT) with T = T_m (p/p_m)^((g-1)/g)."""
    g, tm, pm = 1.25, 2650.0, 30e5
    x = np.linspace(0.2, 1.0, 50)
    t = tm * x ** ((g - 1) / g)
    saha = saha_current_ratio(x * pm, t, pm, tm, 9.25)
    np.testing.assert_allclose(saitzkoff_ratio(x, g, tm, 9.25), saha, rtol=1e-12)
    assert saitzkoff_ratio(1.0, g, tm, 9.25) == pytest.approx(1.0)
    assert np.all(np.diff(saitzkoff_ratio(x, g, tm, 9.25)) > 0)  # peaks at p = p_m


@pytest.mark.parametrize("sa", SPARK_ADVANCES)
def test_post_flame_peaks_at_the_ppp(sa):
    tr = trace(sa)
    c = components(tr)
    assert abs(peak_deg(tr.theta_deg, c.post_flame) - ppp(tr)) <= 3.0
    # The flame-front tail does not pull the hump of the combined current away.
    near = np.abs(tr.theta_deg - ppp(tr)) < 10.0
    combined = (c.flame_front + c.post_flame)[near]
    assert abs(tr.theta_deg[near][np.argmax(combined)] - ppp(tr)) <= 3.0
    # Also when evaluated directly on the 128-sample DAQ grid.
    p = sample(tr.theta_deg, tr.pressure_pa)
    d = ion_components_ua(DAQ_THETA_DEG, p, sample(tr.theta_deg, tr.temperature_k),
                          sample(tr.theta_deg, tr.gamma), -sa, RPM, DTD, deterministic_shape())
    assert abs(peak_deg(DAQ_THETA_DEG, d.post_flame) - ppp(tr)) <= 3.0


def test_later_spark_moves_flame_front_and_post_flame_later():
    ff, pf = [], []
    for sa in SPARK_ADVANCES:  # decreasing advance = later spark
        tr = trace(sa)
        c = components(tr)
        ff.append(peak_deg(tr.theta_deg, c.flame_front))
        pf.append(peak_deg(tr.theta_deg, c.post_flame))
        assert ff[-1] < pf[-1] - 5.0  # the flame front precedes the post flame
    assert np.all(np.diff(ff) < 0) and np.all(np.diff(pf) < 0)


def test_flame_front_position_and_width():
    """Peak 0.4-0.7 dtd after the spark, a few degrees wide (FWHM)."""
    tr = trace(20.0)
    c = components(tr)
    after = peak_deg(tr.theta_deg, c.flame_front) + 20.0
    assert 0.4 * DTD <= after <= 0.7 * DTD
    fine = np.linspace(-30, 20, 5001)
    ff = np.interp(fine, tr.theta_deg, c.flame_front)
    above = fine[ff >= 0.5 * ff.max()]
    assert 3.0 <= above[-1] - above[0] <= 10.0


def test_typical_magnitudes_at_mid_load():
    c = components(trace(22.0))
    assert 5.0 <= c.post_flame.max() <= 20.0
    assert 15.0 <= c.flame_front.max() <= 40.0
    assert 2500.0 <= c.tm_k <= 2800.0


def test_post_flame_grows_and_weak_probability_falls_with_load():
    amps, tms, probs = [], [], []
    for p_ivc in (0.3e5, 0.5e5, 0.9e5):
        tr = trace(22.0, p_ivc_pa=p_ivc, qin_j=600.0 * p_ivc / 0.5e5)
        c = components(tr)
        amps.append(c.post_flame.max())
        tms.append(c.tm_k)
        probs.append(postflame_weak_probability(c.pm_pa))
    assert np.all(np.diff(amps) > 0) and np.all(np.diff(tms) > 0)
    assert np.all(np.diff(probs) < 0)
    assert probs[0] > 0.3 and probs[-1] < 0.1


# --- ignition phase, misfire -------------------------------------------------------


@pytest.mark.parametrize("rpm", [1000.0, 2300.0, 5000.0])
def test_ringing_stays_inside_theta_end(rpm):
    """Zero before the spark and from theta_end = theta_st + 8 deg n/1500 rpm on
    (Publ. 2 eq. 1); a clipped-size negative spike and an oscillation inside."""
    theta = np.linspace(-60.0, 60.0, 12001)
    tr = trace(None)
    p = np.interp(theta, tr.theta_deg, tr.pressure_pa)
    ig = -20.0
    end = ringing_end_deg(ig, rpm)
    assert end == pytest.approx(ig + 8.0 * rpm / 1500.0)
    c = ion_components_ua(theta, p, p * 0 + 500.0, p * 0 + 1.3, ig, rpm, None,
                          deterministic_shape(), burned=False)
    inside = (theta >= ig) & (theta < end)
    assert np.all(c.ignition[~inside] == 0.0)
    assert c.ignition[inside].min() <= -50.0
    ring = c.ignition[inside & (c.ignition > -50.0)]
    assert ring.max() > 2.0 and ring.min() < -1.0
    assert np.abs(c.ignition[(theta > end - 0.05) & (theta < end)]).max() < 0.05


def test_misfire_has_no_ions():
    tr = trace(None)  # motored pressure
    # Spark fired but nothing burned: only the ignition phase.
    c = components(tr, ignition=-20.0, burned=False)
    assert np.all(c.flame_front == 0.0) and np.all(c.post_flame == 0.0)
    total = c.total
    assert np.all(total[tr.theta_deg >= ringing_end_deg(-20.0, RPM)] == 0.0)
    assert total.min() < -5.0
    # No spark at all: nothing.
    none = ion_current_ua(tr.theta_deg, tr.pressure_pa, tr.temperature_k, tr.gamma, None, RPM,
                          None, deterministic_shape())
    assert np.all(none == 0.0)
    # With noise, a misfire shows only measurement noise of the stated size.
    noisy = ion_current_ua(tr.theta_deg, tr.pressure_pa, tr.temperature_k, tr.gamma, None, RPM,
                           None, draw_ion_shape(np.random.default_rng(1)))
    assert 0.3 < noisy.std() < 1.0 and abs(noisy.mean()) < 0.3


def test_adc_clips_the_spike_at_raw_zero():
    sa = 22.0
    tr = trace(sa)
    ion = sample(tr.theta_deg, ion_current_ua(tr.theta_deg, tr.pressure_pa, tr.temperature_k,
                                              tr.gamma, -sa, RPM, DTD, deterministic_shape()))
    counts = to_counts(ion, AdcScale(lsb=0.025, offset=-5.0, bits=12))
    spark = int(np.searchsorted(DAQ_THETA_DEG, -sa))
    assert counts[spark] == 0 and counts[spark + 1] == 0
    assert counts.max() < 4095  # the combustion phases stay inside the range


# --- randomness ----------------------------------------------------------------------


def test_seeded_draws_reproduce():
    tr = trace(20.0)
    a = components(tr, draw_ion_shape(np.random.default_rng(42))).total
    b = components(tr, draw_ion_shape(np.random.default_rng(42))).total
    c = components(tr, draw_ion_shape(np.random.default_rng(43))).total
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_noise_is_the_same_function_of_theta_on_any_grid():
    tr = trace(20.0)
    shape = draw_ion_shape(np.random.default_rng(3))
    fine = components(tr, shape).total
    daq = ion_current_ua(DAQ_THETA_DEG, sample(tr.theta_deg, tr.pressure_pa),
                         sample(tr.theta_deg, tr.temperature_k), sample(tr.theta_deg, tr.gamma),
                         -20.0, RPM, DTD, shape)
    np.testing.assert_allclose(daq, sample(tr.theta_deg, fine), atol=0.05)


@pytest.fixture(scope="module")
def thousand_cycles():
    tr = trace(22.0)
    rng = np.random.default_rng(2024)
    shapes = [draw_ion_shape(rng) for _ in range(1000)]
    comps = [components(tr, s) for s in shapes]
    return tr, shapes, comps


def binomial_ok(k: int, n: int, p: float, z: float = 4.0) -> bool:
    return abs(k - n * p) <= z * math.sqrt(n * p * (1 - p))


def test_double_flame_front_fraction(thousand_cycles):
    tr, shapes, comps = thousand_cycles
    n_double = sum(s.second_peak for s in shapes)
    assert binomial_ok(n_double, len(shapes), DEFAULT_ION_PARAMS.double_prob)
    # ... and they are visible: two maxima in the flame-front phase.
    two = 0
    for s, c in zip(shapes, comps, strict=True):
        if s.second_peak:
            peaks, _ = find_peaks(c.flame_front, prominence=0.02 * c.flame_front.max())
            two += len(peaks) >= 2
    assert two >= 0.8 * n_double


def test_missing_post_flame_fraction(thousand_cycles):
    """Cycles whose post-flame hump is below a third of the median one: as many
    as the load-dependent probability says."""
    tr, shapes, comps = thousand_cycles
    pf = np.array([c.post_flame.max() for c in comps])
    p_weak = postflame_weak_probability(comps[0].pm_pa)
    assert 0.15 < p_weak < 0.4  # a sizeable minority at this low-mid load
    weak = pf < np.median(pf) / 3.0
    assert binomial_ok(int(weak.sum()), len(pf), p_weak)
    flagged = np.array([c.pf_weak for c in comps])
    assert np.sum(weak != flagged) <= 0.02 * len(pf)  # the drawn flag is what one sees


def test_flame_front_to_post_flame_ratio(thousand_cycles):
    tr, shapes, comps = thousand_cycles
    ratio = np.array([c.flame_front.max() / c.post_flame.max() for c in comps if not c.pf_weak])
    assert 1.5 <= np.median(ratio) <= 3.0
    # and amplitudes really vary from cycle to cycle
    pf = np.array([c.post_flame.max() for c in comps if not c.pf_weak])
    assert 0.15 < np.std(np.log(pf)) < 0.6


def test_params_drive_the_fractions():
    tr = trace(22.0)
    params = IonModelParams(double_prob=0.0, pf_weak_prob_max=0.0)
    rng = np.random.default_rng(5)
    for _ in range(50):
        s = draw_ion_shape(rng, params)
        c = components(tr, s, params=params)
        assert not s.second_peak and not c.pf_weak

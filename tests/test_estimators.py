"""PPP estimators of pc_host against the thesis's formulas and plant-generated cycles.

The plant (engine, ion current, pressure sensor, DAQ with the DBC's ADC
scales) makes realistic buffers; pc_host never imports it at run time.
Accuracy is reported per spark advance; run ``pytest -s`` to see the tables.
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from pc_host import kullback as kb
from pc_host.estimators import (
    STATUSES,
    Estimate,
    EstimateBatch,
    available_estimators,
    get_estimator,
)
from pc_host.lsq import fit_gaussians, gauss_sum
from pc_host.truth import ppp_from_pressure
from pc_host.window import ignition_window_end_deg, window_ion, window_ion_batch
from plant.daq import DAQ_THETA_DEG, from_counts, sample
from plant.engine import EngineConfig, run_cycle
from plant.ion import DEFAULT_ION_PARAMS, ringing_end_deg
from plant.measurement import adc_scales_from_dbc, measure_cycle

TH = np.asarray(DAQ_THETA_DEG, dtype=float)
SAAB = EngineConfig.from_preset("saab")
SWEEP_SA = (35.0, 30.0, 25.0, 20.0, 15.0, 10.0, 5.0)
NAMES = ("kullback-raw", "kullback", "lsq2", "lsq3")


# --- plant-generated buffers ---------------------------------------------------

def plant_cycles(cfg: EngineConfig, sa: float, n: int, rng: np.random.Generator,
                 misfire_every: int = 0, ion_params=DEFAULT_ION_PARAMS) -> dict:
    """n cycles at spark advance ``sa`` through the lab's measurement chain, as
    the host receives them (ADC counts converted back to uA and Pa). Every
    ``misfire_every``-th cycle is a misfire the way the plant node injects it:
    the spark fires (spike and ringing) but nothing burns."""
    scales = adc_scales_from_dbc()
    ion, pres, ppp, mis = [], [], [], []
    for k in range(n):
        misfire = misfire_every > 0 and k % misfire_every == misfire_every - 1
        cyc = run_cycle(cfg, None if misfire else sa, rng)
        if misfire:
            cyc = replace(cyc, trace=replace(cyc.trace, ignition_deg=-sa))
        ch = measure_cycle(cyc, rng, scales, ion_params=ion_params, burned=not misfire)
        ion.append(ch.ion_adc_ua)
        pres.append(from_counts(ch.pressure_counts, scales["pressure"]))
        ppp.append(cyc.result.ppp_deg)
        mis.append(misfire)
    return {"ion": np.array(ion), "p": np.array(pres), "ppp": np.array(ppp),
            "mis": np.array(mis), "sa": sa, "rpm": cfg.operating_point.rpm}


@pytest.fixture(scope="module")
def sweep() -> list[dict]:
    """The Publ. 2 Fig. 5 experiment on the simulated engine: SAAB preset
    (eq. 5 burn angles with cycle-to-cycle variation), 2300 rpm, 50 kPa, spark
    advance stepped 35 -> 5 deg BTDC."""
    rng = np.random.default_rng(2024)
    return [plant_cycles(SAAB, sa, 120, rng) for sa in SWEEP_SA]


def run_estimator(name: str, data: dict, every: int = 1) -> tuple[np.ndarray, np.ndarray]:
    est = get_estimator(name)
    rows = range(0, len(data["ppp"]), every)
    res = [est.estimate(TH, data["ion"][k], data["sa"], data["rpm"]) for k in rows]
    return (np.array([r.ppp_deg for r in res]), np.array([r.status for r in res]))


def accuracy(sweep: list[dict], name: str, every: int = 1) -> dict:
    """Per spark advance: bias, RMS and RMS of 10-cycle means of the error on
    the cycles the estimator calls "ok" whose true PPP is 5-30 deg."""
    rows, errs = [], []
    for data in sweep:
        est, status = run_estimator(name, data, every)
        true = data["ppp"][::every]
        inside = (true > 5.0) & (true < 30.0)
        ok = inside & (status == "ok")
        e = est[ok] - true[ok]
        errs.append(e)
        m = len(e) // 10 * 10
        e10 = e[:m].reshape(-1, 10).mean(axis=1) if m else e
        rows.append({"sa": data["sa"], "n": int(inside.sum()), "ok": int(ok.sum()),
                     "true": float(np.mean(true[inside])) if inside.any() else math.nan,
                     "bias": float(np.mean(e)) if len(e) else math.nan,
                     "rms": float(np.sqrt(np.mean(e**2))) if len(e) else math.nan,
                     "rms10": float(np.sqrt(np.mean(e10**2))) if len(e) else math.nan})
    e = np.concatenate(errs)
    m = len(e) // 10 * 10
    total = {"n": sum(r["n"] for r in rows), "ok": len(e), "bias": float(np.mean(e)),
             "rms": float(np.sqrt(np.mean(e**2))),
             "rms10": float(np.sqrt(np.mean(e[:m].reshape(-1, 10).mean(axis=1) ** 2)))}
    return {"rows": rows, "total": total}


def print_table(name: str, acc: dict) -> None:
    print(f"\n{name}: error vs true PPP (ok cycles, true PPP 5-30 deg)")
    print("   SA  true PPP   ok/n     bias    RMS   RMS(10-mean)")
    for r in acc["rows"]:
        if r["n"]:
            print(f"  {r['sa']:4.0f}  {r['true']:7.1f}  {r['ok']:4d}/{r['n']:<4d} "
                  f"{r['bias']:6.2f} {r['rms']:6.2f} {r['rms10']:8.2f}")
    t = acc["total"]
    print(f"  all            {t['ok']:4d}/{t['n']:<4d} {t['bias']:6.2f} {t['rms']:6.2f} "
          f"{t['rms10']:8.2f}")


# --- window (Publ. 2 eq. 1) -----------------------------------------------------

def test_window_end_formula():
    assert ignition_window_end_deg(20.0, 1500.0) == pytest.approx(-12.0)
    assert ignition_window_end_deg(20.0, 3000.0) == pytest.approx(-4.0)
    assert ignition_window_end_deg(-5.0, 750.0) == pytest.approx(9.0)
    for sa, rpm in ((35.0, 2300.0), (10.0, 4000.0)):  # the plant's ringing ends there too
        assert ignition_window_end_deg(sa, rpm) == pytest.approx(ringing_end_deg(-sa, rpm))


def test_window_zeroes_ignition_phase_and_clips_negatives():
    ion = np.linspace(-3.0, 10.0, TH.size)
    w = window_ion(TH, ion, 20.0, 1500.0, extra_deg=1.0)  # keep theta >= -11
    assert np.all(w[TH < -11.0] == 0.0)
    keep = TH >= -11.0
    assert np.array_equal(w[keep], np.maximum(ion[keep], 0.0))
    assert np.all(w >= 0.0)
    batch = window_ion_batch(TH, np.vstack([ion, ion]), [20.0, 10.0], [1500.0, 1500.0], 1.0)
    assert np.array_equal(batch[0], w)
    assert np.all(batch[1][TH < -1.0] == 0.0) and batch[1][TH == -1.0] > 0.0


# --- Kullback recursion (Publ. 2 Sec. 5.3) --------------------------------------

def _two_modes(rng, m1=-8.0, s1=3.0, m2=18.0, s2=9.0, noise=0.4, lead_zeros=20):
    y = (20.0 * np.exp(-0.5 * ((TH - m1) / s1) ** 2) + 9.0 * np.exp(-0.5 * ((TH - m2) / s2) ** 2)
         + noise * rng.standard_normal(TH.size))
    y = np.maximum(y, 0.0)
    y[:lead_zeros] = 0.0
    return y


@pytest.mark.parametrize("seed", range(8))
def test_recursive_kullback_equals_direct(seed):
    rng = np.random.default_rng(seed)
    y = _two_modes(rng, m1=rng.uniform(-20, 0), m2=rng.uniform(5, 40),
                   lead_zeros=int(rng.integers(0, 40)))
    if seed % 2:
        y[rng.integers(0, TH.size, 30)] = 0.0  # scattered empty samples
    res = kb.kullback(TH, y)
    ref, ref_trace = kb.kullback_direct(TH, y)
    trace = kb.kullback_trace(TH, y)
    assert res.t_index == ref.t_index >= 0
    for a, b in zip(res, ref, strict=True):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-9)
    valid = np.isfinite(ref_trace["j1"])
    assert np.array_equal(np.isfinite(trace["j1"]), valid)
    for key in kb.TRACE_ROWS:
        np.testing.assert_allclose(trace[key][valid], ref_trace[key][valid], rtol=1e-8, atol=1e-9)
    out, t = kb.kullback_batch(TH, np.vstack([y, y[::-1]]))
    assert t[0] == res.t_index and out[0, 0] == pytest.approx(res.mu2_deg, abs=1e-12)


def _printed_sigma1_recursion(theta, w):
    """sigma1^2 as the thesis prints it: divided by sigma1(t+1), read as the only
    computable value, sigma1 of the previous step."""
    p = w / w.sum()
    q1, m1, v1 = 0.0, 0.0, 0.0
    out = np.full(theta.size, np.nan)
    for t in range(theta.size - 1):
        q1n = q1 + p[t]
        if q1n > 0.0:
            m1n = (q1 * m1 + theta[t] * p[t]) / q1n
            num = q1 * (v1 + (m1 - m1n) ** 2) + p[t] * (theta[t] - m1n) ** 2
            v1 = num / math.sqrt(v1) if v1 > 0.0 else num / q1n
            m1 = m1n
        q1 = q1n
        out[t] = v1
    return out


def test_sigma1_recursion_divides_by_q1_not_sigma1():
    """The trap of Publ. 2 Sec. 5.3: the printed sigma1^2 update divides by
    sigma1(t+1). The kernel's class-1 variance must be the weighted variance of
    the class at every threshold; the printed update is not, and picks another
    split, so this test fails for an implementation that follows the print."""
    y = _two_modes(np.random.default_rng(7))
    trace = kb.kullback_trace(TH, y)
    _, direct = kb.kullback_direct(TH, y)
    p = y / y.sum()
    for t in (30, 40, 60, 90):
        c = TH[: t + 1]
        q = p[: t + 1].sum()
        mean = (p[: t + 1] * c).sum() / q
        var = (p[: t + 1] * (c - mean) ** 2).sum() / q
        assert trace["var1"][t] == pytest.approx(var, rel=1e-9)
        assert direct["var1"][t] == pytest.approx(var, rel=1e-12)
    printed = _printed_sigma1_recursion(TH, y)
    ok = np.isfinite(direct["j1"])
    assert np.max(np.abs(printed[ok] / direct["var1"][ok] - 1.0)) > 0.5
    q1, q2 = direct["q1"], 1.0 - direct["q1"]
    with np.errstate(invalid="ignore", divide="ignore"):
        j_printed = np.where(ok, -q1 * np.log(q1) - q2 * np.log(q2)
                             + 0.5 * (q1 * np.log(printed) + q2 * np.log(direct["var2"])), np.inf)
    assert int(np.nanargmin(j_printed)) != kb.kullback(TH, y).t_index


def test_empty_and_zero_variance_classes_never_win():
    # Leading zeros (empty class 1), then one isolated sample (zero variance),
    # the real two modes, and one isolated sample at the end (class 2 of one sample).
    y = _two_modes(np.random.default_rng(3), noise=0.0, lead_zeros=0)
    y[:40] = 0.0
    y[TH > 45.0] = 0.0
    y[5] = 50.0
    y[-1] = 3.0
    res = kb.kullback(TH, y)
    trace = kb.kullback_trace(TH, y)
    assert res.q1 > kb.Q_MIN and res.q2 > kb.Q_MIN
    assert res.var1_deg2 > kb.VAR_MIN_DEG2 and res.var2_deg2 > kb.VAR_MIN_DEG2
    # t = 0..4: class 1 empty; t = 5..39: class 1 is the lone spike (variance 0);
    # theta >= 45: class 2 is the lone last sample (variance 0). All skipped
    # (log 0 = -inf would otherwise win).
    assert np.all(np.isinf(trace["j1"][:40]))
    assert np.all(np.isinf(trace["j1"][:-1][TH[:-1] >= 45.0]))
    # round-off leaves ~1e-29 deg^2, not 0: a test "> 0" would let it win
    assert np.all(trace["var1"][5:40] < 1e-20)
    # ... and the split is the real one, between the modes
    assert -8.0 < res.threshold_deg < 15.0
    # a class just narrower than var_min is skipped as well
    tight = kb.kullback(TH, y, var_min=1e3)
    assert tight.t_index == -1
    # no charge at all: no threshold, no estimate
    empty = kb.kullback(TH, np.zeros_like(TH))
    assert empty.t_index == -1 and math.isnan(empty.mu2_deg)
    one = np.zeros_like(TH)
    one[60] = 1.0
    assert kb.kullback(TH, one).t_index == -1


# --- synthetic currents with known means -----------------------------------------

@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("m2", (12.0, 25.0))
def test_estimators_find_the_known_post_flame_mean(name, m2):
    """Flame front and post flame as the two Gaussians of Publ. 1 eq. 3, well
    separated, with measurement noise (none for the printed algorithm: the
    clipped noise on the empty end of the buffer moves its mu2 some 2 deg
    late, which is what the correction's noise floor removes); spark at 30 deg
    BTDC, 1500 rpm."""
    rng = np.random.default_rng(int(m2))
    errs = []
    est = get_estimator(name)
    noise = 0.0 if name == "kullback-raw" else 0.3
    for _ in range(10):
        y = (18.0 * np.exp(-0.5 * ((TH + 15.0) / 2.5) ** 2)
             + 8.0 * np.exp(-0.5 * ((TH - m2) / 8.0) ** 2) + noise * rng.standard_normal(TH.size))
        e = est.estimate(TH, y, 30.0, 1500.0)
        assert e.status == "ok", e
        errs.append(e.ppp_deg - m2)
    tol = {"kullback-raw": 0.3, "kullback": 0.5, "lsq2": 0.3, "lsq3": 0.3}[name]
    assert abs(np.mean(errs)) < tol and np.max(np.abs(errs)) < 2.0 * tol + 0.5


def test_lsq_recovers_the_parameters_of_eq3():
    true = [(20.0, -12.0, 2.5), (9.0, 18.0, 8.0)]
    y = gauss_sum(TH, true)
    f = fit_gaussians(TH, y, [(15.0, -10.0, 3.0), (7.0, 14.0, 6.0)], (-40.0, 94.0))
    assert f.success and f.fit == pytest.approx(1.0, abs=1e-9)
    for got, want in zip(f.gaussians, true, strict=True):
        assert got == pytest.approx(want, abs=1e-5)
    a1, a2, a3, b1, b2, b3 = f.eq3_parameters()
    assert (a2, a3, b2, b3) == pytest.approx((2 * 2.5**2, -12.0, 2 * 8.0**2, 18.0), abs=1e-4)


# --- interface -------------------------------------------------------------------

def test_registry_and_estimate_record():
    assert set(NAMES) <= set(available_estimators())
    with pytest.raises(ValueError, match="unknown estimator"):
        get_estimator("peak-search")
    e = get_estimator("kullback").estimate(TH, np.full(TH.size, np.nan), 20.0, 2000.0)
    assert e.status == "failed" and math.isnan(e.ppp_deg)
    assert get_estimator("lsq2").estimate(TH[:50], TH, 20.0, 2000.0).status == "failed"
    with pytest.raises(AttributeError):  # immutable
        e.status = "ok"
    assert isinstance(e, Estimate) and set(STATUSES) == {
        "ok", "misfire", "no_post_flame", "poor_fit", "failed"}


def test_pc_host_does_not_import_plant():
    code = ("import sys, pc_host.estimators, pc_host.truth, pc_host.window;"
            "sys.exit(any(m == 'plant' or m.startswith('plant.') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


# --- plant-generated cycles -------------------------------------------------------

def test_true_ppp_from_the_pressure_buffer(sweep):
    """Five-point parabola on the measured, quantised pressure: 0.07 deg RMS measured."""
    errs = []
    for data in sweep:
        inside = (data["ppp"] > 5.0) & (data["ppp"] < 30.0)
        est = np.array([ppp_from_pressure(TH, p) for p in data["p"][inside]])
        errs.append(est - data["ppp"][inside])
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(e**2)) < 0.15 and abs(np.mean(e)) < 0.06
    assert np.percentile(np.abs(e), 99) < 0.5
    # noise-free samples: the three-point vertex is nearly exact
    rng = np.random.default_rng(5)
    for sa in (30.0, 15.0):
        cyc = run_cycle(SAAB, sa, rng)
        p = sample(cyc.trace.theta_deg, cyc.trace.pressure_pa)
        assert ppp_from_pressure(TH, p, half_width=1) == pytest.approx(cyc.result.ppp_deg,
                                                                       abs=0.03)


def test_misfires_are_detected():
    """10 % plant-injected misfires (spark, no burn) at three operating points,
    interleaved with firing cycles: precision and recall >= 99 %."""
    rng = np.random.default_rng(11)
    tp = fp = fn = 0
    for rpm, map_kpa, sa in ((2300.0, 50.0, 25.0), (1500.0, 40.0, 30.0), (2300.0, 70.0, 15.0)):
        cfg = SAAB.with_operating_point(rpm, map_kpa)
        data = plant_cycles(cfg, sa, 200, rng, misfire_every=10)
        for name in ("kullback", "kullback-raw"):
            _, status = run_estimator(name, data)
            said = status == "misfire"
            tp += int(np.sum(said & data["mis"]))
            fp += int(np.sum(said & ~data["mis"]))
            fn += int(np.sum(~said & data["mis"]))
    precision, recall = tp / (tp + fp), tp / (tp + fn)
    print(f"\nmisfire detection: precision {precision:.4f} recall {recall:.4f} "
          f"(tp {tp}, fp {fp}, fn {fn})")
    assert precision >= 0.99 and recall >= 0.99


def _same(a: Estimate, b: Estimate) -> bool:
    """Equal status and the same floats (NaN equal to NaN)."""
    eq = lambda x, y: x == y or (math.isnan(x) and math.isnan(y))  # noqa: E731
    return a.status == b.status and eq(a.ppp_deg, b.ppp_deg) and eq(a.fit, b.fit)


@pytest.fixture(scope="module")
def mixed_cycles() -> dict:
    """320 plant cycles at four points: 10 % misfires, runs without a post
    flame, a few bad rows (NaN sample, spark too late for the buffer, rpm 0)."""
    rng = np.random.default_rng(21)
    weak = replace(DEFAULT_ION_PARAMS, pf_weak_prob_max=1.0, pf_weak_half_pa=1e12)
    parts = []
    for rpm, map_kpa, sa, ion_params in ((1500.0, 40.0, 30.0, DEFAULT_ION_PARAMS),
                                         (2300.0, 50.0, 15.0, weak),
                                         (3000.0, 70.0, 20.0, DEFAULT_ION_PARAMS),
                                         (4000.0, 90.0, 10.0, DEFAULT_ION_PARAMS)):
        cfg = SAAB.with_operating_point(rpm, map_kpa)
        d = plant_cycles(cfg, sa, 80, rng, misfire_every=10, ion_params=ion_params)
        parts.append((d["ion"], np.full(80, sa), np.full(80, rpm)))
    ion, sa, rpm = (np.concatenate(x) for x in zip(*parts, strict=True))
    ion[17, 60] = np.nan
    sa[41] = -85.0  # window ends past the buffer
    rpm[250] = 0.0
    return {"ion": ion, "sa": sa, "rpm": rpm}


@pytest.mark.parametrize("kwargs", ({}, {"history": 6}, {"expected_charge_uadeg": 400.0},
                                    {"correction": {"k_noise": 2.0}, "fit_min": 0.8}))
def test_batch_equals_cycle_by_cycle(mixed_cycles, kwargs):
    """estimate_batch of the kullback estimator (one pass: window, noise,
    charge, misfire test with its running median, one kernel call, statuses)
    gives the estimates of estimate() called cycle by cycle, bit for bit, and
    leaves the same charge history: a batch in two halves, or after some
    per-cycle calls, continues where they stopped."""
    ion, sa, rpm = mixed_cycles["ion"], mixed_cycles["sa"], mixed_cycles["rpm"]
    one, batch = get_estimator("kullback", **kwargs), get_estimator("kullback", **kwargs)
    want = [one.estimate(TH, ion[k], float(sa[k]), float(rpm[k])) for k in range(len(sa))]
    first = batch.estimate_batch(TH, ion[:150], sa[:150], rpm[:150])
    got = list(first) + list(batch.estimate_batch(TH, ion[150:], sa[150:], rpm[150:]))
    assert all(_same(a, b) for a, b in zip(want, got, strict=True))
    # The columns are the records' values; indexing builds the same records.
    assert isinstance(first, EstimateBatch) and len(first) == 150
    assert list(first.status) == [e.status for e in want[:150]]
    assert np.array_equal(first.ppp_deg, [e.ppp_deg for e in want[:150]], equal_nan=True)
    assert np.array_equal(first.fit, [e.fit for e in want[:150]], equal_nan=True)
    assert all(_same(first[k], want[k]) for k in (0, 9, 17, -1))
    assert all(_same(a, b) for a, b in zip(first[10:20], want[10:20], strict=True))
    assert list(batch._charges) == list(one._charges)
    status = {e.status for e in want}
    assert {"ok", "misfire", "no_post_flame", "failed"} <= status
    mixed = get_estimator("kullback", **kwargs)
    for k in range(100):
        mixed.estimate(TH, ion[k], float(sa[k]), float(rpm[k]))
    rest = mixed.estimate_batch(TH, ion[100:], sa[100:], rpm[100:])
    assert all(_same(a, b) for a, b in zip(want[100:], rest, strict=True))


def test_batch_of_the_other_estimators_equals_cycle_by_cycle(mixed_cycles):
    ion, sa, rpm = mixed_cycles["ion"], mixed_cycles["sa"], mixed_cycles["rpm"]
    for name, sl in (("kullback-raw", slice(None)), ("lsq2", slice(0, None, 8))):
        one, batch = get_estimator(name), get_estimator(name)
        want = [one.estimate(TH, ion[k], float(sa[k]), float(rpm[k]))
                for k in range(len(sa))[sl]]
        got = batch.estimate_batch(TH, ion[sl], sa[sl], rpm[sl])
        assert all(_same(a, b) for a, b in zip(want, got, strict=True)), name
    bad = get_estimator("kullback").estimate_batch(TH[:-1], ion[:3], sa[:3], rpm[:3])
    assert [e.status for e in bad] == ["failed"] * 3


def test_grid_fit_is_the_exp_fit(mixed_cycles):
    """mixture_fit_grid (Gaussians by recurrence, exact exps every 16 samples)
    against mixture_fit (an exp per sample) at the corrected kernel's classes
    on plant cycles, and on random classes down to sigma = 1 sample: equal
    to 1e-12; narrower classes and degenerate ones take the exps."""
    ion, sa, rpm = mixed_cycles["ion"], mixed_cycles["sa"], mixed_cycles["rpm"]
    i0 = np.searchsorted(TH, [ignition_window_end_deg(s, n) + 1.0
                              for s, n in zip(sa, rpm, strict=True)])
    diffs = []
    for k in np.flatnonzero(np.isfinite(ion).all(axis=1) & (i0 < TH.size - 4)):
        r = kb.kullback_corrected(TH, ion[k], int(i0[k]))
        if not math.isfinite(r["fit"]):
            continue
        w = np.where(np.arange(TH.size) >= i0[k],
                     np.maximum(ion[k] - 3.0 * r["noise_sd_ua"], 0.0), 0.0)
        args = (r["q1"], r["mu1_deg"], r["var1_deg2"], r["q2"], r["mu2_deg"], r["var2_deg2"])
        exact = kb.mixture_fit(TH, w, int(i0[k]), *args)
        assert exact == r["fit"] or abs(exact - r["fit"]) < 1e-12
        diffs.append(abs(kb.mixture_fit_grid(TH, w, int(i0[k]), *args) - exact))
    assert len(diffs) > 150 and max(diffs) < 1e-12
    rng = np.random.default_rng(8)
    for _ in range(300):
        w = np.abs(rng.standard_normal(TH.size))
        q1 = rng.uniform()
        c = (q1, rng.uniform(-40, 100), 10 ** rng.uniform(0.0, 3.0),
             1.0 - q1, rng.uniform(-40, 100), 10 ** rng.uniform(0.0, 3.0))
        k = int(rng.integers(0, 120))
        assert kb.mixture_fit_grid(TH, w, k, *c) == pytest.approx(kb.mixture_fit(TH, w, k, *c),
                                                                  rel=1e-12, abs=1e-12)
    spike = np.zeros(TH.size)
    spike[60] = 5.0
    c = (0.0, math.nan, math.nan, 1.0, TH[60], 1e-30)  # a one-sample "mode"
    assert kb.mixture_fit_grid(TH, spike, 30, *c) == kb.mixture_fit(TH, spike, 30, *c)


def test_numba_median_and_sum_are_numpys():
    """The kernels' noise sd (median by bucket count and selection) and charge
    (pairwise sum) are np.median's and np.sum's values to the bit: on random
    data, with ties, constant runs, outliers that crowd every other value into
    one bucket, and differences that overflow."""
    rng = np.random.default_rng(4)
    for _ in range(4000):
        n = int(rng.integers(3, 300))
        y = rng.standard_normal(n) * 10.0 ** rng.uniform(-3, 3)
        u = rng.random()
        if u < 0.3:
            y = np.round(y, 1)  # ties
        elif u < 0.4:
            y[rng.integers(0, n, 1 + n // 20)] = 1e6 * rng.standard_normal()  # outliers
        elif u < 0.45:
            y[: int(rng.integers(0, n))] = 2.5  # a constant run (zero differences)
        elif u < 0.5:
            y = np.where(rng.random(n) < 0.5, 1.7e308, -1.7e308)  # differences overflow
        elif u < 0.52:
            y = np.full(n, -0.3)
        i0 = int(rng.integers(0, n))
        with np.errstate(over="ignore", invalid="ignore"):
            d = np.abs(np.diff(y[i0:]))
            want = 1.482602 * np.median(d) / math.sqrt(2.0) if n - i0 >= 3 else 0.0
            total = float(np.sum(y[i0:]))
        assert kb.noise_sd(y, i0) == want
        got = kb.sum_from(y, i0)
        assert got == total or (math.isnan(got) and math.isnan(total))


def test_weak_post_flame_is_flagged():
    """Cycles whose post flame is missing (the plant's weak-hump draw forced on):
    the corrected Kullback must not call most of them ok."""
    rng = np.random.default_rng(13)
    weak = replace(DEFAULT_ION_PARAMS, pf_weak_prob_max=1.0, pf_weak_half_pa=1e12)
    data = plant_cycles(SAAB, 25.0, 100, rng, ion_params=weak)
    _, status = run_estimator("kullback", data)
    frac_ok = np.mean(status == "ok")
    print(f"\nmissing post flame: {100 * frac_ok:.0f} % called ok")
    assert frac_ok < 0.1


def test_kullback_accuracy_on_plant_cycles(sweep):
    """The issue's goals for the corrected Kullback estimator, where true PPP is
    5-30 deg: |bias| <= 0.5 deg, 10-cycle-mean error <= 1.0 deg RMS, per-cycle
    RMS <= 2.5 deg. Measured here: bias 0.13, RMS 0.60, 10-cycle 0.33 deg on
    75 % of the cycles (1.27 deg RMS, 0.07 bias on a 1400-cycle rerun with
    another seed, the difference being a handful of double-flame-front
    outliers)."""
    acc = accuracy(sweep, "kullback")
    print_table("kullback", acc)
    t = acc["total"]
    assert abs(t["bias"]) <= 0.5 and t["rms10"] <= 1.0 and t["rms"] <= 2.5
    assert t["ok"] >= 0.6 * t["n"]  # the statuses do not buy accuracy by refusing cycles
    for r in acc["rows"]:
        if r["ok"] >= 30:
            assert abs(r["bias"]) <= 1.0 and r["rms10"] <= 1.5 and r["rms"] <= 3.5


def test_correction_beats_the_printed_algorithm(sweep):
    raw = accuracy(sweep, "kullback-raw")
    print_table("kullback-raw", raw)
    corrected = accuracy(sweep, "kullback")
    assert raw["total"]["rms"] > 2.0 * corrected["total"]["rms"]
    assert abs(raw["total"]["bias"]) > 1.0 > abs(corrected["total"]["bias"])


@pytest.mark.slow
@pytest.mark.parametrize("name", ("lsq2", "lsq3"))
def test_least_squares_accuracy_on_plant_cycles(sweep, name):
    """The slow reference methods of Publ. 1 on every third cycle."""
    acc = accuracy(sweep, name, every=3)
    print_table(name, acc)
    t = acc["total"]
    assert abs(t["bias"]) <= 1.0 and t["rms"] <= 3.0 and t["ok"] >= 0.5 * t["n"]


def test_the_parabola_fit_is_numpys_least_squares_fit():
    """pc_host.parabola (closed form, for the pressure PPP and the post-flame
    vertex, on the host's hot path) against np.polyfit."""
    from pc_host.parabola import least_squares_parabola

    rng = np.random.default_rng(3)
    for n in (3, 4, 5, 9):
        for _ in range(500):
            x = np.sort(rng.choice(np.arange(-4.0, 5.0), n, replace=False))
            y = rng.normal(size=n) * 1e5
            want = np.polyfit(x, y, 2)[:2]
            assert np.allclose(least_squares_parabola(x, y), want, rtol=1e-8, atol=1e-6)


def test_a_row_whose_sums_overflow_fails_and_leaves_the_history_alone():
    """Finite samples (±1.7e308 alternating) whose charge sum overflows to NaN:
    the cycle is 'failed' on both paths, its charge stays out of the misfire
    median, and the rows after it get the same estimates either way."""
    bump = lambda a: a * np.exp(-0.5 * ((TH - 20.0) / 8.0) ** 2)  # noqa: E731
    alt = np.where(np.arange(TH.size) % 2, 1.7e308, -1.7e308)
    rows = np.array([bump(19), bump(238), bump(22), bump(37), alt, bump(8), bump(311),
                     bump(2.2)])
    sa, rpm = np.full(len(rows), 20.0), np.full(len(rows), 1500.0)
    for name in ("kullback", "kullback-raw"):
        one, batch = get_estimator(name), get_estimator(name)
        want = [one.estimate(TH, r, 20.0, 1500.0) for r in rows]
        got = list(batch.estimate_batch(TH, rows, sa, rpm))
        assert want[4].status == "failed", name
        assert all(_same(a, b) for a, b in zip(want, got, strict=True)), name
        assert list(batch._charges) == list(one._charges) and np.isfinite(one._charges).all()


def test_an_empty_batch_is_empty():
    est = get_estimator("kullback")
    assert len(est.estimate_batch(TH, [], [], [])) == 0
    assert len(est.estimate_batch(TH, np.empty((0, TH.size)), [], [])) == 0

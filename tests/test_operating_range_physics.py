"""The engine and the estimator across the operating range (the speeds and loads the model covers).

The loop used to stay open above ~5000 rpm: the burn model's speed trend was
extrapolated beyond the thesis's measured 1000-3500 rpm, so MBT fell to ~19
deg BTDC at 6000 rpm and the ignition-ringing window (Publ. 2 eq. 1, 8 deg
at 1500 rpm, 32 deg at 6000 rpm) covered the post flame. These tests hold
the physics and the estimator to what fixed it, on plant cycles through the
DBC's ADC, with the ion-sense circuit's offset and drift.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ionspark.studies.estimator_accuracy import simulate_buffers
from pc_host.estimate_io import THETA_DEG
from pc_host.estimators import get_estimator
from pc_host.window import ignition_window_end_deg
from plant.combustion import mean_burn_angles, operating_point_factor
from plant.engine import EngineConfig, mbt
from plant.ion_sense import IonOffsetDrift, IonSenseParams
from plant.node import PlantNodeConfig

SAAB = EngineConfig.from_preset("saab")


def nominal_mbt(rpm: float, map_kpa: float):
    cfg = SAAB.with_operating_point(rpm, map_kpa)
    return mbt(replace(cfg, burn=replace(cfg.burn, ccv=False)))


def test_burn_angles_do_not_shrink_beyond_the_measured_speeds():
    burn = SAAB.burn
    at = {n: operating_point_factor(burn, n, 0.5e5) for n in (1000, 2300, 3500, 5000, 7000)}
    assert at[2300] == pytest.approx(1.0)  # the thesis's hump inside its data
    assert at[1000] < at[2300] and at[3500] < at[2300]
    # beyond 3500 rpm the burn time shrinks no faster than 1/N: angles grow
    assert at[3500] < at[5000] < at[7000]
    assert at[7000] / at[3500] == pytest.approx(2.0 ** (1.0 / 3.0), rel=1e-9)
    dtd_low, _ = mean_burn_angles(burn, -25.0, 2300, 0.5e5, SAAB.environment)
    dtd_high, _ = mean_burn_angles(burn, -25.0, 6500, 0.5e5, SAAB.environment)
    assert 16.0 <= dtd_low < dtd_high <= 37.0  # inside the thesis's Fig. 15 range


@pytest.mark.parametrize("map_kpa", [55.0, 100.0])
def test_mbt_advances_with_speed_and_leaves_the_post_flame_outside_the_window(map_kpa):
    sa = {n: nominal_mbt(float(n), map_kpa) for n in (3500, 4500, 5500, 6500)}
    advances = [sa[n].spark_advance_deg for n in sorted(sa)]
    assert advances == sorted(advances)  # as on every production map
    for n, r in sa.items():
        # the window ends before the PPP: the top of the post flame is measured
        assert ignition_window_end_deg(r.spark_advance_deg, n) + 1.0 < r.ppp_deg - 3.0, n


def test_offset_drift_is_stationary_with_the_set_spread():
    p = IonSenseParams(dc_offset_ua=0.3, drift_sd_ua=0.2, drift_tau_s=2.0)
    drift = IonOffsetDrift(p, np.random.default_rng(4))
    x = np.array([drift.advance(0.05) for _ in range(40000)])
    assert np.mean(x) == pytest.approx(0.3, abs=0.03)
    assert np.std(x) == pytest.approx(0.2, rel=0.1)
    lag = round(2.0 / 0.05)  # one time constant: correlation 1/e
    r = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert r == pytest.approx(np.exp(-1.0), abs=0.08)
    steady = IonOffsetDrift(IonSenseParams(0.5, 0.0, 1.0), np.random.default_rng(0))
    assert {steady.advance(1.0) for _ in range(5)} == {0.5}


@pytest.mark.parametrize("field, value, words", [
    ("ion_offset_ua", 20.0, "ion_offset_ua 20 uA is outside"),
    ("ion_drift_ua", -1.0, "ion_drift_ua -1 uA is outside"),
    ("ion_drift_tau_s", 0.0, "ion_drift_tau_s must be positive"),
    ("ion_offset_ua", float("nan"), "ion_offset_ua must be a finite number"),
])
def test_a_bad_ion_sense_setting_is_refused_in_one_line(field, value, words):
    with pytest.raises(ValueError, match=words) as err:
        replace(PlantNodeConfig(), **{field: value}).validate()
    assert "\n" not in str(err.value) and str(err.value).startswith("plant: ")


# 10 % of the post-flame peak and a drift of 3 %: three times the default
STRONG = IonSenseParams(dc_offset_ua=0.9, drift_sd_ua=0.27, drift_tau_s=5.0)


@pytest.fixture(scope="module", params=[(1500.0, 55.0), (4500.0, 35.0), (6500.0, 80.0)],
                ids=lambda p: f"{p[0]:g}rpm-{p[1]:g}kPa")
def range_buffers(request):
    """Cycles at the point's MBT and 4 deg either side, every 10th a misfire,
    once without and once with an ion-sense offset (the same engine draws)."""
    rpm, map_kpa = request.param
    sa = nominal_mbt(rpm, map_kpa).spark_advance_deg
    sparks = [sa - 4.0, sa, sa + 4.0]
    clean = simulate_buffers([(rpm, map_kpa)], sparks, 80, seed=3, misfire_every=10)
    offset = simulate_buffers([(rpm, map_kpa)], sparks, 80, seed=3, misfire_every=10,
                              ion_sense=STRONG)
    return request.param, clean, offset


def _figures(b):
    est = get_estimator("kullback")
    e = est.estimate_batch(THETA_DEG, b.ion, b.spark_advance_deg, b.rpm)
    mis = b.cycle % 10 == 9
    fired = ~mis
    ok = (e.status == "ok") & fired
    err = e.ppp_deg[ok] - b.ppp_true_deg[ok]
    return {"flagged": np.mean(e.status[mis] == "misfire"),
            "false": np.mean(e.status[fired] == "misfire"),
            "ok": np.mean(ok[fired]), "bias": float(np.mean(err)),
            "median_abs": float(np.median(np.abs(err))), "outliers": np.mean(np.abs(err) > 5.0),
            "baseline": est.baseline_ua}


def test_misfires_and_estimates_survive_an_offset_and_drift(range_buffers):
    point, clean, offset = range_buffers
    a, b = _figures(clean), _figures(offset)
    for f in (a, b):
        assert f["flagged"] == 1.0, point  # every misfire is called one
        assert f["false"] <= 0.01, point  # and almost no fired cycle
        assert abs(f["bias"]) <= 0.3 and f["median_abs"] <= 0.6, (point, f)
        assert f["outliers"] <= 0.02, (point, f)
    assert b["ok"] >= a["ok"] - 0.03, point  # the offset costs (almost) no estimate
    assert abs(b["bias"] - a["bias"]) <= 0.15, point
    assert b["baseline"] == pytest.approx(0.9, abs=0.3)  # it found the offset


def test_usable_estimates_at_high_speed(range_buffers):
    (rpm, map_kpa), clean, _ = range_buffers
    f = _figures(clean)
    floor = {55.0: 0.78, 35.0: 0.55, 80.0: 0.88}[map_kpa]  # weak post flames at light load
    assert f["ok"] >= floor, (rpm, map_kpa, f)

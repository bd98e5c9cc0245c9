"""``ionspark evaluate-estimator``: its figures on a case with a known answer, and
the corrected Kullback estimator's goals on plant cycles."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import ionspark.cli
from ionspark.studies import estimator_accuracy as ev
from ionspark.studies.settings import OPERATING_POINTS, SPARK_ADVANCES
from pc_host.estimate_io import Buffers
from pc_host.estimators import Estimate

BIAS, SPREAD = 1.5, 3.0


class FixedBias:
    """A fake estimator: the estimate and the status are written in the buffer
    (sample 0: the estimate, sample 1: 1 for ok, 0 for poor_fit)."""

    def estimate(self, theta, ion, spark_advance_deg, rpm) -> Estimate:
        return Estimate(float(ion[0]), "ok" if ion[1] > 0.5 else "poor_fit", 0.9)


def known_case() -> Buffers:
    """Three blocks (SA 30, 20, 10) of 24 cycles with true PPP inside 5-30 deg:
    20 ok cycles whose error alternates BIAS +- SPREAD, and 4 poor fits 20 deg
    off. A fourth block (SA 4) with true PPP 40 deg: 20 ok cycles 10 deg late."""
    est, ok, true, sa = [], [], [], []
    rng = np.random.default_rng(0)
    for spark, base in ((30.0, 25.0), (20.0, 15.0), (10.0, 8.0)):
        sign = 1.0
        for k in range(24):
            t = base + rng.uniform(-2.0, 2.0)
            poor = k % 6 == 5
            est.append(t + (20.0 if poor else BIAS + sign * SPREAD))
            sign = sign if poor else -sign
            ok.append(not poor)
            true.append(t)
            sa.append(spark)
    for _ in range(20):
        t = 40.0 + rng.uniform(-1.0, 1.0)
        est.append(t + 10.0)
        ok.append(True)
        true.append(t)
        sa.append(4.0)
    n = len(est)
    ion = np.zeros((n, 128))
    ion[:, 0], ion[:, 1] = est, ok
    return Buffers(cycle=np.arange(n), spark_advance_deg=np.array(sa), rpm=np.full(n, 2300.0),
                   ion=ion, ppp_true_deg=np.array(true), map_kpa=np.full(n, 50.0))


def test_figures_of_a_fixed_bias():
    buffers = known_case()
    run = ev.run_method(buffers, FixedBias, name="fixed-bias")
    s = run.summary(buffers)
    f = s["in_range"]
    assert f["cycles"] == 72 and f["ok"] == 60 and f["frac_ok"] == pytest.approx(60 / 72)
    assert f["status_counts"]["ok"] == 60 and f["status_counts"]["poor_fit"] == 12
    assert f["bias_deg"] == pytest.approx(BIAS)
    assert f["rms_deg"] == pytest.approx(math.hypot(BIAS, SPREAD))
    assert f["sd_deg"] == pytest.approx(SPREAD)
    # 10-cycle means of an alternating error leave the bias; 2 means per block
    assert f["rms10_deg"] == pytest.approx(BIAS) and f["means10"] == 6
    assert f["outlier_rate"] == 0.0  # |error| <= 4.5
    ma = f["moving_average"]
    assert ma["1"]["rms_deg"] == pytest.approx(f["rms_deg"])
    assert ma["3"]["rms_deg"] == pytest.approx(math.hypot(BIAS, SPREAD / 3.0))
    assert ma["3"]["n"] == 3 * (20 - 2)
    for length in ("6", "12"):  # whole periods of the alternation: the bias only
        assert ma[length]["rms_deg"] == pytest.approx(BIAS)
        assert ma[length]["corr"] == pytest.approx(1.0)
    assert ma["1"]["corr"] < ma["3"]["corr"] < ma["6"]["corr"]
    assert f["corr"] == pytest.approx(ma["1"]["corr"])
    # all cycles: the late block comes in, 10 deg off, every one an outlier
    a = s["all"]
    assert a["cycles"] == 92 and a["ok"] == 80
    assert a["bias_deg"] == pytest.approx((60 * BIAS + 20 * 10.0) / 80)
    assert a["outlier_rate"] == pytest.approx(20 / 80)
    assert s["estimates"] == 92 and s["us_per_estimate"] >= 0.0


def test_subsampling_takes_every_kth_cycle_of_each_block():
    buffers = known_case()
    rows = ev.subsample(buffers, 3)
    assert rows[:8].tolist() == [0, 3, 6, 9, 12, 15, 18, 21]
    assert rows[8] == 24 and len(rows) == 3 * 8 + 7
    run = ev.run_method(buffers, FixedBias, every=3)
    assert run.rows.tolist() == rows.tolist() and run.summary(buffers)["every"] == 3


def test_blocks_follow_each_cylinder():
    """Two cylinders in turn: each cylinder's consecutive cycles at one point
    form a block, though the rows alternate."""
    sa = np.repeat([30.0, 20.0], 6)
    b = Buffers(cycle=np.arange(12) // 2, spark_advance_deg=sa, rpm=np.full(12, 2000.0),
                ion=np.zeros((12, 128)), cylinder=np.tile([1, 2], 6))
    assert b.blocks().tolist() == [0, 1] * 3 + [2, 3] * 3


def test_moving_average():
    x = np.array([1.0, 2.0, 6.0, 3.0])
    assert ev.moving_average(x, 2).tolist() == [1.5, 4.0, 4.5]
    assert ev.moving_average(x, 4).tolist() == [3.0]
    assert ev.moving_average(x, 5).size == 0


@pytest.fixture(scope="module")
def plant_grid() -> Buffers:
    """The default grid (three speeds and loads, SA 35..4 deg) with 40 cycles per point."""
    return ev.simulate_buffers(OPERATING_POINTS, SPARK_ADVANCES, 40, seed=7)


def test_kullback_meets_the_goals(plant_grid):
    """Issue goals where true PPP is 5-30 deg: |bias| <= 0.5, 10-cycle-mean RMS
    <= 1.0, per-cycle RMS <= 2.5 deg. Measured on this grid: bias 0.3, RMS 0.7,
    10-cycle 0.5 deg on 78 % of the cycles (the 2160-cycle default run: 0.26,
    1.06, 0.56)."""
    result, _ = ev.evaluate(plant_grid, ["kullback", "kullback-raw"])
    k = result["methods"]["kullback"]["in_range"]
    print(f"\nkullback 5-30 deg: bias {k['bias_deg']:.3f} RMS {k['rms_deg']:.3f} "
          f"RMS10 {k['rms10_deg']:.3f} corr {k['corr']:.4f} ok {k['frac_ok']:.3f} "
          f"outliers {k['outlier_rate']:.4f}")
    assert abs(k["bias_deg"]) <= 0.5 and k["rms10_deg"] <= 1.0 and k["rms_deg"] <= 2.5
    assert k["frac_ok"] >= 0.6 and k["corr"] >= 0.95 and k["means10"] >= 40
    assert k["cycles"] >= 0.6 * len(plant_grid)
    raw = result["methods"]["kullback-raw"]["in_range"]
    assert raw["rms_deg"] > 2.0 * k["rms_deg"] and abs(raw["bias_deg"]) > 1.0
    # averaging helps (Publ. 3 Fig. 10)
    ma = result["methods"]["kullback"]["in_range"]["moving_average"]
    assert ma["12"]["rms_deg"] < ma["1"]["rms_deg"] and ma["12"]["corr"] > ma["1"]["corr"]


def test_plant_buffers_carry_the_grid(plant_grid):
    n = len(OPERATING_POINTS) * len(SPARK_ADVANCES) * 40
    assert len(plant_grid) == n and plant_grid.ion.shape == (n, 128)
    assert np.unique(plant_grid.blocks()).size == n // 40
    assert set(plant_grid.rpm.tolist()) == {1500.0, 2300.0, 3000.0}
    assert np.all(np.isfinite(plant_grid.ppp_true_deg))


def test_cli_small_run(tmp_path, capsys):
    argv = ["evaluate-estimator", "--methods", "kullback", "lsq2", "--every", "lsq2=4",
            "--cycles-per-point", "8", "--operating-points", "2300/50",
            "--spark-advances", "30", "15", "--plot", str(tmp_path), "--json"]
    assert ionspark.cli.main(argv) == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert set(out) >= {"methods", "grid", "plots"} and set(out["methods"]) == {"kullback",
                                                                                 "lsq2"}
    assert out["grid"]["cycles"] == 16 and out["grid"]["every"] == {"kullback": 1, "lsq2": 4}
    lsq2 = out["methods"]["lsq2"]
    assert lsq2["estimates"] == 4 and lsq2["every"] == 4
    for m in out["methods"].values():
        assert {"bias_deg", "rms_deg", "rms10_deg", "corr", "outlier_rate", "frac_ok",
                "moving_average"} <= m["in_range"].keys() and m["all"]["cycles"] == m["estimates"]
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["estimator_averaging.png", "estimator_moving_average.png",
                     "estimator_scatter.png"]
    assert all((tmp_path / n).stat().st_size > 10_000 for n in names)
    assert "kullback: 16 estimates" in cap.err  # progress on stderr
    assert ionspark.cli.main(argv[:-3] + ["--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and "every 4th cycle" in cap.out and "lsq2" in cap.out


@pytest.mark.parametrize("extra, needle", [
    (["--methods", "peak-search"], "unknown method 'peak-search'"),
    (["--methods", "kullback", "--every", "lsq3=2"], "'lsq3' is not among"),
    (["--operating-points", "90000/50"], "rpm"),
    (["--spark-advances", "80"], "spark advance"),
    (["--cycles-per-point", "0"], "--cycles-per-point"),
    (["--operating-points", "2300"], "RPM/KPA"),  # argparse: SystemExit(2)
    (["--every", "lsq3=0"], "METHOD=K"),
])
def test_cli_usage_errors(extra, needle, capsys):
    try:
        code = ionspark.cli.main(["evaluate-estimator", "--quiet", *extra])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and needle in err, err

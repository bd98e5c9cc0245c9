"""The optimal-spark-advance study against Publ. 7 Sec. 6-9 (Table 4, Figs. 20-36, eq. 11)."""

import json

import numpy as np
import pytest

import ionspark.cli
from ionspark.cli import study_descriptors as cli
from ionspark.studies import optimal_spark as study
from plant import optimal_spark as osa
from plant.combustion import draw_burn_angles
from plant.engine import run_cycle

NOMINAL = osa.nominal_config()


def test_eq8_is_the_line_through_the_thesis_points():
    assert osa.eq8_dtb_deg(15.0) == pytest.approx(12.0)
    assert osa.eq8_dtb_deg(35.0) == pytest.approx(38.0)


def test_parameters_reach_the_engine_with_fixed_burn_angles():
    cfg = osa.with_parameter(NOMINAL, "vcr", 1.5)
    assert cfg.heat_release.vcr_frac == pytest.approx(0.015)
    cfg = osa.with_parameter(NOMINAL, "dtd_dtb", 35.0)
    assert (cfg.burn.mode, cfg.burn.dtd_deg, cfg.burn.dtb_deg) == ("fixed", 35.0, 38.0)
    assert osa.with_parameter(NOMINAL, "qin", 500.0).cycle_heat_release().qin_j == 500.0
    assert run_cycle(osa.with_parameter(NOMINAL, "dtb", 30.0), 20.0).result.dtb_deg == 30.0
    with pytest.raises(ValueError, match="unknown parameter"):
        osa.with_parameter(NOMINAL, "rpm", 1.0)


def test_spark_at_mbt_moves_with_the_rapid_burn_while_ppp_stays():
    """Sec. 6.1, Figs. 20-21: MBT moves widely with dtb, the PPP at MBT little
    (Table 4 row dtb: 18 deg against 7.5 deg; ours 17.6 against 5.1)."""
    pts = osa.parameter_series("dtb", [5.0, 15.0, 25.0, 35.0, 45.0])
    r = osa.descriptor_ranges(pts)
    assert r["theta_ig_range_deg"] > 15.0
    assert r["ppp_range_deg"] < 8.0
    assert r["ppp_range_deg"] < 0.35 * r["theta_ig_range_deg"]
    assert all(9.0 < p.ppp_deg < 17.0 for p in pts)  # Sec. 6.1: 10-17 deg ATDC
    # later ignition for a faster burn (Fig. 20)
    assert np.all(np.diff([p.theta_ig_deg for p in pts]) < 0.0)


def test_theta45_moves_least_when_the_burn_angles_are_correlated():
    """Table 4 row 4 (eq. 8): theta45 1.0 deg, theta50 3.0, PPP 15, theta_ig 50.
    Ours: theta45 the smallest and about a third of theta50, as the thesis says;
    our PPP range (~4.5 deg) is a third of the thesis's 15 (docs/publ7-optimal-spark.md)."""
    r = osa.descriptor_ranges(osa.parameter_series("dtd_dtb", np.linspace(10.0, 40.0, 5)))
    assert r["mfb45_range_deg"] < 2.0
    assert r["mfb45_range_deg"] < min(r["mfb50_range_deg"], r["ppp_range_deg"],
                                      r["theta_ig_range_deg"])
    assert r["mfb50_range_deg"] > 2.0 * r["mfb45_range_deg"]
    assert r["theta_ig_range_deg"] > 40.0


def test_holding_ppp_at_14_deg_loses_little_over_the_rapid_burn_range():
    """Sec. 6.5, Fig. 30: < 0.4 % in the thesis for dtb in [10, 35]; ours < 0.6 %
    (0.56 % at the corner dtd 15, dtb 35)."""
    losses = []
    for dtd in (15.0, 45.0):
        for dtb in (10.0, 22.5, 35.0):
            cfg = osa.with_parameter(osa.with_parameter(NOMINAL, "dtd", dtd), "dtb", dtb)
            res = osa.loss_at_held_ppp(cfg)
            assert run_cycle(cfg, -res["theta_ig_held_deg"], step_deg=0.25).result.ppp_deg \
                == pytest.approx(14.0, abs=1e-3)
            losses.append(res["loss_pct"])
    assert min(losses) >= 0.0
    assert max(losses) < 0.6


def test_gains_of_fig36_with_the_eq5_burn_model():
    """Sec. 9.3: at MBT (-21 deg in the thesis) the MFB gains are ~1 and the PPP
    gain ~0.8; the gains grow linearly with later ignition and PPP's is the lower.
    Our MBT with eq. 5 at 2300 rpm is 4 deg earlier (-25.3), where the gains are
    0.72 / 0.82; at -21 deg they are 0.91 / 1.02."""
    cfg = osa.gain_config()
    at21 = osa.gains_at(cfg, -21.0)
    assert at21["mfb45"] == pytest.approx(1.0, abs=0.1)
    assert at21["mfb50"] == pytest.approx(1.0, abs=0.1)
    assert 0.7 <= at21["ppp"] <= 1.0
    assert at21["ppp"] < min(at21["mfb45"], at21["mfb50"])
    early, late = osa.gains_at(cfg, -30.0), osa.gains_at(cfg, -12.0)
    for k in ("ppp", "mfb45", "mfb50"):
        assert early[k] < at21[k] < late[k]
    # linear in the ignition (the quadratic burn angles of eq. 5): -21 is midway
    for k in ("mfb45", "mfb50"):
        assert at21[k] == pytest.approx(0.5 * (early[k] + late[k]), abs=0.03)


def test_ppp_collapses_toward_tdc_at_very_late_spark_with_slow_burn():
    """Sec. 9.1, Fig. 35: late spark and a large dtb put the pressure maximum at
    TDC; the larger dtb, the earlier the ignition where PPP turns back."""
    igs = np.arange(-40.0, 10.1, 2.0)
    slow = osa.ambiguity_sweep(55.0, ignitions_deg=igs)
    fast = osa.ambiguity_sweep(20.0, ignitions_deg=igs)
    assert slow["ambiguous"] and slow["ppp_max_deg"] > 8.0
    assert abs(slow["ppp_at_latest_deg"]) < 2.0  # at TDC
    assert slow["turn_theta_ig_deg"] < fast["turn_theta_ig_deg"] - 10.0
    # one PPP, two ignition angles: PPPs read before the turn recur after it
    ppp = np.array(slow["ppp_deg"])
    k = int(np.argmax(ppp))
    before, after = ppp[:k], ppp[k + 1:]
    assert np.any((after >= before.min()) & (after < ppp[k]))


def test_gauss_hermite_expectation_agrees_with_the_plants_draws():
    """eq. 11 by quadrature over the plant's CCV pdf = the mean over its draws."""
    ig = osa.mbt_point(NOMINAL).theta_ig_deg
    pdf = osa.plant_pdf(NOMINAL, ig)
    quad = osa.expected_descriptors(NOMINAL, ig, pdf, order=7)
    rng = np.random.default_rng(5)
    draws = [draw_burn_angles(NOMINAL.burn, ig, pdf.mean_dtd_deg, pdf.mean_dtb_deg, rng)
             for _ in range(2000)]
    works = np.array([run_cycle(NOMINAL, -ig, step_deg=0.25, burn_angles=d).result.work_j
                      for d in draws])
    assert quad["work_j"] == pytest.approx(works.mean(), abs=3.5 * works.std() / np.sqrt(2000))
    assert quad["work_j"] < osa.mbt_point(NOMINAL).work_j  # CCV costs work


def test_cycle_to_cycle_variation_barely_moves_the_optimum():
    """Sec. 8.2: Delta theta_ig 0.28 deg, theta45 0.26, theta50 0.27, PPP -0.29 with
    the largest variations; ours +0.28 / +0.27 / +0.27 / -0.10."""
    pdf = osa.plant_pdf(NOMINAL, osa.CCV_LARGEST_AT_IGNITION_DEG)
    res = osa.ccv_optimum(NOMINAL, pdf, order=5)
    s = res["shift"]
    assert 0.1 < s["theta_ig_deg"] < 0.6
    assert s["mfb45_deg"] == pytest.approx(s["theta_ig_deg"], abs=0.1)
    assert -0.5 < s["ppp_deg"] < 0.0
    assert 0.2 < res["work_loss_from_ccv_pct"] < 3.0


def test_cli_constants_match_the_study():
    assert cli.DEFAULT_POINTS == study.DEFAULT_POINTS
    assert cli.MIN_POINTS == study.MIN_POINTS
    assert cli.MIN_CCV_ORDER == study.MIN_CCV_ORDER
    assert cli.DEFAULT_CCV_ORDER == osa.CCV_QUADRATURE_ORDER


TINY = ["study", "descriptors", "--json", "--quiet", "--points", "3", "--ccv-order", "3"]


def test_cli_json_shape_same_for_one_and_two_jobs(capsys, tmp_path):
    assert ionspark.cli.main([*TINY, "--jobs", "1"]) == 0
    one = capsys.readouterr().out
    assert ionspark.cli.main([*TINY, "--jobs", "2", "--plot", str(tmp_path)]) == 0
    two = capsys.readouterr().out
    assert one == two  # deterministic, assembled in task order
    res = json.loads(one)
    assert [r["parameter"] for r in res["rows"]] == list(osa.PARAMETER_NAMES)
    assert set(osa.PARAMETER_NAMES) == {"dtd", "dtb", "dtd_dtb", "c1", "c2", "vcr", "qin",
                                        "gamma300"}
    for r in res["rows"]:
        for key in ("theta_ig_range_deg", "ppp_range_deg", "mfb45_range_deg",
                    "mfb50_range_deg"):
            assert isinstance(r[key], float) and r[key] >= 0.0
    assert {"loss_at_ppp14", "ccv_shift", "ambiguity", "gains"} <= set(res)
    assert res["ccv_shift"]["largest"]["shift"]["theta_ig_deg"] > 0.0
    assert res["loss_at_ppp14"]["max_loss_pct"] < 0.6
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert len(pngs) == 7 and "ppp_ambiguity.png" in pngs


@pytest.mark.parametrize("bad", [["--jobs", "0"], ["--points", "1"], ["--points", "x"],
                                 ["--ccv-order", "2"], ["--points", "100000"]])
def test_cli_refuses_bad_options_in_one_line(bad, capsys):
    try:
        code = ionspark.cli.main(["study", "descriptors", "--quiet", *bad])
    except SystemExit as exc:
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "error" in err


def test_plot_must_be_a_directory(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert ionspark.cli.main(["study", "descriptors", "--quiet", "--plot", str(f)]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_study_efficiency_is_still_there(capsys):
    assert ionspark.cli.main(["study", "efficiency", "--controller", "nope"]) == 2
    assert "unknown controller" in capsys.readouterr().err

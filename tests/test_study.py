"""The efficiency study: its offline coupling is the live loop, and its loss
figures are computed right."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import ionspark.cli
from ionspark.studies.efficiency import (
    Disturbance,
    OfflineLoop,
    StudyConfig,
    calibrate_reference,
    efficiency,
    loss_at_reference,
    loss_curves,
    loss_pct,
    nominal_mbt,
    paired_se_pct,
)

STEADY = """description = "closed loop at 16 deg"
cycles = {cycles}
pace = "lockstep"
seed = {seed}
[testcell]
rpm = 1500.0
map_kpa = 55.0
ppp_ref_deg = 16.0
controller = true
"""


@pytest.mark.parametrize("controller", ["thesis", "scheduled", "mapped", "adaptive"])
def test_offline_loop_is_the_live_loop_frame_for_frame(tmp_path, controller):
    """Same seed, same draws as the plant node (misfire test, burn angles, ion
    chain from one generator): the offline coupling of the ECU and host nodes
    fires exactly the sparks that the live loop over the virtual bus fired."""
    from plant.engine import EngineConfig, run_cycle
    from plant.ion_sense import IonSenseParams, cylinder_drifts
    from plant.measurement import measure_cycle

    cycles, seed = 80, 7
    scenario = tmp_path / "steady.toml"
    scenario.write_text(STEADY.format(cycles=cycles, seed=seed))
    out = tmp_path / "run"
    assert ionspark.cli.main(["run", "--scenario", str(scenario), "--controller", controller,
                          "--out", str(out), "--quiet", "--no-plots"]) == 0
    with open(out / "cycles.csv", newline="") as f:
        live = list(csv.DictReader(f))

    engine = EngineConfig.from_preset("saab").with_operating_point(1500.0, 55.0)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    (drift,) = cylinder_drifts(IonSenseParams(), seed, 1)  # the plant's ion-sense offset

    def simulate(sa: float) -> np.ndarray:
        assert rng.random() >= 0.0  # the plant's misfire draw
        return measure_cycle(run_cycle(engine, sa, rng), rng,
                             ion_offset_ua=drift.advance(120.0 / 1500.0)).ion_counts

    loop = OfflineLoop(controller, 0.1, 16.0)
    offline = [loop.step(1, k, 1500.0, 55.0, 0.0, simulate) for k in range(cycles)]
    assert [round(float(r["spark_advance_deg"]), 3) for r in live] == \
        [round(sa, 3) for sa, _, _ in offline]
    assert [r["estimate_status"] for r in live] == [status for _, _, status in offline]
    assert len({round(sa, 2) for sa, _, _ in offline}) > 10  # the loop did move


def test_loss_and_its_standard_error():
    w_mbt = np.array([100.0, 102.0, 98.0, 100.0] * 10)
    assert loss_pct(w_mbt * 0.99, w_mbt) == pytest.approx(1.0)
    assert loss_pct(w_mbt, w_mbt) == 0.0
    assert paired_se_pct(w_mbt * 0.99, w_mbt) == pytest.approx(0.0, abs=1e-12)
    rng = np.random.default_rng(0)
    noisy = w_mbt - rng.normal(0.5, 0.2, w_mbt.size)
    assert 0.0 < paired_se_pct(noisy, w_mbt) < 0.1


@pytest.fixture(scope="module")
def small():
    cfg = StudyConfig(water=(0.0, 1.0), burn_scale=(1.0,), c1_scale=(1.0,), cycles=150,
                      warmup=60, seed=3)
    return cfg, efficiency(cfg)


def test_study_figures_are_the_means_of_paired_works(small):
    cfg, res = small
    rows = res["rows"]
    assert [(r["water"], r["burn_scale"], r["c1_scale"]) for r in rows] == \
        [(0.0, 1.0, 1.0), (1.0, 1.0, 1.0)]
    for r in rows:
        assert r["closed_loop_loss_pct"] == pytest.approx(
            100 * (1 - r["work_closed_loop_j"] / r["work_mbt_j"]), rel=1e-9)
        assert r["open_loop_loss_pct"] == pytest.approx(
            100 * (1 - r["work_open_loop_j"] / r["work_mbt_j"]), rel=1e-9)
    assert res["closed_loop_loss_pct"] == pytest.approx(
        np.mean([r["closed_loop_loss_pct"] for r in rows]))
    assert res["open_loop_loss_pct"] == pytest.approx(
        np.mean([r["open_loop_loss_pct"] for r in rows]))
    assert res["means_by"]["water"]["1"]["open_loop_loss_pct"] == rows[1]["open_loop_loss_pct"]
    assert res["ppp_ref_deg"] == pytest.approx(nominal_mbt(cfg).ppp_deg)  # 1500 rpm, 55 kPa


def test_study_reproduces_the_known_losses(small):
    """Nominal: the base map is MBT - 2 deg (0.17-0.19 % without CCV); water
    slows the burn, MBT moves ~6 deg earlier and the map loses ~2 % (Publ. 5:
    the closed loop wins 1.5-3 % of torque back); the closed loop stays within
    0.1 % of MBT in both."""
    _, res = small
    nominal, water = res["rows"]
    assert 0.1 < nominal["open_loop_loss_pct"] < 0.3
    assert water["mbt_sa_deg"] - nominal["mbt_sa_deg"] > 4.0
    assert water["open_loop_loss_pct"] > 1.5
    for r in res["rows"]:
        assert r["closed_loop_loss_pct"] < 0.1
        assert abs(r["closed_loop_ppp_mean_deg"] - res["ppp_ref_deg"]) < 0.6


def test_fixed_spark_at_mbt_beats_every_other_fixed_spark_on_the_same_draws():
    from ionspark.studies.efficiency import fixed_spark_works, study_engine

    cfg = StudyConfig(cycles=60, warmup=0)
    engine = Disturbance().apply(study_engine(cfg))
    sa = nominal_mbt(cfg).spark_advance_deg
    at_mbt = fixed_spark_works(cfg, engine, sa, 0)
    assert np.array_equal(at_mbt, fixed_spark_works(cfg, engine, sa, 0))
    for off in (-3.0, 3.0):
        assert loss_pct(fixed_spark_works(cfg, engine, sa + off, 0), at_mbt) > 0.05


def test_cli_json_contract_and_errors(capsys):
    assert ionspark.cli.main(["study", "efficiency", "--json", "--quiet", "--water", "0",
                          "--burn", "1", "--c1", "2", "--cycles", "40", "--warmup", "10",
                          "--controller", "thesis"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert {"closed_loop_loss_pct", "open_loop_loss_pct", "rows"} <= set(res)
    assert res["controller"] == "thesis" and len(res["rows"]) == 1
    # C1 x 2 moves the optimal PPP to ~20 deg: a 16 deg reference loses
    assert res["rows"][0]["mbt_ppp_deg"] > 19.0
    assert res["closed_loop_loss_pct"] > 0.3
    assert ionspark.cli.main(["study", "efficiency", "--controller", "nope"]) == 2
    assert "unknown controller" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        ionspark.cli.main(["study", "efficiency", "--water", "x"])
    assert exc.value.code == 2


def test_the_reference_map_earns_its_place_away_from_1500_rpm():
    """At 4500 rpm the optimum PPP is ~12.5 deg: holding the 16 deg of 1500 rpm
    loses ~0.4 %, the map's reference almost nothing."""
    base = dict(rpm=4500.0, water=(0.0,), burn_scale=(1.0,), c1_scale=(1.0,), cycles=150,
                warmup=60)
    held = efficiency(StudyConfig(controller="scheduled", **base))
    mapped = efficiency(StudyConfig(controller="mapped", **base))
    assert held["ppp_ref_deg"] == mapped["ppp_ref_deg"]  # the same command
    assert held["closed_loop_loss_pct"] > 0.25
    assert mapped["closed_loop_loss_pct"] < 0.1
    # (the ion estimate reads ~1 deg late at 4500 rpm: the true PPP ends below the map's)
    def off(res):
        return abs(res["rows"][0]["closed_loop_ppp_mean_deg"] - res["rows"][0]["mbt_ppp_deg"])
    assert off(mapped) < 0.5 * off(held)


def test_calibrated_reference_is_the_least_grid_mean_loss():
    """Heat transfer C1 x0.5, 1, 2 puts the optimal PPP at ~13, 16 and 20 deg
    (Publ. 7 Table 4): the reference that loses least over the three lies
    between them, loses less than the nominal MBT PPP, and is a minimum."""
    cfg = StudyConfig(water=(0.0,), burn_scale=(1.0,), c1_scale=(0.5, 1.0, 2.0))
    curves = loss_curves(cfg)
    cal = calibrate_reference(cfg, curves)
    mbt_ppp = cal["mbt_ppp_deg"]
    assert min(mbt_ppp) + 1.0 < cal["ppp_ref_deg"] < max(mbt_ppp) - 1.0
    assert cal["expected_loss_pct"] < cal["nominal_expected_loss_pct"] - 0.01

    def mean_loss(ref):
        return np.mean([loss_at_reference(c, ref) for c in curves])

    assert cal["expected_loss_pct"] == pytest.approx(mean_loss(cal["ppp_ref_deg"]))
    for off in (-0.5, 0.5):
        assert mean_loss(cal["ppp_ref_deg"] + off) > cal["expected_loss_pct"]
    # the nominal engine at its own MBT PPP loses nothing (spline of the sweep)
    assert loss_at_reference(curves[1], mbt_ppp[1]) == pytest.approx(0.0, abs=0.005)


def test_a_reference_below_the_ppp_minimum_is_charged_the_clamp():
    curve = {"ppp": np.array([22.0, 20.0, 18.5, 17.5]), "work": np.array([96.0, 99.0, 100.0,
                                                                          99.5]),
             "work_mbt": 100.0, "reachable_below": True, "work_clamp": 97.0}
    assert loss_at_reference(curve, 17.0) == pytest.approx(3.0)
    assert loss_at_reference(curve, 18.5) == pytest.approx(0.0)


def test_cli_calibrated_reference(capsys):
    assert ionspark.cli.main(["study", "efficiency", "--json", "--quiet", "--water", "0",
                          "--burn", "1", "--c1", "1,2", "--cycles", "40", "--warmup", "10",
                          "--ppp-ref", "calibrated"]) == 0
    res = json.loads(capsys.readouterr().out)
    cal = res["reference_calibration"]
    assert res["ppp_ref_deg"] == cal["ppp_ref_deg"]
    # between the optima of C1 x1 (16.1 deg) and x2 (20.1 deg)
    assert 16.5 < res["ppp_ref_deg"] < 19.5
    assert res["reference"].startswith("calibrated")


def test_efficiency_figure_is_written_whole(small, tmp_path):
    import matplotlib.pyplot as plt

    from ionspark.results.figure_io import save_figure
    from ionspark.studies.efficiency_plots import plot_efficiency

    _, res = small
    path = plot_efficiency(res, tmp_path / "figs")
    assert path.name == "efficiency_scheduled.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no partial file left
    # a write that fails leaves nothing behind and still closes the figure
    fig = plt.figure()
    with pytest.raises(OSError):
        save_figure(fig, tmp_path / "missing-dir" / "x.png")
    assert not plt.fignum_exists(fig.number)

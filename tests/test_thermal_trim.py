"""The thermal-ion-current reference trim: its features, its observer, the
``adaptive`` controller, and on the plant that it follows heat transfer."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ionspark.studies.efficiency import StudyConfig, efficiency
from pc_host.controller import ControlInput, get_controller
from pc_host.thermal_trim import DEFAULT_TRIM as DEFAULT
from pc_host.thermal_trim import (
    FLOOR_UA,
    LATE_FROM_DEG,
    ReferenceTrim,
    TrimCalibration,
    feature_level,
    thermal_features,
)

ANCHOR = DEFAULT.at(1500.0, 55.0)  # the calibration at the study's operating point

THETA = np.arange(-33.0, 95.0)  # the DAQ's buffer: 128 samples 1 deg apart


def test_features_are_the_post_flame_peak_and_late_charge():
    ion = np.zeros_like(THETA)
    ion[THETA == -5.0] = 50.0  # flame front: outside both windows
    ion[THETA == 16.0] = 12.0
    ion[THETA == 20.0] = 7.0
    ion[(THETA > LATE_FROM_DEG) & (THETA <= 35.0)] = 2.0  # 10 samples
    ion[THETA == 60.0] = -3.0  # noise below zero adds nothing
    peak, late = thermal_features(THETA, ion)
    assert peak == pytest.approx(math.log(12.0))
    assert late == pytest.approx(math.log(2.0 * 10 * 1.0))
    # no post-flame current at all: floored, finite
    assert thermal_features(THETA, np.zeros_like(THETA)) == (math.log(FLOOR_UA),) * 2


def test_a_buffer_that_misses_the_windows_is_refused():
    theta = np.arange(-33.0, 20.0)
    with pytest.raises(ValueError, match="does not cover"):
        thermal_features(theta, np.ones_like(theta))


def test_level_ignores_the_weak_hump_tail():
    rng = np.random.default_rng(0)
    x = rng.normal(2.0, 0.1, (1000, 2))
    x[:150] = math.log(FLOOR_UA)  # 15 % of cycles with no hump
    # the same small bias in calibration and in use; the plain mean is ruined
    assert feature_level(x) == pytest.approx([2.0, 2.0], abs=0.05)
    assert np.mean(x, axis=0)[0] < 1.2


def _feed(trim: ReferenceTrim, f, ref, n, rpm=1500.0, map_kpa=55.0):
    out = 0.0
    for _ in range(n):
        out = trim.update(tuple(f), ref, rpm, map_kpa)
    return out


def test_level_is_scipys_trimmed_mean():
    from scipy.stats import trim_mean

    x = np.random.default_rng(1).normal(size=(397, 2))
    assert feature_level(x) == pytest.approx(trim_mean(x, 0.2, axis=0), abs=1e-12)


def test_trim_is_zero_for_the_nominal_engine_at_any_ppp_and_load():
    cal = DEFAULT
    p0, f0, s = ANCHOR.ppp0_deg, np.array(ANCHOR.f0), np.array(ANCHOR.slope_per_deg)
    assert _feed(ReferenceTrim(cal), f0, p0, cal.window) == pytest.approx(0.0, abs=1e-9)
    # 4 deg later, the features move by the PPP's own slope: still no trim
    assert _feed(ReferenceTrim(cal), f0 + 4 * s, p0 + 4, cal.window) == \
        pytest.approx(0.0, abs=1e-9)
    # the load drifts 5 kPa (within the restart tolerance): each cycle is taken
    # against the nominal engine at its own load, so no trim either
    trim = ReferenceTrim(cal)
    for k in range(cal.window):
        m = 55.0 + 5.0 * k / cal.window
        point = cal.at(1500.0, m)
        out = trim.update(point.f0, point.ppp0_deg, 1500.0, m)
    assert trim.anchor == (1500.0, 55.0) and out == pytest.approx(0.0, abs=1e-9)


def test_less_thermal_current_means_a_later_reference_within_the_clamp():
    cal, p0 = DEFAULT, ANCHOR.ppp0_deg
    f0 = np.array(ANCHOR.f0)
    trim = ReferenceTrim(cal)
    assert _feed(trim, f0 - 0.05, p0, cal.min_cycles - 1) == 0.0  # not yet
    first = _feed(trim, f0 - 0.05, p0, 1)
    full = _feed(trim, f0 - 0.05, p0, cal.window)
    assert full == pytest.approx(-0.05 * sum(ANCHOR.gain_deg))
    assert full > 0.0  # more heat lost: the optimum is later (Publ. 7 Table 4)
    # with 60 cycles the level scatters more: the gain is shrunk for it
    r = ANCHOR.noise_cycles
    assert first == pytest.approx(full * (1 + r / cal.window) / (1 + r / cal.min_cycles))
    assert 0.0 < first <= full
    assert _feed(ReferenceTrim(cal), f0 - 5.0, p0, cal.window) == cal.max_trim_deg
    assert _feed(ReferenceTrim(cal), f0 + 5.0, p0, cal.window) == -cal.max_trim_deg


def test_off_the_grid_the_trim_holds_off_and_a_new_point_starts_over():
    cal = DEFAULT
    low = np.array(ANCHOR.f0) - 0.1
    trim = ReferenceTrim(cal)
    learnt = _feed(trim, low, ANCHOR.ppp0_deg, cal.window)
    assert abs(learnt) > 0.5
    # an unknown operating point (a lost EngineState) teaches nothing and keeps it all
    assert trim.update(ANCHOR.f0, ANCHOR.ppp0_deg, 1500.0, math.nan) == learnt
    assert trim.count == cal.window and not trim.off_point
    # off the grid: held off, forgotten, counted
    assert trim.update(ANCHOR.f0, ANCHOR.ppp0_deg, 6000.0, 55.0) == 0.0
    assert trim.off_point and trim.off_point_cycles == 1 and trim.count == 0
    # back on the grid it starts over
    assert _feed(trim, low, ANCHOR.ppp0_deg, cal.min_cycles - 1) == 0.0
    assert not trim.off_point
    # a move beyond the tolerance within the grid restarts the history there
    _feed(trim, low, ANCHOR.ppp0_deg, cal.window)
    moved = (1500.0 + cal.rpm_tol + 1.0, 55.0)
    trim.update(ANCHOR.f0, ANCHOR.ppp0_deg, *moved)
    assert trim.count == 1 and trim.anchor == moved and trim.trim_deg == 0.0


def test_calibration_is_bilinear_between_its_points_and_round_trips_as_json():
    cal = DEFAULT
    for j, m in enumerate(cal.map_kpa):
        for i, r in enumerate(cal.rpm):
            assert cal.at(r, m) == cal.points[j][i]
    if len(cal.rpm) > 1:
        r = 0.5 * (cal.rpm[0] + cal.rpm[1])
        mid = cal.at(r, cal.map_kpa[0])
        a, b = cal.points[0][0], cal.points[0][1]
        assert mid.ppp0_deg == pytest.approx(0.5 * (a.ppp0_deg + b.ppp0_deg))
        assert mid.gain_deg == pytest.approx(np.mean([a.gain_deg, b.gain_deg], axis=0))
    assert cal.at(-1e4, 1e4) == cal.points[-1][0]  # clamped
    assert TrimCalibration.from_json(cal.to_json()) == cal


@pytest.mark.parametrize("spoil, message", [
    (lambda d: d["points"][0][0].pop("gain_deg"), r"point \[0\]\[0\] lacks gain_deg"),
    (lambda d: d["points"][0][0].update(gain_deg=[1.0, float("nan")]), "gain_deg must be 2 finite"),
    (lambda d: d["points"][0][0].update(f0=[1.0]), "f0 must be 2 finite"),
    (lambda d: d["points"][0][0].update(noise_cycles=-1.0), "noise_cycles"),
    (lambda d: d.update(points=[[]]), "do not match"),
    (lambda d: d.update(rpm=[], points=[]), "empty"),
    (lambda d: d.update(rpm_tol=-5.0), "positive"),
    (lambda d: d.update(window=10, min_cycles=20), "window"),
    (lambda d: d.update(window=400.5), "integers"),
    (lambda d: d.update(max_trim_deg=float("nan")), "finite"),
    (lambda d: d.update(max_trim_deg=1e6), "exceeds HostReference.ReferenceTrim"),
    (lambda d: d.update(window=True), "integers"),  # a bool is not a count
    (lambda d: d.update(window=10**12), "integers 100000 >= window"),
    (lambda d: d.update(rpm="1234"), "rpm must be a list"),  # not the axis (1, 2, 3, 4)
    (lambda d: d.pop("points"), "missing points"),
    (lambda d: d.update(points={"a": 1}), "points must be a list"),
    (lambda d: d.update(points=[[1, 2]]), "points must be rows"),
])
def test_bad_calibration_records_are_refused_with_what_is_wrong(spoil, message):
    data = DEFAULT.to_json()
    data["points"] = [[dict(p) for p in row] for row in data["points"]]
    spoil(data)
    with pytest.raises(ValueError, match=f"thermal trim.*{message}"):
        TrimCalibration.from_json(data)


def test_adaptive_is_mapped_until_it_has_learnt_and_keeps_one_trim_per_cylinder():
    from pc_host.controller import SETTLE_SKIP_CYCLES

    a, m = get_controller("adaptive"), get_controller("mapped")
    rng = np.random.default_rng(2)
    low = tuple(np.array(ANCHOR.f0) - 0.1)  # this cylinder loses more heat
    for n in range(SETTLE_SKIP_CYCLES + DEFAULT.min_cycles - 1):
        u = ControlInput(1, n, 16.0 + rng.normal(0, 2), True, 16.0, 0.0, 1500.0, 55.0,
                         thermal=low)
        assert a.update(u) == m.update(u)
    # the first SETTLE_SKIP_CYCLES after the switch-on taught nothing
    assert a.trims[1].count == DEFAULT.min_cycles - 1
    for n in range(100, 100 + DEFAULT.window):
        a.update(ControlInput(1, n, 16.0, True, 16.0, 0.0, 1500.0, 55.0, thermal=low))
        a.update(ControlInput(2, n, ANCHOR.ppp0_deg, True, 16.0, 0.0, 1500.0, 55.0,
                              thermal=ANCHOR.f0))
    rows = [a.trims[1]._ring[k] for k in range(DEFAULT.window)]
    expected = ANCHOR.trim(feature_level(np.array(rows)), DEFAULT.window, DEFAULT.window)
    assert a.trims[1].trim_deg == pytest.approx(min(expected, DEFAULT.max_trim_deg))
    assert a.trims[1].trim_deg > 0.5  # less thermal current: a later reference
    assert abs(a.trims[2].trim_deg) < 1e-9
    # not ok, loop open, or a step of the commanded reference: nothing learnt
    n1 = a.trims[1].count
    a.update(ControlInput(1, 999, math.nan, False, 16.0, 0.0, 1500.0, 55.0, thermal=low))
    a.update(ControlInput(1, 999, 30.0, True, 16.0, 0.0, 1500.0, 55.0, thermal=low,
                          closed_loop=False))
    for n in range(SETTLE_SKIP_CYCLES):
        a.update(ControlInput(1, 1000 + n, 14.0, True, 14.0, 0.0, 1500.0, 55.0, thermal=low))
    assert a.trims[1].count == n1
    assert a.trim_report(1) == (a.trims[1].trim_deg, "active", n1)
    assert a.reference_used(1) == pytest.approx(14.0 + a.trims[1].trim_deg)


def test_a_trim_file_is_for_the_adaptive_controller_and_fits_the_dbc(tmp_path):
    import json

    from pc_host.node import HostConfig

    path = tmp_path / "wide.json"
    path.write_text(json.dumps({**DEFAULT.to_json(), "max_trim_deg": 30.0}))
    with pytest.raises(ValueError, match="for the adaptive controller"):
        HostConfig(controller="mapped", trim_calibration=str(path)).validate()
    # refused when the scenario is checked, before any node is built
    with pytest.raises(ValueError, match="exceeds HostReference.ReferenceTrim"):
        HostConfig(controller="adaptive", trim_calibration=str(path)).validate()


def test_a_calibration_file_nested_too_deep_is_one_line(tmp_path):
    from pc_host.thermal_trim import load_calibration

    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000)
    with pytest.raises(ValueError, match="nested too deep"):
        load_calibration(path)


def test_the_reference_used_goes_on_the_bus_and_into_the_log(tmp_path):
    """``HostReference`` (DBC) carries the reference the host held each cycle
    to; the recorder decodes it into cycles.csv and summary.json has the trims."""
    import json

    import ionspark.cli
    from ionspark.results.analysis import read_cycles

    scenario = tmp_path / "steady.toml"
    scenario.write_text('description = "adaptive, steady"\ncycles = 160\npace = "lockstep"\n'
                        'seed = 4\n[testcell]\nrpm = 1500.0\nmap_kpa = 55.0\n'
                        'ppp_ref_deg = 16.0\ncontroller = false\n'
                        '[[timeline]]\ncycle = 20\ncontroller = true\n')
    out = tmp_path / "run"
    assert ionspark.cli.main(["run", "--scenario", str(scenario), "--controller", "adaptive",
                          "--out", str(out), "--quiet", "--no-plots"]) == 0
    c = read_cycles(out / "cycles.csv")
    used, trim = c["ppp_ref_used_deg"], c["reference_trim_deg"]
    assert np.isfinite(used).all()
    assert np.abs(used - (c["ppp_ref_deg"] + trim)).max() <= 0.05  # one LSB apart at most
    from pc_host.controller import SETTLE_SKIP_CYCLES

    on = c["controller_on"] == 1
    first_on = c["cycle"][on].min()
    # open-loop cycles and the settling after the switch-on teach nothing
    taught = on & (c["estimate_status"] == "ok") & (c["cycle"] >= first_on + SETTLE_SKIP_CYCLES)
    learnt = c["cycle"] >= first_on + SETTLE_SKIP_CYCLES + DEFAULT.min_cycles + 1
    assert (trim[~learnt] == 0.0).all() and (trim[learnt] != 0.0).any()
    host = json.loads((out / "summary.json").read_text())["nodes"]["host"]
    assert host["reference_trim"]["1"]["cycles_averaged"] == int(taught.sum()) > 80


SEEDS = (5, 6, 7)


@pytest.fixture(scope="module", params=[(1500.0, 55.0), (1000.0, 55.0)],
                ids=["1500rpm", "1000rpm"])
def heat_transfer_rows(request):
    """Per controller, the C1 x0.5 and x2 rows of three seeds, in that order,
    at the study's operating point and at 1000 rpm (where heat transfer moves
    the optimum most)."""
    rpm, map_kpa = request.param
    cfg = StudyConfig(water=(0.0,), burn_scale=(1.0,), c1_scale=(0.5, 2.0), cycles=400,
                      warmup=200, rpm=rpm, map_kpa=map_kpa)
    return {name: [r for seed in SEEDS
                   for r in efficiency(replace(cfg, controller=name, seed=seed))["rows"]]
            for name in ("mapped", "adaptive")}


def test_on_the_plant_the_trim_follows_heat_transfer_and_wins_work(heat_transfer_rows):
    """C1 x0.5 moves the optimal PPP ~3 deg earlier, x2 ~4 deg later (Publ. 7
    Table 4): the mapped reference stays put, the trimmed one moves towards
    each optimum and loses less than half the work (these seeds and
    disturbance levels are not the calibration's). One run's trim scatters by
    about a degree (400 cycles of a noisy feature), so the figures are means
    over the seeds."""
    fixed, trimmed = heat_transfer_rows["mapped"], heat_transfer_rows["adaptive"]

    def mean(rows, key, c1):
        return np.mean([r[key] for r in rows if r["c1_scale"] == c1])

    ppp = "closed_loop_ppp_mean_deg"
    assert mean(trimmed, ppp, 0.5) < mean(fixed, ppp, 0.5) - 1.0
    assert mean(trimmed, ppp, 2.0) > mean(fixed, ppp, 2.0) + 1.0
    loss = "closed_loop_loss_pct"
    assert np.mean([r[loss] for r in trimmed]) < 0.6 * np.mean([r[loss] for r in fixed])
    # the trim adds little spark scatter of its own (its learning moves it over
    # the run): each trimmed run's spark SD is within 0.3 deg of the fixed
    # reference's on the same seed and disturbance (at 1000 rpm both reach
    # ~1.1 deg: the PPP scatters ~3 deg there)
    sd = "closed_loop_sa_std_deg"
    for t, f in zip(trimmed, fixed, strict=True):
        assert t["c1_scale"] == f["c1_scale"]
        assert t[sd] < f[sd] + 0.3
    assert max(r[sd] for r in trimmed) < 1.2


def test_a_calibration_file_of_ones_own_is_used_and_a_bad_one_is_one_line(tmp_path, capsys):
    import json

    import ionspark.cli
    from ionspark.results.analysis import read_cycles

    data = DEFAULT.to_json()
    for row in data["points"]:
        for p in row:
            p["gain_deg"] = [0.0, 0.0]  # a calibration that never trims
    good = tmp_path / "mine.json"
    good.write_text(json.dumps(data))
    out = tmp_path / "run"
    argv = ["run", "--scenario", "reference-steps", "--cycles", "90", "--controller",
            "adaptive", "--out", str(out), "--quiet", "--no-plots"]
    assert ionspark.cli.main([*argv, "--trim-calibration", str(good)]) == 0
    c = read_cycles(out / "cycles.csv")
    assert (c["reference_trim_deg"] == 0.0).all()

    bad = tmp_path / "bad.json"
    bad.write_text('{"rpm": [1500.0], "map_kpa": [55.0], "points": [[{"ppp0_deg": 16}]]}')
    for path, what in ((bad, "lacks f0"), (tmp_path / "none.json", "No such file")):
        capsys.readouterr()
        assert ionspark.cli.main([*argv, "--trim-calibration", str(path)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(path) in err and what in err


def test_the_trim_loads_nothing_heavy_on_the_hosts_answer_path():
    """The first trim used to import scipy.stats inside the host's answer to a
    cycle (half a second: ECU deadline misses). A fresh interpreter that runs
    the adaptive controller through its first trims has not loaded it."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from pc_host.controller import ControlInput, get_controller\n"
        "from pc_host.thermal_trim import DEFAULT_TRIM as DEFAULT\n"
        "f0 = DEFAULT.at(1500.0, 55.0).f0\n"
        "a = get_controller('adaptive')\n"
        "for n in range(200):\n"
        "    a.update(ControlInput(1, n, 16.0, True, 16.0, 0.0, 1500.0, 55.0,\n"
        "                          thermal=(f0[0] - 0.1, f0[1])))\n"
        "assert a.trims[1].count >= DEFAULT.min_cycles, a.trims[1].count\n"
        "print(sorted(m for m in sys.modules if m.startswith('scipy')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert "scipy.stats" not in out, out

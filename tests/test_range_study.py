"""``ionspark study range``: end to end on a small grid, its refusals, and the
feasibility rules decided from the physics."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

import ionspark.cli
from ionspark.cli import study_range as range_cli
from ionspark.studies import range_study
from ionspark.studies.range_feasibility import PointPhysics, feasibility, ruled_out
from ionspark.studies.range_goals import GOAL_NAMES, OK_SHARE_MIN, meets_goals
from ionspark.studies.range_point import PointTask, point_verdict, run_point_or_report

ROW_FIELDS = ("rpm", "map_kpa", "ok_share", "false_misfire_share", "ppp_error_deg",
              "sa_sd_deg", "settle_cycles", "ppp_ref_deg", "reference", "meets_goals",
              "feasibility", "verdict", "loop_state", "complete")


def test_small_grid_end_to_end(tmp_path, capsys):
    """Two points run as real closed-loop experiments on two processes: stdout is
    the JSON alone, the progress is on stderr, every row has every field, the
    reference is the point's MBT PPP, and the heat map is written."""
    code = ionspark.cli.main(["study", "range", "--rpm", "1500,4500", "--map", "55",
                          "--cycles", "45", "--loop-on", "15", "--jobs", "2", "--json",
                          "--plot", str(tmp_path / "figs"), "--out", str(tmp_path / "runs")])
    out, err = capsys.readouterr()
    assert code == 0
    res = json.loads(out)
    assert "range: 2/2 points" in err and "elapsed" in err and "eta" in err
    assert "range:" not in out
    assert [(r["rpm"], r["map_kpa"]) for r in res["rows"]] == [(1500.0, 55.0), (4500.0, 55.0)]
    for r in res["rows"]:
        for key in ROW_FIELDS:
            assert key in r, key
        assert set(r["meets_goals"]) == set(GOAL_NAMES)
        assert r["complete"], r["incomplete"]
        assert r["cylinders"]["cylinder_1"]["window_cycles"] == 45 - 15
        mbt = r["feasibility"]["physics"]["mbt_ppp_deg"]
        assert abs(r["ppp_ref_deg"] - mbt) <= 0.025 + 1e-9  # the DBC's 0.05 deg step
        assert (tmp_path / "runs" / f"{r['rpm']:g}rpm-55kpa" / "cycles.csv").is_file()
        kind, unexplained = point_verdict(r["meets_goals"], r["feasibility"], True)
        assert (r["verdict"], r["unexplained_goals"]) == (kind, unexplained)
    assert res["rows"][0]["ppp_ref_deg"] != res["rows"][1]["ppp_ref_deg"]
    assert (tmp_path / "figs" / "operating_range.png").read_bytes()[:4] == b"\x89PNG"
    range_cli.print_markdown(res)
    table = capsys.readouterr().out.splitlines()
    assert len(table) == 2 + len(res["rows"])
    assert table[2].startswith("| 1500 | 55 | ") and res["rows"][0]["verdict"] in table[2]


@pytest.mark.parametrize("argv, message", [
    (["--rpm", ""], "comma-separated list"),
    (["--rpm", "1500,"], "comma-separated list"),
    (["--map", "fast"], "comma-separated list"),
    (["--jobs", "0"], "not positive"),
    (["--rpm", "9000"], "outside the model's range"),
    (["--map", "5"], "outside the model's range"),
    (["--rpm", "1500,1500"], "repeat"),
    (["--cycles", "40", "--loop-on", "30"], "with the loop on"),
    (["--cylinders", "99"], "cylinders"),
])
def test_bad_input_is_one_line(argv, message, capsys):
    try:
        code = ionspark.cli.main(["study", "range", "--quiet", *argv])
    except SystemExit as exc:  # argparse's own refusal
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert err.count("\n") == 1, err


def test_a_point_that_cannot_run_is_named_not_dropped(tmp_path, capsys):
    """A point whose run fails (here: its output directory is a file) is a row
    with verdict ``incomplete`` and the error; the table and the defects show it."""
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    row = run_point_or_report(PointTask(rpm=1500.0, map_kpa=55.0, cycles=40, loop_on_cycle=10,
                                        base_offset_deg=-6.0, seed=0, cylinders=1,
                                        out_dir=str(blocker / "point")))
    assert row["verdict"] == "incomplete" and not row["complete"]
    assert "not-a-dir" in row["incomplete"]["error"]
    res = {"protocol": {"cycles": 40, "loop_on_cycle": 10, "base_offset_deg": -6.0,
                        "window_cycles": 100}, "wall_s": 0.0, "jobs": 1, "rows": [row],
           "counts": {"meets": 0, "infeasible": 0, "defect": 0, "incomplete": 1},
           "defects": [{"rpm": 1500.0, "map_kpa": 55.0, "verdict": "incomplete",
                        "goals": list(GOAL_NAMES), "incomplete": row["incomplete"]}]}
    range_cli._print_table(res)
    range_cli.report_defects(res)
    out, err = capsys.readouterr()
    assert "incomplete" in out
    assert err.startswith("study range: INCOMPLETE at 1500 rpm, 55 kPa:")


def test_jobs_below_one_refused_by_the_library():
    with pytest.raises(range_study.RangeStudyError, match="jobs"):
        range_study.range_study(range_study.RangeConfig(rpm=(1500.0,), map_kpa=(55.0,)), 0)


def _physics(**changes) -> PointPhysics:
    base = PointPhysics(rpm=3000.0, map_kpa=80.0, mbt_sa_deg=20.0, mbt_ppp_deg=14.0,
                        pmax_bar=40.0, postflame_weak_probability=0.05, window_end_deg=-4.0,
                        postflame_peak_deg=14.0, postflame_top_rise_deg=6.0,
                        base_spark_deg=14.0, spark_reach_deg=(-1.0, 29.0))
    return replace(base, **changes)


def test_rules_fire_on_their_own_physics_only():
    assert feasibility(_physics())["feasible"]
    assert feasibility(_physics(window_end_deg=11.5))["feasible"]  # 2.5 deg before the peak
    ring = feasibility(_physics(window_end_deg=12.5))
    assert [r["rule"] for r in ring["reasons"]] == ["ringing"]
    assert ruled_out(ring) == set(GOAL_NAMES)
    weak = 1.0 - OK_SHARE_MIN + 0.01
    pf = feasibility(_physics(postflame_weak_probability=weak))
    assert [r["rule"] for r in pf["reasons"]] == ["post_flame"]
    assert ruled_out(pf) == {"ok_share"}
    assert pf["physics"]["ok_share_ceiling"] == pytest.approx(1.0 - weak)
    assert feasibility(_physics(postflame_weak_probability=1.0 - OK_SHARE_MIN - 0.01))["feasible"]
    clamp = feasibility(_physics(mbt_sa_deg=30.0))
    assert [r["rule"] for r in clamp["reasons"]] == ["clamp"]
    assert ruled_out(clamp) == set(GOAL_NAMES)


def test_verdict_calls_an_unexplained_miss_a_defect():
    pf = feasibility(_physics(postflame_weak_probability=0.3))
    fine = dict.fromkeys(GOAL_NAMES, True)
    assert point_verdict(fine, pf, True) == ("meets", [])
    assert point_verdict({**fine, "ok_share": False}, pf, True) == ("infeasible", [])
    assert point_verdict({**fine, "ok_share": False, "sa_sd_deg": False}, pf, True) == (
        "defect", ["sa_sd_deg"])
    assert point_verdict(fine, pf, False)[0] == "incomplete"


def test_goals_at_their_bounds_and_without_a_figure():
    at = {"ok_share": 0.85, "false_misfire_share": 0.01, "ppp_error_deg": -0.5,
          "sa_sd_deg": 1.0}
    assert all(meets_goals(at).values())
    past = {"ok_share": 0.84, "false_misfire_share": 0.011, "ppp_error_deg": 0.51,
            "sa_sd_deg": 1.01}
    assert not any(meets_goals(past).values())
    assert not any(meets_goals(dict.fromkeys(GOAL_NAMES)).values())

"""The Python API at the top of the package (ionspark.api), and the examples a new user
copies, run the way that user would run them: real runs on python-can's virtual bus."""

import json
import math
import os
import re
import subprocess
import sys
import tomllib
import warnings
from dataclasses import MISSING, fields
from pathlib import Path

import numpy as np
import pytest

import ionspark

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "run_scenario.py"
TEMPLATE = ROOT / "examples" / "scenario_template.toml"
CONTROLLER_ON = (ROOT / "ionspark" / "scenarios" / "controller-on.toml").read_text()
NUMERICS = ("numpy", "scipy", "numba", "cantools", "can", "matplotlib")


def this_tree_env() -> dict[str, str]:
    """The environment of a subprocess that imports this tree's ionspark (an editable
    install may point at another checkout)."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    return {**os.environ, "PYTHONPATH": path}


def scenario_file(tmp_path: Path, extra_toml: str) -> Path:
    """controller-on with ``extra_toml`` appended, as a user's own scenario file."""
    path = tmp_path / "scenario.toml"
    path.write_text(CONTROLLER_ON + extra_toml)
    return path


def quietly(**kwargs) -> ionspark.Result:
    """``run_experiment`` without its loop warnings (tests that are not about them)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ionspark.LoopWarning)
        return ionspark.run_experiment(**kwargs)


# ------------------------------------------------------------ (a) the example, as a user runs it
def test_the_example_runs_from_anywhere_and_writes_its_figure(tmp_path):
    out = tmp_path / "results"
    r = subprocess.run([sys.executable, str(EXAMPLE), "--out", str(out), "--cycles", "30"],
                       cwd=tmp_path, env=this_tree_env(), capture_output=True, text=True,
                       timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("cycles: 30 cylinder-cycles in "), lines
    assert lines[1].startswith("loop health: cylinder_1: "), lines
    assert re.fullmatch(r"host latency: p50 \d+\.\d\d ms, p99 \d+\.\d\d ms", lines[2]), lines
    figure = out / "ppp_and_spark.png"
    assert lines[3] == f"figure: {figure}"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and figure.stat().st_size > 10_000
    assert not (tmp_path / "out").exists()  # --out was taken, not the default


# ------------------------------------------------------------ (b) one code path with the CLI
def test_the_api_and_the_command_line_write_the_same_cycle_table(tmp_path):
    api = quietly(scenario="controller-on", cycles=90, seed=7, gain=0.15,
                  out=tmp_path / "api", plots=False)
    cli = tmp_path / "cli"
    subprocess.run([sys.executable, "-m", "ionspark", "run", "--scenario", "controller-on",
                    "--cycles", "90", "--seed", "7", "--gain", "0.15", "--out", str(cli),
                    "--quiet", "--no-plots"], cwd=tmp_path, env=this_tree_env(),
                   capture_output=True, check=True, timeout=300)
    assert api.complete and api.problem is None and api.figures == ()
    assert api.out_dir == tmp_path / "api" and api.cycles_csv == api.out_dir / "cycles.csv"
    assert api.cycles_csv.read_bytes() == (cli / "cycles.csv").read_bytes()
    assert api.summary == json.loads((api.out_dir / "summary.json").read_text())
    assert api.log_path.read_text().count("\n") > 90
    c = api.cycles
    assert c["cycle"].dtype == float and len(c["cycle"]) == 90
    assert c["estimate_status"].dtype.kind == "U" and "ok" in set(c["estimate_status"])
    assert np.isnan(c["ppp_est_deg"][c["estimate_status"] != "ok"]).any()
    assert (c["controller_on"][70:] == 1).all()  # controller-on switches on at cycle 70


# ------------------------------------------------------------ (c) what a caller gets wrong
def test_an_unknown_keyword_is_a_type_error_naming_it():
    with pytest.raises(TypeError, match=r"unknown keyword argument\(s\) cycle; known: .*cycles"):
        ionspark.run_experiment("controller-on", cycle=10)
    with pytest.raises(TypeError, match="plots=False"):
        ionspark.run_experiment("controller-on", no_plots=True)


def test_a_run_that_cannot_start_is_a_value_error_in_the_librarys_words(tmp_path):
    with pytest.raises(ionspark.LaunchError) as exc:
        ionspark.run_experiment("no-such-scenario", out=tmp_path)
    assert isinstance(exc.value, ValueError)
    assert str(exc.value).startswith("unknown scenario 'no-such-scenario' (shipped: ")
    assert "controller-on" in str(exc.value)
    with pytest.raises(ValueError, match="rpm = 90000.0 is outside"):
        ionspark.run_experiment("controller-on", rpm=90000, out=tmp_path)
    with pytest.raises(ValueError, match="cycles = 'ten' should be int"):
        ionspark.run_experiment("controller-on", cycles="ten", out=tmp_path)
    with pytest.raises(ValueError, match="timeout must be a positive number"):
        ionspark.run_experiment("controller-on", timeout=-1, out=tmp_path)
    with pytest.raises(ValueError, match="the nodes that can be restarted are"):
        ionspark.run_experiment("controller-on", restart="plant", out=tmp_path)
    assert not (tmp_path / "summary.json").exists()


# The plant gives up on the ECU's spark and the host's answer after a microsecond (each
# node's lockstep wait): cycles run on without them, and cycles.csv has rows lacking
# EcuSpark or HostCorrection, which makes the run incomplete.
IMPATIENT_PLANT = "\n[plant]\nspark_timeout_s = 0.000001\nanswer_timeout_s = 0.000001\n"


def test_an_incomplete_run_is_returned_with_check_false_and_raised_otherwise(tmp_path):
    sc = scenario_file(tmp_path, IMPATIENT_PLANT)
    r = quietly(scenario=sc, cycles=60, out=tmp_path / "a", plots=False, check=False)
    assert r.complete is False and r.summary["complete"] is False
    assert "lack data" in r.problem and "without" in r.problem, r.problem
    assert len(r.cycles["cycle"]) == 60  # the partial table is there to look at
    with pytest.raises(ionspark.IncompleteRun) as exc:
        quietly(scenario=sc, cycles=60, out=tmp_path / "b", plots=False)
    err = exc.value
    assert isinstance(err, ionspark.LaunchError) and isinstance(err, ValueError)
    assert err.result.complete is False and err.result.out_dir == tmp_path / "b"
    assert str(err) == (f"run incomplete ({err.result.problem}); partial results in "
                        f"{tmp_path / 'b'}")


def test_a_run_that_times_out_keeps_what_it_recorded(tmp_path):
    """The launcher's timeout ends the run, and what was recorded is still written,
    said to be incomplete, not thrown away."""
    r = quietly(scenario="controller-on", cycles=50_000, timeout=1.0, out=tmp_path / "slow",
                plots=False, check=False)  # ~50 s of work at the fastest, stopped after 1
    assert r.complete is False
    assert "launcher: run did not finish within 1 s" in r.problem, r.problem
    assert r.summary["errors"] == {"launcher": "run did not finish within 1 s"}
    rows = len(r.cycles["cycle"])
    # the cycles that ran are there (the one in flight when it stopped may be too)
    assert 0 < rows < 50_000 and r.summary["cycles"] <= rows <= r.summary["cycles"] + 1
    assert (tmp_path / "slow" / "summary.json").is_file() and r.log_path.stat().st_size > 0


# ------------------------------------------------------------ (d) a loop that did not close
def test_a_loop_that_did_not_close_is_a_loop_warning(tmp_path):
    """95 % of the sparks light nothing: the run is complete, and its loop did not close
    (the case of tests/test_loop_health.py); a notebook user sees it as a warning."""
    sc = scenario_file(tmp_path, "\n[plant]\nmisfire_probability = 0.95\n")
    with pytest.warns(ionspark.LoopWarning) as said:
        r = ionspark.run_experiment(sc, cycles=100, out=tmp_path / "run")
    assert r.complete and r.summary["closed_loop_effective"] is False
    assert r.figures == (tmp_path / "run" / "experiment.png",)  # plots are on by default
    assert r.figures[0].read_bytes()[:4] == b"\x89PNG"
    assert [str(w.message) for w in said] == list(r.loop_warnings)
    assert r.loop_warnings[0].startswith("the loop did not close on cylinder 1: ")
    assert said[0].filename == __file__  # it points at the caller's line
    assert issubclass(ionspark.LoopWarning, UserWarning)


# ------------------------------------------------------------ (e) one cycle and its estimate
def test_a_simulated_cycle_and_its_estimate_round_trip():
    c = ionspark.simulate_cycle(25.0, rpm=1500, map_kpa=55, seed=1)
    assert c.theta_deg.shape == c.ion_current_ua.shape == c.pressure_pa.shape == (128,)
    assert c.theta_deg[0] == -33.0 and c.theta_deg[-1] == 94.0
    assert 5.0 < c.ppp_deg < 30.0 and c.mfb50_deg < c.ppp_deg and not c.misfire
    assert c.imep_bar > 1.0 and c.torque_nm > 0.0 and c.descriptors()["ppp_deg"] == c.ppp_deg
    assert 20e5 < c.pressure_pa.max() < 60e5  # Pa
    e = ionspark.estimate(c.ion_current_ua, spark_advance_deg=25.0, rpm=1500)
    assert e.status == "ok" and abs(e.ppp_deg - c.ppp_deg) < 2.0, (e, c.ppp_deg)

    cycles = [ionspark.simulate_cycle(25.0, seed=k) for k in range(20)]
    batch = ionspark.estimate(np.array([k.ion_current_ua for k in cycles]),
                              spark_advance_deg=25.0, rpm=np.full(20, 1500.0))
    ok = batch.status == "ok"
    error = batch.ppp_deg[ok] - np.array([k.ppp_deg for k in cycles])[ok]
    assert ok.sum() >= 16 and np.abs(error).max() < 4.0 and np.median(np.abs(error)) < 1.0
    assert list(batch)[0] == batch[0]  # each row an Estimate, as the host's

    misfire = ionspark.simulate_cycle(25.0, motored=True, seed=3)  # spark, nothing burns
    assert misfire.misfire
    assert ionspark.estimate(misfire.ion_current_ua, spark_advance_deg=25.0,
                             rpm=1500).status == "misfire"
    motored = ionspark.simulate_cycle(None, motored=True)  # no spark at all
    assert motored.spark_advance_deg is None and abs(motored.ppp_deg) < 2.0  # compression


def test_the_cycle_and_estimate_examples_of_the_docstrings_hold():
    import doctest

    import ionspark.api.engine

    assert doctest.testmod(ionspark.api.engine).failed == 0


def test_simulate_and_estimate_refuse_what_they_cannot_do():
    with pytest.raises(ValueError, match="engine speed 9000 rpm is outside the model's range"):
        ionspark.simulate_cycle(25.0, rpm=9000)
    with pytest.raises(ValueError, match="spark advance"):
        ionspark.simulate_cycle(None)
    with pytest.raises(ValueError, match="unknown preset"):
        ionspark.simulate_cycle(25.0, preset="v12")
    with pytest.raises(ValueError, match="water must be within"):
        ionspark.simulate_cycle(25.0, water=math.nan)
    with pytest.raises(ValueError, match=r"unknown estimator 'pressure' \(known: kullback-raw"):
        ionspark.estimate(np.zeros(128), spark_advance_deg=25.0, rpm=1500, method="pressure")
    with pytest.raises(ValueError, match="last axis of theta_deg's 128 samples"):
        ionspark.estimate(np.zeros(100), spark_advance_deg=25.0, rpm=1500)
    with pytest.raises(ValueError, match="one per row"):
        ionspark.estimate(np.zeros((3, 128)), spark_advance_deg=[25.0, 20.0], rpm=1500)
    with pytest.raises(TypeError):
        ionspark.estimate(np.zeros(128), spark_advance_deg=25.0, rpm=1500, fit_mni=0.5)


# ------------------------------------------------------------ (f) the package stays light
def test_import_ionspark_loads_no_numerics_and_lists_the_api():
    probe = ("import json, sys, ionspark\n"
             "names = dir(ionspark)\n"
             "api = (ionspark.run_experiment, ionspark.simulate_cycle, ionspark.Result)\n"
             "print(json.dumps([names, sorted(sys.modules)]))")
    r = subprocess.run([sys.executable, "-c", probe], env=this_tree_env(),
                       capture_output=True, text=True, check=True, timeout=120)
    names, modules = json.loads(r.stdout)
    heavy = sorted(m for m in modules if m.split(".")[0] in NUMERICS)
    assert not heavy, heavy
    assert set(ionspark.__all__) <= set(names)
    assert {"run_experiment", "Result", "IncompleteRun", "LoopWarning", "simulate_cycle",
            "estimate", "study_efficiency", "study_range", "study_descriptors"} <= set(names)
    assert ionspark.__version__ and "__version__" in names
    with pytest.raises(AttributeError, match="no attribute 'run'"):
        ionspark.run  # noqa: B018 - the attribute access is the test
    from ionspark import lab  # a submodule is still imported as one

    assert lab.__name__ == "ionspark.lab"


# ------------------------------------------------------------ (g) the template scenario
def test_the_template_scenario_loads_and_runs(tmp_path):
    import ionspark.cli

    out = tmp_path / "x"
    assert ionspark.cli.main(["run", "--scenario", str(TEMPLATE), "--cycles", "20", "--quiet",
                              "--no-plots", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["cycles"] == 20
    assert summary["scenario"] == "scenario_template"


def test_the_template_documents_every_key_with_its_true_default():
    """Every key of every section is in the template, and each says its default, which
    is the config dataclass's (so the template cannot drift from the code)."""
    from ionspark.lab.config import RESERVED, section_types
    from ionspark.scenario import TOP_LEVEL, CellState, Step

    text = TEMPLATE.read_text()
    data = tomllib.loads(text)
    assert set(data) == set(TOP_LEVEL) | {"testcell", "timeline", *section_types()}
    assert {k for step in data["timeline"] for k in step} <= {f.name for f in fields(Step)}
    documented = _documented_defaults(text)
    for section, cls in {"testcell": CellState, **section_types()}.items():
        keys = {f.name for f in fields(cls)} - set(RESERVED.get(section, {}))
        assert set(data[section]) == keys, section
        for f in fields(cls):
            if f.name in keys:
                assert f.default is not MISSING
                assert documented[section][f.name] == f.default, (section, f.name)


def _documented_defaults(text: str) -> dict[str, dict]:
    """{section: {key: the value after "default" in the key's comment}}; a comment goes
    on over the lines below it that are comments only."""
    out: dict[str, dict] = {}
    section, key, comment = "", None, ""

    def close() -> None:
        if key is not None and section and section != "timeline":
            found = re.search(r"default (\"[^\"]*\"|[-\w.]+)", comment)
            assert found, (section, key, comment)
            out.setdefault(section, {})[key] = tomllib.loads(f"v = {found[1]}")["v"]

    for line in text.splitlines():
        if m := re.match(r"\[+(\w+)\]+", line):
            close()
            section, key = m[1], None
        elif m := re.match(r"(\w+) = [^#]*#(.*)", line):
            close()
            key, comment = m[1], m[2]
        elif re.match(r"\s+#", line) and key is not None:
            comment += line.split("#", 1)[1]
        else:
            close()
            key = None
    close()
    return out


# ------------------------------------------------------------ the studies
def test_the_studies_take_their_settings_by_name():
    with pytest.raises(TypeError, match=r"study_efficiency: unknown keyword argument\(s\) rmp"):
        ionspark.study_efficiency(rmp=1500)
    with pytest.raises(TypeError, match="study_range: unknown .* loop_on; known: .*loop_on_cycle"):
        ionspark.study_range(loop_on=10)
    with pytest.raises(TypeError):
        ionspark.study_descriptors(point=5)
    with pytest.raises(ValueError, match="ppp_ref_deg must be deg ATDC or 'calibrated'"):
        ionspark.study_efficiency(ppp_ref_deg="soon")
    with pytest.raises(ValueError, match="ppp_ref_deg must be within 0..40"):
        ionspark.study_efficiency(ppp_ref_deg=50)  # an int is a number of degrees too
    with pytest.raises(ValueError, match="engine speed 9000 rpm is outside"):
        ionspark.study_range(rpm=[9000])
    with pytest.raises(ValueError, match="jobs must be a whole number of at least 1"):
        ionspark.study_range(rpm=[1500], map_kpa=[55], jobs=0)
    with pytest.raises(ValueError, match="points must be within 2..401"):
        ionspark.study_descriptors(points=1)


def test_a_small_efficiency_study_runs():
    res = ionspark.study_efficiency(water=[0.0], burn_scale=[1], c1_scale=np.array([1.0]),
                                    cycles=20, warmup=0)
    assert len(res["rows"]) == 1 and res["rows"][0]["water"] == 0.0
    assert 0.0 <= res["closed_loop_loss_pct"] < res["open_loop_loss_pct"]


def test_a_one_point_range_study_runs(tmp_path):
    lines: list[str] = []
    res = ionspark.study_range(rpm=[1500], map_kpa=(55,), cycles=40, loop_on_cycle=10,
                               window_cycles=20, jobs=1, out=tmp_path, progress=lines.append)
    (row,) = res["rows"]
    assert (row["rpm"], row["map_kpa"]) == (1500.0, 55.0) and row["verdict"] in res["counts"]
    assert res["protocol"]["cycles"] == 40 and len(lines) == 1
    assert (Path(row["out_dir"]) / "cycles.csv").is_file()


def test_a_small_descriptors_study_runs():
    res = ionspark.study_descriptors(points=2, jobs=1, ccv_order=3)
    assert res["points"] == 2 and 10.0 < res["nominal_mbt"]["ppp_deg"] < 20.0

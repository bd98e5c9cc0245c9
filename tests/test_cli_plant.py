"""The plant's commands as a user runs them: JSON contract, files, one-line errors."""

import csv
import json
import math
import subprocess
import sys

import pytest

import ionspark.cli

CYCLE_KEYS = {"ppp_deg", "mfb10_deg", "mfb45_deg", "mfb50_deg", "mfb85_deg", "pr50_deg",
              "work_j", "imep_bar", "torque_nm", "pmax_bar", "dtd_deg", "dtb_deg"}


def run_json(capsys, *argv):
    assert ionspark.cli.main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_cycle_json_has_the_contract_keys(capsys):
    out = run_json(capsys, "cycle", "--rpm", "2300", "--map-kpa", "50", "--sa", "22",
                   "--preset", "table3", "--no-ccv")
    assert out.keys() >= CYCLE_KEYS
    assert out["dtd_deg"] == 23.0 and out["dtb_deg"] == 17.0
    assert 10.0 < out["ppp_deg"] < 25.0 and out["mfb10_deg"] == pytest.approx(-22.0 + 23.0)


def test_cycle_seed_reproduces_and_ccv_varies(capsys):
    a = run_json(capsys, "cycle", "--sa", "22", "--seed", "5")
    b = run_json(capsys, "cycle", "--sa", "22", "--seed", "5")
    c = run_json(capsys, "cycle", "--sa", "22", "--seed", "6")
    assert a == b and a["ppp_deg"] != c["ppp_deg"]


def test_cycle_overrides_reach_the_model(capsys):
    base = run_json(capsys, "cycle", "--sa", "22", "--no-ccv")
    hot = run_json(capsys, "cycle", "--sa", "22", "--no-ccv", "--c1", "2")
    slow = run_json(capsys, "cycle", "--sa", "22", "--no-ccv", "--dtb", "30")
    assert hot["work_j"] < base["work_j"]
    assert slow["ppp_deg"] > base["ppp_deg"] and slow["dtb_deg"] == 30.0


def test_motored_cycle_json_has_nulls_not_nan(capsys):
    out = run_json(capsys, "cycle", "--motored")
    assert out["mfb50_deg"] is None and out["misfire"] is True
    assert out["ppp_deg"] < 0.0


def test_cycle_csv_and_plot(tmp_path, capsys):
    trace = tmp_path / "c.csv"
    png = tmp_path / "c.png"
    assert ionspark.cli.main(["cycle", "--sa", "20", "--csv", str(trace), "--plot", str(png)]) == 0
    rows = list(csv.DictReader(trace.read_text().splitlines()))
    assert {"crank_angle_deg", "pressure_pa"} <= rows[0].keys()
    assert float(rows[0]["crank_angle_deg"]) == -127.0
    assert float(rows[-1]["crank_angle_deg"]) == 130.0
    daq = list(csv.DictReader((tmp_path / "c_daq.csv").read_text().splitlines()))
    assert len(daq) == 128
    assert float(daq[0]["crank_angle_deg"]) == -33.0 and float(daq[-1]["crank_angle_deg"]) == 94.0
    assert all(0 <= int(r["ion_counts"]) <= 4095 for r in daq)
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert not list(tmp_path.glob("*.partial"))


def test_sweep_json_and_maximum(capsys, tmp_path):
    out = run_json(capsys, "sweep", "--sa-from", "10", "--sa-to", "40", "--step", "2",
                   "--plot", str(tmp_path / "s.png"))
    pts = out["points"]
    assert len(pts) == 16
    keys = {"spark_advance_deg", "work_j", "ppp_deg", "mfb45_deg", "mfb50_deg", "pr50_deg",
            "imep_bar", "torque_nm"}
    assert keys <= pts[0].keys()
    works = [p["work_j"] for p in pts]
    k = works.index(max(works))
    assert 0 < k < len(pts) - 1  # interior maximum
    assert (tmp_path / "s.png").exists()


def test_mbt_json(capsys):
    out = run_json(capsys, "mbt", "--dtd", "23", "--dtb", "17")
    assert {"spark_advance_deg", "ppp_deg", "mfb45_deg", "mfb50_deg", "work_j"} <= out.keys()
    assert 20.0 < out["spark_advance_deg"] < 27.0


@pytest.mark.parametrize("argv,needle", [
    (["cycle", "--rpm", "-100", "--sa", "20"], "engine speed"),
    (["cycle", "--rpm", "90000", "--sa", "20"], "engine speed"),
    (["cycle", "--sa", "nan"], "not a finite number"),
    (["cycle", "--sa", "75"], "spark advance"),
    (["cycle", "--preset", "nope", "--sa", "20"], "unknown preset"),
    (["cycle", "--map-kpa", "500", "--sa", "20"], "manifold pressure"),
    (["cycle"], "--sa"),
    (["sweep", "--sa-from", "0", "--sa-to", "90"], "spark advance"),
    (["mbt", "--dtb", "-3"], "--dtb"),
    (["cycle", "--sa", "20", "--water", "3"], "--water"),
])
def test_bad_input_is_one_line_and_exit_2(argv, needle):
    proc = subprocess.run([sys.executable, "-m", "ionspark", *argv], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert proc.stdout == ""


def test_console_script_runs():
    proc = subprocess.run(["ionspark", "cycle", "--sa", "20", "--json"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and not math.isnan(json.loads(proc.stdout)["ppp_deg"])

"""``ionspark estimate``: offline estimation of recorded buffers, as a user runs it."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import ionspark.cli
from pc_host import estimate_io as eio
from pc_host.estimators import STATUSES, get_estimator
from plant.daq import DAQ_THETA_DEG


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    """180 plant buffers, two cylinders firing in turn, every 20th cycle of a
    cylinder a misfire (spark, no burn)."""
    path = tmp_path_factory.mktemp("buffers") / "buffers.csv"
    assert ionspark.cli.main(["estimate", "--make-example", str(path), "--cycles", "180",
                          "--seed", "3", "--cylinders", "2", "--misfire-every", "20"]) == 0
    return path


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_theta_grid_is_the_daq_grid():
    assert np.array_equal(eio.THETA_DEG, np.asarray(DAQ_THETA_DEG, dtype=float))


def test_round_trip(example, tmp_path, capsys):
    out = tmp_path / "est.csv"
    assert ionspark.cli.main(["estimate", "--input", str(example), "--output", str(out)]) == 0
    summary = capsys.readouterr().err.strip().splitlines()
    assert len(summary) == 1 and str(out) in summary[0]
    src, got = read_csv(example), read_csv(out)
    assert len(got) == len(src) == 180
    assert list(got[0]) == ["cycle", "cylinder", "ppp_est_deg", "status", "fit", "ppp_true_deg"]
    for a, b in zip(src, got, strict=True):
        assert (a["cycle"], a["cylinder"]) == (b["cycle"], b["cylinder"])
        assert float(a["ppp_true_deg"]) == pytest.approx(float(b["ppp_true_deg"]), abs=1e-4)
        assert b["status"] in STATUSES
        if b["status"] == "ok":
            assert b["ppp_est_deg"] != "" and float(b["fit"]) >= 0.5
        if b["status"] == "misfire":
            assert b["ppp_est_deg"] == "" and b["fit"] == ""
    assert {r["cylinder"] for r in got} == {"1", "2"}
    status = np.array([r["status"] for r in got])
    assert np.sum(status == "misfire") == 8  # 180 rows, 90 per cylinder, every 20th
    ok = status == "ok"
    assert ok.mean() > 0.5
    est = np.array([float(r["ppp_est_deg"] or "nan") for r in got])[ok]
    true = np.array([float(r["ppp_true_deg"]) for r in got])[ok]
    assert np.corrcoef(est, true)[0, 1] > 0.9
    inside = (true >= 5.0) & (true <= 30.0)
    assert np.sqrt(np.mean((est - true)[inside] ** 2)) < 2.5


def test_same_path_as_the_host(example):
    """One estimator per cylinder, rows in file order: what HostNode does live."""
    b = eio.read_buffers(example)
    got, _ = eio.estimate_buffers(b, "kullback")
    per_cyl = {c: get_estimator("kullback") for c in (1, 2)}
    want = [per_cyl[int(c)].estimate(DAQ_THETA_DEG, b.ion[k], float(b.spark_advance_deg[k]),
                                     float(b.rpm[k])) for k, c in enumerate(b.cylinder)]
    assert [e.status for e in got] == [e.status for e in want]
    assert [e.ppp_deg for e in got] == pytest.approx([e.ppp_deg for e in want], nan_ok=True)


def test_batch_per_cylinder_is_the_same_as_cycle_by_cycle(example):
    """``estimate --input`` runs each cylinder's rows through estimate_batch:
    the same statuses and the same floats as one estimate() per row."""
    b = eio.read_buffers(example)
    rows = np.arange(len(b))[::-1][::2][::-1]  # a subset, still in file order
    for method in ("kullback", "kullback-raw"):
        want, _ = eio.estimate_buffers(b, method, rows)
        got, seconds = eio.estimate_buffers(b, method, rows, batch=True)
        assert [e.status for e in got] == [e.status for e in want]
        for key in ("ppp_deg", "fit"):
            x = np.array([getattr(e, key) for e in got])
            y = np.array([getattr(e, key) for e in want])
            assert np.array_equal(x, y, equal_nan=True)
        assert seconds.shape == (rows.size, 2) and np.all(seconds >= 0.0)
    assert "misfire" in {e.status for e in got}


def test_any_unit_proportional_to_the_current(example):
    b = eio.read_buffers(example)
    rows = np.arange(0, len(b), 3)
    ua, _ = eio.estimate_buffers(b, "kullback", rows)
    volts, _ = eio.estimate_buffers(replace(b, ion=b.ion * 0.04), "kullback", rows)
    assert [e.status for e in ua] == [e.status for e in volts]
    assert [e.ppp_deg for e in ua] == pytest.approx([e.ppp_deg for e in volts], nan_ok=True)


def test_json_and_stdout(example, capsys):
    assert ionspark.cli.main(["estimate", "--input", str(example), "--method", "kullback-raw",
                          "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "kullback-raw" and out["rows"] == 180
    assert len(out["estimates"]) == 180 and sum(out["status_counts"].values()) == 180
    assert out["figures"]["in_range"]["cycles"] <= 180
    assert {"bias_deg", "rms_deg", "rms10_deg", "corr"} <= out["figures"]["all"].keys()
    assert ionspark.cli.main(["estimate", "--input", str(example)]) == 0
    cap = capsys.readouterr()
    rows = list(csv.DictReader(cap.out.splitlines()))
    assert len(rows) == 180 and "kullback: 180 rows" in cap.err


def test_optional_columns_are_optional(tmp_path, example, capsys):
    b = eio.read_buffers(example)
    minimal = tmp_path / "min.csv"
    eio.write_buffers(minimal, replace(b, cylinder=None, ppp_true_deg=None, map_kpa=None))
    out = tmp_path / "est.csv"
    assert ionspark.cli.main(["estimate", "--input", str(minimal), "--output", str(out)]) == 0
    rows = read_csv(out)
    assert list(rows[0]) == ["cycle", "ppp_est_deg", "status", "fit"] and len(rows) == 180


# --- malformed files ----------------------------------------------------------------

def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _edit(lines: list[str], line: int, column: str, value: str | None) -> list[str]:
    """Set (or, with None, drop) one field of one line (1-based, header = 1)."""
    header = lines[0].split(",")
    k = header.index(column)
    fields = lines[line - 1].split(",")
    if value is None:
        del fields[k]
    else:
        fields[k] = value
    return [*lines[: line - 1], ",".join(fields), *lines[line:]]


def _drop_column(lines: list[str], column: str) -> list[str]:
    k = lines[0].split(",").index(column)
    return [",".join(f for j, f in enumerate(ln.split(",")) if j != k) for ln in lines]


CASES = {
    "missing rpm": (lambda ls: _drop_column(ls, "rpm"), ["line 1", "'rpm'"]),
    "missing sample": (lambda ls: _drop_column(ls, "i127"), ["line 1", "'i127'", "128"]),
    "extra sample": (lambda ls: [ls[0] + ",i128"] + [x + ",0" for x in ls[1:]],
                     ["line 1", "'i128'"]),
    "text in a sample": (lambda ls: _edit(ls, 4, "i17", "abc"),
                         ["row 3 (line 4)", "'i17'", "'abc'"]),
    "nan spark": (lambda ls: _edit(ls, 6, "spark_advance_deg", "nan"),
                  ["row 5 (line 6)", "'spark_advance_deg'", "finite"]),
    "inf sample": (lambda ls: _edit(ls, 2, "i40", "inf"), ["row 1 (line 2)", "'i40'"]),
    "empty sample": (lambda ls: _edit(ls, 9, "i3", ""), ["row 8 (line 9)", "'i3'"]),
    "short row": (lambda ls: _edit(ls, 7, "i127", None), ["row 6 (line 7)", "'i127'"]),
    "long row": (lambda ls: [*ls[:3], ls[3] + ",1.0", *ls[4:]], ["row 3 (line 4)", "fields"]),
    "fractional cycle": (lambda ls: _edit(ls, 3, "cycle", "2.5"), ["row 2 (line 3)", "'cycle'"]),
    "zero rpm": (lambda ls: _edit(ls, 5, "rpm", "0"), ["row 4 (line 5)", "'rpm'", "positive"]),
    "bad truth": (lambda ls: _edit(ls, 5, "ppp_true_deg", "late"),
                  ["row 4 (line 5)", "'ppp_true_deg'"]),
    "header only": (lambda ls: ls[:1], ["no data rows"]),
    "empty file": (lambda ls: [], ["empty file"]),
    "duplicate column": (lambda ls: [ls[0].replace("map_kpa", "rpm")] + ls[1:],
                         ["line 1", "'rpm'", "twice"]),
    "cycle past int64": (lambda ls: _edit(ls, 3, "cycle", "9223372036854775808"),
                         ["row 2 (line 3)", "'cycle'", "out of range"]),
    "cycle 1e300": (lambda ls: _edit(ls, 3, "cycle", "1e300"),
                    ["row 2 (line 3)", "'cycle'", "out of range"]),
}


@pytest.mark.parametrize("case", CASES)
def test_malformed_file_is_one_line_exit_2(case, example, tmp_path, capsys):
    edit, needles = CASES[case]
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(edit(_lines(example)[:12])) + "\n")
    out = tmp_path / "est.csv"
    out.write_text("previous results\n")
    assert ionspark.cli.main(["estimate", "--input", str(bad), "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ionspark estimate: error: ")
    for needle in needles:
        assert needle in err, (needle, err)
    assert out.read_text() == "previous results\n"  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv", "est.csv"]


def test_a_failed_write_leaves_no_half_file(example, tmp_path, monkeypatch):
    out = tmp_path / "est.csv"
    out.write_text("previous results\n")

    def half_then_fail(f, rows):
        f.write("cycle,ppp_est_deg\n0,1.0\n")
        raise OSError("disk full")

    monkeypatch.setattr(eio, "write_estimates", half_then_fail)
    assert ionspark.cli.main(["estimate", "--input", str(example), "--output", str(out)]) == 2
    assert out.read_text() == "previous results\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["est.csv"]


def test_a_failed_write_leaves_no_file_at_all(example, tmp_path, monkeypatch):
    out = tmp_path / "new.csv"
    monkeypatch.setattr(eio, "write_estimates", lambda f, rows: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        ionspark.cli.main(["estimate", "--input", str(example), "--output", str(out)])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, needle", [
    (["--input", "nowhere.csv"], "nowhere.csv"),
    (["--input", "x.csv", "--method", "peak-search"], "unknown method 'peak-search'"),
    (["--make-example", "x.csv", "--cycles", "0"], "--cycles"),
    (["--make-example", "x.csv", "--rpm", "90000"], "rpm"),
    (["--make-example", "x.csv", "--rpm", "nan"], "finite"),  # argparse: SystemExit(2)
    (["--make-example", "x.csv", "--input", "y.csv"], "not allowed with"),
])
def test_usage_errors(argv, needle, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    try:
        code = ionspark.cli.main(["estimate", *argv])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and needle in err, err
    assert not (tmp_path / "x.csv").exists()


def test_cli_through_a_subprocess(example, tmp_path):
    """The installed entry point's contract: exit 2, one line on stderr."""
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(_edit(_lines(example)[:3], 3, "i5", "x")) + "\n")
    r = subprocess.run([sys.executable, "-m", "ionspark", "estimate", "--input", str(bad)],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().count("\n") == 0 and "row 2 (line 3), column 'i5'" in r.stderr


def test_unknown_truth_is_carried_and_not_counted(example, tmp_path, capsys):
    lines = _lines(example)
    for line in range(2, 60):
        lines = _edit(lines, line, "ppp_true_deg", "" if line % 2 else "NaN")
    part = tmp_path / "part.csv"
    part.write_text("\n".join(lines) + "\n")
    assert ionspark.cli.main(["estimate", "--input", str(part), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["estimates"][0]["ppp_true_deg"] is None
    assert out["figures"]["all"]["cycles"] == 180 - 58
    assert out["figures"]["all"]["bias_deg"] is not None


def test_odd_text_is_one_line_too(example, tmp_path, capsys):
    """A column that only looks like a sample (i², not ASCII digits) is an
    extra column; bytes that are not UTF-8 are a one-line error naming the line."""
    lines = _lines(example)[:6]
    odd = tmp_path / "odd.csv"
    odd.write_text("\n".join([lines[0] + ",i\u00b2"] + [x + ",7" for x in lines[1:]]) + "\n")
    assert ionspark.cli.main(["estimate", "--input", str(odd), "--json"]) == 0
    capsys.readouterr()
    raw = tmp_path / "latin1.csv"
    raw.write_bytes(("\n".join(lines[:3]) + "\n").encode() + b"1,\xff\xfe\n")
    assert ionspark.cli.main(["estimate", "--input", str(raw), "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "line 4" in err and "UTF-8" in err, err


def test_an_output_in_a_missing_directory_is_named_as_asked(example, tmp_path, capsys):
    target = tmp_path / "nodir" / "est.csv"
    assert ionspark.cli.main(["estimate", "--input", str(example), "--output", str(target)]) == 2
    err = capsys.readouterr().err
    assert str(target) in err and "partial" not in err, err


def test_the_output_may_not_be_the_input_and_example_options_need_make_example(
        example, tmp_path, capsys):
    copy = tmp_path / "buffers.csv"
    copy.write_bytes(example.read_bytes())
    for argv, needle in (
            (["--input", str(copy), "--output", str(copy)], "is the input file"),
            (["--input", str(copy), "--cycles", "5", "--seed", "3"],
             "--cycles, --seed: only with --make-example"),
            (["--make-example", str(tmp_path / "x.csv"), "--cycles", "100000000000"],
             "--cycles must be within 1..1000000")):
        assert ionspark.cli.main(["estimate", *argv]) == 2
        [line] = capsys.readouterr().err.strip().splitlines()
        assert needle in line
    assert copy.read_bytes() == example.read_bytes()  # the input is untouched
    assert not (tmp_path / "x.csv").exists()

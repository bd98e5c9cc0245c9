"""Bad input to the plant-side commands: one line on stderr naming the option or
file, exit 2, no traceback, no half-written result and no temporary file left.

Most cases run ``ionspark.main`` in this process (fast); the ones whose noise
would only show in a fresh interpreter (argparse's exit, asammdf's ``__del__``
at shutdown) run ``python -m ionspark``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ionspark.cli
from ionspark.cli import engine as plant_cli
from plant.params import COMPRESSION_RATIO_RANGE, PRESETS
from plant.traces import TraceError, select_cycles


def one_line_error(capsys, *argv: str) -> str:
    """Run the CLI in-process: exit 2, nothing on stdout, exactly one stderr line."""
    try:
        rc = ionspark.cli.main(list(argv))
    except SystemExit as exc:  # argparse's errors exit
        rc = exc.code
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1, err
    assert out == "" and "Traceback" not in err
    return lines[0]


def run_cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ionspark", *argv], capture_output=True,
                          text=True, timeout=120)


def assert_one_line_exit_2(proc: subprocess.CompletedProcess) -> str:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    return lines[0]


def no_partial(directory: Path) -> None:
    left = [p.name for p in directory.rglob("*") if "partial" in p.name]
    assert not left, left


@pytest.fixture(scope="module")
def traces(tmp_path_factory) -> dict[str, Path]:
    """A fired and a motored plant cycle as CSV, and a CSV with a 200 kB field."""
    d = tmp_path_factory.mktemp("traces")
    fired, motored = d / "c.csv", d / "m.csv"
    assert ionspark.cli.main(["cycle", "--sa", "22", "--csv", str(fired)]) == 0
    assert ionspark.cli.main(["cycle", "--motored", "--csv", str(motored)]) == 0
    long = d / "longline.csv"
    long.write_text("crank_angle_deg,pressure_pa\n1," + "9" * 200_000 + "\n")
    return {"fired": fired, "motored": motored, "long": long}


@pytest.fixture(scope="module")
def mdf_files(tmp_path_factory) -> dict[str, Path]:
    asammdf = pytest.importorskip("asammdf")
    d = tmp_path_factory.mktemp("mdf")
    t = np.arange(100) * 1e-4
    ang = np.linspace(-127.0, 130.0, 100)
    p = 5e4 + 2e6 * np.exp(-(ang / 30.0) ** 2)
    mdf = asammdf.MDF(version="4.10")
    mdf.append([asammdf.Signal(p, t, name="pressure", unit="furlong"),
                asammdf.Signal(ang, t, name="crank_angle_deg", unit="deg")])
    unit = d / "unit.mf4"
    mdf.save(str(unit), overwrite=True)
    mdf.close()
    trunc = d / "trunc.mf4"
    trunc.write_bytes(unit.read_bytes()[:64])
    return {"unit": unit, "trunc": trunc}


# --- 1. --seed ---------------------------------------------------------------------------

def test_negative_seed_is_an_argparse_error():
    line = assert_one_line_exit_2(run_cli("cycle", "--sa", "22", "--seed", "-1"))
    assert "--seed" in line


# --- 2. model option ranges, divergence, MBT outside the search -------------------------

@pytest.mark.parametrize("argv,needle", [
    (["cycle", "--sa", "22", "--c1", "1e9"], "--c1"),
    (["cycle", "--sa", "22", "--qin", "1e9"], "--qin"),
    (["cycle", "--sa", "22", "--qin", "0"], "--qin"),
    (["cycle", "--sa", "22", "--t-ivc", "1e6"], "--t-ivc"),
    (["cycle", "--sa", "22", "--t-wall", "1e6"], "--t-wall"),
    (["cycle", "--sa", "22", "--solver-step", "100"], "--solver-step"),
    (["cycle", "--sa", "22", "--solver-step", "1e-9"], "--solver-step"),
    (["cycle", "--sa", "22", "--c2", "1e9"], "--c2"),
    (["cycle", "--sa", "22", "--vcr-pct", "1e9"], "--vcr-pct"),
    (["sweep", "--c1", "1e9"], "--c1"),
    (["mbt", "--c1", "1e9"], "--c1"),
    (["mbt", "--qin", "1e9"], "--qin"),
    (["mbt", "--dtd", "1e6"], "--dtd"),
    (["mbt", "--dtb", "0"], "--dtb"),
])
def test_model_options_outside_their_range(capsys, argv, needle):
    line = one_line_error(capsys, *argv)
    assert needle in line and "range" in line


def test_presets_lie_inside_the_option_ranges():
    for preset in PRESETS.values():
        hr, burn = preset.heat_release, preset.burn
        values = {"--dtd": burn.dtd_deg, "--dtb": burn.dtb_deg, "--c1": hr.c1, "--c2": hr.c2,
                  "--vcr-pct": 100.0 * hr.vcr_frac, "--qin": hr.qin_j, "--t-ivc": hr.t_ivc_k,
                  "--t-wall": hr.t_w_k, "--solver-step": 1.0}
        plant_cli.check_option_ranges(values)
        lo, hi = COMPRESSION_RATIO_RANGE
        assert lo <= preset.geometry.compression_ratio <= hi


def test_mbt_beyond_the_search_range_is_one_line(capsys):
    line = one_line_error(capsys, "mbt", "--dtd", "80")
    assert "MBT search range" in line


@pytest.mark.parametrize("argv", [
    ["cycle", "--sa", "22", "--c1", "1e9"],
    ["sweep", "--c1", "1e9", "--sa-from", "20", "--sa-to", "21"],
    ["mbt", "--c1", "1e9"],
])
def test_a_diverged_model_is_one_line(capsys, monkeypatch, argv):
    # the ranges keep the model from diverging; widened, the net behind them shows
    monkeypatch.setitem(plant_cli.OPTION_RANGES, "--c1", (0.0, 1e10, "", False))
    line = one_line_error(capsys, *argv)
    assert "the model diverged at these parameters: --c1 1e+09" in line


# --- 3. --plot paths ----------------------------------------------------------------------

@pytest.mark.parametrize("command", [["cycle", "--sa", "22"], ["sweep", "--sa-to", "2"],
                                     ["heat-release", "--sa", "22"]])
@pytest.mark.parametrize("name,needle", [("x.txt", "'.txt'"), ("noext", "no extension"),
                                         ("adir", "directory")])
def test_plot_to_a_non_image_path(capsys, tmp_path, traces, command, name, needle):
    (tmp_path / "adir").mkdir()
    target = tmp_path / name
    extra = ["--input", str(traces["fired"])] if command[0] == "heat-release" else []
    line = one_line_error(capsys, *command, *extra, "--plot", str(target))
    assert f"--plot {target}" in line and needle in line
    if needle != "directory":
        assert "png" in line
        assert not target.exists()
    no_partial(tmp_path)


def test_save_figure_refuses_before_writing(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ionspark.results.figure_io import save_figure

    fig = plt.figure()
    with pytest.raises(ValueError, match=r"x\.txt.*png"):
        save_figure(fig, tmp_path / "x.txt")
    assert not plt.fignum_exists(fig.number)
    assert list(tmp_path.iterdir()) == []
    fig = plt.figure()
    assert save_figure(fig, tmp_path / "ok.svg").read_text().lstrip().startswith("<?xml")


# --- 4. --cycles -------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["heat-release", "identify"])
@pytest.mark.parametrize("spec,needle", [("3-1", "reversed"), ("0-99999999999", "99999999999"),
                                         ("x", "indices")])
def test_cycles_spec(capsys, traces, command, spec, needle):
    kind = "fired" if command == "heat-release" else "motored"
    line = one_line_error(capsys, command, "--input", str(traces[kind]), "--cycles", spec)
    assert "--cycles" in line and needle in line


def test_select_cycles_checks_before_expanding():
    tr = [object(), object(), object()]
    assert select_cycles(tr, "0-1,2") == tr
    with pytest.raises(TraceError, match="does not exist"):
        select_cycles(tr, f"0-{10**18}")


# --- 5. an over-long CSV field --------------------------------------------------------------

@pytest.mark.parametrize("command", ["heat-release", "identify"])
def test_csv_field_over_the_limit(capsys, traces, command):
    line = one_line_error(capsys, command, "--input", str(traces["long"]))
    assert f"{traces['long']}: line 2" in line and "limit" in line


# --- 6. and 8. MDF -----------------------------------------------------------------------------

def test_truncated_mdf_is_one_line_without_asammdf_noise(mdf_files):
    proc = run_cli("heat-release", "--input", str(mdf_files["trunc"]), "--sa", "22")
    line = assert_one_line_exit_2(proc)
    assert str(mdf_files["trunc"]) in line and "not a readable MDF file" in line
    assert "Exception ignored" not in proc.stderr


def test_mdf_unknown_unit_is_refused(capsys, mdf_files):
    line = one_line_error(capsys, "heat-release", "--input", str(mdf_files["unit"]))
    assert str(mdf_files["unit"]) in line and "furlong" in line and "--unit" in line


# --- 7. identify values -----------------------------------------------------------------------

@pytest.mark.parametrize("extra,needle", [
    (["--set", "gamma300=-5"], "--set gamma300=-5"),
    (["--set", "gain=-1"], "--set gain=-1"),
    (["--set", "gain=0"], "--set gain=0"),
    (["--set", "c1=-5"], "--set c1=-5"),
    (["--set", "tw_k=-1"], "--set tw_k=-1"),
    (["--set", "gamma300=1e308"], "--set gamma300=1e+308"),
    (["--set", "theta0_deg=1000"], "--set theta0_deg=1000"),
    (["--set", "vc_m3=1"], "compression ratio"),
    (["--theta0", "10"], "--theta0 10"),
    (["--c1", "1e9"], "--c1"),
    (["--compression-ratio", "1e9"], "--compression-ratio"),
    (["--bore-mm", "1e9"], "--bore-mm"),
    (["--set", "p0_pa=4e5"], "starting point"),
])
def test_identify_values_outside_the_model(capsys, traces, extra, needle):
    line = one_line_error(capsys, "identify", "--input", str(traces["motored"]), *extra)
    assert needle in line


# --- 9. study base-map -------------------------------------------------------------------------

@pytest.mark.parametrize("argv,needle", [(["--preset", "nope"], "nope"),
                                         (["--margin", "-100"], "--margin"),
                                         (["--margin", "1e300"], "--margin")])
def test_calibrate_map_request(capsys, tmp_path, argv, needle):
    out = tmp_path / "map.csv"
    assert needle in one_line_error(capsys, "study", "base-map", "--out", str(out), *argv)
    assert list(tmp_path.iterdir()) == []


def test_base_map_function_refuses_too_with_a_library_error():
    """The library says ValueError; only the command line turns it into exit 2."""
    from ionspark.studies.base_map import base_map_from_mbt

    with pytest.raises(ValueError, match="unknown preset"):
        base_map_from_mbt(preset="nope")
    with pytest.raises(ValueError, match="--margin"):
        base_map_from_mbt(margin_deg=float("nan"))


# --- 10. cycle --csv -------------------------------------------------------------------------

def test_csv_to_a_directory(capsys, tmp_path):
    (tmp_path / "adir").mkdir()
    line = one_line_error(capsys, "cycle", "--sa", "22", "--csv", str(tmp_path / "adir"))
    assert f"--csv {tmp_path / 'adir'}" in line and "directory" in line
    no_partial(tmp_path)


def test_csv_pair_is_checked_before_either_is_written(capsys, tmp_path):
    (tmp_path / "x_daq.csv").mkdir()
    line = one_line_error(capsys, "cycle", "--sa", "22", "--csv", str(tmp_path / "x.csv"))
    assert "x_daq.csv is a directory" in line
    assert not (tmp_path / "x.csv").exists()
    no_partial(tmp_path)


def test_csv_in_a_missing_directory_names_the_users_path(capsys, tmp_path):
    target = tmp_path / "nodir" / "c.csv"
    line = one_line_error(capsys, "cycle", "--sa", "22", "--csv", str(target))
    assert f"--csv {target}" in line and "partial" not in line


def test_csv_write_failure_leaves_nothing(capsys, tmp_path, monkeypatch):
    real = plant_cli._write_rows
    calls = []

    def second_fails(path, header, rows):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(path))
        real(path, header, rows)

    monkeypatch.setattr(plant_cli, "_write_rows", second_fails)
    target = tmp_path / "x.csv"
    line = one_line_error(capsys, "cycle", "--sa", "22", "--csv", str(target))
    assert f"--csv {target}" in line and "No space left" in line and "partial" not in line
    assert list(tmp_path.iterdir()) == []

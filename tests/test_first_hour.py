"""What a new user meets in the first hour (issue 12): each of these was a surprise.

A real-time run stopped at 120 s whatever its length; a failed run deleted the old
results but kept the old figure; an empty table crashed the plotting; the first
run's minute of numba compiling was silent (and the progress line said "0/s eta
8946 s"); the errors blamed a missing vcan0 on a kernel without SocketCAN, showed
Python's "missing 1 required positional argument" for an adapter without
--channel, and a pcan warning about uptime; the figure's title said only the
scenario; tables showed float noise; a typo in a scenario file named the scenario.
"""

from __future__ import annotations

import errno
import io
import json
import math
import socket

import pytest

import ionspark.lab.buses  # noqa: F401 - first: python-can without asammdf (see canlog)
from ionspark.cli import main
from ionspark.lab import adapters, progress
from ionspark.lab.compile_notice import NOTICE, CompileNotice
from ionspark.lab.config import load_run
from ionspark.lab.experiment import RESULT_FILES, START_ALLOWANCE_S, default_timeout_s
from ionspark.lab.options import NODE_SETTINGS, RunOptions
from ionspark.lab.summary import figure_title, write_results
from ionspark.recorder import COLUMN_SIGNALS, COLUMNS

QUICK = ["--scenario", "controller-on", "--quiet", "--no-plots"]


def scenario_file(tmp_path, text: str):
    path = tmp_path / "cell.toml"
    path.write_text(text)
    return str(path)


# ----------------------------------------------------------------- the run's timeout
def test_a_real_time_run_may_take_its_engine_time_and_more(tmp_path):
    """reference-steps in real time: 1 cylinder at 1500 rpm is 12.5 cycles/s, so its
    cycles take longer than the 120 s the timeout used to be."""
    sc, configs = load_run(RunOptions(scenario="reference-steps", pace="realtime"))
    engine_s = sc.cycles * 120.0 / sc.testcell.rpm
    assert engine_s >= 120.0  # the run that always failed (with its start-up)
    assert default_timeout_s(sc, 1) == pytest.approx(START_ALLOWANCE_S + 1.5 * engine_s)
    # a step to a lower speed makes the rest of the run slower: counted per step
    path = scenario_file(tmp_path, "pace = 'realtime'\ncycles = 1000\n[testcell]\nrpm = 3000\n"
                                   "[[timeline]]\ncycle = 400\nrpm = 1000\n")
    sc, _ = load_run(RunOptions(scenario=path))
    expected = 400 * 120 / 3000 + 600 * 120 / 1000
    assert default_timeout_s(sc, 1) == pytest.approx(START_ALLOWANCE_S + 1.5 * expected)
    sc, configs = load_run(RunOptions(scenario="reference-steps", cylinders=4))
    assert default_timeout_s(sc, 4) == pytest.approx(START_ALLOWANCE_S + 0.05 * sc.cycles * 4)


def test_the_timeout_and_its_default_are_in_the_help(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--timeout S" in text and "1.5 x the engine's time" in text


# ----------------------------------------------------------------- old results
def test_a_run_that_cannot_open_its_bus_leaves_the_old_results_alone(tmp_path, capsys):
    for name in RESULT_FILES:
        (tmp_path / name).write_text("old")
    assert main(["run", *QUICK, "--cycles", "3", "--out", str(tmp_path),
                 "--interface", "socketcan", "--channel", "nosuchcan9"]) == 2
    assert "cannot open CAN interface" in capsys.readouterr().err
    assert all((tmp_path / name).read_text() == "old" for name in RESULT_FILES)


def test_a_new_run_without_figures_removes_the_old_figure(tmp_path):
    for name in RESULT_FILES:
        (tmp_path / name).write_text("old")
    assert main(["run", *QUICK, "--cycles", "3", "--out", str(tmp_path)]) == 0
    assert not (tmp_path / "experiment.png").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["cycles"] == 3


def test_a_table_without_rows_gives_a_summary_and_no_figure(tmp_path):
    (tmp_path / "cycles.csv").write_text(",".join(COLUMNS) + "\n")
    summary = {"scenario": "x", "cycles": 40}
    write_results(summary, tmp_path, plots=True)  # raised KeyError: 'cylinder'
    assert json.loads((tmp_path / "summary.json").read_text())["cycles"] == 40
    assert not (tmp_path / "experiment.png").exists()


# ----------------------------------------------------------------- the first run
def test_compiling_is_announced_once_and_a_compiled_kernel_is_silent():
    import numba

    @numba.njit(cache=False)
    def triple(x):
        return 3 * x

    said = io.StringIO()
    with CompileNotice(said):
        assert triple(2) == 6
        assert triple(2.5) == 7.5  # a second signature: no second notice
    lines = said.getvalue().splitlines()
    assert lines[0] == NOTICE and len(lines) == 2 and "compiled in" in lines[1], lines
    again = io.StringIO()
    with CompileNotice(again):
        triple(4)
    assert again.getvalue() == ""
    with CompileNotice(again, enabled=False):  # --quiet
        numba.njit(lambda x: x + 1)(1)
    assert again.getvalue() == ""


def test_the_progress_rate_counts_from_the_first_cycle(monkeypatch, capsys):
    clock = [100.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: clock[0])
    bar = progress.Progress(1000, True, log_period_s=1.0)
    clock[0] += 60.0  # a minute of compiling
    bar.update(0, force=True)
    assert "starting" in capsys.readouterr().err
    bar.update(10, force=True)
    clock[0] += 2.0
    bar.update(210, force=True)
    line = capsys.readouterr().err.splitlines()[-1]
    assert "100/s" in line and "eta   7.9 s" in line, line
    fast = progress.Progress(60, True, log_period_s=1.0)  # done before a second reading
    clock[0] += 1.0
    fast.update(60, force=True)
    line = capsys.readouterr().err.splitlines()[-1]
    assert "60/s" in line and "done" in line, line


# ----------------------------------------------------------------- errors
def test_a_kernel_without_socketcan_is_told_from_a_missing_interface(monkeypatch, capsys):
    def no_can(family, *args):
        if family == getattr(socket, "AF_CAN", None):
            raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")
        return real(family, *args)

    real = socket.socket
    monkeypatch.setattr(adapters.socket, "socket", no_can)
    assert main(["run", *QUICK, "--cycles", "2", "--interface", "socketcan"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert "this kernel has no SocketCAN" in err and "udp_multicast" in err
    assert "ip link add" not in err  # not the advice for a missing vcan0


def test_with_socketcan_in_the_kernel_a_missing_interface_is_still_named(monkeypatch):
    class Socket:
        def __init__(self, *args):
            pass

        def close(self):
            pass

    monkeypatch.setattr(adapters.socket, "socket", Socket)
    assert adapters.socketcan_missing() is None


@pytest.mark.parametrize("interface, said", [
    ("kvaser", "--interface kvaser needs --channel (e.g. 0)"),
    ("slcan", "--interface slcan needs --channel (e.g. /dev/ttyACM0"),
])
def test_an_adapter_without_its_channel_says_which_option_to_give(capsys, interface, said):
    assert main(["run", *QUICK, "--cycles", "2", "--interface", interface]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0], err
    assert "positional argument" not in err[0]


def test_pcan_without_its_driver_says_what_to_install_and_nothing_of_uptime(capsys):
    assert main(["run", *QUICK, "--cycles", "2", "--interface", "pcan"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "PCAN-Basic" in err[0] and "uptime" not in err[0], err


def test_a_typo_in_a_scenario_file_names_the_file(tmp_path, capsys):
    path = scenario_file(tmp_path, "cycles = 10\n[host]\ngian = 0.2\n")
    assert main(["run", "--scenario", path, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"scenario file {path}: [host]" in err and "gian" in err, err


# ----------------------------------------------------------------- what the user sees
def test_the_figure_title_says_what_sets_the_run_apart(tmp_path):
    assert main(["run", *QUICK, "--cycles", "4", "--out", str(tmp_path), "--rpm", "2500",
                 "--gain", "0.15", "--seed", "7"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    st = summary["settings"]
    assert (st["rpm"], st["gain"], st["seed"], st["controller"]) == (2500, 0.15, 7, "thesis")
    assert set(NODE_SETTINGS) <= set(st)  # what ionspark replay rebuilds the nodes from
    title = figure_title(summary)
    for part in ("controller-on", "seed 7", "controller thesis", "C = 0.15", "2500 rpm",
                 "55 kPa", "estimator kullback"):
        assert part in title, (part, title)


def test_the_legend_explains_lp_and_the_overlapping_shades(tmp_path):
    from ionspark.results.analysis import read_cycles
    from ionspark.results.plots import LEGEND_NOTE, PLOT_COLUMNS, experiment_figure

    assert main(["run", *QUICK, "--cycles", "20", "--out", str(tmp_path)]) == 0
    fig = experiment_figure(read_cycles(tmp_path / "cycles.csv", PLOT_COLUMNS), "t")
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert LEGEND_NOTE in texts and "LP:" in LEGEND_NOTE and "overlap" in LEGEND_NOTE


def test_table_values_are_written_to_their_signals_resolution(tmp_path):
    import csv

    from dbc import load_contract

    assert main(["run", *QUICK, "--cycles", "60", "--out", str(tmp_path)]) == 0
    contract = load_contract(False)
    with open(tmp_path / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for column, (message, signal) in COLUMN_SIGNALS.items():
        scale = contract.message(message).get_signal_by_name(signal).scale
        for row in rows:
            text = row[column]
            if text:
                decimals = len(text.partition(".")[2])
                assert 10 ** -decimals <= scale + 1e-12, (column, text)  # no more digits
                steps = float(text) / scale
                assert math.isclose(steps, round(steps), abs_tol=1e-6), (column, text)
    assert rows[-1]["correction_deg"].count(".") == 1
    assert len(rows[-1]["correction_deg"].partition(".")[2]) == 3  # 0.025 deg

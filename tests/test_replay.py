"""``ionspark replay``: a run's can.log into the host or the ECU gives its answers back
bit for bit (any log format, off-line or onto a bus); another estimator is a what-if;
bad input is one line, exit 2, no files."""

import csv
import json
import uuid

import can
import pytest

import ionspark
import ionspark.cli

CYCLES = 40
#: controller-on's engine and reference with the loop closing at cycle 10, so that a
#: short run has closed-loop corrections to compare
SCENARIO = """description = "replay test: controller-on, the loop closed from cycle 10"
cycles = 40
pace = "lockstep"
seed = 2

[testcell]
rpm = 1500.0
map_kpa = 55.0
ppp_ref_deg = 16.0
controller = false

[ecu]
base_offset_deg = -12.0

[[timeline]]
cycle = 10
controller = true
"""
HOST_CORRECTION, ECU_SPARK = 0x110, 0x100


def _run(tmp_path_factory, name: str, **overrides):
    root = tmp_path_factory.mktemp(name)
    scenario = root / "closes-at-10.toml"
    scenario.write_text(SCENARIO)
    r = ionspark.run_experiment(str(scenario), cylinders=1, plots=False,
                                out=str(root / "run"), **overrides)
    assert r.complete and r.summary["settings"]["scenario"] == str(scenario)
    return r.log_path


@pytest.fixture(scope="module")
def fd_log(tmp_path_factory):
    return _run(tmp_path_factory, "fd")


@pytest.fixture(scope="module")
def classic_log(tmp_path_factory):
    return _run(tmp_path_factory, "classic", classic=True)


def _frames(path, frame_id):
    """(id, data, flags) of every frame of ``frame_id`` in the log, in its order."""
    with can.LogReader(str(path)) as reader:
        return [(m.arbitration_id, bytes(m.data), m.is_extended_id, bool(m.is_fd),
                 bool(m.bitrate_switch)) for m in reader if m.arbitration_id == frame_id]


def _main(capsys, *argv):
    rc = ionspark.cli.main(["replay", *map(str, argv)])
    return rc, capsys.readouterr()


def test_a_lockstep_run_replays_into_the_host_bit_for_bit(fd_log, tmp_path, capsys):
    out = tmp_path / "replay"
    rc, said = _main(capsys, fd_log, "--out", out, "--check", "--json", "--no-plots")
    assert rc == 0, said.err
    summary = json.loads(said.out)
    assert summary["settings"]["source"] == "summary.json"
    assert summary["what_if"] == {} and summary["all_identical"]
    host = summary["messages"]["HostCorrection"]
    assert host["recorded"] == host["replayed"] == host["identical"] == CYCLES
    # not only by the replay's own count: the files, frame by frame (E2E counter, CRC)
    recorded = _frames(fd_log, HOST_CORRECTION)
    assert len(recorded) == CYCLES and _frames(out / "replayed.log", HOST_CORRECTION) == recorded
    assert sorted(p.name for p in out.iterdir()) == ["replay.csv", "replay.json",
                                                     "replayed.log"]
    with open(out / "replay.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == CYCLES and all(r["identical"] == "1" for r in rows)
    assert {float(r["correction_diff_deg"]) for r in rows} == {0.0}
    assert any(float(r["recorded_correction_deg"]) != 0.0 for r in rows[10:])  # loop closed


def test_the_ecu_replays_bit_for_bit(fd_log):
    r = ionspark.replay_log(fd_log, node="ecu", plots=False)
    spark = r.summary["messages"]["EcuSpark"]
    assert r.identical and spark["identical"] == spark["recorded"] == CYCLES


@pytest.mark.parametrize("fmt", ["asc", "blf", "mf4", "csv", "trc"])
def test_every_log_format_replays_identically(fmt, fd_log, classic_log):
    """python-can's writer of each format, from the run's can.log (TRC keeps no CAN FD
    frames: the classic run's log; CSV keeps no FD flag: restored from the length)."""
    source = classic_log if fmt == "trc" else fd_log
    converted = source.with_suffix(f".{fmt}")  # beside summary.json
    with can.LogReader(str(source)) as reader, can.Logger(str(converted)) as writer:
        for msg in reader:
            writer.on_message_received(msg)
    r = ionspark.replay_log(converted, plots=False)
    host = r.summary["messages"]["HostCorrection"]
    assert r.identical and host["identical"] == CYCLES, r.summary["notes"]
    assert r.summary["settings"]["classic"] == (fmt == "trc")


def test_another_estimator_is_a_what_if_with_a_table_and_a_figure(fd_log, tmp_path):
    r = ionspark.replay_log(fd_log, estimator="lsq2", out=tmp_path / "what-if")
    assert r.summary["what_if"] == {"estimator": ["kullback", "lsq2"]}
    assert not r.identical
    d = r.summary["differences"]
    assert d["ppp_est_deg"]["cycles"] > 10 and d["ppp_est_deg"]["max_abs_diff"] > 0.1
    assert d["correction_deg"]["max_abs_diff"] > 0.0
    truth = d["ppp_est_minus_true"]  # both estimators against the log's PlantTruth
    assert truth["recorded"]["cycles"] > 10 and truth["replayed"]["rms_deg"] > 0.0
    assert any(row["ppp_est_diff_deg"] != 0.0 for row in r.rows)
    assert r.files["figure"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(r.files["table"], newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == CYCLES and rows[0]["ppp_true_deg"]  # truth from PlantTruth
    assert json.loads(r.files["summary"].read_text())["what_if"] == r.summary["what_if"]


def test_onto_the_virtual_bus_the_host_answers_live(fd_log, tmp_path):
    """The log played with its timing on python-can's virtual bus, the recorded host
    frames left out: the host's live answers are the recorded ones."""
    r = ionspark.replay_log(fd_log, onto_bus=True, interface="virtual",
                            channel=f"replay-{uuid.uuid4().hex[:8]}", out=tmp_path,
                            plots=False, log_format="blf")
    host = r.summary["messages"]["HostCorrection"]
    assert r.summary["mode"] == "bus" and r.summary["frames_own_skipped"] > CYCLES
    assert r.identical and host["identical"] == CYCLES
    assert _frames(tmp_path / "replayed.blf", HOST_CORRECTION) == _frames(fd_log,
                                                                          HOST_CORRECTION)


@pytest.mark.vcan
def test_onto_vcan_the_host_answers_live(fd_log, vcan_channel):
    r = ionspark.replay_log(fd_log, onto_bus=True, interface="socketcan",
                            channel=vcan_channel, plots=False)
    assert r.identical and r.summary["messages"]["HostCorrection"]["identical"] == CYCLES


def test_a_damaged_log_is_replayed_as_far_as_it_goes(fd_log, tmp_path, capsys):
    """A garbled line and a frame the DBC does not have: each said in one line and
    counted; the rest replays (without summary.json: the scenario's settings, said)."""
    lines = fd_log.read_text().splitlines()
    damaged = tmp_path / "damaged.log"
    damaged.write_text("\n".join(lines[:200] + ["(1.0) can0 7FF#DEADBEEF", "garbled"]
                                 + lines[200:]) + "\n")
    rc, said = _main(capsys, damaged, "--json", "--scenario", fd_log.parent.parent
                     / "closes-at-10.toml", "--no-plots")
    assert rc == 0, said.err
    summary = json.loads(said.out)
    assert summary["log_problems"] == {"unreadable_line": 1, "not_in_dbc": 1}
    notes = [line for line in said.err.splitlines() if line.startswith("ionspark replay: note:")]
    assert len(notes) == 3 and "no summary.json" in notes[0], said.err
    assert summary["messages"]["HostCorrection"]["identical"] == CYCLES


def _bad_logs(tmp_path, fd_log):
    heartbeats = [line for line in fd_log.read_text().splitlines() if " 70" in line]
    mf4 = tmp_path / "cut.mf4"
    with can.LogReader(str(fd_log)) as reader, can.Logger(str(tmp_path / "whole.mf4")) as w:
        for msg in reader:
            w.on_message_received(msg)
    mf4.write_bytes((tmp_path / "whole.mf4").read_bytes()[:2000])
    files = {"empty.log": "", "text.log": "this is not\na CAN log\n",
             "heartbeats.log": "\n".join(heartbeats) + "\n", "frames.xyz": "x"}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    return {"empty": tmp_path / "empty.log", "not a log": tmp_path / "text.log",
            "no frames for the host": tmp_path / "heartbeats.log",
            "unknown format": tmp_path / "frames.xyz", "missing": tmp_path / "none.log",
            "cut mf4": mf4}


@pytest.mark.parametrize("case", ["empty", "not a log", "no frames for the host",
                                  "unknown format", "missing", "cut mf4"])
def test_a_log_with_nothing_to_replay_is_one_line_and_exit_2(case, fd_log, tmp_path, capsys):
    log = _bad_logs(tmp_path, fd_log)[case]
    out = tmp_path / "out"
    out.mkdir()
    (out / "replay.json").write_text("{}")  # an older replay's: not left looking new
    rc, said = _main(capsys, log, "--out", out)
    assert rc == 2
    assert said.err.startswith("ionspark replay: error: ") and said.err.count("\n") == 1, \
        said.err
    assert list(out.iterdir()) == []


@pytest.mark.parametrize(("argv", "says"), [
    (["--estimator", "nope"], "kullback"),
    (["--controller", "nope"], "thesis"),
    (["--interface", "virtual"], "--onto-bus"),
    (["--node", "ecu", "--estimator", "lsq2"], "host"),
])
def test_a_bad_setting_is_one_line_and_exit_2(argv, says, fd_log, capsys):
    rc, said = _main(capsys, fd_log, *argv)
    assert rc == 2 and said.err.count("\n") == 1 and says in said.err, said.err


def test_the_command_line_knows_the_formats_python_can_reads():
    from ionspark.canlog import LOG_FORMATS
    from ionspark.cli.replay import _FORMATS

    assert tuple(f.lstrip(".") for f in LOG_FORMATS) == _FORMATS


def test_another_gain_is_a_what_if_that_check_refuses(fd_log, capsys):
    rc, said = _main(capsys, fd_log, "--gain", 0.2, "--json", "--no-plots")
    assert rc == 0, said.err
    summary = json.loads(said.out)
    assert summary["what_if"] == {"gain": [0.1, 0.2]}
    assert summary["differences"]["correction_deg"]["max_abs_diff"] > 0.0
    assert summary["differences"]["ppp_est_deg"]["max_abs_diff"] == 0.0  # same estimator
    rc, said = _main(capsys, fd_log, "--gain", 0.2, "--check", "--quiet")
    assert rc == 2 and said.err.count("\n") == 1 and "--check" in said.err, said.err


def test_an_older_summary_names_only_the_scenario(fd_log, tmp_path, capsys):
    """A summary.json without ``settings``: the scenario and pace from it, the rest
    the scenario's and the log's (its one cylinder), said in one note."""
    summary = json.loads((fd_log.parent / "summary.json").read_text())
    scenario = summary["settings"]["scenario"]
    del summary["settings"]
    summary["scenario"] = scenario
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    log = tmp_path / "can.log"
    log.write_bytes(fd_log.read_bytes())
    rc, said = _main(capsys, log, "--json", "--no-plots")
    assert rc == 0, said.err
    s = json.loads(said.out)
    assert s["settings"]["source"] == "summary.json (scenario only)"
    assert s["settings"]["cylinders"] == [1] and s["all_identical"]
    assert "an older run" in said.err

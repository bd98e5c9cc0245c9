"""The run's logs in the formats test-bench tools read (ionspark.canlog, ``--log``).

Each format is written by python-can's writer and read back by python-can's reader
frame for frame against can.log; can.log names the run's channel, so can-utils'
tools take it as is (log2asc here; canplayer onto vcan0 in test_canlog_vcan.py).
"""

from __future__ import annotations

import shutil
import subprocess

import pytest

import ionspark.lab.buses  # noqa: F401 - first: python-can without asammdf (see canlog)
from ionspark.canlog import LOG_FORMATS, LogFile, can, check_log_name, read_log
from ionspark.cli import main

EXTRA = ("run.asc", "run.blf", "run.mf4", "copy.log")


def key(msg: can.Message) -> tuple:
    """What a log must keep of a frame: identity, payload, FD flags (and its time)."""
    return (msg.arbitration_id, msg.is_extended_id, bytes(msg.data), msg.dlc, msg.is_fd,
            msg.bitrate_switch, msg.is_remote_frame, msg.is_error_frame)


@pytest.fixture(scope="module", params=["fd", "classic"])
def run_dir(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param)
    argv = ["run", "--scenario", "controller-on", "--cycles", "12", "--cylinders", "2",
            "--quiet", "--no-plots", "--out", str(out)]
    argv += ["--classic"] if request.param == "classic" else []
    for name in EXTRA:
        argv += ["--log", name]
    assert main(argv) == 0
    return out, request.param


def test_every_format_reads_back_frame_for_frame(run_dir):
    out, variant = run_dir
    ref = list(read_log(out / "can.log"))
    assert len(ref) > 200
    assert any(m.is_fd for m in ref) == (variant == "fd")
    assert any(len(m.data) > 8 for m in ref) == (variant == "fd")  # the sample buffers
    for name in EXTRA:
        got = list(read_log(out / name))
        assert [key(m) for m in got] == [key(m) for m in ref], name
        # each frame's time since the first, to the formats' resolution (ASC: 1 us)
        late = max(abs((a.timestamp - got[0].timestamp) - (b.timestamp - ref[0].timestamp))
                   for a, b in zip(got, ref, strict=True))
        assert late < 2e-6, (name, late)
    assert not list(out.glob("*.partial"))


def test_can_log_names_the_runs_channel_and_can_utils_take_it(run_dir, tmp_path):
    out, _ = run_dir
    line = (out / "can.log").read_text().splitlines()[0]
    assert line.split()[1] == "vcan0", line  # not the in-process bus's random name
    if shutil.which("log2asc") is None:
        pytest.skip("can-utils' log2asc is not installed (apt install can-utils)")
    # log2asc keeps the frames of the interfaces it is given: all of them, here
    asc = tmp_path / "from-can-utils.asc"
    subprocess.run(["log2asc", "-I", str(out / "can.log"), "-O", str(asc), "vcan0"],
                   check=True, capture_output=True)
    ref, got = list(read_log(out / "can.log")), list(read_log(asc))
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in ref]


def test_log_channel_names_the_interface_in_every_text_log(tmp_path):
    assert main(["run", "--scenario", "controller-on", "--cycles", "3", "--quiet", "--no-plots",
                 "--out", str(tmp_path), "--log-channel", "can1", "--log", "b.log"]) == 0
    for name in ("can.log", "b.log"):
        lines = (tmp_path / name).read_text().splitlines()
        assert lines and {ln.split()[1] for ln in lines} == {"can1"}, name


def test_a_log_not_closed_is_only_a_partial_file(tmp_path):
    log = LogFile(tmp_path / "run.blf", "vcan0")
    log.write(can.Message(arbitration_id=0x100, data=bytes(range(64)), is_fd=True))
    assert not (tmp_path / "run.blf").exists() and (tmp_path / "run.blf.partial").exists()
    assert log.close() == tmp_path / "run.blf"
    (msg,) = read_log(tmp_path / "run.blf")
    assert bytes(msg.data) == bytes(range(64)) and msg.is_fd


@pytest.mark.parametrize("argv, said", [
    (["--log", "run.txt"], "the log format follows the suffix, one of .log, .asc, .blf, .mf4"),
    (["--log", "sub/run.blf"], "a file name, written in the output directory"),
    (["--log", "can.log"], "every run writes it"),
])
def test_a_bad_log_name_is_one_line_and_exit_2(tmp_path, capsys, argv, said):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--cycles", "2", "--out", str(tmp_path), *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0], err
    assert not any(tmp_path.iterdir())  # nothing started


def test_reading_a_log_that_is_not_one_says_so(tmp_path):
    bad = tmp_path / "x.blf"
    bad.write_bytes(b"not a BLF file at all" * 10)
    with pytest.raises(ValueError, match="x.blf"):
        list(read_log(bad))
    with pytest.raises(ValueError, match="no such log file"):
        list(read_log(tmp_path / "absent.asc"))
    assert check_log_name("x.trc") and not any(check_log_name(f"x{s}") for s in LOG_FORMATS)


@pytest.mark.parametrize("suffix", sorted(LOG_FORMATS))
def test_a_frame_keeps_the_runs_channel_whatever_bus_it_came_from(tmp_path, suffix):
    """The in-process bus's name has digits ("ionspark-3924abcd"): MF4 took them for a
    channel number and failed ("3924 out of bounds for uint8") on some runs."""
    log = LogFile(tmp_path / f"x{suffix}", "vcan0")
    log.write(can.Message(arbitration_id=0x80, data=b"\x01\x02", channel="ionspark-3924abcd"))
    log.close()
    (msg,) = read_log(tmp_path / f"x{suffix}")
    assert msg.channel == ("vcan0" if suffix == ".log" else 1)

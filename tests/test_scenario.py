"""Scenario files: every key checked, one place for each fact, one-line errors."""

import subprocess
import sys

import pytest


def run_bad(tmp_path, text):
    f = tmp_path / "s.toml"
    f.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "ionspark", "run", "--scenario", str(f),
                           "--out", str(tmp_path / "out"), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.parametrize("text,needle", [
    ("cycles = 10\n[plant]\nrpm = 2000.0\n", "[plant] rpm is set by [testcell] rpm"),
    ("cycles = 10\n[plant]\ncycles = 5\n", "[plant] cycles is set by the top-level 'cycles'"),
    ("cycles = 10\n[ecu]\nbanana = 1\n", "unknown key 'banana'"),
    ("cycles = 10\n[host]\ngain = 'high'\n", "gain = 'high' should be float"),
    ("cycles = 10\n[[timeline]]\ncycle = 40\nwater = 1.0\n", "outside 0..9"),
    # what the test cell would only have failed to send mid-run, now refused at load
    ("cycles = 10\n[testcell]\nppp_ref_deg = 500.0\n",
     "[testcell]: ppp_ref_deg = 500.0 is outside -10..60"),
    ("cycles = 10\n[testcell]\nfeedback = 'bogus'\n", "feedback 'bogus' is not one of ion"),
    ("cycles = 10\n[[timeline]]\ncycle = 3\nwater = 3.0\n",
     "timeline[0] (cycle 3): water = 3.0 is outside 0..1"),
    ("cycles = 10\n[[timeline]]\ncycle = 3\nppp_ref_deg = nan\n",
     "ppp_ref_deg = nan is not a finite number"),
    # every section: numbers finite, durations positive
    ("cycles = 10\n[ecu]\nrate_limit_deg = nan\n", "[ecu]: rate_limit_deg = nan is not a finite"),
    ("cycles = 10\n[plant]\nspark_timeout_s = -1.0\n", "spark_timeout_s = -1.0 must be positive"),
    ("cycles = 10\n[host]\nbuffer_timeout_s = 0.0\n", "buffer_timeout_s = 0.0 must be positive"),
    ("cycles = 10\n[ecu]\nheartbeat_period_s = 0.0\n", "heartbeat_period_s = 0.0 must be"),
    # the ECU's limits within what EcuSpark carries
    ("cycles = 10\n[ecu]\nbase_offset_deg = 1e300\n", "base_offset_deg = 1e+300 is outside"),
    ("cycles = 10\n[ecu]\nspark_max_deg = 70.0\n", "spark_max_deg = 70.0 is outside -20..60"),
    ("cycles = 10\nseed = -1\n", "seed = -1 is negative"),
    ("cycles = 10\n[plant]\npreset = 'nope'\n", "unknown preset 'nope'"),
    ("cycles = 10\n[[timeline]]\ncycle = 3\nrpm = 99999.0\n", "rpm = 99999.0 is outside"),
    # ... and a step the engine model does not cover, in the plant's words
    ("cycles = 10\n[[timeline]]\ncycle = 5\nrpm = 9000.0\n[[timeline]]\ncycle = 3\n"
     "map_kpa = 60.0\n", "timeline step at cycle 5: engine speed 9000 rpm is outside the model"),
])
def test_bad_scenario_is_one_line_naming_what(tmp_path, text, needle):
    assert needle in run_bad(tmp_path, text)


def test_a_scenario_file_that_is_not_text_is_one_line(tmp_path):
    f = tmp_path / "s.toml"
    f.write_bytes(b"cycles = 10\n\xff\xfe\n")
    proc = subprocess.run([sys.executable, "-m", "ionspark", "run", "--scenario", str(f),
                           "--out", str(tmp_path / "out"), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    [line] = proc.stderr.strip().splitlines()
    assert f"scenario file {f}: cannot read it" in line and "utf-8" in line

"""What a run keeps does not grow with its length: the recorder streams its rows,
the host keeps its statistics in fixed size, the analysis reads the table by column."""

import csv
import math

import numpy as np
import pytest

from dbc import Encoder
from ionspark.recorder import COLUMNS, RecorderNode
from ionspark.results import analysis
from ionspark.results.analysis import read_cycles
from pc_host.stats import RELATIVE_RESOLUTION, LogHistogram, RunningMoments

ENC = Encoder()


# ------------------------------------------------------------------ statistics
@pytest.mark.parametrize("n", [1, 2, 3, 10, 57, 20_000])
def test_histogram_percentiles_are_within_a_bin_and_the_extremes_exact(n):
    x = np.random.default_rng(n).lognormal(-2.0, 0.7, n)
    h = LogHistogram()
    for v in x:
        h.add(float(v))
    assert h.n == n and h.max == x.max() and h.min == x.min()
    assert h.percentile(100) == x.max() and h.percentile(0) == x.min()
    for q in (1, 25, 50, 90, 99, 99.9):
        exact = np.percentile(x, q)
        assert abs(h.percentile(q) / exact - 1) <= RELATIVE_RESOLUTION, q
    assert len(h.counts) == h.nbins  # fixed, whatever n


def test_histogram_of_an_interval_and_of_nothing():
    h = LogHistogram()
    assert math.isnan(h.percentile(50)) and math.isnan(h.summary()["max"])
    for v in (0.1, 0.2, 0.3):
        h.add(v)
    before = h.snapshot()
    assert math.isnan(h.percentile(50, *h.since(before)))  # nothing since
    for v in (5.0, 6.0, 7.0, math.nan):
        h.add(v)
    counts, bounds = h.since(before)
    assert sum(counts) == 3 and bounds[1] == 7.0  # the overall max is the interval's
    assert abs(h.percentile(50, counts, bounds) / 6.0 - 1) <= RELATIVE_RESOLUTION
    assert 5.0 / (1 + RELATIVE_RESOLUTION) <= bounds[0] <= 5.0
    h.add(1e9)  # beyond the last bin: counted, and the max still exact
    assert h.max == 1e9 and h.percentile(100) == 1e9


def test_running_moments_are_the_mean_and_rms():
    x = np.random.default_rng(1).normal(0.3, 2.0, 5000)
    m = RunningMoments()
    assert math.isnan(m.mean) and math.isnan(m.rms)
    for v in x:
        m.add(float(v))
    assert m.mean == pytest.approx(np.mean(x), rel=1e-12)
    assert m.rms == pytest.approx(np.sqrt(np.mean(x**2)), rel=1e-12)


# ------------------------------------------------------------------ recorder
def answer(cyl: int, k: int):
    return ENC.encode("HostCorrection", {"Cylinder": cyl, "Cycle": k, "Correction": 0.5,
                                         "PppEstimate": 16.0 + k % 3, "EstimateStatus": "ok"})


def cycle_frames(cyl: int, k: int, answered: bool = True) -> list:
    """One cylinder-cycle's frames (``answered``: with the host's answer), encoded
    as they are sent (E2E counters in sequence)."""
    key = {"Cylinder": cyl, "Cycle": k}
    low = {"Cylinder": cyl, "CycleLow": k}  # the truth frames carry the cycle's low byte
    return [
        ENC.encode("EngineState", {**key, "EngineSpeed": 1500.0, "ManifoldPressure": 55.0}),
        ENC.encode("EcuSpark", {**key, "SparkAdvance": 20.0 + k % 5, "Correction": 0.5}),
        *([answer(cyl, k)] if answered else []),
        ENC.encode("PlantTruth", {**low, "Misfire": 0, "PppTrue": 16.5, "Imep": 4.5,
                                  "BrakeTorque": 56.0}),
        ENC.encode("PlantTruthBurn", {**low, "Mfb50": 10.0, "FlameDevelopmentAngle": 21.0,
                                      "RapidBurnAngle": 16.0}),
    ]


def command(from_cycle: int, ref: float):
    return ENC.encode("TestCellCommand", {"ClosedLoopEnable": 1, "FeedbackSource": "ion",
                                          "PppReference": ref, "WaterInjection": 0.0,
                                          "FromCycle": from_cycle})


def rows_of(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_the_recorder_streams_rows_in_order_and_keeps_only_a_window(tmp_path):
    """Rows are written once ``open_cycles`` behind the newest EngineState, in (cycle,
    cylinder) order; the table is renamed into place only by write()."""
    rec = RecorderNode(tmp_path, open_cycles=4)
    for _ in range(2):  # the test cell and its repeat: a new stream is believed from its second
        rec.on_frame(command(0, 16.0), 0.0)
    for k in range(300):
        if k == 100:
            rec.on_frame(command(102, 19.0), 0.0)  # a change two cycles ahead, as sent
        for cyl in (1, 3):
            # cylinder 3's answer of cycle 200 comes two cycles late
            for m in cycle_frames(cyl, k, answered=(cyl, k) != (3, 200)):
                rec.on_frame(m, 0.0)
        if k == 202:
            rec.on_frame(answer(3, 200), 0.0)
        assert len(rec.open_rows) <= rec.open_cycles + 1
        assert len(rec.commands) <= 2
    assert not (tmp_path / "cycles.csv").exists()  # only the partial, until whole
    assert len(rows_of(tmp_path / "cycles.csv.partial")) > 0  # flushed while running
    rec.write()
    assert not (tmp_path / "cycles.csv.partial").exists()
    rows = rows_of(tmp_path / "cycles.csv")
    assert [(int(r["cycle"]), int(r["cylinder"])) for r in rows] == [
        (k, c) for k in range(300) for c in (1, 3)]
    assert list(rows[0]) == list(COLUMNS)
    assert [r["ppp_ref_deg"] for r in rows[203:206]] == ["16.00", "19.00", "19.00"]
    assert rows[2 * 200 + 1]["estimate_status"] == "ok"  # the late answer, within the window
    s = rec.summary()
    assert s["rows"] == 600 and s["incomplete_rows"] == 0 and s["late_frames"] == 0


def test_a_frame_for_a_written_row_is_counted_not_lost(tmp_path):
    rec = RecorderNode(tmp_path, open_cycles=2)
    for _ in range(2):  # the test cell and its repeat: a new stream is believed from its second
        rec.on_frame(command(0, 16.0), 0.0)
    for k in range(10):
        for m in cycle_frames(1, k, answered=k != 3):
            rec.on_frame(m, 0.0)
    rec.on_frame(answer(1, 3), 0.0)  # the host's answer of cycle 3 after cycle 9: written
    rec.on_frame(command(1, 21.0), 0.0)  # a change for written rows
    rec.write()
    s = rec.summary()
    assert s["late_frames"] == 2
    assert s["late_frames_by_message"] == {"HostCorrection": 1, "TestCellCommand": 1}
    rows = rows_of(tmp_path / "cycles.csv")
    assert len(rows) == 10 and s["incomplete_rows"] == 1 == s["rows"] - 9
    assert rows[3]["ppp_est_deg"] == ""  # written without it, as it was when closed
    assert rows[0]["ppp_ref_deg"] == "16.00" and rows[9]["ppp_ref_deg"] == "21.00"
    assert (tmp_path / "can.log").read_text().count("\n") == rec.frames == 53  # all logged


def test_a_crash_leaves_no_table_under_the_real_name(tmp_path):
    rec = RecorderNode(tmp_path, open_cycles=2)
    for k in range(20):
        for m in cycle_frames(1, k):
            rec.on_frame(m, 0.0)
    # no write(): the process died
    assert not (tmp_path / "cycles.csv").exists()
    assert (tmp_path / "cycles.csv.partial").exists()


# ------------------------------------------------------------------ analysis
def test_read_cycles_by_column_as_the_row_reader_did(tmp_path, monkeypatch):
    monkeypatch.setattr(analysis, "READ_BLOCK", 3)  # several blocks
    path = tmp_path / "t.csv"
    path.write_text("a,b,s,late\n1,,x,1\n2,2.5,y,2\n3,nan,z,3\n4,1e3,w,4\n5,,v,text\n")
    c = read_cycles(path)
    assert list(c) == ["a", "b", "s", "late"]
    np.testing.assert_array_equal(c["a"], [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(c["b"], [np.nan, 2.5, np.nan, 1000.0, np.nan])
    assert c["s"].dtype == object and c["s"].tolist() == list("xyzwv")
    # text only in a later block: the whole column is text, as before
    assert c["late"].dtype == object and c["late"].tolist() == ["1", "2", "3", "4", "text"]
    assert list(read_cycles(path, ("b", "a", "nope"))) == ["a", "b"]
    path.write_text("a,b\n")
    assert read_cycles(path) == {}


# ------------------------------------------------------------------ run status
def test_run_status_lines_add_up_to_the_run(tmp_path):
    """``ionspark run --status``: a line per period and one at the end; the host's
    latency counts of the intervals add up to its estimates, and the table is whole."""
    import json

    import ionspark.cli

    out, status = tmp_path / "out", tmp_path / "status.jsonl"
    assert ionspark.cli.main(["run", "--scenario", "controller-on", "--cycles", "400", "--out",
                          str(out), "--quiet", "--no-plots", "--status", str(status),
                          "--status-period", "0.1"]) == 0
    lines = [json.loads(x) for x in status.read_text().splitlines()]
    summary = json.loads((out / "summary.json").read_text())
    assert lines[-1].get("end") and not any(x.get("end") for x in lines[:-1])
    assert lines[-1]["cylinder_cycles"] == 400 == summary["cycles"]
    done = [x["cylinder_cycles"] for x in lines]
    assert done == sorted(done)
    assert sum(x["host_latency_ms"]["n"] for x in lines) == summary["nodes"]["host"]["estimates"]
    assert all(x["rss_mb"] > 0 and x["recorder_open_cycles"] <= 65 for x in lines)
    # the loop's estimates of the intervals add up to the host's closed-loop cycles
    states = summary["nodes"]["host"]["loop_state"]["cycles"]["cylinder_1"]
    on = sum(n for state, n in states.items() if state != "open")
    assert sum(x["loop_on_estimates"] for x in lines) == on == 400 - 70
    shares = [x["loop_on_usable_share"] for x in lines if x["loop_on_estimates"]]
    assert shares and all(0.0 <= v <= 1.0 for v in shares)
    assert all(x["loop_on_usable_share"] is None for x in lines if not x["loop_on_estimates"])
    rec = summary["nodes"]["recorder"]
    assert rec["rows"] == 400 and rec["incomplete_rows"] == rec["late_frames"] == 0
    assert len(rows_of(out / "cycles.csv")) == 400

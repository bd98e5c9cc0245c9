"""A run's recordings put together (ionspark.recording, the launcher's accounting)."""

import csv

import numpy as np

from dbc import Encoder, segment_buffer
from ionspark import recording
from ionspark.recorder import COLUMNS, RecorderNode

ENC = Encoder()


def cycle_frames(k: int, cylinder: int = 1, host: bool = True):
    out = [ENC.encode("EngineState", {"Cylinder": cylinder, "Cycle": k, "EngineSpeed": 1000.0,
                                      "ManifoldPressure": 55.0}),
           ENC.encode("EcuSpark", {"Cylinder": cylinder, "Cycle": k, "SparkAdvance": 20.0,
                                   "Correction": 0.5})]
    out += segment_buffer("ion", cylinder, k, np.full(128, 400, np.uint16), counter=k)
    out.append(ENC.encode("PlantTruth", {"Cylinder": cylinder, "CycleLow": k, "Misfire": 0,
                                         "PppTrue": 16.0, "Imep": 8.0, "BrakeTorque": 50.0}))
    if host:
        out.append(ENC.encode("HostCorrection", {"Cylinder": cylinder, "Cycle": k,
                                                 "Correction": 0.6, "PppEstimate": 16.5,
                                                 "EstimateStatus": "ok"}))
    return out


def record(folder, frames, write=True):
    rec = RecorderNode(folder)
    rec.start(0.0)
    for i, m in enumerate(frames):
        m.timestamp = 1000.0 + 0.001 * i
        rec.on_frame(m, m.timestamp)
    if write:
        rec.write()
    return rec


def test_a_killed_recorders_log_is_cut_to_whole_lines_and_its_table_rebuilt(tmp_path):
    import can

    frames = [m for k in range(6) for m in cycle_frames(k)]
    whole = tmp_path / "whole"
    record(whole, frames)
    killed = tmp_path / "killed"
    rec = record(killed, frames, write=False)
    rec.logs[0].flush()  # as far as the OS got before SIGKILL ...
    with open(killed / "can.log.partial", "a") as f:
        f.write("(1000.5) vcan0 110#00")  # ... and a line cut in the middle
    assert recording.salvage_log(killed)
    assert not (killed / "can.log.partial").exists()
    assert not recording.salvage_log(killed)  # nothing left to do
    with can.LogReader(str(killed / "can.log")) as reader:
        assert len(list(reader)) == len(frames)
    rows, source = recording.segment_table(killed)
    assert source == "can.log"
    assert rows == recording.read_table(whole / "cycles.csv")


def test_merged_tables_have_every_cylinder_cycle_and_count_the_gap(tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    record(first, [m for k in range(0, 4) for m in cycle_frames(k)]
           + cycle_frames(4, host=False))
    record(second, [m for k in range(7, 10) for m in cycle_frames(k)])
    tables = [recording.segment_table(d)[0] for d in (first, second)]
    rows = recording.merge_tables(tables, [(k, 1) for k in range(10)])
    assert [int(r["cycle"]) for r in rows] == list(range(10))
    assert list(rows[0]) == list(COLUMNS)
    gap = recording.shortfall(rows)
    assert gap["cylinder_cycles"] == 10
    assert gap["rows_missing"] == 2 and gap["gaps"] == [[5, 6]]
    assert gap["rows_lacking"] == {"EngineState": 2, "EcuSpark": 2, "HostCorrection": 3,
                                   "PlantTruth": 2}
    assert gap["rows_incomplete"] == 3 and not gap["complete"]
    out = tmp_path / "cycles.csv"
    recording.write_table(out, rows)
    with open(out, newline="") as f:
        assert list(csv.DictReader(f)) == rows


def test_a_field_comes_from_the_first_table_that_has_it():
    a = [{"cycle": "3", "cylinder": "1", "rpm": "1000.0000", "ppp_ref_deg": ""}]
    b = [{"cycle": "3", "cylinder": "1", "rpm": "999.0000", "ppp_ref_deg": "16.0000"}]
    (row,) = recording.merge_tables([a, b])
    assert row["rpm"] == "1000.0000" and row["ppp_ref_deg"] == "16.0000"


def test_the_launcher_accounts_for_a_cycle_no_recorder_heard(tmp_path):
    import ionspark.lab.summary

    record(tmp_path, [m for k in (0, 1, 3) for m in cycle_frames(k)])
    rec = ionspark.lab.summary.account_recordings(tmp_path, [tmp_path], 4, (1,))
    assert rec["rows_missing"] == 1 and rec["gaps"] == [[2, 2]]
    assert rec["segments"] == [{"out": ".", "log": True, "log_salvaged": False,
                                "table_from": "cycles.csv", "rows": 3, "cycles": [0, 3]}]
    rows = recording.read_table(tmp_path / "cycles.csv")
    assert [int(r["cycle"]) for r in rows] == [0, 1, 2, 3]
    summary = {"recording": rec}
    assert ionspark.lab.summary.lacking_data(summary) == (
        "1 of 4 cylinder-cycles lack data: 1 not recorded (cycles 2)")


def test_the_hosts_loop_state_reaches_the_table_and_an_unreported_one_stays_empty(tmp_path):
    frames = cycle_frames(0) + cycle_frames(1)  # HostCorrection without LoopState: "none"
    for k, state in ((2, "holding"), (3, "pressure_fallback")):
        frames += cycle_frames(k, host=False)
        frames.append(ENC.encode("HostCorrection", {
            "Cylinder": 1, "Cycle": k, "Correction": 0.6, "PppEstimate": 16.5,
            "EstimateStatus": "no_post_flame", "LoopState": state}))
    record(tmp_path, frames)
    rows = recording.read_table(tmp_path / "cycles.csv")
    assert [r["loop_state"] for r in rows] == ["", "", "holding", "pressure_fallback"]

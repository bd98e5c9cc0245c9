"""`ionspark monitor`: the state fed a recorded run shows what cycles.csv holds, bad frames
are counted, the textual app renders it headless and quits cleanly, the command prints a
snapshot."""

import asyncio
import csv
import io
import itertools
import json
import math
import subprocess
import sys
import threading
import time

import can
import pytest
from guest_scenario import guest_scenario

import ionspark.cli
from dbc import Encoder, load_contract
from dbc.busload import frame_seconds
from ionspark.monitor.listen import BusListener
from ionspark.monitor.state import MonitorState
from ionspark.monitor.view import bus_line, chart_rows, cylinder_cells, snapshot_text

CYCLES = 30
SWITCH = 10
#: cycles.csv column -> (message, signal) it is decoded from: the resolution to compare to
NUMERIC = {
    "rpm": ("EngineState", "EngineSpeed"), "map_kpa": ("EngineState", "ManifoldPressure"),
    "spark_advance_deg": ("EcuSpark", "SparkAdvance"),
    "correction_deg": ("EcuSpark", "Correction"),
    "ppp_ref_deg": ("TestCellCommand", "PppReference"),
    "ppp_ref_used_deg": ("HostReference", "PppReferenceUsed"),
    "ppp_est_deg": ("HostCorrection", "PppEstimate"),
    "ppp_true_deg": ("PlantTruth", "PppTrue"), "torque_nm": ("PlantTruth", "BrakeTorque"),
    "imep_bar": ("PlantTruth", "Imep"),
}
TEXT = ("estimate_status", "ecu_status", "loop_state", "controller_on")
_channels = itertools.count()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 30-cycle lockstep run of two cylinders, the loop on from cycle 10: its can.log's
    frames and its cycles.csv rows."""
    tmp = tmp_path_factory.mktemp("monitor")
    sc = guest_scenario(tmp / "sc.toml", CYCLES, SWITCH, buffer_timeout_s=5.0)
    out = tmp / "out"
    r = subprocess.run([sys.executable, "-m", "ionspark", "run", "--scenario", sc,
                        "--cylinders", "2", "--no-plots", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=240, check=False)
    assert r.returncode == 0, r.stderr
    frames = list(can.LogReader(str(out / "can.log")))
    with open(out / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return frames, rows


def fed(frames, **kwargs) -> MonitorState:
    state = MonitorState(**kwargs)
    for msg in frames:
        state.on_frame(msg, msg.timestamp)
    return state


def resolution(column: str) -> float:
    message, signal = NUMERIC[column]
    return load_contract(None).message(message).get_signal_by_name(signal).scale


def assert_row_equal(shown: dict, row: dict) -> None:
    for col in NUMERIC:
        want = float(row[col]) if row[col] else math.nan
        got = shown.get(col, math.nan)
        if math.isnan(want):
            assert math.isnan(got), (col, got, row)
        else:
            assert abs(got - want) <= resolution(col) / 2, (col, got, want)
    for col in TEXT:
        assert str(shown.get(col) if shown.get(col) is not None else "") == row[col], col


def test_every_cylinder_shows_the_last_row_of_cycles_csv(recorded):
    frames, rows = recorded
    state = fed(frames)
    snap = state.snapshot(frames[-1].timestamp)
    last = {int(r["cylinder"]): r for r in rows if int(r["cycle"]) == CYCLES - 1}
    assert sorted(last) == [1, 2]
    assert [c["cylinder"] for c in snap["cylinders"]] == [1, 2]
    for shown in snap["cylinders"]:
        assert shown["cycle"] == CYCLES - 1
        assert_row_equal(shown, last[shown["cylinder"]])
    assert snap["cylinders"][0]["ecu_status"].startswith("closed_loop")  # the loop is on
    assert snap["controller"]["ClosedLoopEnable"] == 1
    assert snap["engine"]["rpm"] == 1500
    assert snap["faults"]["total"] == 0 and snap["faults"]["error_frames"] == 0
    text = snapshot_text(snap)
    assert "closed loop" in text and f"{CYCLES - 1}" in text


def test_the_strip_chart_history_is_every_cycle_of_the_table(recorded):
    frames, rows = recorded
    snap = fed(frames).snapshot(frames[-1].timestamp, history=True)
    for cyl, hist in snap["history"].items():
        table = {int(r["cycle"]): r for r in rows if int(r["cylinder"]) == cyl}
        assert [h["cycle"] for h in hist] == sorted(table)
        for h in hist:
            for col in ("ppp_est_deg", "ppp_ref_deg", "ppp_true_deg", "spark_advance_deg"):
                want = float(table[h["cycle"]][col] or "nan")
                assert (math.isnan(want) and math.isnan(h[col])
                        or abs(h[col] - want) <= resolution(col) / 2), (cyl, h, col)


def test_node_states_from_the_heartbeats_and_lost_when_silent(recorded):
    frames, _ = recorded
    state = fed(frames, pace="realtime")
    end = frames[-1].timestamp
    nodes = {n["node"]: n for n in state.snapshot(end)["nodes"]}
    assert nodes["Plant"]["status"] == "stopping"  # its last heartbeat said so
    for name in ("ECU", "Host", "TestCell"):
        assert nodes[name]["status"] == "running" and nodes[name]["age_s"] < 1.0, nodes[name]
        assert nodes[name]["fault_count"] == 0
    assert nodes["Recorder"]["status"] == "unheard"  # the recorder does not log itself
    later = {n["node"]: n for n in state.snapshot(end + 2.5)["nodes"]}
    assert later["Plant"]["status"] == "ended" and later["ECU"]["status"] == "lost"
    lockstep = {n["node"]: n for n in fed(frames, pace="lockstep").snapshot(end + 2.5)["nodes"]}
    assert lockstep["ECU"]["status"] == "running" and lockstep["ECU"]["late"]
    snap = state.snapshot(end + 5.0)
    assert snap["silent"] and "no frames for 5 s" in bus_line(snap)


def test_bad_frames_are_counted_and_change_nothing(recorded):
    frames, _ = recorded
    state = fed(frames)
    t = frames[-1].timestamp
    before = state.snapshot(t)["cylinders"]
    enc = Encoder()
    good = enc.encode("EcuSpark", {"Cylinder": 1, "Cycle": CYCLES - 1, "SparkAdvance": 40.0,
                                   "Correction": 5.0, "ClosedLoop": 1})
    short = can.Message(arbitration_id=good.arbitration_id, data=good.data[:7],
                        is_extended_id=False)
    bad_crc = bytearray(good.data)
    bad_crc[0] ^= 0xFF
    crc = can.Message(arbitration_id=good.arbitration_id, data=bad_crc, is_extended_id=False)
    unknown = can.Message(arbitration_id=0x5A5, data=b"\x01\x02", is_extended_id=False)
    ion = load_contract(False).buffer("ion").message
    short_buffer = can.Message(arbitration_id=ion.frame_id, data=bytes(12), is_fd=True,
                               is_extended_id=False)
    error = can.Message(is_error_frame=True, arbitration_id=0x004, data=bytes(8))
    for i, msg in enumerate((short, crc, crc, unknown, short_buffer, error)):
        state.on_frame(msg, t + 0.001 * i)
    snap = state.snapshot(t + 0.01)
    f = snap["faults"]
    assert f["groups"] == {"malformed": 2, "e2e": 2, "unknown_id": 1, "implausible": 0}
    assert f["counts"] == {"bad_crc": 2, "bad_length": 2, "unknown_id": 1}
    assert f["error_frames"] == 1
    assert f["by_message"]["0x5A5"] == {"unknown_id": 1}
    assert snap["cylinders"] == before  # no rejected frame changed a row
    # A valid frame from a second sender: its counter jumps, so the first is not believed
    # (the nodes' E2E state machine); the stream it then continues is.
    state.on_frame(good, t + 0.02)
    assert state.snapshot(t + 0.02)["faults"]["counts"]["stale_counter"] == 1
    assert state.rows[1][CYCLES - 1]["spark_advance_deg"] != 40.0
    state.on_frame(enc.encode("EcuSpark", {"Cylinder": 1, "Cycle": CYCLES - 1,
                                           "SparkAdvance": 40.0, "Correction": 5.0,
                                           "ClosedLoop": 1}), t + 0.03)
    assert state.rows[1][CYCLES - 1]["spark_advance_deg"] == 40.0


def test_rates_and_load_are_the_busload_formula_over_the_frames_seen():
    state = MonitorState(bitrate=1_000_000, data_bitrate=4_000_000, window_s=1.0)
    fd = can.Message(arbitration_id=0x300, data=bytes(64), is_fd=True, bitrate_switch=True,
                     is_extended_id=False)
    for i in range(2000):  # 1000 frames/s for 2 s
        state.on_frame(fd, 100.0 + i / 1000)
    bus = state.snapshot(102.0)["bus"]
    assert bus["frames_per_s"] == pytest.approx(1000, rel=0.01)
    assert bus["load"] == pytest.approx(1000 * frame_seconds(64, True, True, 1e6, 4e6)[2],
                                        rel=0.01)
    assert not bus["assumed_bitrates"] and not bus["classic"]
    assert state.snapshot(110.0)["bus"]["frames_per_s"] == 0  # a silent bus is 0, not stale


def test_chart_rows_put_each_series_at_its_value():
    rows, lo, hi = chart_rows({"ppp_ref_deg": [16.0] * 4,
                               "ppp_est_deg": [10.0, 20.0, None, math.nan]}, 4, 11)
    assert (lo, hi) == (10.0, 20.0) and len(rows) == 11
    assert rows[0] == " •  "  # 20 deg: the top row
    assert rows[4] == "────"  # 16 deg: 4 of 10 rows down from 20
    assert rows[10] == "•   "  # 10 deg: the bottom row
    flat, lo, hi = chart_rows({"ppp_ref_deg": [16.0] * 3}, 5, 3)
    assert (lo, hi) == (15.0, 17.0) and flat[1] == "  ───"  # newest at the right
    assert chart_rows({}, 5, 2)[0] == ["     ", "     "]


# ------------------------------------------------------------------ the textual app
def _feeder(channel: str, frames, stop: threading.Event, repeat: bool = False):
    """Sends ``frames`` on the virtual ``channel`` from a thread (again and again with
    ``repeat``) until ``stop``."""
    def send():
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            while not stop.is_set():
                for m in frames:
                    if stop.is_set():
                        break
                    bus.send(m)
                    time.sleep(0.0002)
                if not repeat:
                    break
        finally:
            bus.shutdown()

    t = threading.Thread(target=send, daemon=True)
    t.start()
    return t


def _run_app(frames, plot: bool, script):
    from ionspark.monitor.app import MonitorApp

    channel = f"monitor-test-{next(_channels)}"
    bus = can.Bus(interface="virtual", channel=channel)
    listener = BusListener(bus, MonitorState()).start()
    stop = threading.Event()
    feeder = _feeder(channel, frames, stop)
    app = MonitorApp(listener, period=0.1, plot=plot, where=f"virtual {channel}")

    async def main():
        async with app.run_test(size=(150, 48)) as pilot:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                await pilot.pause(0.2)
                snap = app.last_snapshot
                if snap and snap["frames"] >= len(frames):
                    break
            await pilot.pause(0.3)  # one more redraw with everything in
            await script(app, pilot)
            await pilot.press("q")
            await pilot.pause(0.1)

    try:
        asyncio.run(main())
    finally:
        stop.set()
        feeder.join(5)
        listener.close()
    return app, listener, bus


def test_the_app_renders_the_values_and_q_quits_and_shuts_the_bus(recorded):
    frames, rows = recorded
    last = {int(r["cylinder"]): r for r in rows if int(r["cycle"]) == CYCLES - 1}
    seen = {}

    async def look(app, pilot):
        from textual.widgets import DataTable, Static

        table = app.query_one("#cylinders", DataTable)
        seen["cylinders"] = [[str(c) for c in table.get_row_at(i)]
                             for i in range(table.row_count)]
        nodes = app.query_one("#nodes", DataTable)
        seen["nodes"] = {str(nodes.get_row_at(i)[0]): str(nodes.get_row_at(i)[1])
                         for i in range(nodes.row_count)}
        seen["bus"] = str(app.query_one("#bus", Static).render())
        seen["plot_shown"] = app.query_one("#plot").display

    app, listener, bus = _run_app(frames, False, look)
    assert app.return_code == 0 and listener.closed and bus._is_shutdown
    shown = {int(r[0]): r for r in seen["cylinders"]}
    assert sorted(shown) == [1, 2]
    state = fed(frames)
    for cyl, row in last.items():
        assert shown[cyl] == cylinder_cells(state.cylinder_row(cyl))
        assert shown[cyl][1] == row["cycle"]
        assert shown[cyl][2] == f"{float(row['spark_advance_deg']):.2f}"
        assert shown[cyl][7] == f"{float(row['ppp_true_deg']):.2f}"
    assert seen["nodes"]["ECU"] in ("running", "lost") and seen["nodes"]["Recorder"] == "unheard"
    assert "frames/s" in seen["bus"] and not seen["plot_shown"]


def test_the_plot_draws_the_chart_and_its_keys_work(recorded):
    frames, _ = recorded
    seen = {}

    async def look(app, pilot):
        from ionspark.monitor.app import StripChart

        chart = app.query_one("#chart", StripChart)
        seen["chart"] = str(chart.render())
        seen["first"] = app.chart_cylinder
        await pilot.press("c")
        seen["next"] = app.chart_cylinder
        await pilot.press("p")
        seen["hidden"] = not app.query_one("#plot").display
        app.save_screenshot(str(tmp / "monitor.svg"))

    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        app, listener, bus = _run_app(frames, True, look)
        assert (tmp / "monitor.svg").stat().st_size > 1000
    assert "•" in seen["chart"] and "×" in seen["chart"] and "─" in seen["chart"]
    assert f"cycles 0..{CYCLES - 1}" in seen["chart"]
    assert (seen["first"], seen["next"]) == (1, 2) and seen["hidden"]
    assert listener.closed and bus._is_shutdown


# ------------------------------------------------------------------ the command
def test_the_command_prints_a_snapshot_of_a_virtual_bus(recorded, capsys):
    frames, _ = recorded
    channel = f"monitor-test-{next(_channels)}"
    stop = threading.Event()
    feeder = _feeder(channel, frames, stop, repeat=True)
    try:
        rc = ionspark.cli.main(["monitor", "--interface", "virtual", "--channel", channel,
                                "--snapshot", "1.5", "--json"])
    finally:
        stop.set()
        feeder.join(5)
    assert rc == 0
    snap = json.loads(capsys.readouterr().out)
    assert [c["cylinder"] for c in snap["cylinders"]] == [1, 2]
    assert snap["frames"] > 100 and snap["bus"]["frames_per_s"] > 0
    assert {n["node"]: n["status"] for n in snap["nodes"]}["Host"] in ("running", "stopping")
    rc = ionspark.cli.main(["monitor", "--interface", "virtual", "--channel", channel,
                            "--snapshot", "0.3"])
    out = capsys.readouterr().out
    assert rc == 0 and f"virtual {channel}" in out and "no frames" in out


@pytest.mark.parametrize(("argv", "said"), [
    (["--interface", "socketcan", "--channel", "nosuchcan0", "--snapshot", "1"],
     "cannot open CAN interface 'socketcan' channel 'nosuchcan0'"),
    (["--json"], "--json prints a snapshot"),
    ([], "the dashboard needs a terminal"),
])
def test_the_command_fails_in_one_line(capsys, monkeypatch, argv, said):
    monkeypatch.setattr(sys, "stdin", io.StringIO())  # not a terminal, even under -s
    rc = ionspark.cli.main(["monitor", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("ionspark monitor: error: ") and said in err, err
    assert err.count("\n") == 1


@pytest.mark.vcan
def test_the_monitor_beside_a_run_on_vcan(vcan_channel, tmp_path):
    """`ionspark monitor --snapshot` as its own process beside `ionspark run` on vcan0,
    interrupted after the run: it saw both cylinders' last cycle, every node, no fault."""
    import select
    import signal

    sc = guest_scenario(tmp_path / "sc.toml", 60, 10)
    monitor = subprocess.Popen(
        [sys.executable, "-m", "ionspark", "monitor", "--interface", "socketcan",
         "--channel", vcan_channel, "--pace", "lockstep", "--snapshot", "900", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # its line once its bus is open (an emulated guest: tens of seconds of imports)
        assert select.select([monitor.stderr], [], [], 300)[0], "the monitor never started"
        ready = monitor.stderr.readline()
        assert "listening on socketcan" in ready, ready
        rc = ionspark.cli.main(["run", "--scenario", sc, "--cylinders", "2", "--interface",
                                "socketcan", "--channel", vcan_channel, "--no-plots",
                                "--quiet", "--out", str(tmp_path / "out"), "--timeout", "300"])
        monitor.send_signal(signal.SIGINT)
        out, err = monitor.communicate(timeout=120)
    finally:
        if monitor.poll() is None:
            monitor.kill()
    assert rc == 0 and monitor.returncode == 0, err
    snap = json.loads(out)
    with open(tmp_path / "out" / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    last = {int(r["cylinder"]): r for r in rows if int(r["cycle"]) == 59}
    for shown in snap["cylinders"]:
        assert shown["cycle"] == 59
        assert_row_equal(shown, last[shown["cylinder"]])
    assert snap["faults"]["total"] == 0, snap["faults"]
    heard = {n["node"]: n["status"] for n in snap["nodes"]}
    assert heard["Plant"] in ("stopping", "ended") and heard["Recorder"] != "unheard", heard

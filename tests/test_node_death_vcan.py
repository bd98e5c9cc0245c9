"""Node death, restart and a bus flood on a real SocketCAN vcan0, in real time.

Each test runs `ionspark run --interface socketcan --pace realtime` in this process (the
launcher forks the five nodes from it: nothing is imported again, and a restart is
quick) with a supervision policy (`--keep-going`, `--restart NODE`), and a thread of
the test kills one node's process (its pid is in DIR/<node>.pid while it runs) once
the plant has run a given number of cylinder-cycles, or floods the bus. Every figure
asserted comes from the files a user gets: summary.json (the nodes' own counters, the
launcher's `supervision` and `recording`), cycles.csv and the recorders' logs.

One cylinder at 1000 rpm (120 ms an engine cycle) keeps the loop light enough for the
one-CPU guest of .ci/uml-vcan; every wait is derived from the crank time of the run.
Run them with `.ci/uml-vcan python3 -m pytest -m vcan tests/test_node_death_vcan.py`.
"""

import csv
import json
import os
import signal
import statistics
import threading
import time
from pathlib import Path

import pytest

import ionspark.lab.buses  # noqa: F401 - first: python-can without asammdf (see _import_can)

# every test here judges real-time timing: skipped, saying why, on a guest too slow
pytestmark = [pytest.mark.vcan, pytest.mark.usefixtures("real_time_guest")]

RPM = 1000.0
CYCLE_S = 120.0 / RPM  # one engine cycle, one cylinder
WATCHDOG = 5  # the ECU's watchdog_cycles
REF = 16.0
#: Real time, the dead-peer time: 20 heartbeat periods (dbc.peers.DEAD_PERIODS).
DEAD_AFTER_S = 2.0
#: What a node may take, once it has decided to end, to write its files and exit in the
#: one-CPU guest (measured: well under 1 s; the recorder writes can.log and cycles.csv).
EXIT_SLACK_S = 4.0

SCENARIO = """\
description = "vcan test: {what}"
cycles = {cycles}
pace = "realtime"
seed = 3

[testcell]
rpm = {rpm}
map_kpa = 55.0
ppp_ref_deg = {ref}
controller = true

[plant]
peer_timeout_s = 120.0  # the plant waits for the others' first heartbeats (a slow guest)

[ecu]
base_offset_deg = -4.0  # the base map alone puts the PPP ~5 deg late: the loop has work
watchdog_cycles = {watchdog}

[host]
gain = 0.2  # twice the thesis's C: the loop closes again within ~25 cycles
{timeline}"""


def scenario(tmp_path: Path, what: str, cycles: int, timeline: str = "") -> str:
    path = tmp_path / "scenario.toml"
    path.write_text(SCENARIO.format(what=what, cycles=cycles, rpm=RPM, ref=REF,
                                    watchdog=WATCHDOG, timeline=timeline))
    return str(path)


def run(channel: str, tmp_path: Path, what: str, cycles: int, *argv: str,
        timeline: str = "") -> tuple[int, dict, float]:
    """`ionspark run` in real time on vcan0 into tmp_path/out: its exit status,
    summary.json and wall time."""
    import ionspark.cli

    out = tmp_path / "out"
    scenario_file = scenario(tmp_path, what, cycles, timeline)
    timeout = 120.0 + 3.0 * cycles * CYCLE_S  # start-up in the guest, then the crank time
    t0 = time.monotonic()
    rc = ionspark.cli.main(["run", "--scenario", scenario_file, "--interface", "socketcan",
                        "--channel", channel, "--out", str(out), "--timeout", str(timeout),
                        "--quiet", "--no-plots", *argv])
    wall = time.monotonic() - t0
    summary = json.loads((out / "summary.json").read_text())
    print(f"ionspark run {' '.join(argv)}: exit {rc} after {wall:.1f} s")
    return rc, summary, wall


def progress(out: Path) -> int:
    try:
        return int((out / "plant.progress").read_text() or 0)
    except (OSError, ValueError):
        return 0


def when_plant_reaches(out: Path, cycles: int, action, timeout_s: float = 300.0):
    """Run ``action()`` in a thread once the plant has published ``cycles``; the thread
    (join it) keeps what action returned in ``.result`` and any exception in ``.error``."""

    def target():
        try:
            deadline = time.monotonic() + timeout_s
            while progress(out) < cycles:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the plant never reached cycle {cycles}")
                time.sleep(0.05)  # plant.progress changes every 0.2 s
            thread.result = action()
        except BaseException as exc:  # noqa: BLE001 - re-raised by the test
            thread.error = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.result = thread.error = None
    thread.start()
    return thread


def kill(out: Path, role: str, sig: int = signal.SIGKILL) -> dict:
    pid = int((out / f"{role}.pid").read_text())
    at = progress(out)
    os.kill(pid, sig)
    return {"pid": pid, "at_cycle": at, "t": time.monotonic()}


def finish(thread) -> object:
    thread.join(60.0)
    assert thread.error is None, thread.error
    return thread.result


def rows_of(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def f(row: dict, key: str) -> float:
    return float(row[key]) if row[key] != "" else float("nan")


def why(summary: dict) -> str:
    """The counters that explain a failure (for assertion messages)."""
    keys = ("cylinder_cycles", "misfires", "spark_missing", "realtime_overruns", "sparks",
            "deadline_misses", "fallback_cycles", "estimates", "status", "rows",
            "incomplete_rows", "finished", "stop_reason", "peers")
    nodes = {r: {k: n[k] for k in keys if k in n} for r, n in summary["nodes"].items()}
    return json.dumps({"errors": summary["errors"], "recording": summary.get("recording"),
                       "supervision": summary.get("supervision"), "nodes": nodes})


def assert_every_cycle_appears(out: Path, summary: dict, cycles: int) -> list[dict]:
    """cycles.csv has one row per cylinder-cycle the plant ran, and summary.json's
    `recording` counts what the rows lack (the run is not complete if any do)."""
    rows = rows_of(out / "cycles.csv")
    assert [int(r["cycle"]) for r in rows] == list(range(cycles)), why(summary)
    rec = summary["recording"]
    assert rec["cylinder_cycles"] == cycles
    lacking = {m: sum(1 for r in rows if r[c] == "") for m, c in
               {"EngineState": "rpm", "EcuSpark": "ecu_status",
                "HostCorrection": "estimate_status", "PlantTruth": "misfire"}.items()}
    assert rec["rows_lacking"] == lacking, why(summary)
    if rec["rows_incomplete"]:
        assert not summary["complete"], why(summary)
    return rows


def ended_by_itself(summary: dict, role: str) -> dict:
    starts = summary["supervision"]["nodes"][role]
    last = starts[-1]
    assert last["summary"] and last["finished"] and not last["stopped_by_launcher"], starts
    return last


# ------------------------------------------------------------------------------- tests
def test_host_killed_and_restarted_ecu_falls_back_and_loop_closes_again(vcan_channel, tmp_path):
    """The host is SIGKILLed mid-run and started again by the launcher (`--restart host`,
    2.5 s later). The ECU falls back to its base map ``watchdog_cycles`` after the last
    correction and the plant fires on it; the restarted host's fresh E2E counters are
    accepted after at most a couple of rejected corrections (killed at cycle 36, the old
    host's alive counter is about 3 and the new one's 0 is out of the window), the ECU
    is back in closed loop and the PPP back at the reference.

    Measured in the one-CPU guest (1 cylinder, 1000 rpm, killed at cycle 30-36 of
    120-130), over four runs: 23-35 cycles without the host, the first fallback always
    6 cycles (watchdog_cycles + 1) after its last correction, 19-32 fallback cycles on
    the base map of which 0-3 misfired (sparks that missed their latch in the loaded
    guest, as elsewhere in the run), closed loop again 1-4 cycles after the new host's
    first answer, mean PPP of the last 30 cycles 15.2-16.4 deg (reference 16). How long
    the host is away is the machine's: in CI's guest within the whole suite it was 30 to
    56 cycles (the restart delay and the new host's start share the one CPU with the
    running nodes), and the new host's answers came too late for the ECU for up to 14
    cycles more while it warmed up, so the run is 180 cycles, leaving the loop 55 to
    settle after any of those.
    """
    cycles, kill_at = 180, 36
    out = tmp_path / "out"
    killer = when_plant_reaches(out, kill_at, lambda: kill(out, "host"))
    # down for longer than the dead-peer time, so that the ECU also counts it lost
    rc, summary, wall = run(vcan_channel, tmp_path, "host killed", cycles,
                            "--restart", "host", "--restart-delay", "2.5")
    killed = finish(killer)
    sup = summary["supervision"]
    assert sup["restarts"] == {"host": 1}, why(summary)
    assert [(d["node"], d["exit"]) for d in sup["deaths"]] == [("host", "killed by SIGKILL")]
    assert summary["nodes"]["plant"]["finished"] and summary["errors"] == {}, why(summary)
    rows = assert_every_cycle_appears(out, summary, cycles)
    assert rc == 2 and not summary["complete"]  # the cycles without the host lack its answer

    answered = [r["estimate_status"] != "" for r in rows]
    gone = next(k for k in range(max(kill_at - 3, 1), cycles - 3)
                if not any(answered[k:k + 3]))  # the first cycle the dead host missed
    last = gone - 1  # its last answer
    back = next(k for k in range(gone, cycles) if answered[k])  # the new host's first
    silent = back - gone
    assert silent > WATCHDOG + 2, f"the host was back after {silent} cycles: no fallback"
    assert summary["recording"]["rows_lacking"]["HostCorrection"] >= silent
    status = [r["ecu_status"] for r in rows]
    first_fallback = status.index("fallback", gone)
    assert first_fallback <= last + WATCHDOG + 1, (last, first_fallback)
    closed = next(k for k in range(back, cycles) if status[k].startswith("closed_loop"))
    fallback = rows[first_fallback:closed]
    assert all(r["ecu_status"] == "fallback" for r in fallback), status[first_fallback:closed]
    # on the base map (the spark of cycle 0, before any correction) once the rate limit
    # (3 deg a cycle) has taken the correction out; the plant fired on it (a spark
    # command every cycle; a misfire only where the guest made a spark miss its latch)
    base = f(rows[0], "spark_advance_deg")
    assert all(r["spark_advance_deg"] != "" for r in rows)
    assert abs(f(rows[back], "spark_advance_deg") - base) < 0.05, (base, rows[back])
    # Every fallback cycle has its spark command (above); one that missed the latch is a
    # misfire. In a one-CPU guest the restarted host's interpreter start takes the only
    # CPU for seconds, and a clean CI run saw 26 of 66 fallback cycles miss it so.
    fired = sum(r["misfire"] == "0" for r in fallback)
    assert fired >= 0.5 * len(fallback), (fired, len(fallback))
    plant, ecu = summary["nodes"]["plant"], summary["nodes"]["ecu"]
    assert plant["misfires"] == plant["spark_missing"], why(summary)
    assert ecu["fallback_cycles"] >= len(fallback), why(summary)
    assert ecu["peers"]["Host"]["lost"] == 1 and ecu["peers"]["Host"]["returned"] == 1
    # the restarted host's counters: accepted after a resync, at most a couple rejected
    # (none when the old host's last counter happened to leave the new one's 0 inside the
    # window: how many corrections it sent before the kill is the machine's timing)
    faults = ecu["faults"]["by_message"].get("HostCorrection", {})
    rejected = sum(faults.get(k, 0) for k in ("stale_counter", "repeated_counter", "bad_crc"))
    assert rejected <= 2, faults
    # The new host's first answers may come later than the next cycle's spark while its
    # interpreter warms up in a one-CPU guest (a CI run saw 14 cycles of that): the ECU
    # rejects an answer two cycles old, so the loop closes after the first in-time one.
    # (a row's deadline_miss says whether the previous cycle's correction was in time)
    in_time = next(k for k in range(back, cycles - 1) if rows[k + 1]["deadline_miss"] == "0")
    assert closed - in_time <= 10, (back, in_time, closed)
    assert closed <= cycles - 55, f"closed loop again only at {closed}: no time to settle"
    tail = [r for r in rows[-30:] if r["misfire"] == "0"]
    assert sum(r["ecu_status"].startswith("closed_loop") for r in tail) >= 0.8 * len(tail)
    assert len({r["correction_deg"] for r in tail}) > 5  # corrections applied, moving
    ppp = statistics.fmean(f(r, "ppp_true_deg") for r in tail)
    assert abs(ppp - REF) < 1.5, ppp
    print(f"host killed at cycle {killed['at_cycle']}: {silent} cycles without it, first "
          f"fallback {first_fallback - last} cycles after its last answer, "
          f"{len(fallback)} fallback cycles, {len(fallback) - fired} of them misfired; "
          f"E2E rejections {rejected} ({faults}), first in-time answer {in_time - back} "
          f"cycle(s) after its first, closed loop {closed - in_time} cycle(s) after that, "
          f"PPP of the last 30 cycles {ppp:.2f} deg; ECU deadline "
          f"misses {ecu['deadline_misses']}, fallbacks {ecu['fallback_cycles']}, plant "
          f"misfires {plant['misfires']}, overruns {plant['realtime_overruns']}; "
          f"wall {wall:.1f} s")


def test_ecu_killed_the_plant_misfires_without_sparks_and_ends_cleanly(vcan_channel, tmp_path):
    """The ECU is SIGKILLed mid-run and stays down (`--keep-going`): every cycle after it
    is a counted misfire (no spark command), the host answers them as misfires, and
    the plant runs to its last cycle and exits cleanly with its summary.

    Measured in the guest (60 cycles, killed at cycle 20-21), four runs: 38-40 cycles
    without a spark command, each one a misfire and a row without EcuSpark, plus 0-6
    earlier sparks that missed their latch in the loaded guest; plant exit 0."""
    cycles, kill_at = 60, 20
    out = tmp_path / "out"
    killer = when_plant_reaches(out, kill_at, lambda: kill(out, "ecu"))
    rc, summary, wall = run(vcan_channel, tmp_path, "ECU killed", cycles, "--keep-going")
    killed = finish(killer)
    assert [(d["node"], d["exit"]) for d in summary["supervision"]["deaths"]] == [
        ("ecu", "killed by SIGKILL")], why(summary)
    assert "ecu" not in summary["nodes"] and summary["errors"] == {}, why(summary)
    plant = summary["nodes"]["plant"]
    assert plant["finished"] and plant["cylinder_cycles"] == cycles, why(summary)
    plant_start = summary["supervision"]["nodes"]["plant"][-1]
    assert plant_start["exit"] == "exit 0" and not plant_start["stopped_by_launcher"]
    rows = assert_every_cycle_appears(out, summary, cycles)
    assert rc == 2 and not summary["complete"]
    no_spark = [int(r["cycle"]) for r in rows if r["ecu_status"] == ""]
    assert no_spark and no_spark == list(range(no_spark[0], cycles)), no_spark
    assert killed["at_cycle"] - 2 <= no_spark[0] <= killed["at_cycle"] + 3
    misfired = {int(r["cycle"]) for r in rows if r["misfire"] == "1"}
    assert set(no_spark) <= misfired  # every cycle without a spark command misfired ...
    assert plant["misfires"] == plant["spark_missing"] == len(misfired), why(summary)
    late = sorted(misfired - set(no_spark))  # ... and so did sparks that missed the latch
    host = summary["nodes"]["host"]
    # each misfire is answered as one, unless its buffer came incomplete to the host (a
    # segment the loaded one-CPU guest delivered too late: seen once in CI)
    unread = host["status"].get("incomplete_buffer", 0)
    assert unread <= 2, why(summary)
    assert plant["misfires"] - unread <= host["status"].get("misfire", 0) <= plant["misfires"]
    assert plant["peers"]["ECU"]["lost"] >= 1 and plant["peers"]["ECU"]["gone"]
    assert host["peers"]["ECU"]["gone"]
    print(f"ECU killed at cycle {killed['at_cycle']}: {len(no_spark)} cycles without a "
          f"spark command, {plant['misfires']} misfires of {cycles} ({len(late)} earlier "
          f"sparks missed their latch: {late}), plant exit 0; wall {wall:.1f} s")


def test_test_cell_killed_nodes_keep_its_last_commands_run_completes(vcan_channel, tmp_path):
    """The test cell is SIGKILLed after its step at cycle 15 (reference 18 deg, 50 kPa)
    and before the one at cycle 65 (which never goes out). The nodes keep the last
    commands: closed loop on, the 18 deg reference, 50 kPa; the run completes (four runs
    in the guest: complete every time, every node counted the test cell lost)."""
    cycles, kill_at = 80, 35
    timeline = """
[[timeline]]
cycle = 15
ppp_ref_deg = 18.0
map_kpa = 50.0

[[timeline]]
cycle = 65
ppp_ref_deg = 14.0
map_kpa = 60.0
controller = false
"""
    out = tmp_path / "out"
    killer = when_plant_reaches(out, kill_at, lambda: kill(out, "testcell"))
    rc, summary, wall = run(vcan_channel, tmp_path, "test cell killed", cycles,
                            "--keep-going", timeline=timeline)
    killed = finish(killer)
    assert [(d["node"], d["exit"]) for d in summary["supervision"]["deaths"]] == [
        ("testcell", "killed by SIGKILL")], why(summary)
    assert rc == 0 and summary["complete"] and summary["errors"] == {}, why(summary)
    rows = assert_every_cycle_appears(out, summary, cycles)
    assert summary["recording"]["rows_incomplete"] == 0
    after = rows[15:]
    assert all(r["controller_on"] == "1" for r in after)
    assert all(abs(f(r, "map_kpa") - 50.0) < 0.1 for r in after)
    assert all(abs(f(r, "ppp_ref_used_deg") - 18.0) < 0.1 for r in after)  # the host's
    assert all(abs(f(r, "ppp_ref_deg") - 18.0) < 0.1 for r in after)  # what was commanded
    for role in ("plant", "ecu", "host", "recorder"):
        assert summary["nodes"][role]["peers"]["TestCell"]["lost"] == 1, why(summary)
    print(f"test cell killed at cycle {killed['at_cycle']}: run complete, {cycles} cycles "
          f"on its last commands; wall {wall:.1f} s")


def test_recorder_restarted_logs_on_in_its_own_files_and_the_gap_is_counted(vcan_channel, tmp_path):
    """The recorder is SIGKILLed and restarted (`--restart recorder`, 1 s later). The
    killed one's can.log is salvaged up to its last whole line and its table rebuilt
    from it; the restarted one writes DIR/recorder.1/. Every file parses (can.LogReader,
    csv), cycles.csv has every cylinder-cycle, and the cycles no recorder heard are
    empty rows, counted as a gap.

    Measured in the guest (80-90 cycles, killed at cycle 30-31), three runs: a gap of
    15-17 cycles (1 s restart delay plus the new recorder's start), the last 2-3 cycles
    before the kill among them (lines still in the killed recorder's write buffer)."""
    import can

    cycles, kill_at = 80, 30
    out = tmp_path / "out"
    killer = when_plant_reaches(out, kill_at, lambda: kill(out, "recorder"))
    rc, summary, wall = run(vcan_channel, tmp_path, "recorder restarted", cycles,
                            "--restart", "recorder")
    killed = finish(killer)
    assert summary["supervision"]["restarts"] == {"recorder": 1}, why(summary)
    assert summary["nodes"]["plant"]["finished"] and summary["errors"] == {}, why(summary)
    rec = summary["recording"]
    first, second = rec["segments"]
    assert first["out"] == "." and first["log_salvaged"] and first["table_from"] == "can.log"
    assert second["out"] == "recorder.1" and second["table_from"] == "cycles.csv"
    assert not list(out.rglob("*.partial")), list(out.rglob("*.partial"))
    logs = [out / "can.log", out / "recorder.1" / "can.log"]
    frames = []
    for log in logs:
        with can.LogReader(str(log)) as reader:
            frames.append(list(reader))
        assert frames[-1], log
    for table in (out / "cycles.csv", out / "recorder.1" / "cycles.csv"):
        assert rows_of(table)
    rows = assert_every_cycle_appears(out, summary, cycles)
    assert rc == 2 and not summary["complete"]
    gap = rec["gaps"]
    assert len(gap) == 1, gap
    lo, hi = gap[0]
    assert first["cycles"][1] < lo <= killed["at_cycle"] + 1 and hi < second["cycles"][0]
    sources = ("rpm", "ecu_status", "estimate_status", "misfire")
    assert rec["rows_missing"] == hi - lo + 1 == sum(
        1 for r in rows if all(r[c] == "" for c in sources))
    # the gap is also in time: the logs end and begin around it
    assert frames[0][-1].timestamp < frames[1][0].timestamp
    print(f"recorder killed at cycle {killed['at_cycle']}: gap cycles {lo}-{hi} "
          f"({hi - lo + 1} rows), first log salvaged with {len(frames[0])} frames, "
          f"second {len(frames[1])}; wall {wall:.1f} s")


def test_plant_killed_every_other_node_ends_within_the_dead_peer_time(vcan_channel, tmp_path):
    """The plant is SIGKILLed (`--keep-going`: the launcher does not stop the others).
    Each of the ECU, host, test cell and recorder notices the plant's heartbeat has
    stopped, ends by itself and writes its summary (the recorder its files), within
    the dead-peer time of real time (20 heartbeat periods, 2 s) plus its exit; every
    cycle the plant ran is in cycles.csv.

    Measured in the guest (killed at cycle 30-31 of 200), three runs: every node gone
    1.88-2.33 s after the plant (the launcher sees exits every 0.1 s)."""
    cycles, kill_at = 200, 30
    out = tmp_path / "out"
    killer = when_plant_reaches(out, kill_at, lambda: kill(out, "plant"))
    rc, summary, wall = run(vcan_channel, tmp_path, "plant killed", cycles, "--keep-going")
    killed = finish(killer)
    assert rc == 2 and not summary["complete"]
    assert set(summary["errors"]) == {"plant"}, why(summary)
    assert "killed by SIGKILL" in summary["errors"]["plant"]
    assert summary["cycles"] == summary["recording"]["cylinder_cycles"]
    plant_end = summary["supervision"]["nodes"]["plant"][-1]["ended_s"]
    ends = {}
    for role in ("ecu", "host", "testcell", "recorder"):
        last = ended_by_itself(summary, role)
        assert last["stop_reason"] == "the plant's heartbeat stopped", last
        assert summary["nodes"][role]["peers"]["Plant"]["lost"] == 1
        ends[role] = last["ended_s"] - plant_end
    assert all(0.5 * DEAD_AFTER_S < t <= DEAD_AFTER_S + EXIT_SLACK_S for t in ends.values()), ends
    ran = summary["recording"]["cylinder_cycles"]
    assert killed["at_cycle"] <= ran < cycles
    assert_every_cycle_appears(out, summary, ran)
    print(f"plant killed at cycle {killed['at_cycle']} ({ran} cycles ran): nodes ended "
          + ", ".join(f"{r} {t:.2f} s" for r, t in ends.items())
          + f" after it; wall {wall:.1f} s")


def test_a_two_second_flood_of_id_0x001_degrades_the_loop_and_it_recovers(vcan_channel, tmp_path):
    """For 2 s a sender puts frames of ID 0x001 (the highest priority) on vcan0 as fast as
    it can. Nothing crashes, every loss is counted, and once the flood is over the loop
    is whole again within a bounded number of cycles.

    On vcan0 there is no arbitration: the kernel's acceptance filters keep 0x001 away
    from the plant, ECU, host and test cell, so what the flood costs them is CPU (the
    sender and the recorder share the guest's one CPU with them); the recorder hears
    every frame and loses some of the loop's. Measured in the one-CPU guest (1000 rpm,
    100 cycles, python-can sending 980-2,300 frames/s), four runs on a machine loaded by
    other work: 1-10 deadline misses, 3-13 misfires (sparks that missed their latch),
    0 fallbacks, 23-44 plant overruns, host latency p99 11-32 ms, against 0-3, 0-5, 0,
    7-23 and 10-22 ms in the same guest's runs without a flood; the recorder lost the
    frames of 3-7 rows (none without a flood); every row clean again 0-3 cycles after
    the flood. The recorder's own heartbeat stops while it drains the flood: the others
    count it lost once, and returned."""
    import can

    cycles, flood_at, flood_s = 100, 30, 2.0
    out = tmp_path / "out"

    def flood() -> dict:
        sent = full = 0
        msg = can.Message(arbitration_id=0x001, is_extended_id=False, data=bytes(8))
        with can.Bus(interface="socketcan", channel=vcan_channel, fd=True) as bus:
            t0 = time.time()
            while time.time() - t0 < flood_s:
                try:
                    bus.send(msg, timeout=0.0)
                    sent += 1
                except can.CanError:
                    full += 1  # the queue is full: as fast as the sender can
            return {"t0": t0, "t1": time.time(), "sent": sent, "full": full}

    flooder = when_plant_reaches(out, flood_at, flood)
    rc, summary, wall = run(vcan_channel, tmp_path, "bus flood", cycles)
    fl = finish(flooder)
    assert summary["errors"] == {}, why(summary)
    assert all(n["finished"] or role in ("ecu", "host", "testcell")
               for role, n in summary["nodes"].items()), why(summary)
    plant, ecu, recorder = (summary["nodes"][r] for r in ("plant", "ecu", "recorder"))
    assert plant["finished"] and plant["cylinder_cycles"] == cycles, why(summary)
    heard = recorder["faults"]["by_message"]["0x1"]["unknown_id"]
    assert 0 < heard <= fl["sent"], (heard, fl)
    rows = assert_every_cycle_appears(out, summary, cycles)
    assert (rc == 0) == summary["complete"]
    # when each cycle's EngineState went out, from the recorder's log (frames it lost
    # during the flood leave cycles without a time)
    from dbc import load_database

    db = load_database(False)
    es = db.get_message_by_name("EngineState")
    started = {}
    with can.LogReader(str(out / "can.log")) as reader:
        for m in reader:
            if m.arbitration_id == es.frame_id:
                started.setdefault(int(es.decode(bytes(m.data))["Cycle"]), m.timestamp)
    during = sorted(k for k, t in started.items() if fl["t0"] <= t <= fl["t1"])
    after = min(k for k, t in started.items() if t > fl["t1"])

    def clean(r: dict) -> bool:
        return (all(r[c] != "" for c in ("rpm", "ecu_status", "estimate_status", "misfire"))
                and r["ecu_status"].startswith("closed_loop") and r["deadline_miss"] == "0"
                and r["misfire"] == "0")

    # clean again: three clean cycles in a row (the loaded guest misses the odd latch
    # anywhere in a run, so a longer run of clean cycles would measure the machine)
    recovered = next(k for k in range(after, cycles) if all(clean(r) for r in rows[k:k + 3]))
    bad = [int(r["cycle"]) for r in rows if not clean(r)]
    assert recovered - after <= WATCHDOG + 5, (after, recovered, bad)
    assert ecu["fallback_cycles"] <= len(during) + WATCHDOG, why(summary)
    misses, fallbacks = ecu["deadline_misses"], ecu["fallback_cycles"]
    print(f"flood {fl['sent']} frames in {fl['t1'] - fl['t0']:.2f} s "
          f"({fl['sent'] / (fl['t1'] - fl['t0']):.0f}/s, {fl['full']} refused), cycles "
          f"{during[:1]}..{during[-1:]} during it; deadline misses {misses}, fallbacks "
          f"{fallbacks}, misfires {plant['misfires']}, overruns {plant['realtime_overruns']}, "
          f"host p99 {summary['host_latency_ms_p99']:.1f} ms; recorder heard {heard} of "
          f"the flood, rows lacking {summary['recording']['rows_lacking']}; bad cycles "
          f"{bad} ({sum(k < during[0] for k in bad)} before the flood); clean again "
          f"{recovered - after} cycle(s) after the flood; "
          f"wall {wall:.1f} s")

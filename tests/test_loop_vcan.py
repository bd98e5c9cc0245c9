"""The closed loop on a real SocketCAN vcan0: five OS processes, can-utils and cantools.

`ionspark run --interface socketcan --channel vcan0` (or `--interface config`, python-can's
own configuration) runs the plant, ECU, host, test cell and recorder as separate processes
on the kernel's vcan0. The tests call the command in this process: the launcher forks the
nodes from it, so numpy, scipy, numba and cantools are imported once per session (a fresh
interpreter takes about a minute for that under .ci/uml-vcan's emulated CPU). One test
starts the nodes as `ionspark <node>` commands instead, where interpreters start quickly.

Runs are short (syscalls and Python are ~35x slower in the guest) and every wait is
bounded: a broken bus fails a test, never hangs it. Run them with
`.ci/uml-vcan python3 -m pytest -m vcan tests/test_loop_vcan.py`, or natively with a vcan0.
"""

import csv
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from guest_scenario import guest_scenario

import ionspark.lab.buses  # first: it imports python-can without asammdf (see _import_can)
import ionspark.lab.nodes
import ionspark.lab.spawn
import ionspark.lab.supervise

pytestmark = pytest.mark.vcan

DBC = Path(__file__).resolve().parent.parent / "dbc" / "ionspark.dbc"
ROLES = ("recorder", "testcell", "host", "ecu", "plant")
RUN_TIMEOUT_S = 300.0  # per run, passed to `ionspark run --timeout`
TOOL_TIMEOUT_S = 120.0  # a cantools start-up in the guest takes ~30 s
MARKER_ID = 0x5A5  # no message of the DBC: traffic of a test, not of the loop

def scenario(tmp_path: Path, cycles: int, switch: int = 4) -> str:
    return guest_scenario(tmp_path / f"vcan-{cycles}.toml", cycles, min(switch, cycles - 1))


def run_loop(out: Path, *argv: str) -> tuple[int, dict | None]:
    """`ionspark run ... --out OUT` in this process: exit status and summary.json."""
    import ionspark.cli

    t0 = time.monotonic()
    rc = ionspark.cli.main(["run", *argv, "--out", str(out), "--timeout", str(RUN_TIMEOUT_S)])
    path = out / "summary.json"
    summary = json.loads(path.read_text()) if path.exists() else None
    print(f"ionspark run {' '.join(argv)}: exit {rc} after {time.monotonic() - t0:.1f} s")
    return rc, summary


def rows_of(out: Path) -> list[dict]:
    with open(out / "cycles.csv", newline="") as f:
        return list(csv.DictReader(f))


def counters(summary: dict) -> str:
    """The node counters that tell a slow run from a lossy one (for assertion messages)."""
    keys = ("cylinder_cycles", "answer_timeouts", "step_holds", "step_timeouts",
            "spark_missing", "peers_missing", "sparks", "deadline_misses", "late_corrections",
            "estimates", "status", "rows", "incomplete_rows", "frames_sent", "frames_received",
            "send_errors", "kernel_drops", "rcvbuf_bytes", "controller_overruns")
    nodes = {role: {k: n[k] for k in keys if k in n} | {"faults": n["faults"]["by_message"]}
             for role, n in summary.get("nodes", {}).items()}
    return json.dumps({"wall_s": summary.get("wall_s"), "errors": summary.get("errors"),
                       "incomplete": summary.get("incomplete"), "nodes": nodes})


def has_net_admin() -> bool:
    """CAP_NET_ADMIN (root's, usually): SO_RCVBUFFORCE may exceed net.core.rmem_max."""
    caps = next(line for line in Path("/proc/self/status").read_text().splitlines()
                if line.startswith("CapEff:"))
    return bool(int(caps.split()[1], 16) >> 12 & 1)


def granted_rcvbuf() -> int:
    """The receive buffer the kernel grants a node here: all of
    ionspark.lab.buses.receive_buffer_size() with CAP_NET_ADMIN (root), else what
    net.core.rmem_max allows."""
    wanted = ionspark.lab.buses.receive_buffer_size()
    if has_net_admin():
        return wanted
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    rmem_default = int(Path("/proc/sys/net/core/rmem_default").read_text())
    return max(min(-(-wanted // 2), rmem_max) * 2, rmem_default)


def node_logs(out: Path) -> dict[str, str]:
    """What the nodes wrote to stderr (the tail of each), less the line each writes
    where the kernel grants a smaller receive buffer than asked for (not root, and
    net.core.rmem_max too small: natively, as a normal user)."""
    short = granted_rcvbuf() < ionspark.lab.buses.receive_buffer_size()
    logs = {}
    for p in out.glob("*.stderr"):
        lines = [line for line in p.read_text().splitlines()
                 if not (short and "net.core.rmem_max" in line)]
        if lines:
            logs[p.name] = "\n".join(lines)[-500:]
    return logs


def assert_complete(rc: int, summary: dict | None, out: Path, cycles: int) -> list[dict]:
    """The run finished, every node wrote its summary, and cycles.csv has every
    cylinder-cycle with the ECU's spark, the host's answer and the plant's truth."""
    assert summary is not None, f"no summary.json (exit {rc})"
    why = counters(summary)
    assert rc == 0 and summary["complete"], why
    assert summary["errors"] == {}, why
    assert summary["cycles"] == cycles, why
    assert sorted(summary["nodes"]) == sorted(ROLES), why
    plant = summary["nodes"]["plant"]
    assert plant["finished"] and plant["peers_missing"] == [], why
    assert plant["answer_timeouts"] == plant["spark_missing"] == plant["step_timeouts"] == 0, why
    assert summary["nodes"]["host"]["estimates"] == cycles, why
    assert summary["nodes"]["recorder"]["incomplete_rows"] == 0, why
    assert all(n["send_errors"] == 0 for n in summary["nodes"].values()), why
    # nothing lost in the kernel: every node's queue had the size asked for, and held
    assert summary["incomplete"] == {} and summary["kernel_drops"] == 0, why
    assert all(n["kernel_drops"] == 0 and n["rcvbuf_bytes"] == granted_rcvbuf()
               for n in summary["nodes"].values()), why
    logs = node_logs(out)
    assert not logs, f"a node wrote to stderr: {logs}"
    rows = rows_of(out)
    assert [int(r["cycle"]) for r in rows] == list(range(cycles))  # one cylinder, no gaps
    for r in rows:
        for key in ("rpm", "spark_advance_deg", "ppp_true_deg", "estimate_status",
                    "ecu_status", "controller_on", "deadline_miss"):
            assert r[key] != "", f"cycle {r['cycle']}: no {key}"
    return rows


def progress(out: Path) -> int:
    try:
        return int((out / "plant.progress").read_text() or 0)
    except (OSError, ValueError):
        return 0


def when_running(out: Path, cycles: int, action, timeout: float = RUN_TIMEOUT_S):
    """Run ``action()`` in a thread once the plant has published ``cycles``; the thread
    (join it) keeps any exception in ``.error``."""

    def target():
        try:
            deadline = time.monotonic() + timeout
            while progress(out) < cycles:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the plant never reached cycle {cycles}")
                time.sleep(0.05)
            action()
        except BaseException as exc:  # noqa: BLE001 - re-raised by the test
            thread.error = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.error = None
    thread.start()
    return thread


def node_processes(monkeypatch) -> dict:
    """The node processes of the next run in this process, by role, as they start
    (ionspark.lab.spawn.start_node wrapped), for a test that signals one of them."""
    procs = {}
    real_start = ionspark.lab.spawn.start_node

    def start_node(role, *args):
        procs[role] = real_start(role, *args)
        return procs[role]

    monkeypatch.setattr(ionspark.lab.supervise, "start_node", start_node)
    return procs


def socketcan_bus(channel: str, fd: bool = True):
    """A test's own bus, with the nodes' receive buffer (and drop count)."""
    from dbc.socketcan_rx import SocketcanRxBus

    return SocketcanRxBus(channel, fd=fd,
                          receive_buffer_bytes=ionspark.lab.buses.receive_buffer_size())


def cantools_cmd() -> list[str]:
    exe = shutil.which("cantools")
    return [exe] if exe else [sys.executable, "-m", "cantools"]


def need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.skip(f"{tool} not found: install can-utils (apt-get install can-utils)")
    return path


def stop_process(p: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
    if p.poll() is None:
        p.send_signal(sig)
    try:
        p.wait(timeout=TOOL_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


# ------------------------------------------------------------------------------- tests
def test_closed_loop_as_processes_on_socketcan(vcan_channel, tmp_path):
    """(a) The thesis loop, nodes as OS processes on vcan0: complete, no gaps, and the
    loop acts: once the test cell switches the controller on, the spark advances."""
    cycles, switch = 24, 4
    out = tmp_path / "out"
    rc, summary = run_loop(out, "--scenario", scenario(tmp_path, cycles, switch),
                           "--interface", "socketcan", "--channel", vcan_channel)
    rows = assert_complete(rc, summary, out, cycles)
    assert summary["bus"] == {"interface": "socketcan", "channel": vcan_channel, "fd": True,
                              "spawn": ionspark.lab.spawn.default_spawn()}
    # Same results as the virtual run: the table, the traffic, the merged summary, the figure.
    for name in ("cycles.csv", "can.log", "summary.json", "experiment.png"):
        assert (out / name).stat().st_size > 0, name
    for role in ROLES:  # ... plus each node's own summary, merged into summary.json
        assert json.loads((out / f"{role}.json").read_text())["node"] == role
    assert "control" in summary

    sa = [float(r["spark_advance_deg"]) for r in rows]
    on = [int(r["controller_on"]) for r in rows]
    assert on == [0] * switch + [1] * (cycles - switch), "ECU's ClosedLoop flag per cycle"
    assert max(sa[:switch]) - min(sa[:switch]) < 0.5  # open loop: the base map only
    assert sa[-1] > sa[switch - 1] + 5.0, f"spark did not advance: {sa}"  # PPP late -> advance
    ppp_est = [float(r["ppp_est_deg"]) for r in rows if r["ppp_est_deg"]]
    assert len(ppp_est) >= cycles // 2 and 0.0 < sum(ppp_est) / len(ppp_est) < 45.0

    # Real-time figures of a lockstep run are still measured and reported.
    assert isinstance(summary["deadline_misses"], int) and summary["deadline_misses"] >= 0
    assert summary["nodes"]["ecu"]["sparks"] == cycles
    p50, p99 = summary["host_latency_ms_p50"], summary["host_latency_ms_p99"]
    assert 0.0 < p50 <= p99
    print(f"vcan loop: {cycles} cylinder-cycles in {summary['wall_s']:.1f} s "
          f"({summary['cylinder_cycles_per_s']:.2f}/s), host latency p50 {p50:.2f} ms, "
          f"p99 {p99:.2f} ms, deadline misses {summary['deadline_misses']}")


class Wire:
    """can-utils and cantools on vcan0 for the whole module, as a user runs them:

    * ``candump -L vcan0 > candump.log`` (replayable with canplayer), and
    * ``candump vcan0 | cantools decode --single-line dbc/ionspark.dbc``, whose lines
      are collected in :attr:`decoded`.

    Started once, before the first test, because cantools takes ~30 s to start in the
    guest: it gets ready while the first run imports the project. A test delimits its
    traffic with marker frames (an ID that no message of the DBC has).
    """

    def __init__(self, channel: str, tmp: Path):
        self.channel = channel
        self.log_path = tmp / "candump.log"
        self.decoded: list[str] = []
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        # the nodes' receive buffer (-r, which the kernel doubles): cantools decodes
        # slowly, and a candump blocked on its pipe must not lose frames in the kernel
        rcvbuf = ["-r", str(ionspark.lab.buses.receive_buffer_size() // 2)]
        self.dump_log = subprocess.Popen(["candump", *rcvbuf, "-L", channel], stdout=self._log,
                                         stderr=subprocess.DEVNULL)
        self.dump = subprocess.Popen(["candump", *rcvbuf, channel], stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}  # its output line by line
        self.decode = subprocess.Popen([*cantools_cmd(), "decode", "--single-line", str(DBC)],
                                       stdin=self.dump.stdout, stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True, env=env)
        self.dump.stdout.close()  # the pipe is cantools' now
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.decode.stdout:
            self.decoded.append(line.rstrip("\n"))

    def mark(self, label: str) -> tuple[int, int]:
        """Send a marker until both tools have it: (its index in :attr:`decoded`, in the
        candump -L log's lines). Neither tool says when it is ready; this proves it."""
        import can

        data = label.encode()[:8]
        hexdata = " ".join(f"{b:02X}" for b in data)
        deadline = time.monotonic() + TOOL_TIMEOUT_S
        with socketcan_bus(self.channel) as bus:
            while True:
                live = [i for i, line in enumerate(self.decoded)
                        if f"{MARKER_ID:03X}" in line and hexdata in line]
                logged = [i for i, line in enumerate(self.log_lines())
                          if f"{MARKER_ID:03X}#{data.hex().upper()}" in line]
                if live and logged:
                    return live[0], logged[0]
                assert self.decode.poll() is None, "\n".join(self.decoded[-20:])
                assert time.monotonic() < deadline, "candump | cantools decode: no frames"
                bus.send(can.Message(arbitration_id=MARKER_ID, is_extended_id=False,
                                     data=data), timeout=1.0)
                time.sleep(0.5)

    def log_lines(self) -> list[str]:
        return self.log_path.read_text().splitlines()

    def stop(self) -> None:
        """Stop the tools (again: a no-op): decoding every frame costs the guest CPU."""
        for p in (self.dump, self.dump_log):
            stop_process(p, signal.SIGINT)
        stop_process(self.decode)  # it has its EOF by now
        self._reader.join(10.0)
        self._log.close()


@pytest.fixture(scope="module", autouse=True)
def wire(vcan_channel, tmp_path_factory):
    """The module's :class:`Wire`, or None where can-utils is missing."""
    if shutil.which("candump") is None:
        yield None
        return
    w = Wire(vcan_channel, tmp_path_factory.mktemp("wire"))
    try:
        yield w
    finally:
        w.stop()


def test_candump_captures_the_run_and_cantools_decodes_it(vcan_channel, tmp_path, monkeypatch,
                                                          wire):
    """(b) can-utils on the wire while the loop runs (the nodes take the bus from
    python-can's own configuration: CAN_INTERFACE / CAN_CHANNEL):

    * live: ``candump vcan0 | cantools decode --single-line dbc/ionspark.dbc`` decodes
      every frame of the loop, with the values the recorder tabulated;
    * logged: ``candump -L vcan0 > run.log`` holds the same frames as the recorder's
      can.log, CAN FD with BRS, and cantools' log reader decodes its ``##`` lines too.
    """
    need("candump")
    cycles = 12
    out = tmp_path / "out"
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", vcan_channel)
    try:
        live0, log0 = wire.mark("b-start")
        rc, summary = run_loop(out, "--scenario", scenario(tmp_path, cycles),
                               "--interface", "config", "--quiet", "--no-plots")
        live1, log1 = wire.mark("b-end")
    finally:
        wire.stop()  # the later tests need no more of it
    rows = assert_complete(rc, summary, out, cycles)
    assert summary["bus"]["interface"] == "socketcan"
    assert summary["bus"]["channel"] == vcan_channel

    # live decode: every message of every cycle, the values the recorder saw
    decoded = wire.decoded[live0 + 1:live1]
    names = Counter(m.group(1) for line in decoded
                    if (m := re.search(r" :: (\w+)\(", line)))
    assert names["EngineState"] == names["EcuSpark"] == names["HostCorrection"] == cycles
    assert names["PlantTruth"] == names["PlantTruthBurn"] == cycles
    assert names["IonBuffer"] == names["PressureBuffer"] == 4 * cycles  # 4 FD segments
    assert names["HeartbeatPlant"] and names["HeartbeatRecorder"]
    marker = f"Unknown frame id {MARKER_ID} (0x{MARKER_ID:x})"
    undecoded = [line for line in decoded
                 if not re.search(r" :: \w+\(", line) and not line.endswith(marker)]
    assert not undecoded, f"cantools decode did not decode: {undecoded[:5]}"
    spark = {}
    for line in decoded:
        m = re.search(r"EcuSpark\(.*?Cycle: (\d+), SparkAdvance: (-?[\d.]+) deg", line)
        if m:
            spark[int(m.group(1))] = float(m.group(2))
    assert sorted(spark) == list(range(cycles))
    for r in rows:
        assert spark[int(r["cycle"])] == pytest.approx(float(r["spark_advance_deg"]), abs=1e-3)

    # logged: the recorder's can.log and candump's -L log hold the same combustion frames
    # (heartbeats and the test cell's repeats depend on timing: some are sent before the
    # recorder listens or after it stopped)
    from cantools.database import load_file
    from cantools.logreader import Parser

    from dbc import load_contract

    contract = load_contract(False)
    combustion = {contract.message(name).frame_id for name in (
        "EngineState", "EcuSpark", "HostCorrection", "PlantTruth", "PlantTruthBurn",
        "IonBuffer", "PressureBuffer")}

    def loop_frames(lines: list[str]) -> Counter:
        frames = Counter()
        for line in lines:
            can_id, _, data = line.split()[2].partition("#")
            if int(can_id, 16) in combustion:
                fd = data.startswith("#")  # '##' and one digit of FD flags, then the data
                frames[(int(can_id, 16), data[2:] if fd else data)] += 1
        return frames

    logged = wire.log_lines()[log0 + 1:log1]
    dumped = loop_frames(logged)
    assert dumped == loop_frames((out / "can.log").read_text().splitlines())
    assert sum(dumped.values()) == 13 * cycles
    fd_lines = [line for line in logged if "##" in line]
    assert len(fd_lines) == 8 * cycles
    assert all(int(line.split("##")[1][0], 16) & 0x1 for line in fd_lines), "BRS flag"
    db = load_file(str(DBC))
    frames = [fr for _, fr in Parser(io.StringIO("\n".join(logged))).iterlines() if fr]
    decoded_log = Counter(db.get_message_by_frame_id(fr.frame_id).name for fr in frames
                          if fr.frame_id != MARKER_ID)
    assert decoded_log["IonBuffer"] == decoded_log["PressureBuffer"] == 4 * cycles
    assert decoded_log["EcuSpark"] == cycles


def test_classic_can_variant_runs_on_vcan(vcan_channel, tmp_path):
    """(c) ``--classic``: the same loop with 8-byte buffer frames (32 segments each)."""
    cycles = 10
    out = tmp_path / "out"
    rc, summary = run_loop(out, "--scenario", scenario(tmp_path, cycles), "--classic",
                           "--interface", "socketcan", "--channel", vcan_channel,
                           "--quiet", "--no-plots")
    assert_complete(rc, summary, out, cycles)
    assert summary["bus"]["fd"] is False
    from dbc import load_database

    classic = {m.name: m.frame_id for m in load_database(True).messages}
    ids = Counter()
    with open(out / "can.log") as f:
        for line in f:
            assert "##" not in line, f"CAN FD frame on a classic run: {line}"
            can_id, data = line.split()[2].split("#")
            assert len(data) <= 16
            ids[int(can_id, 16)] += 1
    assert ids[classic["IonBufferClassic"]] == ids[classic["PressureBufferClassic"]] == 32 * cycles
    assert summary["nodes"]["host"]["faults"]["total"] == 0


def test_injected_garbage_is_counted_and_crashes_nothing(vcan_channel, tmp_path, monkeypatch):
    """(d) Frames injected into the running loop, with cansend and python-can: a
    HostCorrection with a bad CRC (the ECU and the plant drop and count it), an
    unknown ID in classic CAN and in CAN FD, a short EcuSpark. The loop completes, every
    node writes its summary, and summary.json counts each fault. The nodes take the
    bus from python-can's configuration file (~/.canrc)."""
    cansend = need("cansend")
    from dbc import load_contract
    from dbc.e2e import e2e_crc

    contract = load_contract(False)
    spec = contract.e2e("HostCorrection")
    data = bytearray(bytes.fromhex("0010070000400000"))  # cylinder 1, cycle 7
    data[spec.crc_byte] = e2e_crc(spec, data) ^ 0x5A  # wrong on purpose
    host_id = contract.message("HostCorrection").frame_id
    spark_id = contract.message("EcuSpark").frame_id
    injected = [  # with cansend: only the recorder (the last node to stop) must see these
        "5A6#DEADBEEF",  # unknown ID, classic
        "1F5A5A20##1" + "11" * 24,  # unknown extended ID, CAN FD with BRS
    ]

    procs = node_processes(monkeypatch)

    def inject():
        import can

        # The plant is frozen while the frames go in, so that the loop cannot end before
        # the recorder has them all: a cansend is a process start (slow in a guest), and
        # a fast loop can be over between the two. Its socket keeps what comes meanwhile.
        os.kill(procs["plant"].pid, signal.SIGSTOP)
        try:
            # First, in one burst from python-can, what the plant must count: it is the
            # first node to stop.
            bad_crc = can.Message(arbitration_id=host_id, is_extended_id=False,
                                  data=bytes(data))
            short_spark = can.Message(arbitration_id=spark_id, is_extended_id=False,
                                      data=b"\x01\x02")  # EcuSpark of 2 bytes: bad length
            with socketcan_bus(vcan_channel) as bus:
                for msg in (bad_crc, short_spark, bad_crc):
                    bus.send(msg, timeout=1.0)
            injected_by_cycle.append(progress(out))
            for frame in injected:
                subprocess.run([cansend, vcan_channel, frame], check=True,
                               timeout=TOOL_TIMEOUT_S)
            injected_by_cycle.append(progress(out))
        finally:
            os.kill(procs["plant"].pid, signal.SIGCONT)

    home = tmp_path / "home"
    home.mkdir()
    (home / ".canrc").write_text(f"[default]\ninterface = socketcan\nchannel = {vcan_channel}\n")
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    cycles = 30
    injected_by_cycle: list[int] = []
    out = tmp_path / "out"
    injector = when_running(out, 3, inject)
    rc, summary = run_loop(out, "--scenario", scenario(tmp_path, cycles),
                           "--interface", "config", "--quiet", "--no-plots")
    injector.join(TOOL_TIMEOUT_S)
    assert injector.error is None, injector.error
    assert len(injected_by_cycle) == 2 and injected_by_cycle[0] < cycles - 1, (
        f"injection done at plant cycles {injected_by_cycle} of {cycles}: too late to count")
    assert progress(out) == 0  # the launcher cleans up after itself
    assert_complete(rc, summary, out, cycles)
    assert summary["bus"]["channel"] == vcan_channel
    faults = summary["faults"]
    ecu, plant, recorder = faults["ecu"], faults["plant"], faults["recorder"]
    assert ecu["by_message"]["HostCorrection"]["bad_crc"] == 2
    assert plant["by_message"]["HostCorrection"]["bad_crc"] == 2
    assert recorder["by_message"]["HostCorrection"]["bad_crc"] == 2
    assert recorder["by_message"]["0x5A6"]["unknown_id"] == 1
    assert recorder["by_message"]["0x1F5A5A20"]["unknown_id"] == 1
    assert plant["by_message"]["EcuSpark"]["bad_length"] == 1
    assert recorder["by_message"]["EcuSpark"]["bad_length"] == 1
    assert faults["host"]["by_message"]["EcuSpark"]["bad_length"] == 1
    assert faults["testcell"]["total"] == 0  # its kernel filters keep the garbage out


def test_sigterm_stops_every_node_and_keeps_their_summaries(vcan_channel, tmp_path):
    """SIGTERM to `ionspark run` mid-run: every node is stopped and writes its summary,
    the recorder its files; summary.json merges them and says the run is incomplete."""
    out = tmp_path / "out"
    old = signal.signal(signal.SIGTERM, lambda *_: None)  # a late signal must not kill pytest
    try:
        killer = when_running(out, 3, lambda: os.kill(os.getpid(), signal.SIGTERM))
        rc, summary = run_loop(out, "--scenario", scenario(tmp_path, 400),
                               "--interface", "socketcan", "--channel", vcan_channel,
                               "--quiet", "--no-plots")
        killer.join(TOOL_TIMEOUT_S)
    finally:
        signal.signal(signal.SIGTERM, old)
    assert killer.error is None, killer.error
    assert rc == 2 and summary is not None and not summary["complete"]
    assert summary["errors"] == {"launcher": "stopped by SIGTERM"}
    assert sorted(summary["nodes"]) == sorted(ROLES)
    assert all(not n["finished"] for n in summary["nodes"].values())
    done = summary["nodes"]["plant"]["cylinder_cycles"]
    assert 3 <= done < 400 and summary["cycles"] == done
    # The plant is stopped first and the recorder last, after reading what was queued:
    # it has a row for every cycle the plant published (stopped together, the recorder
    # could go first while the plant ran on for cycles it never saw). Only the cycle cut
    # short may lack frames.
    assert len(rows_of(out)) >= done, counters(summary)
    assert summary["kernel_drops"] == 0, counters(summary)
    assert summary["nodes"]["recorder"]["incomplete_rows"] <= 1, counters(summary)
    assert (out / "can.log").stat().st_size > 0


def test_a_recorder_that_falls_behind_counts_the_frames_the_kernel_dropped(
        vcan_channel, tmp_path, monkeypatch):
    """The recorder with room for 8 frames, frozen (SIGSTOP) for a few cycles while the
    loop runs on: the kernel drops what its queue cannot hold. The recorder counts the
    drops (kernel_drops), summary.json sums them and says the run is incomplete, and
    `ionspark run` exits 2 with one line saying so."""
    import socket

    from dbc.socketcan_rx import SKB_TRUESIZE, SO_RCVBUFFORCE

    real_open = ionspark.lab.buses.open_bus
    real_run_node = ionspark.lab.nodes.run_node
    procs = node_processes(monkeypatch)
    out = tmp_path / "out"
    thawed = tmp_path / "thawed"

    role_here: dict = {}  # the node this (forked) process runs

    def run_node(role, opts):
        role_here["role"] = role
        return real_run_node(role, opts)

    def open_bus(args, cfg=None):
        """In the forked recorder: a queue of 8 frames until the test says it is thawed
        (then the usual size again, or it may lose the plant's last heartbeat too and
        wait for the launcher's SIGTERM)."""
        bus = real_open(args, cfg)
        if role_here.get("role") != "recorder":
            return bus
        usual = bus.rcvbuf_bytes
        bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 * SKB_TRUESIZE // 2)

        def thaw():
            while not thawed.exists():
                time.sleep(0.02)
            try:
                bus.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, usual // 2)
            except PermissionError:
                bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, usual // 2)

        threading.Thread(target=thaw, daemon=True).start()
        return bus

    def freeze():
        os.kill(procs["recorder"].pid, signal.SIGSTOP)
        try:
            deadline = time.monotonic() + RUN_TIMEOUT_S
            while progress(out) < 6 and time.monotonic() < deadline:
                time.sleep(0.05)  # 3 cycles: ~40 frames for a queue of 8
        finally:
            os.kill(procs["recorder"].pid, signal.SIGCONT)
            thawed.touch()

    monkeypatch.setattr(ionspark.lab.nodes, "open_bus", open_bus)
    monkeypatch.setattr(ionspark.lab.nodes, "run_node", run_node)
    cycles = 10
    freezer = when_running(out, 3, freeze)
    rc, summary = run_loop(out, "--scenario", scenario(tmp_path, cycles), "--interface",
                           "socketcan", "--channel", vcan_channel, "--quiet", "--no-plots")
    freezer.join(TOOL_TIMEOUT_S)
    assert freezer.error is None, freezer.error
    assert summary is not None and rc == 2, counters(summary)
    nodes = summary["nodes"]
    assert nodes["plant"]["finished"] and summary["errors"] == {}, counters(summary)
    drops = nodes["recorder"]["kernel_drops"]
    assert drops > 0 and summary["kernel_drops"] == drops  # the other nodes lost nothing
    assert not summary["complete"]
    assert summary["incomplete"]["recorder"].startswith(
        f"recorder lost {drops} frame{'s' if drops > 1 else ''} in the kernel's receive queue")
    # what it lost is what cycles.csv lacks: whole cycles went while it was frozen
    assert "cycles.csv" in summary["incomplete"]["recorder"], counters(summary)
    # it read or lost no more than the others sent (the rest: before it listened, after)
    sent = sum(n["frames_sent"] for role, n in nodes.items() if role != "recorder")
    assert nodes["recorder"]["frames_received"] + drops <= sent, counters(summary)


@pytest.mark.parametrize("classic", [False, True], ids=["fd", "classic"])
def test_the_recorder_keeps_every_frame_at_four_cylinders_and_6000_rpm(vcan_channel,
                                                                      tmp_path, classic):
    """Real time, 4 cylinders at 6000 rpm (200 combustions/s; classic CAN carries 72
    frames each): the busiest schedule a run of the shipped engine has. In a one-CPU guest
    the nodes cannot keep up with the crank (misses and overruns, counted), but no frame is
    lost below them: the recorder logs every frame every other node sent, the kernel
    drops nothing, and every cylinder-cycle the plant ran has its row."""
    path = guest_scenario(tmp_path / "busy.toml", 40, 4, pace="realtime", rpm=6000.0)
    out = tmp_path / "out"
    argv = ["--scenario", str(path), "--cylinders", "4", "--interface", "socketcan",
            "--channel", vcan_channel, "--quiet", "--no-plots"]
    rc, summary = run_loop(out, *argv, *(["--classic"] if classic else []))
    assert summary is not None, f"no summary.json (exit {rc})"
    nodes = summary["nodes"]
    assert nodes["plant"]["finished"] and summary["errors"] == {}, counters(summary)
    assert summary["kernel_drops"] == 0, counters(summary)
    assert all(n["kernel_drops"] == 0 for n in nodes.values()), counters(summary)
    assert summary["cycles"] == 160 and len(rows_of(out)) == 160
    # every frame of every combustion the plant published is in can.log
    import can

    from dbc import load_contract

    contract = load_contract(classic)
    per_cycle = {"EngineState": 1, "PlantTruth": 1, "PlantTruthBurn": 1}
    for b in contract.buffers:
        per_cycle[b.name] = b.n_segments
        if b.check.message is not None:
            per_cycle[b.check.message.name] = 1
    ids = {contract.message(name).frame_id: name for name in per_cycle}
    logged = Counter(ids[m.arbitration_id] for m in can.LogReader(str(out / "can.log"))
                     if m.arbitration_id in ids and not m.is_extended_id)
    assert logged == {name: n * 160 for name, n in per_cycle.items()}, (logged, counters(summary))
    print(f"4 x 6000 rpm {'classic' if classic else 'FD'}: {sum(logged.values())} plant frames, "
          f"all logged; {summary['deadline_misses']} deadline misses, "
          f"{nodes['plant'].get('realtime_overruns')} overruns")


def test_an_interface_that_cannot_carry_the_run_is_one_line_and_exit_2(
        vcan_channel, tmp_path, capfd, monkeypatch):
    """No such interface, python-can's configuration naming none, an interface that is
    down or whose MTU cannot carry CAN FD: one line on stderr, exit 2, no node started."""
    import ionspark.cli

    def error_of(*argv: str) -> str:
        capfd.readouterr()
        rc = ionspark.cli.main(["run", "--cycles", "3", "--quiet", "--out", str(tmp_path / "o"),
                            *argv])
        err = capfd.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1, err
        assert err[0].startswith("ionspark run: error: "), err
        assert not (tmp_path / "o" / "plant.json").exists()
        return err[0]

    msg = error_of("--interface", "socketcan", "--channel", "vcan9")
    assert "cannot open CAN interface 'socketcan' channel 'vcan9'" in msg
    assert "ip link add dev vcan9 type vcan" in msg
    if not Path("/etc/can.conf").exists():
        monkeypatch.setenv("HOME", str(tmp_path))
        monkeypatch.delenv("CAN_INTERFACE", raising=False)
        monkeypatch.delenv("CAN_CHANNEL", raising=False)
        assert "CAN_INTERFACE" in error_of("--interface", "config")
    if os.geteuid() == 0 and shutil.which("ip"):  # in the guest: a classic-only vcan
        name = "vcan-ionspark"
        subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"], check=True)
        try:
            msg = error_of("--interface", "socketcan", "--channel", name)
            assert f"{name} is down" in msg
            subprocess.run(["ip", "link", "set", name, "mtu", "16", "up"], check=True)
            msg = error_of("--interface", "socketcan", "--channel", name)
            assert "MTU 16, CAN FD needs 72" in msg and "--classic" in msg
        finally:
            subprocess.run(["ip", "link", "del", name], check=False)


def test_nodes_as_threads_share_one_connection(vcan_channel, tmp_path):
    """``--spawn threads`` (the default on adapters that one process at a time can
    open: slcan, gs_usb, PCAN): the nodes run in one process on one bus connection
    through a gateway. Their frames are on vcan0 for everyone, and a frame from vcan0
    reaches them."""
    import can

    from dbc import load_contract

    contract = load_contract(False)
    spark_id = contract.message("EcuSpark").frame_id
    cycles = 16
    out = tmp_path / "out"
    seen = Counter()
    injected = []
    stop = threading.Event()

    listener_bus = []

    def listen():
        # This thread shares the interpreter with the nodes and may lag behind them: it
        # keeps injecting (every 0.2 s, once it has seen the loop) until the run is over.
        with socketcan_bus(vcan_channel) as bus:
            listener_bus.append(bus)
            next_at = 0.0
            while True:
                msg = bus.recv(timeout=0.05)
                if msg is None and stop.is_set():
                    return  # the run is over and its frames are all read
                if msg is not None:
                    seen[msg.arbitration_id] += 1
                if seen and not stop.is_set() and time.monotonic() >= next_at:
                    bus.send(can.Message(arbitration_id=0x5A6, is_extended_id=False,
                                         data=len(injected).to_bytes(2, "big")), timeout=1.0)
                    injected.append(time.monotonic())
                    next_at = injected[-1] + 0.2

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    try:
        rc, summary = run_loop(out, "--scenario", scenario(tmp_path, cycles), "--spawn",
                               "threads", "--interface", "socketcan", "--channel",
                               vcan_channel, "--quiet", "--no-plots")
    finally:
        stop.set()
        listener.join(10.0)
    assert rc == 0 and summary["complete"], counters(summary)
    assert summary["bus"]["spawn"] == "threads"
    gateway = summary["gateway"]
    assert gateway["kernel_drops"] == 0 and gateway["rcvbuf_bytes"] == granted_rcvbuf()
    assert listener_bus[0].kernel_drops == 0  # it saw every frame the gateway sent
    assert summary["kernel_drops"] == 0
    assert gateway["echoes_dropped"] == 0  # SocketCAN gives no sender its own frames
    assert gateway["to_bus"] == sum(seen.values()) and gateway["send_errors"] == 0
    assert 1 <= gateway["from_bus"] <= len(injected), (gateway, len(injected))
    heard = summary["faults"]["recorder"]["by_message"]["0x5A6"]["unknown_id"]
    assert 1 <= heard <= gateway["from_bus"]  # the last may come after the recorder stopped
    assert seen[spark_id] == cycles
    assert seen[contract.message("IonBuffer").frame_id] == 4 * cycles
    assert [int(r["cycle"]) for r in rows_of(out)] == list(range(cycles))


def test_nodes_started_as_ionspark_commands(vcan_channel, tmp_path, interpreter_start_s):
    """``--spawn exec``: each node runs as the ``ionspark <node> ...`` command, as it would on
    separate machines. Skipped where interpreters start slowly (an emulated CPU: each of
    the five would take a minute to import numpy, scipy, numba and cantools)."""
    start_s = interpreter_start_s
    if start_s > 0.5:
        pytest.skip(f"a bare interpreter takes {start_s:.1f} s to start here (an emulated "
                    "CPU?): five nodes importing the project would take minutes")
    cycles = 8
    out = tmp_path / "out"
    rc, summary = run_loop(out, "--scenario", scenario(tmp_path, cycles), "--spawn", "exec",
                           "--interface", "socketcan", "--channel", vcan_channel,
                           "--quiet", "--no-plots")
    assert_complete(rc, summary, out, cycles)
    assert summary["bus"]["spawn"] == "exec"
    assert summary["nodes"]["host"]["faults"]["total"] == 0

"""Frames lost on the way in are counted and make a run incomplete (no SocketCAN needed).

The SocketCAN side itself (a sized receive buffer, the kernel's drop count) is tested on
a real vcan0 in tests/test_socketcan_rx_vcan.py; here: the buffer's size as derived from
the DBC, the parsing of recvmsg's control messages, the node runner's counters and drain,
the launcher's stop order, and how summary.json and `ionspark run` report losses.
"""

from __future__ import annotations

import itertools
import json
import math
import signal
import socket
import struct
import subprocess
from types import SimpleNamespace

import can
import pytest

import ionspark.lab.buses
from dbc import bus_load, load_contract
from dbc.runtime import (
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_RX_OVERFLOW,
    NodeRunner,
    SharedFrameVirtualBus,
    is_controller_overrun,
)
from dbc.socketcan_rx import (
    SKB_TRUESIZE,
    SO_RXQ_OVFL,
    STALL_S,
    burst_frames_per_s,
    parse_ancillary,
    receive_buffer_bytes,
)
from plant.params import LIMITS

SO_TIMESTAMPNS = 35
_names = (f"test-losses-{i}" for i in itertools.count())


# ------------------------------------------------------------------ the buffer's size
def test_the_receive_buffer_holds_the_busiest_schedule_of_the_dbc_for_the_stall():
    cylinders = load_contract(True).message("EngineState").get_signal_by_name("Cylinder")
    assert cylinders.maximum == 8  # what the DBC can number, not the 4 the plant simulates
    fps = bus_load(LIMITS.rpm_max, 8, classic=True)["frames_per_s"]
    assert burst_frames_per_s(LIMITS.rpm_max) == fps
    # the busiest: fewer cylinders, a lower speed or CAN FD are all lighter
    for rpm, cyl, classic in ((LIMITS.rpm_max, 4, True), (LIMITS.rpm_max, 8, False),
                              (LIMITS.rpm_max / 2, 8, True)):
        assert bus_load(rpm, cyl, classic=classic)["frames_per_s"] < fps
    wanted = receive_buffer_bytes(LIMITS.rpm_max)
    assert wanted == math.ceil(fps * STALL_S) * SKB_TRUESIZE
    assert wanted == ionspark.lab.buses.receive_buffer_size()
    assert wanted // SKB_TRUESIZE > 50 * 278  # the kernel's default holds 278 frames
    assert receive_buffer_bytes(LIMITS.rpm_max, stall_s=0.25) < wanted


def test_recvmsg_control_messages_give_the_timestamp_and_the_drop_count():
    stamp = (socket.SOL_SOCKET, SO_TIMESTAMPNS, struct.pack("@ll", 12, 345))
    drops = (socket.SOL_SOCKET, SO_RXQ_OVFL, struct.pack("@I", 68))
    assert parse_ancillary([stamp]) == (stamp, None)  # nothing dropped: no count sent
    assert parse_ancillary([stamp, drops]) == (stamp, 68)
    assert parse_ancillary([drops, stamp]) == (stamp, 68)
    assert parse_ancillary([(socket.SOL_IP, SO_RXQ_OVFL, b"\0\0\0\1"), stamp]) == (stamp, None)
    assert parse_ancillary([]) == (None, None)


def test_a_short_receive_buffer_is_one_line_saying_how_to_raise_it():
    short = SimpleNamespace(channel="vcan0", rcvbuf_wanted=12_933_888, rcvbuf_bytes=425_984,
                            rmem_max_needed=6_466_944)
    line = ionspark.lab.buses.rcvbuf_warning(short)
    assert "\n" not in line and "vcan0" in line and "425984 bytes (555 frames)" in line
    assert "sudo sysctl -w net.core.rmem_max=6466944" in line
    assert ionspark.lab.buses.rcvbuf_warning(
        SimpleNamespace(channel="vcan0", rcvbuf_wanted=100, rcvbuf_bytes=100)) is None
    assert ionspark.lab.buses.rcvbuf_warning(can.Bus(interface="virtual")) is None


# ------------------------------------------------------------------ the node runner
class Listener:
    """A node that records what it is given and stops after ``n`` frames."""

    name = "listener"

    def __init__(self, n: int = 10**9, drain_on_stop: bool = False):
        self.n, self.got, self.drain_on_stop = n, [], drain_on_stop

    def start(self, now):
        return []

    def on_frame(self, msg, now):
        self.got.append(msg)
        return [can.Message(arbitration_id=0x123, data=b"\x01")]  # never sent once stopped

    def on_timer(self, now):
        return []

    def next_timer(self):
        return None

    @property
    def finished(self):
        return len(self.got) >= self.n

    def summary(self):
        return {"node": self.name}


def _overrun(flags: int) -> can.Message:
    return can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, is_extended_id=False,
                       data=bytes([0, flags, 0, 0, 0, 0, 0, 0]))


def test_error_frames_reporting_a_controller_overflow_are_counted():
    assert is_controller_overrun(_overrun(CAN_ERR_CRTL_RX_OVERFLOW))
    assert is_controller_overrun(_overrun(0x02))  # TX overflow
    assert not is_controller_overrun(_overrun(0x04))  # RX warning level: nothing lost
    assert not is_controller_overrun(can.Message(arbitration_id=0x004, data=b"\x00\x01"))
    channel = next(_names)
    tx = SharedFrameVirtualBus(channel=channel)
    rx = SharedFrameVirtualBus(channel=channel)
    try:
        for msg in (_overrun(1), can.Message(arbitration_id=0x100), _overrun(4), _overrun(3)):
            tx.send(msg)
        runner = NodeRunner(Listener(4), rx)
        runner.run()
        s = runner.summary()
        assert s["controller_overruns"] == 2 and s["frames_received"] == 4
        # the virtual bus has no kernel queue: nothing to drop, nothing to report
        assert s["kernel_drops"] is None and s["rcvbuf_bytes"] is None
    finally:
        tx.shutdown()
        rx.shutdown()


@pytest.mark.parametrize("drain", [True, False])
def test_a_listener_stopped_still_gets_the_frames_already_queued(drain):
    channel = next(_names)
    tx = SharedFrameVirtualBus(channel=channel)
    rx = SharedFrameVirtualBus(channel=channel)
    for i in range(5):
        tx.send(can.Message(arbitration_id=0x200 + i))
    other = SharedFrameVirtualBus(channel=channel)  # would hear what the node answers
    try:
        node = Listener(drain_on_stop=drain)
        runner = NodeRunner(node, rx)
        runner.stop.set()  # SIGTERM before it read anything
        runner.run()
        assert [m.arbitration_id for m in node.got] == ([0x200 + i for i in range(5)]
                                                        if drain else [])
        assert runner.frames_received == len(node.got)
        assert runner.frames_sent == 0 and other.recv(timeout=0.0) is None  # answers dropped
    finally:
        for b in (tx, rx, other):
            b.shutdown()


def test_the_recorder_is_the_node_that_drains():
    from ionspark.recorder import RecorderNode
    from plant.node import PlantNode

    assert RecorderNode.drain_on_stop and not PlantNode.drain_on_stop


# ------------------------------------------------------------------ the launcher
class FakeProc:
    """The part of Popen that _stop_all uses; exits one poll after its SIGTERM."""

    def __init__(self, role: str, log: list):
        self.role, self.log, self.code, self.term = role, log, None, False

    def poll(self):
        if self.term and self.code is None:
            self.code = 0
            self.log.append(("exited", self.role))
        return self.code

    def send_signal(self, sig):
        assert sig == signal.SIGTERM
        self.log.append(("term", self.role))
        self.term = True

    def wait(self, timeout=None):
        if self.poll() is None:
            raise subprocess.TimeoutExpired(self.role, timeout)
        return self.code

    def kill(self):
        self.code = -9


def test_nodes_stop_plant_first_and_recorder_last_each_group_waited_for():
    log: list = []
    procs = {r: FakeProc(r, log) for r in ionspark.lab.options.ROLES}  # start order
    ionspark.lab.supervise._stop_all(procs)
    assert sorted(r for g in ionspark.lab.supervise.STOP_ORDER for r in g) == sorted(
        ionspark.lab.options.ROLES)
    assert log[:2] == [("term", "plant"), ("exited", "plant")]
    assert log[-2:] == [("term", "recorder"), ("exited", "recorder")]
    middle = log[2:-2]
    assert [e for e in middle if e[0] == "term"] == [("term", r) for r in ("ecu", "host",
                                                                           "testcell")]
    assert len(middle) == 6


SC = SimpleNamespace(name="t", pace="lockstep", cycles=24)


def _nodes(**changes) -> dict:
    nodes = {r: {"node": r, "faults": {}, "kernel_drops": 0, "rcvbuf_bytes": 12_933_888,
                 "controller_overruns": 0} for r in ionspark.lab.options.ROLES}
    nodes["plant"]["cylinder_cycles"] = 24
    nodes["recorder"].update(rows=24, incomplete_rows=0)
    for key, value in changes.items():
        role, field = key.split("__")
        nodes[role][field] = value
    return nodes


def test_a_run_without_losses_is_complete():
    s = ionspark.lab.summary.summarise(SC, _nodes(), 1.0, {}, True)
    assert s["complete"] and s["incomplete"] == {}
    assert s["kernel_drops"] == 0 and s["controller_overruns"] == 0
    virtual = _nodes()
    for n in virtual.values():
        n.update(kernel_drops=None, rcvbuf_bytes=None)
    s = ionspark.lab.summary.summarise(SC, virtual, 1.0, {}, True)
    assert s["complete"] and s["kernel_drops"] is None


def test_kernel_drops_make_a_run_incomplete_and_say_where():
    s = ionspark.lab.summary.summarise(SC, _nodes(recorder__kernel_drops=68, host__kernel_drops=2,
                                             recorder__incomplete_rows=5), 1.0, {}, True)
    assert not s["complete"] and s["kernel_drops"] == 70
    rec = s["incomplete"]["recorder"]
    assert rec.startswith("recorder lost 68 frames in the kernel's receive queue (receive "
                          "buffer 12933888 bytes, 16841 frames")
    assert "cycles.csv has 5 incomplete rows" in rec
    assert s["incomplete"]["host"].startswith("host lost 2 frames")
    small = ionspark.lab.summary.summarise(
        SC, _nodes(ecu__kernel_drops=1, ecu__rcvbuf_bytes=425_984),
        1.0, {}, True)
    assert "425984 bytes of the 12933888 wanted" in small["incomplete"]["ecu"]
    assert "net.core.rmem_max=6466944" in small["incomplete"]["ecu"]


def test_missing_rows_overruns_and_the_gateways_drops_make_a_run_incomplete():
    s = ionspark.lab.summary.summarise(SC, _nodes(recorder__rows=20), 1.0, {}, True)
    assert s["incomplete"] == {
        "recorder": "recorder: cycles.csv has 20 rows for the plant's 24 cylinder-cycles"}
    s = ionspark.lab.summary.summarise(SC, _nodes(ecu__controller_overruns=1), 1.0, {}, True)
    assert not s["complete"] and s["controller_overruns"] == 1
    assert "1 overrun" in s["incomplete"]["ecu"]
    virtual = _nodes()
    for n in virtual.values():
        n.update(kernel_drops=None, rcvbuf_bytes=None)
    s = ionspark.lab.summary.summarise(SC, virtual, 1.0, {}, True,
                                  gateway={"kernel_drops": 3, "rcvbuf_bytes": 12_933_888})
    assert not s["complete"] and s["kernel_drops"] == 3
    assert s["incomplete"]["gateway"].startswith("gateway lost 3 frames")


def test_ionspark_run_says_why_a_run_is_incomplete_in_one_line_and_exits_2(
        tmp_path, monkeypatch, capsys):
    import ionspark.cli

    def lossy_run(sc, *args, **kwargs):
        return ionspark.lab.summary.summarise(sc, _nodes(recorder__kernel_drops=68,
                                                    plant__cylinder_cycles=0,
                                                    recorder__rows=0), 1.0, {}, True)

    monkeypatch.setattr(ionspark.lab.experiment, "run_threads", lossy_run)
    rc = ionspark.cli.main(["run", "--cycles", "3", "--quiet", "--no-plots", "--out",
                        str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("ionspark run: error: run incomplete (recorder lost 68 frames in "
                             "the kernel's receive queue"), err
    assert json.loads((tmp_path / "summary.json").read_text())["complete"] is False

"""The XCP-on-CAN slave core (dbc.xcp) and the A2L generator (ionspark.xcp.a2l): the
slave alone, command by command; the A2L read by a third-party parser (pya2ldb); and
pyxcp, a real XCP master, against the slave served on python-can's virtual bus."""

import contextlib
import math
import queue
import re
import struct
import threading
import time

import can
import pytest

from dbc.contract import load_contract
from dbc.runtime import NodeRunner, start_thread
from dbc.xcp.can_slave import XCP_CAN_IDS, XcpCanSlave, xcp_packet_limits
from dbc.xcp.daq import TIME_EVENT_MS, engine_event_channels
from dbc.xcp.memory import XcpMemoryMap, XcpVariable
from dbc.xcp.protocol import XcpCmd, XcpErr, XcpResource
from dbc.xcp.seedkey import BENCH_SECRET, pyxcp_seed_n_key, xcp_key
from dbc.xcp.slave import ID_ADDRESS, XcpSlave

GAIN, PPP_REF, TICK, ANGLE, FLAGS = 0x1000, 0x1004, 0x2000, 0x2004, 0x2008
TIME_EVENT = 4  # engine_event_channels(4): combustion of cylinders 1..4, then 10 ms


class Demo:
    """A demo node's state behind a memory map: two calibrations, three measurements."""

    def __init__(self):
        self.gain, self.ppp_ref, self.tick = 0.1, 17.0, 0

    def memory(self) -> XcpMemoryMap:
        def setter(name):
            return lambda v: setattr(self, name, v)
        return XcpMemoryMap([
            XcpVariable("gain", GAIN, "FLOAT32_IEEE", "-", 0.0, 1.0, "calibration",
                        lambda: self.gain, setter("gain"), "PI-like law gain C"),
            XcpVariable("ppp_ref", PPP_REF, "FLOAT32_IEEE", "deg", -10.0, 60.0,
                        "calibration", lambda: self.ppp_ref, setter("ppp_ref")),
            XcpVariable("tick", TICK, "ULONG", "cycles", 0, 2**32 - 1, "measurement",
                        lambda: self.tick),
            XcpVariable("angle", ANGLE, "FLOAT32_IEEE", "deg", -1e6, 1e6, "measurement",
                        lambda: self.tick * 0.5),
            XcpVariable("flags", FLAGS, "UBYTE", "-", 0, 255, "measurement",
                        lambda: self.tick % 256),
        ])


def _slave(demo=None, fd=False, seeds=None):
    demo = demo or Demo()
    cto, dto = xcp_packet_limits(fd)
    kw = {} if seeds is None else {"seed_source": lambda n: next(seeds)}
    return XcpSlave(demo.memory(), "ionspark_demo", engine_event_channels(4),
                    max_cto=cto, max_dto=dto, **kw), demo


def _connected(**kw):
    slave, demo = _slave(**kw)
    assert slave.on_command(bytes([XcpCmd.CONNECT, 0]))[0] == 0xFF
    return slave, demo


def _unlock(slave):
    res = slave.on_command(bytes([XcpCmd.GET_SEED, 0, XcpResource.CAL_PAG]))
    seed = res[2:2 + res[1]]
    key = xcp_key(seed, XcpResource.CAL_PAG)
    return slave.on_command(bytes([XcpCmd.UNLOCK, len(key)]) + key)


def _mta(address):
    return struct.pack("<BBBBI", XcpCmd.SET_MTA, 0, 0, 0, address)


def _short_upload(n, address):
    return struct.pack("<BBBBI", XcpCmd.SHORT_UPLOAD, n, 0, 0, address)


def _err(code):
    return bytes([0xFE, code])


# -- the slave alone ----------------------------------------------------------------------

def test_silent_until_connect_and_connect_layout():
    slave, _ = _slave()
    assert slave.on_command(bytes([XcpCmd.GET_STATUS])) == b""
    res = slave.on_command(bytes([XcpCmd.CONNECT, 0]))
    # PID, RESOURCE (CAL/PAG | DAQ), COMM_MODE_BASIC (Intel, byte, OPTIONAL), MAX_CTO,
    # MAX_DTO (WORD), protocol and transport versions
    assert res == bytes([0xFF, 0x05, 0x80, 8, 8, 0, 1, 1])
    assert slave.on_command(bytes([XcpCmd.DISCONNECT])) == b"\xff"
    assert slave.on_command(bytes([XcpCmd.GET_STATUS])) == b""


def test_status_comm_mode_daq_processor_synch_and_unknown():
    slave, _ = _connected()
    assert slave.on_command(bytes([XcpCmd.GET_STATUS])) == bytes([0xFF, 0, 0x01, 0, 0, 0])
    info = slave.on_command(bytes([XcpCmd.GET_COMM_MODE_INFO]))
    assert len(info) == 8 and info[0] == 0xFF and info[2] == 0  # no optional mode
    res = slave.on_command(bytes([XcpCmd.GET_DAQ_PROCESSOR_INFO]))
    assert res[0] == 0xFF and res[1] & 0x01  # dynamic DAQ
    assert struct.unpack_from("<HHBB", res, 2) == (16, 5, 0, 0)  # 5 events, absolute PIDs
    # byte granularity, 7-byte entries, no STIM, no timestamps
    assert slave.on_command(bytes([XcpCmd.GET_DAQ_RESOLUTION_INFO])) == bytes(
        [0xFF, 1, 7, 1, 0, 0, 0, 0])
    assert slave.on_command(bytes([XcpCmd.SYNCH])) == _err(XcpErr.ERR_CMD_SYNCH)
    assert slave.on_command(bytes([0xC0])) == _err(XcpErr.ERR_CMD_UNKNOWN)
    assert slave.on_command(bytes([XcpCmd.SET_MTA, 0])) == _err(XcpErr.ERR_CMD_SYNTAX)


def test_get_id_is_uploaded_from_the_mta():
    slave, _ = _connected()
    res = slave.on_command(bytes([XcpCmd.GET_ID, 1]))
    assert res[:4] == bytes([0xFF, 0, 0, 0])
    length = struct.unpack_from("<I", res, 4)[0]
    assert length == len("ionspark_demo") and slave.mta == ID_ADDRESS
    text = b""
    while len(text) < length:
        text += slave.on_command(bytes([XcpCmd.UPLOAD, min(7, length - len(text))]))[1:]
    assert text == b"ionspark_demo"


def test_short_upload_of_a_float_and_a_download_upload_round_trip():
    slave, demo = _connected()
    res = slave.on_command(_short_upload(4, GAIN))
    assert res[0] == 0xFF and struct.unpack("<f", res[1:])[0] == pytest.approx(0.1)
    assert _unlock(slave) == bytes([0xFF, 0])  # nothing protected any more
    # one DOWNLOAD writing two variables, then UPLOAD from the same MTA
    assert slave.on_command(_mta(GAIN)) == b"\xff"
    res = slave.on_command(bytes([XcpCmd.DOWNLOAD, 6]) + struct.pack("<f", 0.3)
                           + struct.pack("<f", 20.0)[:2])
    assert res == _err(XcpErr.ERR_ACCESS_DENIED)  # cuts ppp_ref in half: nothing written
    assert demo.gain == 0.1
    assert slave.on_command(bytes([XcpCmd.DOWNLOAD, 4]) + struct.pack("<f", 0.3)) == b"\xff"
    assert slave.mta == GAIN + 4
    assert slave.on_command(bytes([XcpCmd.DOWNLOAD, 4]) + struct.pack("<f", 20.0)) == b"\xff"
    assert demo.gain == pytest.approx(0.3) and demo.ppp_ref == 20.0
    slave.on_command(_mta(GAIN + 2))
    res = slave.on_command(bytes([XcpCmd.UPLOAD, 7]))
    assert res == _err(XcpErr.ERR_ACCESS_DENIED)  # 0x1008: a hole after ppp_ref
    slave.on_command(_mta(GAIN))
    res = slave.on_command(bytes([XcpCmd.UPLOAD, 6]))
    assert struct.unpack_from("<f", res, 1)[0] == pytest.approx(0.3)
    assert res[5:7] == struct.pack("<f", 20.0)[:2]
    assert slave.on_command(bytes([XcpCmd.UPLOAD, 8])) == _err(XcpErr.ERR_OUT_OF_RANGE)


def test_a_download_is_refused_locked_out_of_range_or_write_protected():
    slave, demo = _connected()
    slave.on_command(_mta(GAIN))
    res = slave.on_command(bytes([XcpCmd.DOWNLOAD, 4]) + struct.pack("<f", 0.2))
    assert res == _err(XcpErr.ERR_ACCESS_LOCKED) and demo.gain == 0.1
    _unlock(slave)
    for bad in (1.5, -0.1, math.nan, math.inf):
        slave.on_command(_mta(GAIN))
        res = slave.on_command(bytes([XcpCmd.DOWNLOAD, 4]) + struct.pack("<f", bad))
        assert res == _err(XcpErr.ERR_OUT_OF_RANGE) and demo.gain == 0.1
    assert slave.mta == GAIN  # a refused download does not move the MTA
    slave.on_command(_mta(TICK))
    res = slave.on_command(bytes([XcpCmd.DOWNLOAD, 4]) + struct.pack("<I", 7))
    assert res == _err(XcpErr.ERR_WRITE_PROTECTED) and demo.tick == 0


def test_seed_and_key():
    seeds = iter([b"\x01\x02\x03\x04", b"\x05\x06\x07\x08", b"\x09\x0a\x0b\x0c"])
    slave, _ = _connected(seeds=seeds)
    # UNLOCK with no seed asked for
    assert slave.on_command(bytes([XcpCmd.UNLOCK, 4, 0, 0, 0, 0])) == _err(XcpErr.ERR_SEQUENCE)
    # measurement and DAQ are open: no seed
    assert slave.on_command(bytes([XcpCmd.GET_SEED, 0, XcpResource.DAQ])) == bytes([0xFF, 0])
    assert (slave.on_command(bytes([XcpCmd.GET_SEED, 0, 0x03]))
            == _err(XcpErr.ERR_OUT_OF_RANGE))
    res = slave.on_command(bytes([XcpCmd.GET_SEED, 0, XcpResource.CAL_PAG]))
    assert res == bytes([0xFF, 4, 1, 2, 3, 4])
    # a wrong key: ERR_ACCESS_LOCKED, and the session ends
    assert slave.on_command(bytes([XcpCmd.UNLOCK, 4, 0, 0, 0, 0])) == _err(
        XcpErr.ERR_ACCESS_LOCKED)
    assert not slave.connected and slave.on_command(bytes([XcpCmd.GET_STATUS])) == b""
    slave.on_command(bytes([XcpCmd.CONNECT, 0]))
    res = slave.on_command(bytes([XcpCmd.GET_SEED, 0, XcpResource.CAL_PAG]))
    key = xcp_key(res[2:6], XcpResource.CAL_PAG)
    assert key == pyxcp_seed_n_key(XcpResource.CAL_PAG, res[2:6]) and len(key) == 4
    assert key != xcp_key(res[2:6], XcpResource.CAL_PAG, BENCH_SECRET + b"x")
    assert slave.on_command(bytes([XcpCmd.UNLOCK, 4]) + key) == bytes([0xFF, 0])
    assert slave.on_command(bytes([XcpCmd.GET_SEED, 0, XcpResource.CAL_PAG])) == bytes(
        [0xFF, 0])  # unlocked: nothing to ask for
    # a new session locks again; the default seeds are random, one per request
    random_slave, _ = _connected()
    two = {random_slave.on_command(bytes([XcpCmd.GET_SEED, 0, 1]))[2:] for _ in range(2)}
    assert len(two) == 2


def _cmd(slave, *fields, fmt):
    return slave.on_command(struct.pack(fmt, *fields))


def _alloc(slave, odt_sizes):
    """FREE_DAQ, ALLOC_DAQ 1, ALLOC_ODT len(odt_sizes), ALLOC_ODT_ENTRY per ODT."""
    ok = b"\xff"
    assert slave.on_command(bytes([XcpCmd.FREE_DAQ])) == ok
    assert _cmd(slave, XcpCmd.ALLOC_DAQ, 0, 1, fmt="<BBH") == ok
    assert _cmd(slave, XcpCmd.ALLOC_ODT, 0, 0, len(odt_sizes), fmt="<BBHB") == ok
    for k, n in enumerate(odt_sizes):
        assert _cmd(slave, XcpCmd.ALLOC_ODT_ENTRY, 0, 0, k, n, fmt="<BBHBB") == ok


def _write_daq(slave, size, address):
    return _cmd(slave, XcpCmd.WRITE_DAQ, 0xFF, size, 0, address, fmt="<BBBBI")


def test_daq_sequence_and_configuration_errors():
    slave, _ = _connected()
    seq = _err(XcpErr.ERR_SEQUENCE)
    assert _cmd(slave, XcpCmd.ALLOC_ODT, 0, 0, 1, fmt="<BBHB") == seq  # before ALLOC_DAQ
    assert _cmd(slave, XcpCmd.ALLOC_ODT_ENTRY, 0, 0, 0, 1, fmt="<BBHBB") == seq
    assert _write_daq(slave, 4, TICK) == seq  # no DAQ pointer
    _alloc(slave, [2])
    assert _cmd(slave, XcpCmd.ALLOC_DAQ, 0, 1, fmt="<BBH") == seq  # after ALLOC_ODT
    assert _cmd(slave, XcpCmd.ALLOC_ODT, 0, 0, 1, fmt="<BBHB") == seq  # after ODT_ENTRY
    assert _cmd(slave, XcpCmd.SET_DAQ_PTR, 0, 0, 0, 2, fmt="<BBHBB") == _err(
        XcpErr.ERR_OUT_OF_RANGE)
    assert _cmd(slave, XcpCmd.SET_DAQ_PTR, 0, 0, 0, 0, fmt="<BBHBB") == b"\xff"
    assert _write_daq(slave, 4, 0x3000) == _err(XcpErr.ERR_ACCESS_DENIED)  # unmapped
    assert _write_daq(slave, 4, TICK) == b"\xff"
    assert _write_daq(slave, 4, ANGLE) == _err(XcpErr.ERR_DAQ_CONFIG)  # 8 > MAX_DTO - 1
    assert _write_daq(slave, 1, FLAGS) == b"\xff"
    assert _write_daq(slave, 1, FLAGS) == _err(XcpErr.ERR_OUT_OF_RANGE)  # past the ODT
    # no event bound yet; then modes the slave does not do
    assert _cmd(slave, XcpCmd.START_STOP_DAQ_LIST, 1, 0, fmt="<BBH") == _err(
        XcpErr.ERR_DAQ_CONFIG)
    for mode in (0x02, 0x10, 0x20):  # STIM, TIMESTAMP, PID_OFF
        assert _cmd(slave, XcpCmd.SET_DAQ_LIST_MODE, mode, 0, TIME_EVENT, 1, 0,
                    fmt="<BBHHBB") == _err(XcpErr.ERR_MODE_NOT_VALID)
    assert _cmd(slave, XcpCmd.SET_DAQ_LIST_MODE, 0, 0, 9, 1, 0, fmt="<BBHHBB") == _err(
        XcpErr.ERR_OUT_OF_RANGE)  # no event channel 9
    assert _cmd(slave, XcpCmd.SET_DAQ_LIST_MODE, 0, 0, TIME_EVENT, 1, 0,
                fmt="<BBHHBB") == b"\xff"
    assert _cmd(slave, XcpCmd.START_STOP_DAQ_LIST, 1, 0, fmt="<BBH") == bytes([0xFF, 0])
    assert slave.on_command(bytes([XcpCmd.GET_STATUS]))[1] & 0x40  # DAQ running
    assert _cmd(slave, XcpCmd.SET_DAQ_PTR, 0, 0, 0, 0, fmt="<BBHBB") == _err(
        XcpErr.ERR_DAQ_ACTIVE)
    assert _cmd(slave, XcpCmd.START_STOP_SYNCH, 0, fmt="<BB") == b"\xff"  # stop all
    assert not slave.on_command(bytes([XcpCmd.GET_STATUS]))[1] & 0x40


def test_daq_lists_on_events_with_prescaler_and_absolute_pids():
    slave, demo = _connected()
    ok = b"\xff"
    slave.on_command(bytes([XcpCmd.FREE_DAQ]))
    assert _cmd(slave, XcpCmd.ALLOC_DAQ, 0, 2, fmt="<BBH") == ok
    assert _cmd(slave, XcpCmd.ALLOC_ODT, 0, 0, 2, fmt="<BBHB") == ok  # list 0: PIDs 0, 1
    assert _cmd(slave, XcpCmd.ALLOC_ODT, 0, 1, 1, fmt="<BBHB") == ok  # list 1: PID 2
    for daq, odt in ((0, 0), (0, 1), (1, 0)):
        assert _cmd(slave, XcpCmd.ALLOC_ODT_ENTRY, 0, daq, odt, 1, fmt="<BBHBB") == ok
    for daq, odt, size, address in ((0, 0, 4, TICK), (0, 1, 4, ANGLE), (1, 0, 1, FLAGS)):
        _cmd(slave, XcpCmd.SET_DAQ_PTR, 0, daq, odt, 0, fmt="<BBHBB")
        assert _write_daq(slave, size, address) == ok
    _cmd(slave, XcpCmd.SET_DAQ_LIST_MODE, 0, 0, 0, 1, 0, fmt="<BBHHBB")  # cylinder 1
    _cmd(slave, XcpCmd.SET_DAQ_LIST_MODE, 0, 1, TIME_EVENT, 2, 0, fmt="<BBHHBB")  # 20 ms
    assert _cmd(slave, XcpCmd.START_STOP_DAQ_LIST, 2, 0, fmt="<BBH") == bytes([0xFF, 0])
    assert _cmd(slave, XcpCmd.START_STOP_DAQ_LIST, 2, 1, fmt="<BBH") == bytes([0xFF, 2])
    assert slave.on_event(0, 0.0) == []  # selected, not started yet
    assert _cmd(slave, XcpCmd.START_STOP_SYNCH, 1, fmt="<BB") == ok
    got = []
    for k in range(1, 5):
        demo.tick = k
        got.append((slave.on_event(0, k * 0.01), slave.on_event(TIME_EVENT, k * 0.01)))
    for k, (combustion, timer) in enumerate(got, start=1):
        assert combustion == [bytes([0]) + struct.pack("<I", k),
                              bytes([1]) + struct.pack("<f", k * 0.5)]
        assert timer == ([bytes([2, k])] if k % 2 == 0 else [])  # prescaler 2
    assert slave.on_event(1, 0.05) == [] and slave.event_times[TIME_EVENT] == 0.04


def test_memory_map_refuses_a_bad_declaration():
    get = lambda: 0.0  # noqa: E731
    with pytest.raises(ValueError, match="overlap"):
        XcpMemoryMap([XcpVariable("a", 0, "ULONG", "-", 0, 1, "measurement", get),
                      XcpVariable("b", 2, "UBYTE", "-", 0, 1, "measurement", get)])
    with pytest.raises(ValueError, match="setter"):
        XcpMemoryMap([XcpVariable("a", 0, "UWORD", "-", 0, 1, "calibration", get)])
    with pytest.raises(ValueError, match="type"):
        XcpMemoryMap([XcpVariable("a", 0, "DOUBLE", "-", 0, 1, "measurement", get)])


def test_a_measurement_out_of_its_type_saturates():
    def read(dtype, value):
        v = XcpVariable("m", 0, dtype, "-", 0, 1, "measurement", lambda: value)
        return XcpMemoryMap([v]).read(0, v.size)
    assert read("UBYTE", 300) == b"\xff" and read("UBYTE", -3) == b"\x00"
    assert read("SWORD", -40000) == struct.pack("<h", -32768)
    assert read("UWORD", math.nan) == b"\x00\x00" and read("ULONG", 7.6) == bytes([8, 0, 0, 0])
    assert struct.unpack("<f", read("FLOAT32_IEEE", 1e300))[0] == math.inf
    assert math.isnan(struct.unpack("<f", read("FLOAT32_IEEE", math.nan))[0])


def test_can_adapter_classic_and_fd():
    slave, _ = _slave(fd=True)
    fd = XcpCanSlave(slave, 0x740, 0x741, fd=True)
    def frame(data, can_id=0x740, extended=False):
        return can.Message(arbitration_id=can_id, data=data, is_fd=True,
                           is_extended_id=extended)
    assert fd.on_frame(frame(b"\xff\x00", 0x100), 0.0) == []
    assert fd.on_frame(frame(b"\xff\x00", extended=True), 0.0) == []  # 29-bit 0x740
    (res,) = fd.on_frame(frame(b"\xff\x00"), 0.0)
    assert res.arbitration_id == 0x741 and res.is_fd and len(res.data) == 8
    assert res.data[3] == 64 and struct.unpack_from("<H", res.data, 4)[0] == 64
    (res,) = fd.on_frame(frame(bytes([XcpCmd.GET_ID, 1])), 0.0)
    assert len(res.data) == 8
    (res,) = fd.on_frame(frame(bytes([XcpCmd.UPLOAD, 13])), 0.0)
    assert len(res.data) == 16 and res.data[1:14] == b"ionspark_demo"  # padded to 16
    assert fd.commands == 3 and fd.on_event(0, 0.0) == [] and fd.dtos == 0
    with pytest.raises(ValueError, match="classic"):
        XcpCanSlave(slave, 0x740, 0x741, fd=False)


def test_xcp_ids_are_reserved_in_the_dbc_and_collide_with_nothing():
    db = load_contract(None).db
    used = {m.frame_id for m in db.messages}
    ids = [i for pair in XCP_CAN_IDS.values() for i in pair]
    assert len(set(ids)) == 4 and not used & set(ids)
    comments = {n.name: n.comment for n in db.nodes}
    for node, dbc_node in (("ecu", "ECU"), ("host", "Host")):
        found = [int(h, 16) for h in re.findall(r"0x([0-9A-F]{3}) ", comments[dbc_node])]
        assert tuple(found) == XCP_CAN_IDS[node]


# -- the A2L, parsed by a third-party parser ------------------------------------------------

def test_a2l_parses_with_pya2ldb_and_matches_the_map(tmp_path):
    pya2l = pytest.importorskip("pya2l")
    from pya2l import model

    from ionspark.xcp.a2l import a2l_text

    slave, _ = _slave()
    text = a2l_text(slave, *XCP_CAN_IDS["ecu"])
    assert "CAN_ID_MASTER 0x740" in text and "CAN_ID_SLAVE 0x741" in text
    assert text.count("/begin EVENT") == 5 and "DYNAMIC" in text
    path = tmp_path / "demo.a2l"
    path.write_text(text)
    db = pya2l.import_a2l(str(path), in_memory=True, progress_bar=False, loglevel="ERROR")
    chars = {c.name: c for c in db.query(model.Characteristic).all()}
    meas = {m.name: m for m in db.query(model.Measurement).all()}
    units = {c.name: c.unit for c in db.query(model.CompuMethod).all()}
    for v in slave.memory.variables:
        if v.kind == "calibration":
            c = chars.pop(v.name)
            assert (c.address, c.lowerLimit, c.upperLimit) == (v.address, v.minimum, v.maximum)
            assert units[c.conversion] == v.unit and c.phys_unit.unit == v.unit
        else:
            m = meas.pop(v.name)
            assert (m.ecu_address.address, m.datatype) == (v.address, v.dtype)
            assert (m.lowerLimit, m.upperLimit) == (v.minimum, v.maximum)
            assert units[m.conversion] == v.unit
    assert chars == {} and meas == {}
    assert db.query(model.ModCommon).one().byte_order.byteOrder == "MSB_LAST"
    assert db.query(model.Module).one().name == "ionspark_demo"
    with pytest.raises(ValueError, match="identifiers"):
        a2l_text(XcpSlave(slave.memory, "not an ident", []), 0x740, 0x741)


# -- pyxcp as the master, over python-can's virtual bus -------------------------------------

class _DemoNode:
    """The demo slave as a node the project's runner drives: its frames answered by
    the CAN adapter, its events triggered on request, or its 10 ms time event by its
    own timer (each event a new tick)."""

    name = "xcp-demo"
    finished = False

    def __init__(self, adapter, demo, periodic=False):
        self.adapter, self.demo = adapter, demo
        self.requests = queue.SimpleQueue()  # (event channel, how many)
        self.due = time.monotonic() if periodic else None

    def start(self, now):
        return []

    def on_frame(self, msg, now):
        return self.adapter.on_frame(msg, now)

    def next_timer(self):
        return self.due if self.requests.empty() else 0.0

    def on_timer(self, now):
        if self.requests.empty():
            self.due += TIME_EVENT_MS / 1e3
            self.demo.tick += 1
            return self.adapter.on_event(TIME_EVENT, now)
        channel, count = self.requests.get()
        out = []
        for _ in range(count):
            self.demo.tick += 1
            out += self.adapter.on_event(channel, now)
        return out

    def summary(self):
        return {}

    def can_filters(self):
        return self.adapter.can_filters()


class _DaqFrames:
    """A pyxcp frame-acquisition policy that keeps the DAQ frames."""

    def __init__(self):
        self.frames, self.want, self.done = [], 0, threading.Event()

    def feed(self, category, counter, timestamp, payload):
        from pyxcp.transport import FrameCategory

        if category == FrameCategory.DAQ:
            self.frames.append(bytes(payload))
            if len(self.frames) >= self.want:
                self.done.set()

    def finalize(self):
        pass


@contextlib.contextmanager
def _pyxcp_session(fd, policy, periodic=False):
    """A pyxcp Master on a private virtual channel, with the demo slave (CAN adapter
    on the ECU's IDs, classic or FD) served by a NodeRunner thread on the same
    channel."""
    pytest.importorskip("pyxcp")
    import logging

    from pyxcp.config import create_application_from_config
    from pyxcp.master import Master

    channel = f"xcp-test-{id(policy)}"
    cmd_id, res_id = XCP_CAN_IDS["ecu"]
    slave, demo = _slave(fd=fd)
    node = _DemoNode(XcpCanSlave(slave, cmd_id, res_id, fd=fd), demo, periodic)
    bus = can.Bus(interface="virtual", channel=channel)
    runner = NodeRunner(node, bus, idle_s=0.001)
    thread = start_thread(runner)
    app = create_application_from_config({"Transport": {"CAN": {
        "interface": "virtual", "channel": channel,
        "can_id_master": cmd_id, "can_id_slave": res_id, "fd": fd}}},
        log_level=logging.ERROR)  # not: 'virtual' has no support for 'bitrate', 'fd'
    app.transport.layer = "CAN"
    app.general.seed_n_key_function = pyxcp_seed_n_key
    app.general.disable_error_handling = True  # an ERR packet raises, no retry
    try:
        with Master("can", config=app, policy=policy) as master:  # opens the transport
            yield master, node, demo
    finally:
        runner.stop.set()
        thread.join(timeout=5)
        bus.shutdown()
        assert runner.error is None


@pytest.fixture(params=[False, True], ids=["classic", "fd"])
def pyxcp_master(request):
    policy = _DaqFrames()
    with _pyxcp_session(request.param, policy) as (master, node, demo):
        yield master, node, demo, policy


def _xcp_code(raised) -> XcpErr:
    """The error code of a pyxcp XcpResponseError (a construct enum string)."""
    code = raised.value.get_error_code()
    assert str(code) == XcpErr(code.intvalue).name
    return XcpErr(code.intvalue)


def test_pyxcp_master_against_the_slave(pyxcp_master):
    from pyxcp.types import XcpResponseError

    x, node, demo, policy = pyxcp_master
    slave = node.adapter.slave
    x.connect()
    assert x.slaveProperties.maxCto == slave.max_cto and x.slaveProperties.byteOrder == "INTEL"
    assert x.identifier(1) == "ionspark_demo"
    assert x.getCurrentProtectionStatus()["calpag"]
    # a write without unlock is refused, and nothing changes
    x.setMta(GAIN)
    with pytest.raises(XcpResponseError) as locked:
        x.download(struct.pack("<f", 0.3))
    assert _xcp_code(locked) == XcpErr.ERR_ACCESS_LOCKED
    x.cond_unlock("calpag")
    assert not x.getCurrentProtectionStatus()["calpag"]
    # download, upload back; out of range refused with the XCP code
    x.setMta(GAIN)
    x.download(struct.pack("<f", 0.3))
    assert struct.unpack("<f", x.shortUpload(4, GAIN))[0] == pytest.approx(0.3)
    x.setMta(GAIN)
    with pytest.raises(XcpResponseError) as refused:
        x.download(struct.pack("<f", 2.0))
    assert _xcp_code(refused) == XcpErr.ERR_OUT_OF_RANGE
    assert demo.gain == pytest.approx(0.3)
    # a round trip, measured
    n, t0 = 200, time.perf_counter()
    for _ in range(n):
        x.shortUpload(4, PPP_REF)
    round_trip_ms = (time.perf_counter() - t0) / n * 1e3
    # DAQ: tick and angle on the 10 ms event, one DTO per event
    assert x.getDaqProcessorInfo().daqProperties.daqConfigType == "DYNAMIC"
    x.freeDaq()
    x.allocDaq(1)
    x.allocOdt(0, 1)
    x.allocOdtEntry(0, 0, 2)
    x.setDaqPtr(0, 0, 0)
    x.writeDaq(0xFF, 4, 0, TICK)
    x.writeDaq(0xFF, 1, 0, FLAGS)
    x.setDaqListMode(0x00, 0, TIME_EVENT, 1, 0)
    assert x.startStopDaqList(0x02, 0).firstPid == 0
    x.startStopSynch(0x01)
    start = demo.tick
    events = 2000
    policy.want = events
    t0 = time.perf_counter()
    node.requests.put((TIME_EVENT, events))
    assert policy.done.wait(timeout=60), len(policy.frames)
    dtos_per_s = events / (time.perf_counter() - t0)
    x.startStopSynch(0x00)
    for k, dto in enumerate(policy.frames[:events], start=start + 1):
        assert dto == bytes([0]) + struct.pack("<IB", k, k % 256)
    x.disconnect()
    print(f"\npyxcp over the virtual bus, MAX_DLC {slave.max_dto}: SHORT_UPLOAD round trip "
          f"{round_trip_ms:.2f} ms, {dtos_per_s:.0f} DTOs/s")


def test_pyxcp_daq_processor_on_the_10ms_event():
    """pyxcp's own DAQ layer (DaqList, DaqOnlinePolicy: what a `daq ... --csv` master
    would use) sets up its list from GET_DAQ_PROCESSOR_INFO / GET_DAQ_RESOLUTION_INFO
    and decodes the DTOs of the node's own 10 ms timer."""
    pytest.importorskip("pyxcp")
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy

    class Rows(DaqOnlinePolicy):
        def initialize(self):
            self.rows = []

        def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
            self.rows.append(dict(zip([h[0] for h in self.daq_lists[0].headers], payload,
                                      strict=True)))

        def finalize(self):
            pass

    lists = [DaqList(name="demo", event_num=TIME_EVENT, stim=False, enable_timestamps=False,
                     measurements=[("tick", TICK, 0, "U32"), ("angle", ANGLE, 0, "F32")],
                     priority=0, prescaler=1)]
    import logging

    policy = Rows(lists, logger=logging.getLogger("test_xcp"))  # else pyxcp's application
    # logger: a singleton that parses sys.argv (pytest's). Given a logger, pyxcp 0.29.20's
    # DaqProcessor.__init__ never sets pid_off, which setup() reads:
    policy.pid_off = False
    with _pyxcp_session(False, policy, periodic=True) as (x, _, _):
        x.connect()
        policy.setup()
        policy.start()
        deadline = time.monotonic() + 30
        while len(getattr(policy, "rows", [])) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        policy.stop()
        x.disconnect()
    rows = policy.rows
    assert len(rows) >= 20
    ticks = [r["tick"] for r in rows]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # none lost
    assert all(r["angle"] == r["tick"] * 0.5 for r in rows)


def test_a2l_if_data_parses_with_an_xcp_aml(tmp_path):
    """The IF_DATA XCP block read by pya2ldb's IF_DATA parser with the XCP AML its
    examples ship (Vector's, XCP 1.1: it has no CAN_FD block, so the classic variant)."""
    pya2l = pytest.importorskip("pya2l")
    from pathlib import Path

    from pya2l import model

    from ionspark.xcp.a2l import a2l_text

    aml = Path(pya2l.__file__).parent / "examples" / "vector.aml"
    if not aml.exists():
        pytest.skip("this pya2ldb has no examples/vector.aml")
    slave, _ = _slave()
    text = a2l_text(slave, *XCP_CAN_IDS["host"])
    at = text.index("    /begin MOD_COMMON")  # the A2ML goes first in the MODULE
    path = tmp_path / "with_aml.a2l"
    path.write_text(text[:at] + aml.read_text(encoding="latin-1") + "\n" + text[at:],
                    encoding="latin-1")
    db = pya2l.import_a2l(str(path), in_memory=True, progress_bar=False, loglevel="ERROR")
    (parsed,) = db.parse_ifdata(db.query(model.Module).one().if_data)
    protocol, daq = parsed["XCP"][0]["PROTOCOL_LAYER"], parsed["XCP"][0]["DAQ"]
    assert protocol[8:12] == [8, 8, "BYTE_ORDER_MSB_LAST", "ADDRESS_GRANULARITY_BYTE"]
    assert daq[:3] == ["DYNAMIC", 16, 5]
    assert [e[:3] for e in daq[-1]["EVENT"]] == [
        [e.name, e.short_name, k] for k, e in enumerate(slave.events)]
    assert [e[5] for e in daq[-1]["EVENT"]] == [0, 0, 0, 0, 10]  # the 10 ms time event
    can_ids = parsed["XCP"][1]["XCP_ON_CAN"][0][1]
    assert (can_ids["CAN_ID_MASTER"], can_ids["CAN_ID_SLAVE"]) == XCP_CAN_IDS["host"]

"""dbc.socketcan_rx on a real vcan0: the receive buffer is the size asked for, the frames
the kernel drops from a full queue are counted, and a frame reads as python-can reads it.

Run with `.ci/uml-vcan python3 -m pytest -m vcan tests/test_socketcan_rx_vcan.py` where
the host kernel has no vcan. Every wait is bounded.
"""

from __future__ import annotations

import argparse
import socket
import time
from pathlib import Path

import can
import pytest

import ionspark.lab.buses  # first: it imports python-can without asammdf
from dbc.socketcan_rx import SKB_TRUESIZE, SocketcanRxBus

pytestmark = pytest.mark.vcan

TEST_ID = 0x1F5A5A30  # no message of the DBC (a loop running on the same vcan0 is not ours)
OTHER_ID = 0x1F5A5A31


def _filters(*ids: int) -> list[dict]:
    return [{"can_id": i, "can_mask": 0x1FFFFFFF, "extended": True} for i in ids]


def _read_all(bus: can.BusABC, settle_s: float = 0.5) -> list[can.Message]:
    """Every frame queued now (and any still on its way within ``settle_s``)."""
    got = []
    while (msg := bus.recv(timeout=settle_s)) is not None:
        got.append(msg)
    return got


def _granted(wanted: int) -> int:
    """The SO_RCVBUF the kernel grants for ``wanted`` here: all of it with
    CAP_NET_ADMIN (root), else at most twice net.core.rmem_max."""
    caps = next(line for line in Path("/proc/self/status").read_text().splitlines()
                if line.startswith("CapEff:"))
    if int(caps.split()[1], 16) >> 12 & 1:  # CAP_NET_ADMIN
        return wanted
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    return max(min(-(-wanted // 2), rmem_max) * 2, int(
        Path("/proc/sys/net/core/rmem_default").read_text()))


def test_frames_dropped_from_a_full_receive_queue_are_counted(vcan_channel):
    """A socket that holds 8 frames and is not read while 100 are sent: it keeps 8 and
    counts 92 dropped (exactly: sent - received); frames its filter rejects are not drops."""
    sent = 100
    with SocketcanRxBus(vcan_channel, fd=True, can_filters=_filters(TEST_ID)) as rx, \
            can.Bus(interface="socketcan", channel=vcan_channel, fd=True) as tx:
        rx.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 * SKB_TRUESIZE // 2)
        capacity = rx.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        assert rx.kernel_drops == 0
        for i in range(sent):
            tx.send(can.Message(arbitration_id=TEST_ID, is_fd=True, data=i.to_bytes(2, "big")),
                    timeout=1.0)
            tx.send(can.Message(arbitration_id=OTHER_ID, data=b"\x00"), timeout=1.0)
        got = _read_all(rx)
        assert 0 < len(got) < sent
        assert len(got) == -(-capacity // SKB_TRUESIZE)  # SKB_TRUESIZE per frame, measured
        assert [int.from_bytes(m.data, "big") for m in got] == list(range(len(got)))
        assert rx.kernel_drops == sent - len(got)
        # The frames kept were queued before the drops: they carried no count. The next
        # frame carries the socket's total, and the bus keeps it.
        assert rx.drops_seen == 0
        tx.send(can.Message(arbitration_id=TEST_ID, is_fd=True, data=b"\xff\xff"), timeout=1.0)
        assert len(_read_all(rx)) == 1
        assert rx.drops_seen == rx.kernel_drops == sent - len(got)
    assert rx.kernel_drops == sent - len(got)  # kept after shutdown, for the node's summary


def test_the_launcher_sizes_every_socketcan_receive_buffer_as_computed(vcan_channel, capfd):
    """open_bus on SocketCAN: a SocketcanRxBus whose buffer is receive_buffer_size()
    (12.6 MB: the DBC's busiest schedule at the model's top speed for 0.5 s); where the
    kernel grants less (no root, rmem_max), one line on stderr says how to raise it."""
    args = argparse.Namespace(interface="socketcan", channel=vcan_channel, classic=False,
                              bitrate=None, data_bitrate=None)
    wanted = ionspark.lab.buses.receive_buffer_size()
    capfd.readouterr()
    bus = ionspark.lab.buses.open_bus(args)
    try:
        err = capfd.readouterr().err
        assert isinstance(bus, SocketcanRxBus)
        assert bus.rcvbuf_wanted == wanted
        assert bus.rcvbuf_bytes == _granted(wanted)
        if bus.rcvbuf_bytes < wanted:
            assert err.count("\n") == 1 and "net.core.rmem_max" in err, err
        else:
            assert err == ""
    finally:
        bus.shutdown()


def test_a_frame_reads_as_with_python_cans_own_socketcan_bus(vcan_channel):
    """The same frames through python-can's SocketcanBus and through SocketcanRxBus: the
    same messages (IDs, FD, BRS, ESI, remote and error frames, DLC, data, channel, is_rx)."""
    frames = [
        can.Message(arbitration_id=TEST_ID, is_fd=True, bitrate_switch=True, data=bytes(64)),
        can.Message(arbitration_id=TEST_ID, is_fd=True, error_state_indicator=True,
                    data=b"\x01\x02\x03"),
        can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\xfe\xff"),
        can.Message(arbitration_id=TEST_ID, is_remote_frame=True, dlc=4),
        can.Message(arbitration_id=0x004, is_extended_id=False, is_error_frame=True,
                    data=bytes([0, 0x01, 0, 0, 0, 0, 0, 0])),  # controller: RX overflow
    ]
    filters = _filters(TEST_ID) + [{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}]
    with can.Bus(interface="socketcan", channel=vcan_channel, fd=True,
                 can_filters=filters) as ref, \
            SocketcanRxBus(vcan_channel, fd=True, can_filters=filters,
                           receive_buffer_bytes=1 << 20) as ours, \
            can.Bus(interface="socketcan", channel=vcan_channel, fd=True) as tx:
        for msg in frames:
            tx.send(msg, timeout=1.0)
        want, got = _read_all(ref), _read_all(ours)
    keys = ("arbitration_id", "is_extended_id", "is_fd", "bitrate_switch",
            "error_state_indicator", "is_remote_frame", "is_error_frame", "dlc", "channel",
            "is_rx")
    assert len(want) == len(frames), want  # error frames too: python-can asks for them
    assert [[getattr(m, k) for k in keys] + [bytes(m.data)] for m in got] == \
           [[getattr(m, k) for k in keys] + [bytes(m.data)] for m in want]
    assert all(abs(g.timestamp - w.timestamp) < 1e-6 for g, w in zip(got, want, strict=True))
    assert abs(got[0].timestamp - time.time()) < 60.0  # the kernel's wall-clock stamp
    assert ours.kernel_drops == 0

"""Frames lost on the way in are counted and make a run incomplete (no SocketCAN needed).

The SocketCAN side itself (a sized receive buffer, the kernel's drop count) is tested on
a real vcan0 in tests/test_socketcan_rx_vcan.py; here: the buffer's size as derived from
the DBC and the parsing of recvmsg's control messages.
"""

from __future__ import annotations

import math
import socket
import struct
from types import SimpleNamespace

import can

import ionspark_launch
from dbc import bus_load, load_contract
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
    assert wanted == ionspark_launch.receive_buffer_size()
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
    short = SimpleNamespace(channel="vcan0", rcvbuf_wanted=12_575_232, rcvbuf_bytes=425_984,
                            rmem_max_needed=6_287_616)
    line = ionspark_launch.rcvbuf_warning(short)
    assert "\n" not in line and "vcan0" in line and "425984 bytes (555 frames)" in line
    assert "sudo sysctl -w net.core.rmem_max=6287616" in line
    assert ionspark_launch.rcvbuf_warning(
        SimpleNamespace(channel="vcan0", rcvbuf_wanted=100, rcvbuf_bytes=100)) is None
    assert ionspark_launch.rcvbuf_warning(can.Bus(interface="virtual")) is None

"""The in-process bus the launcher runs the nodes on (dbc.runtime.SharedFrameVirtualBus):
python-can's virtual bus semantics, with acceptance filtering at the sender."""

from __future__ import annotations

import itertools

import can
import pytest

from dbc.e2e import Checker
from dbc.runtime import SharedFrameVirtualBus, acceptance_filters

_names = (f"test-bus-{i}" for i in itertools.count())


@pytest.fixture
def channel():
    return next(_names)


def _bus(channel: str, **kw) -> SharedFrameVirtualBus:
    return SharedFrameVirtualBus(channel=channel, receive_own_messages=False, **kw)


def _drain(bus: can.BusABC) -> list[int]:
    ids = []
    while (m := bus.recv(timeout=0.0)) is not None:
        ids.append(m.arbitration_id)
    return ids


def test_exact_and_masked_filters_pass_what_python_can_would(channel):
    tx, exact, masked, open_ = _bus(channel), _bus(channel), _bus(channel), _bus(channel)
    try:
        exact.set_filters([{"can_id": 0x110, "can_mask": 0x7FF, "extended": False},
                           {"can_id": 0x1F5A5A20, "can_mask": 0x1FFFFFFF, "extended": True}])
        masked.set_filters([{"can_id": 0x700, "can_mask": 0x7F0}])  # heartbeats 0x70x
        sent = [(0x110, False), (0x111, False), (0x110, True), (0x1F5A5A20, True),
                (0x701, False), (0x705, False), (0x710, False)]
        for can_id, ext in sent:
            tx.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=b"\x01"))
        assert _drain(exact) == [0x110, 0x1F5A5A20]
        assert _drain(masked) == [0x701, 0x705]
        assert _drain(open_) == [i for i, _ in sent]
        assert _drain(tx) == []  # no own messages
        for bus, want in ((exact, [0x110, 0x1F5A5A20]), (masked, [0x701, 0x705])):
            reference = [m for m in sent if can.BusABC._matches_filters(
                bus, can.Message(arbitration_id=m[0], is_extended_id=m[1]))]
            assert [i for i, _ in reference] == want  # same answer as python-can's walk
    finally:
        for b in (tx, exact, masked, open_):
            b.shutdown()


def test_a_node_filter_from_the_dbc_wakes_it_only_for_its_messages(channel):
    tx, ecu = _bus(channel), _bus(channel)
    try:
        checker = Checker("ECU")
        ecu.set_filters(acceptance_filters(checker))
        wanted = {f["can_id"] for f in acceptance_filters(checker)}
        for can_id in range(0x000, 0x800, 0x10):
            tx.send(can.Message(arbitration_id=can_id, is_extended_id=False))
        got = _drain(ecu)
        assert got and set(got) <= wanted
        assert set(got) == {i for i in range(0x000, 0x800, 0x10)} & wanted
    finally:
        tx.shutdown()
        ecu.shutdown()


def test_a_sent_frame_is_copied_once_so_the_sender_may_reuse_its_message(channel):
    tx, rx1, rx2 = _bus(channel), _bus(channel), _bus(channel)
    try:
        msg = can.Message(arbitration_id=0x123, is_extended_id=False, data=bytearray(b"\x01\x02"))
        tx.send(msg)
        msg.data[0] = 0xFF  # the sender reuses its buffer
        a, b = rx1.recv(0.0), rx2.recv(0.0)
        assert bytes(a.data) == bytes(b.data) == b"\x01\x02"
        assert a is b and a.is_rx  # one shared, read-only copy
    finally:
        for bus in (tx, rx1, rx2):
            bus.shutdown()


def test_it_shares_a_channel_with_python_cans_own_virtual_bus(channel):
    """A plain ``can.Bus(interface="virtual")`` on the same channel (a user's tool)
    sees our frames and we see its frames; recv times out with None; shutdown
    leaves the channel to the others."""
    ours, theirs = _bus(channel), can.Bus(interface="virtual", channel=channel)
    try:
        ours.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=b"\x01"))
        theirs.send(can.Message(arbitration_id=0x202, is_extended_id=False, data=b"\x02"))
        assert theirs.recv(1.0).arbitration_id == 0x101
        assert ours.recv(1.0).arbitration_id == 0x202
        assert ours.recv(0.0) is None and ours.recv(0.01) is None
        ours.shutdown()
        theirs.send(can.Message(arbitration_id=0x303, is_extended_id=False))  # no error
        with pytest.raises(can.CanOperationError):
            ours.recv(0.0)
    finally:
        ours.shutdown()
        theirs.shutdown()


def test_a_flood_of_frames_does_not_starve_a_nodes_timers():
    """Frames waiting go before a due timer, but not for ever: with a frame always
    waiting, the node's heartbeat still goes out (its peers would take its silence
    for its death)."""
    import threading
    import time

    import can

    from dbc.runtime import FRAMES_BEFORE_TIMER, NodeRunner

    class Node:
        name, finished = "flooded", False

        def __init__(self):
            self.timers, self.frames, self.next = 0, 0, 0.0

        def start(self, now):
            self.next = now
            return []

        def on_frame(self, msg, now):
            self.frames += 1
            time.sleep(0.001)  # a node slower than the flood
            return []

        def on_timer(self, now):
            self.timers += 1
            self.next = now + 0.01
            if self.timers >= 5:
                self.finished = True
            return []

        def next_timer(self):
            return self.next

        def summary(self):
            return {}

    node = Node()
    with can.Bus(interface="virtual", channel="flood-test") as rx, \
            can.Bus(interface="virtual", channel="flood-test") as tx:
        for _ in range(20 * FRAMES_BEFORE_TIMER):  # far more than the node can keep up with
            tx.send(can.Message(arbitration_id=0x001, data=b"\\0" * 8, is_extended_id=False))
        runner = NodeRunner(node, rx)
        t = threading.Thread(target=runner.run)
        t.start()
        t.join(10.0)
    assert node.finished and node.timers == 5
    # the timers did not wait for the queue to empty (without the bound, all 640 first)
    assert node.frames <= 5 * (FRAMES_BEFORE_TIMER + 15) < 20 * FRAMES_BEFORE_TIMER

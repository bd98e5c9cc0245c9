"""Property tests: arbitrary bytes at every decoder, assembler and node edge.

Whatever arrives (a DBC ID or any other, standard or extended, classic or FD, any
length, any bytes), the only outcome is a counted fault: nothing raises, a rejected
frame changes no state (alive counters, the engine's present cycle, a node's table or
spark), and a frame that is accepted is one its sender could have sent (right length,
CRC right, plausible). Deterministic (``derandomize``): the same examples every run.
"""

from __future__ import annotations

import copy

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc import BufferAssembler, Checker, Encoder, load_contract, load_database, segment_buffer
from dbc.e2e import e2e_crc
from dbc.plausibility import CycleWindow
from ecu.config import EcuConfig
from ecu.node import EcuNode
from ionspark.recorder import RecorderNode
from ionspark.testcell import CellState, TestCellNode
from pc_host.node import HostConfig, HostNode
from plant.node import PlantNode, PlantNodeConfig

SETTINGS = settings(max_examples=400, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])
FULL = load_database(None)
DBC_IDS = sorted({m.frame_id for m in FULL.messages})
NODES = ("Plant", "ECU", "Host", "TestCell", "Recorder")
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


@st.composite
def frames(draw, ids=None):
    """Any frame: mostly on a DBC ID (where decoding gets furthest), with its own
    length half the time, else any ID and any length."""
    on_dbc = draw(st.booleans()) or ids is not None
    if on_dbc:
        frame_id = draw(st.sampled_from(ids or DBC_IDS))
        extended = draw(st.integers(0, 9)) == 0
        m = next((m for m in FULL.messages if m.frame_id == frame_id), None)
        own = m.length if m is not None else 8
        length = own if draw(st.booleans()) else draw(st.sampled_from(FD_LENGTHS))
    else:
        extended = draw(st.booleans())
        frame_id = draw(st.integers(0, (1 << 29) - 1 if extended else 0x7FF))
        length = draw(st.sampled_from(FD_LENGTHS))
    data = draw(st.binary(min_size=length, max_size=length))
    return can.Message(arbitration_id=frame_id, is_extended_id=extended, is_fd=length > 8,
                       data=data, is_error_frame=draw(st.integers(0, 49)) == 0,
                       is_remote_frame=False)


def primed_checker(node: str) -> Checker:
    """A node's checker that has seen the engine at cycle 100 and each of its streams."""
    window = CycleWindow(cylinders=(1, 3))
    for cyl in (1, 3):
        window.note_cycle(cyl, 98)  # the engine is running
    rx = Checker(node, classic=None, window=window)
    enc = Encoder()
    for cycle in (99, 100):
        for cyl in (1, 3):
            rx.check(enc.encode("EngineState", {"Cylinder": cyl, "Cycle": cycle,
                                                "EngineSpeed": 1500, "ManifoldPressure": 55.0}))
            window.note_cycle(cyl, cycle)  # the plant does not read EngineState: it makes it
            rx.check(enc.encode("HostCorrection", {"Cylinder": cyl, "Cycle": cycle,
                                                   "Correction": 0.0, "PppEstimate": 16.0,
                                                   "EstimateStatus": "ok"}))
            rx.check(enc.encode("EcuSpark", {"Cylinder": cyl, "Cycle": cycle,
                                             "SparkAdvance": 20.0, "Correction": 0.0}))
    assert rx.faults.total == 0
    return rx


def genuine(rx: Checker, msg: can.Message) -> bool:
    """Could the message's sender have sent this frame? Right length and, where the
    message is E2E protected, a right CRC."""
    m = rx.contract.db.get_message_by_frame_id(msg.arbitration_id)
    if len(msg.data) != m.length:
        return False
    spec = rx.contract.e2e(m.name)
    return spec is None or msg.data[spec.crc_byte] == e2e_crc(spec, bytes(msg.data))


CHECKERS = {node: primed_checker(node) for node in NODES}


@SETTINGS
@given(node=st.sampled_from(NODES), msg=frames())
def test_any_frame_at_a_checker_is_a_counted_fault_or_a_genuine_frame(node, msg):
    rx = CHECKERS[node]
    before_faults = rx.faults.total
    before = (copy.deepcopy(rx._last), dict(rx.window._present), rx.window._newest)
    r = rx.check(msg)
    if r is None:  # not for this node (the DBC's receivers), or an error frame
        assert rx.faults.total == before_faults
    elif not r.ok:
        assert rx.faults.total == before_faults + 1 and r.reason in rx.faults
        assert (rx._last, rx.window._present, rx.window._newest) == before  # changed nothing
    else:
        assert rx.faults.total == before_faults and genuine(rx, msg)


BUFFER_IDS = sorted({b.message.frame_id for b in load_contract(None).buffers}
                    | {b.check.message.frame_id for b in load_contract(None).buffers
                       if b.check.message is not None})


@SETTINGS
@given(classic=st.booleans(), batch=st.lists(frames(ids=BUFFER_IDS), min_size=1, max_size=8))
def test_any_frames_at_the_assembler_never_make_a_buffer_and_are_all_counted(classic, batch):
    window = CycleWindow(cylinders=(1,))
    window.note_cycle(1, 100)
    asm = BufferAssembler(classic=classic, window=window)
    c = np.arange(128, dtype=np.uint16)
    real = segment_buffer("ion", 1, 100, c, classic=classic, counter=100)
    for f in real[:-1]:  # a real buffer being assembled, all but its last frame
        assert asm.feed(f) is None
    counted_at_once = silent = 0
    for msg in batch:
        before = asm.faults.total
        assert asm.feed(msg) is None  # random bytes never reproduce a buffer's CRC-32
        counted_at_once += asm.faults.total > before
        silent += asm.accepts(msg) and not msg.is_error_frame and asm.faults.total == before
    done = asm.feed(real[-1])  # ... nor spoil the real buffer
    assert done is not None and np.array_equal(done.counts, c)
    asm.flush()
    # every random frame is a fault now: rejected at once, or in a buffer of its own that
    # was given up (when the real one completed, or at the flush)
    assert asm.pending == 0
    assert asm.faults.total >= counted_at_once + (silent > 0)


def make_nodes():
    cyl = (1,)
    return {
        "plant": PlantNode(PlantNodeConfig(cycles=3)),
        "ecu": EcuNode(EcuConfig(closed_loop=True), cylinders=cyl),
        "host": HostNode(HostConfig(), cylinders=cyl),
        "testcell": TestCellNode(CellState(), [], cylinders=cyl),
        "recorder": RecorderNode(None, cylinders=cyl),
    }


NODE_OBJECTS = make_nodes()
for _n in NODE_OBJECTS.values():
    _n.start(0.0)


@SETTINGS
@given(role=st.sampled_from(sorted(NODE_OBJECTS)), msg=frames())
def test_any_frame_at_a_node_is_counted_and_answered_with_nothing(role, msg):
    node = NODE_OBJECTS[role]
    before = node.faults.total
    rows = table_size(node)
    out = node.on_frame(msg, 1.0)
    if node.faults.total > before:  # rejected: nothing comes of it
        assert out == [] and table_size(node) == rows


def table_size(node) -> int:
    """Rows a recorder has, written or open (0 for the other nodes)."""
    if not hasattr(node, "open_rows"):
        return 0
    return node.written_rows + sum(len(r) for r in node.open_rows.values())

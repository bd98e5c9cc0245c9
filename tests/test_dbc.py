"""The DBC itself, the contract read from it, the buffers and the numpy fast path."""

from __future__ import annotations

import canmatrix.formats
import cantools
import numpy as np
import pytest

from dbc import (
    DBC_PATH,
    BufferAssembler,
    FaultCounters,
    counts_to_physical,
    load_contract,
    load_database,
    physical_to_counts,
    segment_buffer,
)

FULL = load_contract(None)
VARIANTS = [False, True]
KINDS = ["ion", "pressure"]
CONTROL = ["TestCellCommand", "EcuSpark", "HostCorrection"]
#: signals that are counts, indices or flags: no unit expected
DIMENSIONLESS = {
    "Crc",
    "AliveCounter",
    "Cylinder",
    "Cycle",
    "CycleLow",
    "FromCycle",
    "Segment",
    "BufferCrc",
    "FaultCount",
    "TrimCycles",
    "NextStepCycle",
    "StepsLeft",
}
EXPECTED_UNITS = {
    "EngineSpeed": "rpm",
    "SpeedDemand": "rpm",
    "ManifoldPressure": "kPa",
    "ManifoldPressureDemand": "kPa",
    "SparkAdvance": "deg",
    "Correction": "deg",
    "PppEstimate": "deg",
    "PppReference": "deg",
    "PppReferenceUsed": "deg",
    "ReferenceTrim": "deg",
    "PppTrue": "deg",
    "Mfb50": "deg",
    "FlameDevelopmentAngle": "deg",
    "RapidBurnAngle": "deg",
    "Imep": "bar",
    "BrakeTorque": "Nm",
    "CoolantTemp": "degC",
    "IntakeAirTemp": "degC",
    "Uptime": "s",
    "WaterInjection": "%",
}


# --------------------------------------------------------------------------- the file
def test_parses_with_cantools_strict_and_canmatrix_alike():
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    cm = canmatrix.formats.loadp(str(DBC_PATH))[""]
    assert {f.name for f in cm.frames} == {m.name for m in db.messages}
    for m in db.messages:
        f = cm.frame_by_name(m.name)
        assert f.arbitration_id.id == m.frame_id and not f.arbitration_id.extended
        assert f.size == m.length and f.is_fd == m.is_fd
        for s in m.signals:
            cs = f.signal_by_name(s.name)
            assert (cs.start_bit, cs.size, cs.is_signed) == (s.start, s.length, s.is_signed)
            assert float(cs.factor) == pytest.approx(s.scale)
            assert float(cs.offset) == pytest.approx(s.offset)


def test_every_message_and_signal_has_a_comment_and_physical_units():
    db = load_database(None)
    for m in db.messages:
        assert m.comment, m.name
        for s in m.signals:
            assert s.comment, (m.name, s.name)
            if s.name in EXPECTED_UNITS:
                assert s.unit == EXPECTED_UNITS[s.name], (m.name, s.name)
            elif s.name.startswith("Ion") and s.multiplexer_ids:
                assert s.unit == "uA"
            elif s.name.startswith("Pres") and s.multiplexer_ids:
                assert s.unit == "bar"
            elif s.scale != 1:
                pytest.fail(f"{m.name}.{s.name} is scaled but has no expected unit")
            else:
                assert s.length == 1 or s.choices or s.name in DIMENSIONLESS, (m.name, s.name)


def test_fd_and_classic_buffer_variants():
    assert load_database().get_message_by_name("IonBuffer").is_fd
    assert load_database().get_message_by_name("PressureBuffer").is_fd
    classic = load_database(classic=True)
    for kind in KINDS:
        fd, cl = FULL.buffer(kind, classic=False), FULL.buffer(kind, classic=True)
        assert fd.message.is_fd and fd.message.length == 64
        assert not cl.message.is_fd and cl.message.length == 8
        assert classic.get_message_by_name(cl.name) is cl.message
        assert fd.n_samples == cl.n_samples == 128
        assert (fd.n_segments, cl.n_segments) == (4, 32)
        assert fd.cycle_signal.length == 16 and cl.cycle_signal.length == 8
    # a bus variant does not contain the other variant's buffers
    with pytest.raises(KeyError):
        classic.get_message_by_name("IonBuffer")
    with pytest.raises(KeyError):
        load_database().get_message_by_name("IonBufferClassic")


def test_every_scalar_frame_fits_classic_and_carries_e2e():
    """Every message a node acts on or logs is E2E protected: the scalar ones with
    profile 1 (CRC byte 0, counter in byte 1), each with a Data ID of its own, and
    the buffers as a whole (their counter and CRC-32 in the FD segments, in a check
    frame after the classic ones)."""
    data_ids = []
    for m in FULL.db.messages:
        if FULL.buffer_for_id(m.frame_id) is not None:
            continue
        assert m.length == 8 and not m.is_fd, m.name
        spec = FULL.e2e(m.name)
        assert spec is not None and spec.counter.length == 4 and spec.crc_byte == 0, m.name
        assert spec.counter.start == 8, m.name
        data_ids.append(spec.data_id)
    for b in FULL.buffers:
        if b.check.message is None:  # a check frame's CRC-32 shares its own Data ID
            data_ids.append(b.check.data_id)
        carrier = b.message if b.check.message is None else b.check.message
        assert b.check.counter in carrier.signals and b.check.crc.length == 32
        assert (b.check.message is None) == (not b.classic), b.name
    assert len(set(data_ids)) == len(data_ids)
    for name in CONTROL:
        assert FULL.e2e(name).max_delta == 2


def test_priorities_control_before_buffers():
    ids = {m.name: m.frame_id for m in FULL.db.messages}
    control = max(ids[n] for n in CONTROL + ["EngineState"])
    buffers = min(b.message.frame_id for b in FULL.buffers)
    assert control < buffers
    assert ids["IonBuffer"] < ids["PressureBuffer"]  # what the controller needs first
    assert ids["EcuSpark"] < ids["HostCorrection"]
    assert len(set(ids.values())) == len(ids)


def test_heartbeats_one_id_per_node():
    ids = [FULL.heartbeat(n).frame_id for n in ["plant", "ECU", "host", "TestCell", "recorder"]]
    assert ids == [0x701, 0x702, 0x703, 0x704, 0x705]


def test_sample_scaling_and_angles_as_specified():
    assert counts_to_physical("ion", np.array([0, 4095])) == pytest.approx([-5.0, 97.375])
    assert counts_to_physical("pressure", np.array([0, 4095])) == pytest.approx([-1.0, 101.375])
    for spec in FULL.buffers:
        a = spec.angles()
        assert (a[0], a[-1], a.size) == (-33, 94, 128)


# --------------------------------------------------------------------------- scaling helpers
@pytest.mark.parametrize("kind", KINDS)
def test_physical_counts_inverse_and_clipping(kind):
    counts = np.arange(4096, dtype=np.uint16)
    assert np.array_equal(physical_to_counts(kind, counts_to_physical(kind, counts)), counts)
    lo, hi = counts_to_physical(kind, np.array([0, 4095]))
    clipped = physical_to_counts(kind, np.array([lo - 50, hi + 50, np.nan]))
    assert clipped.tolist() == [0, 4095, 0] and clipped.dtype == np.uint16
    # the scale is the DBC's: a step of one count is the signal's factor
    sig = next(s for s in FULL.buffer(kind, classic=False).message.signals
               if s.multiplexer_ids)
    assert np.diff(counts_to_physical(kind, np.array([7, 8])))[0] == pytest.approx(sig.scale)


# --------------------------------------------------------------------------- buffers
def _counts(rng, edge=None):
    if edge is not None:
        return np.full(128, edge, dtype=np.uint16)
    return rng.integers(0, 4096, 128, dtype=np.uint16)


@pytest.mark.parametrize("classic", VARIANTS)
@pytest.mark.parametrize("kind", KINDS)
def test_round_trip_through_cantools(kind, classic):
    rng = np.random.default_rng(3)
    counts = _counts(rng)
    frames = segment_buffer(kind, cylinder=4, cycle=70_001, counts=counts, classic=classic,
                            counter=21)
    spec = FULL.buffer(kind, classic=classic)
    assert len(frames) == spec.n_segments + classic  # classic: the check frame after them
    db = load_database(None)
    physical = np.full(128, np.nan)
    if classic:
        check = db.decode_message(frames[-1].arbitration_id, frames[-1].data)
        assert frames[-1].arbitration_id == spec.check.message.frame_id
        assert (check["Cylinder"], check["Cycle"], check["AliveCounter"]) == (4, 70_001 % 65536, 5)
        frames = frames[:-1]
    for f in frames:
        assert f.arbitration_id == spec.message.frame_id
        assert f.is_fd == (not classic) and f.bitrate_switch == (not classic)
        sig = db.decode_message(f.arbitration_id, f.data)
        assert sig["Cylinder"] == 4
        assert sig[spec.cycle_signal.name] == 70_001 % (1 << spec.cycle_signal.length)
        for name, v in sig.items():
            if name[-3:].isdigit():
                physical[int(name[-3:])] = v
    assert np.allclose(physical, counts_to_physical(kind, counts), atol=1e-9)


@pytest.mark.parametrize("classic", VARIANTS)
@pytest.mark.parametrize("edge", [None, 0, 4095])
def test_fast_pack_equals_cantools_encode(classic, edge):
    rng = np.random.default_rng(5)
    spec = FULL.buffer("ion", classic=classic)
    counts = _counts(rng, edge)
    packed = spec.codec.pack(2, 513, counts)
    for k, seg in enumerate(spec.codec.segments):
        raw = {
            "Segment": seg,
            "Cylinder": 1,
            spec.cycle_signal.name: 513 % (1 << spec.cycle_signal.length),
        }
        for s in spec.message.signals:
            if s.multiplexer_ids and seg in s.multiplexer_ids:
                raw[s.name] = int(counts[int(s.name[-3:])])
        if not classic:  # the buffer's check, filled in after packing
            raw.update(AliveCounter=0, BufferCrc=0)
        ref = spec.message.encode(raw, scaling=False, strict=True)
        assert packed[k].tobytes() == ref


@pytest.mark.parametrize("classic", VARIANTS)
@pytest.mark.parametrize("kind", KINDS)
def test_pack_kernel_equals_the_numpy_packer_on_random_inputs(kind, classic):
    """SampleCodec.pack (numba) against pack_reference (numpy bincount), bit for bit,
    for every integer dtype the callers use; out-of-range counts rejected by both."""
    rng = np.random.default_rng(23)
    codec = FULL.buffer(kind, classic=classic).codec
    for k in range(300):
        dtype = (np.uint16, np.int64, np.int32, np.uint8)[k % 4]
        top = min(codec.max_count, np.iinfo(dtype).max)
        counts = rng.integers(0, top + 1, codec.n_samples).astype(dtype)
        if k % 10 == 0:
            counts[rng.integers(codec.n_samples)] = top
        cylinder = int(rng.integers(codec.cylinder.minimum, codec.cylinder.maximum + 1))
        cycle = int(rng.integers(0, 1 << 24))
        got = codec.pack(cylinder, cycle, counts)
        ref = codec.pack_reference(cylinder, cycle, counts)
        assert got.dtype == ref.dtype == np.uint8 and got.shape == ref.shape
        assert got.tobytes() == ref.tobytes()
    for bad in (-1, codec.max_count + 1):
        counts = np.zeros(codec.n_samples, dtype=np.int64)
        counts[5] = bad
        for pack in (codec.pack, codec.pack_reference):
            with pytest.raises(ValueError, match="counts must lie"):
                pack(1, 0, counts)


@pytest.mark.parametrize("classic", VARIANTS)
@pytest.mark.parametrize("kind", KINDS)
def test_fast_unpack_equals_cantools_decode_on_random_payloads(kind, classic):
    """Random bytes: both decoders agree bit for bit, or both reject the segment."""
    rng = np.random.default_rng(11)
    spec = FULL.buffer(kind, classic=classic)
    m, codec = spec.message, spec.codec
    agreed = 0
    for _ in range(600):
        data = rng.integers(0, 256, m.length, dtype=np.uint8).tobytes()
        try:
            ref = m.decode(data, scaling=False)
        except Exception:
            with pytest.raises(ValueError):
                codec.unpack(data)
            continue
        seg, cyl, cycle_raw, idx, counts = codec.unpack(data)
        assert seg == ref["Segment"]
        assert cycle_raw == ref[spec.cycle_signal.name]
        assert cyl == ref["Cylinder"] + 1  # raw -> physical through the DBC offset
        expect = [
            ref[n]
            for n in (s.name for s in m.signals if s.multiplexer_ids and seg in s.multiplexer_ids)
        ]
        assert dict(zip(idx.tolist(), counts.tolist(), strict=True)) == {
            int(n[-3:]): v for n, v in ref.items() if n[-3:].isdigit()
        }
        assert sorted(counts.tolist()) == sorted(expect)
        agreed += 1
    assert agreed > 50


@pytest.mark.parametrize("classic", VARIANTS)
@pytest.mark.parametrize("edge", [0, 4095, None])
def test_fast_buffer_decode_equals_cantools(classic, edge):
    rng = np.random.default_rng(13)
    spec = FULL.buffer("pressure", classic=classic)
    counts = _counts(rng, edge)
    frames = segment_buffer("pressure", 8, 9, counts, classic=classic)[: spec.n_segments]
    fast = spec.codec.unpack_buffer([bytes(f.data) for f in frames])
    ref = np.zeros(128, dtype=np.int64)
    for f in frames:
        for n, v in spec.message.decode(f.data, scaling=False).items():
            if n[-3:].isdigit():
                ref[int(n[-3:])] = v
    assert np.array_equal(fast, ref) and np.array_equal(fast, counts)


@pytest.mark.parametrize(
    "bad", [np.full(128, 4096), np.full(128, -1), np.zeros(127), np.zeros(128, dtype=float)]
)
def test_segment_buffer_rejects_bad_counts(bad):
    with pytest.raises(ValueError):
        segment_buffer("ion", 1, 0, bad)


def test_segment_buffer_rejects_bad_cylinder():
    with pytest.raises(ValueError):
        segment_buffer("ion", 9, 0, np.zeros(128, np.uint16))


# --------------------------------------------------------------------------- assembler
@pytest.mark.parametrize("classic", VARIANTS)
def test_assembler_any_order_interleaved(classic):
    rng = np.random.default_rng(17)
    asm = BufferAssembler(classic=classic)
    sent = {}
    frames = []
    for cyl in (1, 3):
        for kind in KINDS:
            sent[(kind, cyl)] = _counts(rng)
            frames += segment_buffer(kind, cyl, 40, sent[(kind, cyl)], classic=classic)
    order = rng.permutation(len(frames))
    done = [b for i in order if (b := asm.feed(frames[i], cycle_hint=40)) is not None]
    assert len(done) == 4 and asm.pending == 0 and asm.faults.total == 0
    for b in done:
        assert b.cycle == 40
        assert np.array_equal(b.counts, sent[(b.kind, b.cylinder)])
        assert np.allclose(b.physical(), counts_to_physical(b.kind, b.counts))


def test_assembler_incomplete_buffer_when_new_cycle_arrives():
    asm = BufferAssembler()
    c = np.zeros(128, np.uint16)
    old = segment_buffer("ion", 1, 10, c)
    new = segment_buffer("ion", 1, 11, c)
    assert all(asm.feed(f) is None for f in old[:-1])
    out = [asm.feed(f) for f in new]
    assert out[-1] is not None and out[-1].cycle == 11
    assert asm.faults["incomplete_buffer"] == 1
    assert asm.faults.by_message() == {"IonBuffer": {"incomplete_buffer": 1}}


def test_assembler_duplicate_segment_is_counted_and_spoils_nothing():
    asm = BufferAssembler()
    f = segment_buffer("pressure", 2, 5, np.zeros(128, np.uint16), counter=5)
    assert asm.feed(f[0]) is None
    assert asm.feed(f[0]) is None  # the same segment again: counted, changes nothing
    done = [b for x in f[1:] if (b := asm.feed(x)) is not None]
    assert len(done) == 1 and done[0].cycle == 5
    assert asm.faults["duplicate_segment"] == 1 and asm.faults["incomplete_buffer"] == 0
    # a complete buffer followed by a repeated segment: counted once, not re-emitted
    g = segment_buffer("pressure", 2, 6, np.zeros(128, np.uint16), counter=6)
    assert [asm.feed(x) is not None for x in g] == [False, False, False, True]
    assert asm.feed(g[1]) is None and asm.feed(g[2]) is None
    assert asm.faults["duplicate_segment"] == 2


@pytest.mark.parametrize("classic", VARIANTS)
def test_a_stray_segment_before_the_real_one_is_outvoted_by_the_buffer_crc(classic):
    """A forged or stray segment with a plausible header, arriving before the real
    one, neither spoils the buffer nor gets into it: the CRC picks the real one."""
    rng = np.random.default_rng(2)
    counts = _counts(rng)
    frames = segment_buffer("ion", 1, 7, counts, classic=classic, counter=7)
    forged = bytearray(frames[1].data)
    forged[-2] ^= 0x5A  # samples changed, header (segment, cylinder, cycle) kept
    stray = frames[1].__class__(arbitration_id=frames[1].arbitration_id, data=bytes(forged),
                                is_fd=frames[1].is_fd, is_extended_id=False)
    asm = BufferAssembler(classic=classic)
    done = [b for f in [stray, *frames] if (b := asm.feed(f)) is not None]
    assert len(done) == 1 and np.array_equal(done[0].counts, counts)
    assert asm.faults["duplicate_segment"] == 1 and asm.faults["bad_buffer_crc"] == 0
    # without the real segment the buffer is dropped, never delivered with the stray one
    asm = BufferAssembler(classic=classic)
    rest = [f for i, f in enumerate(frames) if i != 1]
    assert all(asm.feed(f) is None for f in [stray, *rest])
    assert asm.faults["bad_buffer_crc"] == 1 and asm.completed == 0


@pytest.mark.parametrize("classic", VARIANTS)
def test_a_replayed_buffer_is_rejected_by_its_alive_counter(classic):
    c = np.zeros(128, np.uint16)
    asm = BufferAssembler(classic=classic)
    first = segment_buffer("ion", 1, 3, c, classic=classic, counter=3)
    assert sum(asm.feed(f) is not None for f in first) == 1
    # the same counter for another cycle: a replay (or a stuck sender)
    again = segment_buffer("ion", 1, 4, c, classic=classic, counter=3)
    assert sum(asm.feed(f) is not None for f in again) == 0
    assert asm.faults["repeated_counter"] == 1


def test_assembler_flush_bad_length_and_undefined_segment():
    faults = FaultCounters()
    asm = BufferAssembler(faults)
    f = segment_buffer("ion", 1, 1, np.zeros(128, np.uint16))
    asm.feed(f[0])
    short = f[1].__class__(
        arbitration_id=f[1].arbitration_id, data=bytes(f[1].data)[:8], is_fd=True,
        is_extended_id=False)
    assert asm.feed(short) is None
    # set the multiplexer to a segment the DBC does not define (position read from the DBC)
    mux = FULL.buffer("ion", classic=False).codec.mux
    word = int.from_bytes(bytes(f[2].data), "little")
    word = (word & ~(((1 << mux.length) - 1) << mux.start)) | (31 << mux.start)
    bad = f[2].__class__(
        arbitration_id=f[2].arbitration_id, data=word.to_bytes(len(f[2].data), "little"),
        is_fd=True, is_extended_id=False)
    assert asm.feed(bad) is None
    asm.flush()
    assert (faults["bad_length"], faults["out_of_range"], faults["incomplete_buffer"]) == (1, 1, 1)
    assert asm.pending == 0


def test_classic_cycle_low_byte_is_extended():
    asm = BufferAssembler(classic=True)
    c = np.zeros(128, np.uint16)
    done = [
        b
        for f in segment_buffer("ion", 1, 1000, c, classic=True, counter=0)
        if (b := asm.feed(f, cycle_hint=1001)) is not None
    ]
    assert done[0].cycle == 1000  # 1000 % 256 = 232, nearest to the hint
    nxt = [
        b for f in segment_buffer("ion", 1, 1001, c, classic=True, counter=1)[:-1]
        if (b := asm.feed(f)) is not None
    ]
    assert not nxt and asm.pending == 1  # a classic buffer waits for its check frame


def test_assembler_ignores_other_frames():
    asm = BufferAssembler()
    for msg in segment_buffer("ion", 1, 1, np.zeros(128, np.uint16), classic=True)[::32]:
        assert not asm.accepts(msg) and asm.feed(msg) is None and asm.faults.total == 0

"""E2E protection: CRC8 SAE J1850, the encoder, the per-node checker and its fault counters."""

from __future__ import annotations

import json
import math

import can
import canmatrix.formats
import numpy as np
import pytest

from dbc import (
    DBC_PATH,
    FRAME_REASONS,
    REASONS,
    Checker,
    Encoder,
    FaultCounters,
    crc8_sae_j1850,
    e2e_crc,
    load_contract,
    segment_buffer,
)
from dbc.contract import COMMAND_CYCLE_SIGNALS

CONTRACT = load_contract()

# AUTOSAR SWS CRC Library, CRC8 (SAE J1850) check values
AUTOSAR_VECTORS = [
    ("00000000", 0x59),
    ("F20183", 0x37),
    ("0FAA0055", 0x79),
    ("00FF5511", 0xB8),
    ("332255AABBCCDDEEFF", 0xCB),
    ("926B55", 0x8C),
    ("FFFFFFFF", 0x74),
    ("313233343536373839", 0x4B),  # "123456789": the catalogue check value
]

SAMPLE = {
    "HostCorrection": {
        "Cylinder": 3,
        "Cycle": 41,
        "Correction": -1.275,
        "PppEstimate": 16.35,
        "EstimateStatus": "ok",
        "FeedbackSource": "ion",
    },
    "EcuSpark": {
        "Cylinder": 2,
        "Cycle": 41,
        "SparkAdvance": 23.45,
        "Correction": 0.975,
        "ClosedLoop": 1,
        "Fallback": 0,
        "ClampActive": 1,
        "RateLimitActive": 0,
        "DeadlineMiss": 1,
    },
    "TestCellCommand": {
        "ClosedLoopEnable": 1,
        "FeedbackSource": "pressure",
        "FromCycle": 250,
        "PppReference": 16.0,
        "WaterInjection": 37.5,
    },
    "TestCellOperatingPoint": {
        "FromCycle": 70,
        "SpeedDemand": 1500,
        "ManifoldPressureDemand": 55.5,
    },
}
RECEIVER = {"HostCorrection": "ECU", "EcuSpark": "Plant", "TestCellCommand": "Host",
            "TestCellOperatingPoint": "Plant"}


def _host(cycle, cyl=1, **kw):
    return {
        "Cylinder": cyl,
        "Cycle": cycle,
        "Correction": 0.1,
        "PppEstimate": 15.0,
        "EstimateStatus": "ok",
        **kw,
    }


# --------------------------------------------------------------------------- CRC
@pytest.mark.parametrize(("hexdata", "crc"), AUTOSAR_VECTORS)
def test_crc8_autosar_vectors(hexdata, crc):
    assert crc8_sae_j1850(bytes.fromhex(hexdata)) == crc


def test_crc8_matches_crccheck_on_random_data():
    crccheck = pytest.importorskip("crccheck.crc")
    rng = np.random.default_rng(0)
    for n in range(0, 70):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc8_sae_j1850(data) == crccheck.Crc8SaeJ1850.calc(data)


def test_e2e_crc_covers_data_id_and_every_byte_but_the_crc():
    spec = CONTRACT.e2e("EcuSpark")
    msg = Encoder().encode("EcuSpark", SAMPLE["EcuSpark"])
    data = bytes(msg.data)
    did = bytes([spec.data_id & 0xFF, spec.data_id >> 8])
    body = data[: spec.crc_byte] + data[spec.crc_byte + 1 :]
    assert data[spec.crc_byte] == crc8_sae_j1850(did + body) == e2e_crc(spec, data)
    rng = np.random.default_rng(5)  # the folded register against the definition
    for payload in rng.integers(0, 256, (300, len(data)), dtype=np.uint8):
        b = payload.tobytes()
        assert e2e_crc(spec, b) == crc8_sae_j1850(did + b[: spec.crc_byte]
                                                  + b[spec.crc_byte + 1:])
    other = type(spec)(spec.data_id ^ 1, spec.crc_byte, spec.counter, spec.max_delta)
    assert e2e_crc(other, data) != e2e_crc(spec, data)


def test_data_ids_come_from_the_dbc():
    cm = canmatrix.formats.loadp(str(DBC_PATH))[""]
    for name in SAMPLE:
        assert CONTRACT.e2e(name).data_id == int(cm.frame_by_name(name).attributes["E2EDataID"])
        assert CONTRACT.e2e(name).max_delta == int(
            cm.frame_by_name(name).attributes.get("E2EMaxDeltaCounter", 2)
        )


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("name", list(SAMPLE))
def test_encode_check_round_trip(name):
    enc, rx = Encoder(), Checker(RECEIVER[name], confirm_new_streams=False)
    for k in range(20):  # counter wraps past 15
        values = dict(SAMPLE[name])
        if "Cycle" in values:
            values["Cycle"] = 65_530 + k  # cycle wraps too
        msg = enc.encode(name, values)
        assert not msg.is_fd and len(msg.data) == 8
        r = rx.check(msg, expect_cycle=values.get("Cycle"))
        assert r is not None and r.ok, r
        assert r.signals["AliveCounter"] == k % 16
        for sig, v in values.items():
            if sig == "Cycle":
                assert r.signals[sig] == v % 65536
            elif isinstance(v, str):
                assert r.signals[sig] == v
            else:
                assert r.signals[sig] == pytest.approx(v, abs=1e-9)
    assert rx.faults.total == 0


def test_resolution_of_correction_and_spark():
    enc, rx = Encoder(), Checker("Plant", confirm_new_streams=False)
    r = rx.check(
        enc.encode(
            "EcuSpark", {"Cylinder": 1, "Cycle": 0, "SparkAdvance": 12.34, "Correction": 0.0333}
        )
    )
    assert abs(r.signals["SparkAdvance"] - 12.34) <= 0.05  # <= 0.1 deg resolution
    assert abs(r.signals["Correction"] - 0.0333) <= 0.025


def test_encoder_defaults_required_and_unknown_signals():
    enc = Encoder()
    enc.encode("EcuSpark", {"Cylinder": 1, "Cycle": 1, "SparkAdvance": 10, "Correction": 0})
    with pytest.raises(Exception, match="SparkAdvance"):
        enc.encode("EcuSpark", {"Cylinder": 1, "Cycle": 1, "Correction": 0})
    with pytest.raises(Exception, match="Typo"):
        enc.encode(
            "EcuSpark", {"Cylinder": 1, "Cycle": 1, "SparkAdvance": 1, "Correction": 0, "Typo": 1}
        )
    with pytest.raises(Exception):  # noqa: B017 - outside the DBC's range
        enc.encode("EcuSpark", {"Cylinder": 1, "Cycle": 1, "SparkAdvance": 75, "Correction": 0})
    hb = Checker("Recorder", confirm_new_streams=False).check(
        enc.encode("HeartbeatEcu", {"NodeState": "running", "Uptime": 1.5})
    )
    assert hb.ok and hb.signals["NodeState"] == "running" and hb.signals["FaultCount"] == 0


def test_counters_are_per_message_and_cylinder():
    enc, rx = Encoder(), Checker("ECU")
    for k in range(10):
        for cyl in (1, 3, 4, 2):
            r = rx.check(enc.encode("HostCorrection", _host(k, cyl)))
            assert r.ok and r.signals["AliveCounter"] == k % 16
    assert rx.faults.total == 0


# --------------------------------------------------------------------------- rejections
def test_each_rejection_reason_is_reported_and_counted():
    faults = FaultCounters()
    enc, rx = Encoder(), Checker("Recorder", faults=faults)
    first = enc.encode("HostCorrection", _host(1))
    assert rx.check(first).ok

    corrupt = bytearray(enc.encode("HostCorrection", _host(2)).data)
    corrupt[5] ^= 0x10
    assert (
        rx.check(
            can.Message(arbitration_id=first.arbitration_id, is_extended_id=False, data=corrupt)
        ).reason
        == "bad_crc"
    )

    assert rx.check(first).reason == "repeated_counter"

    for k in range(3):  # frames lost on the way: counter jumps by 4 > max delta 2
        enc.encode("HostCorrection", _host(3 + k))
    assert rx.check(enc.encode("HostCorrection", _host(6))).reason == "stale_counter"
    assert rx.check(enc.encode("HostCorrection", _host(7))).ok  # re-synchronised

    assert rx.check(enc.encode("HostCorrection", _host(8)), expect_cycle=9).reason == (
        "unexpected_cycle"
    )
    late = rx.check(
        enc.encode("HostCorrection", _host(3)), expect_cycle=lambda name, cyl, cycle: cycle >= 8
    )
    assert late.reason == "unexpected_cycle"

    assert (
        rx.check(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\0")).reason
        == "unknown_id"
    )
    assert (
        rx.check(
            can.Message(arbitration_id=first.arbitration_id, is_extended_id=True, data=first.data)
        ).reason
        == "unknown_id"
    )

    assert (
        rx.check(
            can.Message(
                arbitration_id=first.arbitration_id,
                is_extended_id=False,
                data=bytes(first.data)[:7],
            )
        ).reason
        == "bad_length"
    )

    ion = segment_buffer("ion", 1, 1, np.zeros(128, np.uint16))[0]
    mux = CONTRACT.buffer("ion").codec.mux
    word = int.from_bytes(bytes(ion.data), "little") | (((1 << mux.length) - 1) << mux.start)
    bad_mux = can.Message(
        arbitration_id=ion.arbitration_id,
        is_extended_id=False,
        is_fd=True,
        data=word.to_bytes(len(ion.data), "little"),
    )
    assert rx.check(bad_mux).reason == "decode_error"

    assert {r: faults[r] for r in FRAME_REASONS} == {
        "bad_crc": 1,
        "repeated_counter": 1,
        "stale_counter": 1,
        "unexpected_cycle": 2,
        "unknown_id": 2,
        "bad_length": 1,
        "decode_error": 1,
        "implausible": 0,
    }
    assert faults.by_message()["HostCorrection"]["unexpected_cycle"] == 2
    assert faults.by_message()["0x7FF"] == {"unknown_id": 1}


def test_max_delta_is_configurable():
    enc = Encoder()
    strict, lenient = Checker("ECU", max_delta=1), Checker("ECU", max_delta={"HostCorrection": 5})
    frames = [enc.encode("HostCorrection", _host(k)) for k in range(6)]
    for rx in (strict, lenient):
        assert rx.check(frames[0]).ok
    assert strict.check(frames[2]).reason == "stale_counter"  # delta 2 > 1
    assert lenient.check(frames[5]).ok  # delta 5 <= 5


def test_cycle_expectation_wraps_and_ignores_messages_without_cycle():
    enc, rx = Encoder(), Checker("Host", confirm_new_streams=False)
    assert rx.check(
        enc.encode(
            "EcuSpark", {"Cylinder": 1, "Cycle": 65_536 + 7, "SparkAdvance": 5, "Correction": 0}
        ),
        expect_cycle=7,
    ).ok
    assert rx.check(enc.encode("TestCellCommand", SAMPLE["TestCellCommand"]), expect_cycle=123).ok


def test_node_subscription_follows_dbc_receivers():
    ecu = Checker("ECU")
    ion = segment_buffer("ion", 1, 1, np.zeros(128, np.uint16))[0]
    assert ecu.check(ion) is None  # the ECU does not receive ion buffers
    assert "HostCorrection" in ecu.subscribed() and "EcuSpark" not in ecu.subscribed()
    # the plant hears HostCorrection: in lockstep it is the cue for the next combustion
    assert Checker("Plant").check(Encoder().encode("HostCorrection", _host(1))).ok
    assert Checker("Plant").check(ion) is None  # the plant does not listen to its own buffers
    with pytest.raises(ValueError):
        Checker("Nobody")


def test_garbage_never_raises():
    rng = np.random.default_rng(2)
    rx = Checker("Recorder", classic=None)
    ids = [m.frame_id for m in rx.contract.db.messages] + [0, 0x7FF, 0x123]
    seen = set()
    for _ in range(3000):
        n = int(rng.choice([0, 1, 7, 8, 9, 12, 48, 64]))
        msg = can.Message(
            arbitration_id=int(rng.choice(ids)),
            is_extended_id=bool(rng.random() < 0.1),
            is_fd=n > 8,
            data=rng.integers(0, 256, n, dtype=np.uint8).tobytes(),
        )
        r = rx.check(msg, expect_cycle=int(rng.integers(0, 65536)))
        assert r is None or r.reason is None or r.reason in FRAME_REASONS
        seen.add(None if r is None else r.reason)
    assert {"bad_crc", "bad_length", "unknown_id"} <= seen
    assert rx.check(can.Message(is_error_frame=True)) is None


def test_fault_counters_dict_like_and_json_ready():
    f = FaultCounters()
    assert set(f) == set(REASONS) and all(v == 0 for v in f.values()) and len(f) == len(REASONS)
    f.count("bad_crc", "EcuSpark", 2)
    f.count("incomplete_buffer")
    assert f["bad_crc"] == 2 and f.total == 3 and dict(f)["incomplete_buffer"] == 1
    out = json.loads(json.dumps(f.as_dict()))
    assert out["total"] == 3 and out["by_message"] == {"EcuSpark": {"bad_crc": 2}}
    with pytest.raises(ValueError):
        f.count("no_such_reason")


def _random_values(m, rng: np.random.Generator, outside: str | None = None) -> dict:
    """Physical values on each signal's raw grid inside the DBC's range (one signal
    ``outside`` it, if named)."""
    values = {}
    for s in m.signals:
        if s.choices:
            values[s.name] = str(rng.choice([str(v) for v in s.choices.values()]))
            continue
        bits = s.length - 1 if s.is_signed else s.length
        raw_lo, raw_hi = (-(1 << bits), (1 << bits) - 1) if s.is_signed else (0, (1 << bits) - 1)
        lo = s.minimum if s.minimum is not None else raw_lo * s.scale + s.offset
        hi = s.maximum if s.maximum is not None else raw_hi * s.scale + s.offset
        raw = int(rng.integers(math.ceil((lo - s.offset) / s.scale),
                               math.floor((hi - s.offset) / s.scale) + 1))
        values[s.name] = raw * s.scale + s.offset if s.name != outside else hi + abs(s.scale)
    return values


def test_encoder_packs_exactly_what_cantools_strict_packs_and_refuses_the_same():
    """The encoder checks ranges itself and packs without cantools' checks (for speed):
    on every message of both variants, random in-range values give cantools' bytes
    (CRC and counter aside), and a value beyond a signal's range is refused, naming it."""
    rng = np.random.default_rng(7)
    for classic in (False, True):
        contract = load_contract(classic)
        enc = Encoder(classic)
        for m in contract.db.messages:
            if contract.buffer_for_id(m.frame_id) is not None:
                continue  # buffers have their own codec (test_dbc)
            spec = contract.e2e(m.name)
            for _ in range(20):
                values = _random_values(m, rng)
                ours = bytearray(enc.encode(m.name, values).data)
                values.pop("Crc", None)
                if spec is not None:
                    values["AliveCounter"] = m.decode(bytes(ours))["AliveCounter"]
                    values["Crc"] = 0
                    ours[spec.crc_byte] = 0
                ref = m.encode(values, scaling=True, strict=True)
                assert bytes(ours) == ref, m.name
            numeric = [s for s in m.signals if not s.choices
                       and s.name not in ("Crc", "AliveCounter")
                       and contract.cycle_signal(m) is not s
                       and s.name not in COMMAND_CYCLE_SIGNALS]  # these wrap (below)
            for s in numeric:
                with pytest.raises(ValueError, match=f"{m.name}.{s.name}"):
                    enc.encode(m.name, _random_values(m, rng, outside=s.name))
                with pytest.raises(Exception):  # noqa: B017 - cantools refuses it too
                    m.encode(_random_values(m, rng, outside=s.name), scaling=True, strict=True)


def test_command_cycles_wrap_like_the_cycle_counter_past_65535():
    """A test cell running past 65,535 cycles sends its FromCycle (and NextStepCycle,
    past 2**32) modulo the field (cantools would refuse them); receivers extend them."""
    enc, rx = Encoder(), Checker("Plant", confirm_new_streams=False)
    sent = enc.encode("TestCellCommand", {**SAMPLE["TestCellCommand"], "FromCycle": 70_000})
    assert rx.check(sent).signals["FromCycle"] == 70_000 - 65_536
    sched = enc.encode("TestCellSchedule", {"NextStepCycle": 2**32 + 5, "StepPending": 1,
                                            "EngineSeen": 1, "StepsLeft": 1})
    assert rx.check(sched).signals["NextStepCycle"] == 5  # 32 bits: wraps only there


def test_scalar_codec_is_bit_exact_with_cantools_on_every_scalar_message():
    """dbc.scalar_codec against cantools: random payloads decode to the same values
    (and types), and random in-range values encode to the same bytes."""
    from dbc.scalar_codec import ScalarCodec

    rng = np.random.default_rng(11)
    contract = load_contract(None)
    covered = 0
    for m in contract.db.messages:
        codec = ScalarCodec.for_message(m)
        if contract.buffer_for_id(m.frame_id) is not None:
            assert codec is None  # multiplexed: left to cantools
            continue
        assert codec is not None, m.name
        covered += 1
        for _ in range(200):
            data = rng.integers(0, 256, m.length, dtype=np.uint8).tobytes()
            want = m.decode(data, decode_choices=False, scaling=True)
            got = codec.decode(data)
            assert got == want and [type(v) for v in got.values()] == \
                [type(v) for v in want.values()], m.name
            values = _random_values(m, rng)
            assert codec.encode(values) == m.encode(values, scaling=True, strict=True), m.name
    assert covered >= 10


# --------------------------------------------------------------------------- resync, plausibility
def test_a_forged_frame_with_a_matching_crc_does_not_move_the_counter():
    """A stray frame whose CRC happens to match (1 in 256) jumps the counter: it is
    rejected and the real stream goes on undisturbed; a sender that really restarted
    is believed from its second frame, once its new counter has advanced."""
    enc, rx = Encoder(), Checker("ECU")
    assert all(rx.check(enc.encode("HostCorrection", _host(k))).ok for k in range(5))
    forged = Encoder()
    forged.encode("HostCorrection", {**_host(5), "AliveCounter": 12})
    assert rx.check(forged.encode("HostCorrection", _host(5))).reason == "stale_counter"
    assert rx.check(enc.encode("HostCorrection", _host(5))).ok  # the real one: no loss
    assert rx.check(enc.encode("HostCorrection", _host(6))).ok
    restarted = Encoder()  # counters from 0 again
    assert rx.check(restarted.encode("HostCorrection", _host(7))).reason == "stale_counter"
    assert rx.check(restarted.encode("HostCorrection", _host(8))).ok
    assert rx.faults["stale_counter"] == 2 and rx.faults.total == 2


def test_frames_about_another_engine_are_implausible_and_change_nothing():
    from dbc.plausibility import CycleWindow

    window = CycleWindow(cylinders=(1,))
    enc, rx = Encoder(), Checker("Host", window=window)

    def state(cyl, cycle, sender=enc):
        return sender.encode("EngineState", {"Cylinder": cyl, "Cycle": cycle, "EngineSpeed": 1500,
                                          "ManifoldPressure": 55.0, "WaterInjection": 0.0})

    window.note_cycle(1, 99)  # the engine has been running for a while
    assert rx.check(state(1, 100)).ok and window.present(1) == 100
    stray = Encoder()  # another sender: its counters are its own
    assert rx.check(state(5, 100, stray)).reason == "implausible"  # a cylinder not in the run
    assert rx.check(state(1, 8824, stray)).reason == "implausible"  # far ahead: not the engine
    assert rx.check(state(1, 99, stray)).reason == "implausible"  # the engine never goes back
    assert window.present(1) == 100
    spark = {"Cylinder": 1, "SparkAdvance": 20.0, "Correction": 0.0}
    assert rx.check(enc.encode("EcuSpark", {**spark, "Cycle": 100})).ok
    assert rx.check(stray.encode("EcuSpark", {**spark, "Cycle": 65535})).reason == "implausible"
    assert rx.check(enc.encode("EcuSpark", {**spark, "Cycle": 101})).ok  # the counter went on
    assert rx.check(state(1, 103)).ok and window.present(1) == 103  # lost frames: fine
    assert rx.faults["implausible"] == 4 and rx.faults.total == 4
    assert rx.faults.by_message() == {"EngineState": {"implausible": 3},
                                      "EcuSpark": {"implausible": 1}}


def test_a_node_that_joins_a_running_engine_follows_it_from_its_second_engine_state():
    """Before its first EngineState a node takes the engine to be starting (cycle 0); a
    node started late (a restarted host) finds the engine at 5,000: the first frame is
    implausible, the next one that follows on moves the window there. One stray frame
    cannot move it; the real stream moves it back."""
    from dbc.plausibility import CycleWindow

    window = CycleWindow(cylinders=(1,))
    enc, rx = Encoder(), Checker("Host", window=window)

    def state(cycle, sender=enc):
        return sender.encode("EngineState", {"Cylinder": 1, "Cycle": cycle, "EngineSpeed": 1500,
                                             "ManifoldPressure": 55.0})

    assert rx.check(state(5000)).reason == "implausible" and window.present(1) is None
    assert rx.check(state(5001)).ok and window.present(1) == 5001
    stray = Encoder()
    stray.encode("EngineState", {"Cylinder": 1, "Cycle": 0, "EngineSpeed": 1500,
                                 "ManifoldPressure": 55.0, "AliveCounter": 9})
    assert rx.check(state(30_000, stray)).reason == "implausible"
    assert rx.check(state(5002)).ok and window.present(1) == 5002


def test_a_new_stream_of_a_cyclic_message_is_believed_from_its_second_frame():
    """Test-cell commands and heartbeats come every 100 ms: the first frame of a stream
    (a node starting, or a stray frame before it) is not acted upon and not a fault."""
    enc, rx = Encoder(), Checker("Plant")
    command = {"ClosedLoopEnable": 1, "PppReference": 16.0}
    first = rx.check(enc.encode("TestCellCommand", command))
    assert first.reason == "unconfirmed" and rx.unconfirmed == 1 and rx.faults.total == 0
    assert rx.check(enc.encode("TestCellCommand", command)).ok
    hb = rx.check(enc.encode("HeartbeatEcu", {"NodeState": "stopping", "Uptime": 1.0}))
    assert hb.reason == "unconfirmed"  # a lone (stray) "stopping" stops nothing

"""Bad input at the edge of each node: counted, never fatal, and it changes nothing."""

import numpy as np
import pytest
from can import Message

from dbc import Checker, Encoder, segment_buffer
from ecu.config import EcuConfig
from ecu.node import EcuNode
from ionspark.recorder import RecorderNode
from ionspark.testcell import CellState, TestCellNode
from pc_host.node import HostConfig, HostNode
from plant.node import PlantNode, PlantNodeConfig

ENC = Encoder()


def garbage(rng, n=400):
    """Unknown IDs, wrong lengths, random payloads on real IDs, error/remote frames."""
    from dbc import load_database

    ids = [m.frame_id for m in load_database(None).messages] + [0x7FF, 0x123, 0x0]
    out = []
    for _ in range(n):
        fid = int(rng.choice(ids))
        length = int(rng.choice([0, 3, 8, 12, 64]))
        out.append(Message(arbitration_id=fid, is_extended_id=False,
                           is_fd=length > 8, data=rng.integers(0, 256, length).tolist()))
    out.append(Message(arbitration_id=0x100, is_error_frame=True))
    out.append(Message(arbitration_id=0x110, is_remote_frame=True, dlc=8))
    return out


def nodes():
    return [PlantNode(PlantNodeConfig(cycles=3)), EcuNode(EcuConfig(closed_loop=True)),
            HostNode(HostConfig()), TestCellNode(CellState(), []), RecorderNode(None)]


@pytest.mark.parametrize("node", nodes(), ids=lambda n: n.name)
def test_garbage_never_crashes_a_node_and_is_counted(node):
    node.start(0.0)
    rng = np.random.default_rng(3)
    for i, msg in enumerate(garbage(rng)):
        node.on_frame(msg, 0.001 * i)
    assert node.faults.total > 0
    assert node.faults["unknown_id"] > 0


def test_bad_crc_and_stale_counter_change_nothing_in_the_ecu():
    ecu = EcuNode(EcuConfig(closed_loop=True))
    ecu.start(0.0)
    state = ENC.encode("EngineState", {"Cylinder": 1, "Cycle": 0, "EngineSpeed": 2000.0,
                                      "ManifoldPressure": 50.0})
    first = ecu.on_frame(state, 0.0)[0]
    good = ENC.encode("HostCorrection", {"Cylinder": 1, "Cycle": 0, "Correction": 3.0,
                                         "PppEstimate": 20.0, "EstimateStatus": "ok"})
    bad = bytearray(good.data)
    bad[0] ^= 0xFF  # CRC byte
    ecu.on_frame(Message(arbitration_id=good.arbitration_id, data=bad, is_extended_id=False),
                 0.01)
    assert ecu.faults["bad_crc"] == 1 and ecu.logic.state(1).target_correction_deg == 0.0
    ecu.on_frame(good, 0.02)
    ecu.on_frame(good, 0.03)  # the same frame again: repeated counter
    assert ecu.faults["repeated_counter"] == 1
    stale = ENC.encode("HostCorrection", {"Cylinder": 1, "Cycle": 0, "Correction": -9.0,
                                          "PppEstimate": 20.0, "EstimateStatus": "ok",
                                          "AliveCounter": 9})
    ecu.on_frame(stale, 0.04)
    assert ecu.faults["stale_counter"] == 1
    assert ecu.logic.state(1).target_correction_deg == pytest.approx(3.0)  # the good one
    old = ENC.encode("HostCorrection", {"Cylinder": 1, "Cycle": 40, "Correction": 7.0,
                                        "PppEstimate": 20.0, "EstimateStatus": "ok"})
    ecu.on_frame(old, 0.05)  # 40 cycles ahead of the engine: not about this engine
    assert ecu.faults["implausible"] == 1
    ahead = ENC.encode("HostCorrection", {"Cylinder": 1, "Cycle": 1, "Correction": 7.0,
                                          "PppEstimate": 20.0, "EstimateStatus": "ok"})
    ecu.on_frame(ahead, 0.06)  # plausible, but not the cycle the ECU waits for
    assert ecu.faults["unexpected_cycle"] == 1
    nxt = ENC.encode("EngineState", {"Cylinder": 1, "Cycle": 1, "EngineSpeed": 2000.0,
                                    "ManifoldPressure": 50.0})
    spark = Checker("Plant").check(ecu.on_frame(nxt, 0.1)[0]).signals
    assert spark["Correction"] == pytest.approx(3.0)
    assert Checker("Plant").check(first).signals["Correction"] == 0.0


def test_ecu_watchdog_falls_back_when_the_host_is_silent_and_recovers():
    # real-time pacing: the ECU fires at once instead of waiting for the host
    ecu = EcuNode(EcuConfig(closed_loop=True, watchdog_cycles=3, rate_limit_deg=20.0),
                  pace="realtime")
    ecu.start(0.0)
    plant_rx = Checker("Plant")

    def fire(k):
        state = ENC.encode("EngineState", {"Cylinder": 1, "Cycle": k, "EngineSpeed": 2000.0,
                                          "ManifoldPressure": 50.0})
        return plant_rx.check(ecu.on_frame(state, 0.01 * k)[0]).signals

    fire(0)
    ecu.on_frame(ENC.encode("HostCorrection", {"Cylinder": 1, "Cycle": 0, "Correction": 4.0,
                                               "PppEstimate": 20.0, "EstimateStatus": "ok"}), 0)
    flags = [fire(k) for k in range(1, 7)]
    assert flags[0]["Correction"] == pytest.approx(4.0) and not flags[0]["Fallback"]
    assert [f["Fallback"] for f in flags] == [0, 0, 0, 1, 1, 1]
    assert flags[-1]["Correction"] == pytest.approx(0.0)
    assert sum(f["DeadlineMiss"] for f in flags) == 5
    ecu.on_frame(ENC.encode("HostCorrection", {"Cylinder": 1, "Cycle": 6, "Correction": 1.0,
                                               "PppEstimate": 17.0, "EstimateStatus": "ok"}), 1)
    back = fire(7)
    assert not back["Fallback"] and back["Correction"] == pytest.approx(1.0)


def test_plant_misfires_when_no_spark_command_arrives():
    plant = PlantNode(PlantNodeConfig(cycles=2, spark_timeout_s=0.01, answer_timeout_s=0.01))
    out = plant.start(0.0)
    out += plant.on_timer(0.02)  # the ECU never answers
    truth = [Checker("Recorder", classic=None).check(m) for m in out]
    truth = [t.signals for t in truth if t is not None and t.ok and t.name == "PlantTruth"]
    assert truth and truth[0]["Misfire"] == 1
    assert plant.spark_missing == 1 and plant.misfires == 1


def test_host_drops_an_incomplete_buffer_and_answers_so():
    host = HostNode(HostConfig(buffer_timeout_s=0.01))
    host.start(0.0)
    spark = ENC.encode("EcuSpark", {"Cylinder": 1, "Cycle": 0, "SparkAdvance": 20.0,
                                    "Correction": 0.0})
    host.on_frame(spark, 0.0)
    frames = segment_buffer("ion", 1, 0, np.full(128, 400, np.uint16))
    for f in frames[:-1]:  # the last segment is lost
        assert host.on_frame(f, 0.001) == []
    answer = host.on_timer(0.02)
    rx = [Checker("ECU").check(m) for m in answer]
    sig = [r.signals for r in rx if r is not None and r.ok and r.name == "HostCorrection"][0]
    assert sig["EstimateStatus"] == "incomplete_buffer"
    assert sig["Correction"] == 0.0
    assert host.faults["incomplete_buffer"] == 1


def test_a_stray_stopping_heartbeat_does_not_end_the_recording():
    """The recorder drains and stops after the plant says "stopping"; a "stopping"
    that the plant's next heartbeat contradicts (a stray frame whose CRC matched) is
    forgotten, and the recorder goes on."""
    rec = RecorderNode(None)
    rec.start(0.0)
    plant = Encoder()

    def beat(state, now):
        rec.on_frame(plant.encode("HeartbeatPlant", {"NodeState": state, "Uptime": now}), now)

    beat("running", 0.0)
    beat("running", 0.1)
    beat("stopping", 0.15)  # stray
    beat("running", 0.2)
    for t in (0.3, 0.4, 0.5):
        rec.on_timer(t)
    assert not rec.finished
    beat("stopping", 0.6)  # the plant's own
    for t in (0.7, 0.8, 0.9):
        rec.on_timer(t)
    assert rec.finished


def test_a_cycle_without_its_spark_command_keeps_the_correction_the_ecu_holds():
    """Buffers without their EcuSpark (the spark command missed the latch: a misfire)
    are answered "misfire" with the correction the ECU last applied, not 0: a late
    latch must not reset the ECU's integrator."""
    host = HostNode(HostConfig())
    host.start(0.0)
    read = Checker("ECU")
    ion = np.full(128, 400, np.uint16)

    def correction(frames):
        rx = [read.check(m) for m in frames]
        return [r.signals for r in rx if r is not None and r.ok and r.name == "HostCorrection"]

    host.on_frame(ENC.encode("EcuSpark", {"Cylinder": 1, "Cycle": 0, "SparkAdvance": 20.0,
                                          "Correction": 3.0, "ClosedLoop": 1}), 0.0)
    out = []
    for f in segment_buffer("ion", 1, 0, ion, counter=0):
        out += host.on_frame(f, 0.001)
    assert correction(out)  # cycle 0 answered
    out = []
    for f in segment_buffer("ion", 1, 1, ion, counter=1):  # cycle 1: no EcuSpark
        out += host.on_frame(f, 0.1)
    sig = correction(out)[0]
    assert sig["EstimateStatus"] == "misfire" and sig["Correction"] == pytest.approx(3.0)

"""The peer watch (dbc.peers) and what each node does when a peer's heartbeat stops."""

import pytest

from dbc import Checker, Encoder, load_contract
from dbc.peers import DEAD_PERIODS, PeerWatch, dead_after_s, heartbeat_period_s
from ecu.config import EcuConfig
from ecu.node import EcuNode
from ionspark.recorder import RecorderNode
from ionspark.testcell import CellState, TestCellNode
from pc_host.node import HostConfig, HostNode
from plant.node import PlantNode, PlantNodeConfig

ENC = Encoder()
CONTRACT = load_contract(False)


def beat(node: str, state: str = "running"):
    return ENC.encode(CONTRACT.heartbeat(node).name, {
        "NodeState": state, "Uptime": 0.0, "FaultCount": 0})


def test_the_dead_peer_time_is_heartbeat_periods_by_pace():
    period = heartbeat_period_s(CONTRACT, "Plant")
    assert period == pytest.approx(0.1)  # the DBC's GenMsgCycleTime
    assert dead_after_s(period, "realtime") == pytest.approx(DEAD_PERIODS["realtime"] * 0.1)
    assert dead_after_s(period, "lockstep") == pytest.approx(DEAD_PERIODS["lockstep"] * 0.1)
    with pytest.raises(ValueError, match="pace"):
        dead_after_s(period, "warp")


def watch(me: str = "ECU", pace: str = "realtime"):
    # the peer watch on its own: every heartbeat believed (a node believes a new
    # heartbeat stream from its second frame on, see introduce)
    return PeerWatch(CONTRACT, me, pace), Checker(me, confirm_new_streams=False)


def introduce(node, name: str, now: float) -> None:
    """Two heartbeats of ``name``: a node believes a new stream from its second frame."""
    for _ in range(2):
        node.on_frame(beat(name), now)


def feed(w, rx, msg, now):
    r = rx.check(msg)
    return w.heard(r.name, r.signals, now)


def test_a_peer_never_heard_is_not_watched_and_one_heard_is_lost_after_its_silence():
    w, rx = watch()
    t = 0.0
    for _ in range(30):  # the node's own heartbeat timer, nothing heard yet
        t += 0.1
        assert w.check(t) == []
    assert feed(w, rx, beat("Plant"), t)
    assert not feed(w, rx, ENC.encode("EngineState", {"Cylinder": 1, "Cycle": 0,
                                                      "EngineSpeed": 1000.0,
                                                      "ManifoldPressure": 55.0}), t)
    gone = []
    while not gone:
        t += 0.1
        gone = w.check(t)
    assert gone == ["Plant"] and w.gone("Plant")
    assert t == pytest.approx(3.0 + 2.0, abs=0.11)  # heard at 3.0 s, 2 s of silence
    assert w.check(t + 1.0) == []  # reported once
    assert w.summary()["Plant"] == {"lost": 1, "ended": 0, "returned": 0, "gone": True,
                                    "longest_gap_s": 0.0, "events": [[pytest.approx(5.0, abs=0.11),
                                                                      "lost"]]}


def test_a_peer_that_said_stopping_has_ended_and_one_heard_again_has_returned():
    w, rx = watch("Host")
    feed(w, rx, beat("Plant", "stopping"), 0.0)
    feed(w, rx, beat("ECU"), 0.0)
    t, gone = 0.0, []
    while len(gone) < 2:
        t += 0.1
        gone += w.check(t)
    assert sorted(gone) == ["ECU", "Plant"]
    feed(w, rx, beat("ECU"), t + 0.1)  # a restarted ECU
    s = w.summary()
    assert (s["Plant"]["ended"], s["Plant"]["lost"]) == (1, 0)
    assert (s["ECU"]["lost"], s["ECU"]["returned"], s["ECU"]["gone"]) == (1, 1, False)
    assert [e[1] for e in s["ECU"]["events"]] == ["lost", "returned"]


def test_the_watchers_own_stall_is_not_its_peers_silence():
    """A process the OS did not run for 10 s (a loaded machine) wakes up before it has
    read what its peers sent meanwhile: at most STALL_PERIODS of that gap count."""
    w, rx = watch()
    feed(w, rx, beat("Plant"), 0.0)
    assert w.check(10.0) == []
    feed(w, rx, beat("Plant"), 10.01)
    assert w.summary()["Plant"]["lost"] == 0


def test_lockstep_waits_longer():
    w, rx = watch(pace="lockstep")
    feed(w, rx, beat("Plant"), 0.0)
    dead = dead_after_s(0.1, "lockstep")
    assert dead > dead_after_s(0.1, "realtime")
    t = 0.0
    while t < dead - 0.1:
        t += 0.1
        assert w.check(t) == []
    while t < dead + 0.2:
        t += 0.1
        if w.check(t):
            break
    assert w.gone("Plant")


def silence_plant(node, heard_at: float = 0.0, step: float = 0.1, until: float = 10.0):
    """Give ``node`` a plant heartbeat, then only its own timers until it stops."""
    node.start(heard_at)
    introduce(node, "Plant", heard_at)
    t = heard_at
    while not node.finished and t < until:
        t += step
        node.on_timer(t)
    return t


@pytest.mark.parametrize("make", [
    lambda: EcuNode(EcuConfig(closed_loop=True), pace="realtime"),
    lambda: HostNode(HostConfig(), pace="realtime"),
    lambda: TestCellNode(CellState(), [], pace="realtime"),
    lambda: RecorderNode(None, pace="realtime"),
], ids=["ecu", "host", "testcell", "recorder"])
def test_every_node_but_the_plant_ends_when_the_plant_is_gone(make):
    node = make()
    t = silence_plant(node)
    assert node.finished and t == pytest.approx(2.0, abs=0.11)
    assert node.stop_reason == "the plant's heartbeat stopped"
    assert node.peers.summary()["Plant"]["lost"] == 1


def test_the_plant_counts_a_lost_ecu_and_goes_on():
    plant = PlantNode(PlantNodeConfig(cycles=50), pace="realtime")  # 4 s of crank
    plant.start(0.0)
    introduce(plant, "ECU", 0.0)
    t = 0.0
    while t < 3.0:
        t += 0.05
        plant.on_timer(t)
    assert not plant.finished and plant.published > 0
    assert plant.peers.summary()["ECU"]["lost"] == 1


def test_the_runner_reports_the_peers_and_why_a_node_stopped():
    import can

    from dbc.runtime import NodeRunner

    ecu = EcuNode(EcuConfig(), pace="realtime")
    with can.Bus(interface="virtual", channel="peers-test") as bus:
        runner = NodeRunner(ecu, bus)
        silence_plant(ecu)
        s = runner.summary()
    assert s["stop_reason"] == "the plant's heartbeat stopped"
    assert s["peers"]["Plant"]["lost"] == 1

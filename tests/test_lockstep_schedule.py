"""The test cell's cycles: a late test cell delays a lockstep loop, never moves its step,
and its commands land on their cycle past the 16-bit wrap of the cycle fields.

Nothing else in lockstep waits for the test cell, so a change is only on time if the
test cell reacts to EngineState within its lead (two cycles). On a loaded machine it
may not; the plant then holds the cycle that ``TestCellSchedule`` announced until the
change has arrived (or a timeout). These tests drive the two nodes by hand, with the
ECU's and the host's answers made up, so the test cell's lateness is exact.
"""

import pytest

from dbc import Checker, Encoder, extend_from_cycle, extend_next_cycle
from ecu.config import EcuConfig
from ecu.node import EcuNode
from ionspark.recorder import commanded_at
from ionspark.testcell import CellState, Step, TestCellNode
from plant.node import PlantNode, PlantNodeConfig

ENC = Encoder()
E2E_FIELDS = ("Crc", "AliveCounter")


def decoded(frames, name):
    """The signals of the ``name`` frames among ``frames`` (their E2E fields aside),
    read by a checker of their own: each batch is checked, not the tests' order."""
    read = Checker("Recorder", classic=None, confirm_new_streams=False)
    rx = [read.check(m) for m in frames]
    return [{k: v for k, v in r.signals.items() if k not in E2E_FIELDS}
            for r in rx if r is not None and r.ok and r.name == name]


def answer(plant, state, now=0.0):
    """The made-up ECU's spark and host's correction for one EngineState, fed to the
    plant; what the plant sends back (its buffers, the next EngineState)."""
    key = {"Cylinder": int(state["Cylinder"]), "Cycle": int(state["Cycle"])}
    return (plant.on_frame(ENC.encode("EcuSpark", {
        **key, "SparkAdvance": 20.0, "Correction": 0.0}), now)
        + plant.on_frame(ENC.encode("HostCorrection", {
            **key, "Correction": 0.0, "PppEstimate": 16.0, "EstimateStatus": "ok"}), now))


class Loop:
    """A lockstep plant whose ECU and host answer at once. A ``prompt`` test cell sees
    each plant frame as it is sent; otherwise only when the test calls
    :meth:`cell_catches_up`."""

    def __init__(self, cycles=8, step_cycle=4, timeout_s=5.0, prompt=False):
        self.plant = PlantNode(PlantNodeConfig(cycles=cycles, answer_timeout_s=timeout_s,
                                               spark_timeout_s=timeout_s))
        self.cell = TestCellNode(CellState(), [Step(cycle=step_cycle, water=1.0)])
        self.prompt = prompt
        self.to_cell = []  # plant frames the test cell has not seen yet
        self.states = []  # EngineState signals, in order
        self.now = 0.0
        self.feed(introduced(self.cell, self.now))  # initial command and schedule
        self.take(self.plant.start(self.now))

    def feed(self, frames):
        """Test-cell frames to the plant (what the plant answers goes round the loop)."""
        for m in frames:
            self.take(self.plant.on_frame(m, self.now))

    def take(self, frames):
        """Plant frames: the test cell may see them; the made-up ECU and host answer
        each EngineState at once."""
        self.to_cell += frames
        if self.prompt:
            self.cell_catches_up()
        for s in decoded(frames, "EngineState"):
            self.states.append(s)
            self.take(answer(self.plant, s, self.now))

    def cell_catches_up(self):
        frames, self.to_cell = self.to_cell, []
        for m in frames:
            self.feed(self.cell.on_frame(m, self.now))


def introduced(cell, now=0.0):
    """A test cell's first frames and its first repeat: a node believes a new stream of
    the test cell's cyclic frames from its second frame on (as the plant, which waits
    for the test cell's heartbeat, does at the start of a run)."""
    return [*cell.start(now), *cell.on_timer(now + cell.period_s + 1e-6)]


def cycles_seen(loop):
    return [int(s["Cycle"]) for s in loop.states]


def test_a_stalled_test_cell_holds_the_plant_at_its_step_and_the_step_lands_on_time():
    loop = Loop()
    # The test cell sees nothing: the plant runs up to the announced step and holds it.
    assert cycles_seen(loop) == [0, 1, 2, 3]
    assert loop.plant.held is not None and loop.plant.held.cycle == 4
    # The test cell catches up: the change (FromCycle 4) and a schedule past it arrive,
    # and the plant goes on with the water on from exactly cycle 4.
    loop.cell_catches_up()
    assert cycles_seen(loop)[:5] == [0, 1, 2, 3, 4]
    water = [float(s["WaterInjection"]) for s in loop.states]
    assert water[:5] == [0.0, 0.0, 0.0, 0.0, 100.0]
    assert loop.plant.step_timeouts == 0 and loop.plant.held is None
    assert loop.plant.summary()["step_holds"] == 1


def test_a_prompt_test_cell_costs_no_hold():
    loop = Loop(prompt=True)
    water = [float(s["WaterInjection"]) for s in loop.states]
    assert cycles_seen(loop) == list(range(8)) and loop.plant.finished
    assert water == [0.0] * 4 + [100.0] * 4
    assert loop.plant.step_holds == loop.plant.step_timeouts == 0


def test_a_stuck_test_cell_is_waited_for_only_up_to_the_timeout_and_counted():
    loop = Loop(timeout_s=0.5)
    assert cycles_seen(loop) == [0, 1, 2, 3]
    loop.now = 0.4
    loop.take(loop.plant.on_timer(loop.now))
    # its cyclic repeats still announce cycle 4: the wait goes on, its timeout does not move
    loop.feed(loop.cell.on_timer(loop.now))
    assert cycles_seen(loop) == [0, 1, 2, 3]
    loop.now = 0.6
    loop.take(loop.plant.on_timer(loop.now))
    assert cycles_seen(loop) == list(range(8))  # went on without the change
    assert [float(s["WaterInjection"]) for s in loop.states] == [0.0] * 8
    assert loop.plant.step_timeouts == 1
    assert loop.plant.summary()["step_timeouts"] == 1
    # its repeats still announce cycle 4, now behind the engine: late, counted once, and
    # not waited for again
    for now in (0.7, 0.8):
        loop.feed(loop.cell.on_timer(now))
    assert loop.plant.late_steps == 1 and loop.plant.step_holds == 1


def test_the_schedule_says_what_comes_next_and_when_nothing_does():
    cell = TestCellNode(CellState(), [Step(cycle=70000, controller=True),
                                      Step(cycle=5, water=0.5)])
    first = decoded(cell.start(0.0), "TestCellSchedule")
    assert first == [{"NextStepCycle": 5, "StepPending": 1, "EngineSeen": 0, "StepsLeft": 2}]
    after = decoded(cell.on_frame(ENC.encode("EngineState", {
        "Cylinder": 1, "Cycle": 3, "EngineSpeed": 1500.0, "ManifoldPressure": 55.0,
        "WaterInjection": 0.0}), 0.01), "TestCellSchedule")
    # 32 bits: a step may be scheduled any distance ahead; the test cell has seen the engine
    assert after == [{"NextStepCycle": 70000, "StepPending": 1, "EngineSeen": 1,
                      "StepsLeft": 1}]
    empty = TestCellNode(CellState(), [])
    assert decoded(empty.start(0.0), "TestCellSchedule")[0]["StepPending"] == 0


@pytest.mark.parametrize("steps", [[], [Step(cycle=100, water=1.0)],
                                   [Step(cycle=40_000, water=1.0)],  # past half of 16 bits
                                   [Step(cycle=65_000, water=1.0)],  # within 1,024 of 2**16
                                   [Step(cycle=70_000, water=1.0)]])  # past 2**16
def test_no_hold_before_a_step_that_the_run_never_reaches(steps):
    plant = PlantNode(PlantNodeConfig(cycles=3))
    cell = TestCellNode(CellState(), steps)
    for m in introduced(cell):
        plant.on_frame(m, 0.0)
    assert decoded(plant.start(0.0), "EngineState")
    assert plant.held is None


def test_command_cycles_are_read_in_the_window_they_can_be_in():
    # a FromCycle is at most a few cycles ahead, but may be old (a repeat of the state)
    assert extend_from_cycle(70_002 % 65_536, 70_000, 16) == 70_002
    assert extend_from_cycle(4, 70_000, 16) == 65_540  # cycle 4's state, repeated: past
    assert extend_from_cycle(4, 30_000, 16) == 4
    # a next step may be far ahead, but at most a little behind (a late test cell)
    assert extend_next_cycle(40_000, 0, 16) == 40_000
    assert extend_next_cycle(65_535, 0, 16) == -1
    assert extend_next_cycle(5, 70_000, 16) == 131_077


def test_a_switch_lands_on_its_cycle_after_the_cycle_fields_wrapped():
    """Cycle 70,000 (an 80-minute run at 1500 rpm): the closed-loop switch commanded
    from 70,002 on takes effect there, and a repeat of an old state (FromCycle 4 on the
    bus, as it was at the start) is not read as a change still to come."""
    ecu = EcuNode(EcuConfig(), pace="realtime")  # fires without the host's answers
    ecu.start(0.0)
    ecu.logic.state(1).last_cycle = 69_999  # as after a long run
    ecu.window.note_cycle(1, 69_999)

    def fire(cycle):
        state = ENC.encode("EngineState", {"Cylinder": 1, "Cycle": cycle, "EngineSpeed": 1500.0,
                                           "ManifoldPressure": 55.0, "WaterInjection": 0.0})
        return decoded(ecu.on_frame(state, 0.0), "EcuSpark")[0]["ClosedLoop"]

    command = {"ClosedLoopEnable": 0, "FeedbackSource": "ion", "FromCycle": 4,
               "PppReference": 16.0, "WaterInjection": 0.0}
    assert fire(70_000) == 0
    ecu.on_frame(ENC.encode("TestCellCommand", command), 0.0)  # the test cell, as it was
    ecu.on_frame(ENC.encode("TestCellCommand", command), 0.0)  # old state, repeated
    ecu.on_frame(ENC.encode("TestCellCommand", {**command, "ClosedLoopEnable": 1,
                                                "FromCycle": 70_002}), 0.0)
    assert [fire(k) for k in (70_001, 70_002, 70_003)] == [0, 1, 1]


def test_a_test_cell_that_joins_late_is_not_waited_for():
    """A test cell that starts after the plant's first cycle has not seen the
    EngineState its next step waits on, and will not while the plant holds: the plant
    does not hold for it until it says it has seen the engine (``EngineSeen``). A
    step already behind the engine is counted late."""
    plant = PlantNode(PlantNodeConfig(cycles=12))  # no peers: it starts alone
    answered = []

    def answer_all(frames):
        out = []
        for s in decoded(frames, "EngineState"):
            answered.append(int(s["Cycle"]))
            out += answer(plant, s)
        return out

    frames = plant.start(0.0)
    for _ in range(3):  # cycles 0..2 without a test cell
        frames = answer_all(frames)
    cell = TestCellNode(CellState(), [Step(cycle=1, water=1.0), Step(cycle=4, water=0.0)])
    for m in introduced(cell, 0.1):  # announces cycle 1: already behind the engine
        frames += plant.on_frame(m, 0.1)
    assert plant.late_steps == 1
    for m in cell.on_timer(0.3):  # a repeat: counted once
        frames += plant.on_frame(m, 0.3)
    assert plant.late_steps == 1
    while frames:
        frames = answer_all(frames)
    assert answered == list(range(12))
    assert plant.finished and plant.step_holds == plant.step_timeouts == 0


def test_a_restarted_test_cell_is_waited_for_again_once_it_has_seen_the_engine():
    loop = Loop(cycles=8, step_cycle=100, prompt=True)
    plant = loop.plant
    assert plant.cell_follows
    loop.feed(loop.cell.on_timer(0.21))  # its repeat: "I have seen the engine"
    # ... it restarts: its schedules say it has not seen the engine since. Its alive
    # counters start again, so the plant believes it from its second frame on (E2E resync)
    fresh = TestCellNode(CellState(), [Step(cycle=100, water=1.0)])
    for m in fresh.start(0.25):
        plant.on_frame(m, 0.25)
    assert plant.cell_follows and plant.faults["stale_counter"] >= 1
    for m in fresh.on_timer(0.35):  # its first repeat
        plant.on_frame(m, 0.35)
    assert not plant.cell_follows
    fresh.engine_seen = True  # it saw an EngineState
    for m in fresh.on_timer(0.5):
        plant.on_frame(m, 0.5)
    assert plant.cell_follows


def test_a_repeat_is_dated_no_earlier_than_the_engine_cycle_the_test_cell_saw():
    """A repeat of a state set at cycle 4, sent at engine cycle 64,600, says "from
    64,600": the same state, and a 16-bit FromCycle that receivers place in the past
    (from 4 it would read as 936 cycles ahead, a change still to come)."""
    cell = TestCellNode(CellState(), [Step(cycle=4, controller=True)])
    cell.start(0.0)
    # the engine runs on (a cycle in eight of each cylinder's EngineStates arrives, the
    # others are lost: an EngineState more than 16 cycles ahead would be implausible)
    for k in range(0, 64_601, 8):
        cell.on_frame(ENC.encode("EngineState", {
            "Cylinder": 1, "Cycle": k, "EngineSpeed": 1500.0, "ManifoldPressure": 55.0,
            "WaterInjection": 0.0}), 0.0)
    repeat = decoded(cell.on_timer(1.0), "TestCellCommand")[0]
    assert repeat["ClosedLoopEnable"] == 1
    assert extend_from_cycle(int(repeat["FromCycle"]), 64_600, 16) == 64_600


def test_the_recorder_logs_changes_not_repeats():
    """Repeats (dated to the test cell's latest cycle) add nothing to the reference
    log; every change does, a change back to an earlier state included."""
    from ionspark.recorder import RecorderNode

    rec = RecorderNode(None)
    command = {"ClosedLoopEnable": 1, "FeedbackSource": "ion", "PppReference": 16.0,
               "WaterInjection": 0.0}
    for from_cycle, ref in ((0, 16.0), (0, 16.0), (50, 16.0), (100, 19.0), (120, 19.0), (200, 16.0),
                            (230, 16.0)):
        rec.on_frame(ENC.encode("TestCellCommand", {**command, "FromCycle": from_cycle,
                                                    "PppReference": ref}), 0.0)
    assert [(c, s["PppReference"]) for c, s in rec.commands] == [(0, 16.0), (100, 19.0),
                                                                 (200, 16.0)]
    assert [commanded_at(k, rec.commands)[0] for k in (99, 100, 199, 250)] == [
        16.0, 19.0, 19.0, 16.0]

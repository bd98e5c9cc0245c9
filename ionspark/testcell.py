"""The test-cell node: plays a scenario's timeline as CAN commands.

Each change is sent ahead of time, tagged with the cycle it takes effect
from (``FromCycle``), when the engine reaches ``lead_cycles`` before it: the
receivers apply it exactly at that cycle whatever the pacing, so a lockstep
run repeats and a real-time run lands the change on the same cycle. The
present state is also repeated at the DBC's cycle time, as a real test-cell
supervisor does, so a node that starts late still gets it.

After each change and each repeat the test cell says which cycle its next change
takes effect from (``TestCellSchedule``). A lockstep plant holds that cycle until
the change has arrived: nothing else in lockstep waits for the test cell, and a
test cell stalled for more than ``lead_cycles`` (a loaded machine) would otherwise
land the change a cycle late and the run would not repeat.

A plant whose heartbeat has stopped (:mod:`dbc.peers`) ends the test cell; the
other nodes keep the last commands it sent.
"""

from __future__ import annotations

from dbc import extend_cycle
from dbc.runtime import NodeBase
from ionspark.scenario import CellState, Step

COMMAND_FIELDS = ("controller", "ppp_ref_deg", "water", "feedback")
OPERATING_FIELDS = ("rpm", "map_kpa")


class TestCellNode(NodeBase):
    __test__ = False  # not a pytest test class, despite the name
    name = "testcell"
    dbc_node = "TestCell"

    def __init__(self, initial: CellState, timeline: list[Step], classic: bool = False,
                 lead_cycles: int = 2, period_s: float = 0.1, heartbeat_period_s: float = 0.1,
                 pace: str = "lockstep", cylinders: tuple[int, ...] | None = None):
        super().__init__(classic, heartbeat_period_s, pace=pace, cylinders=cylinders)
        self.state = initial
        self.timeline = sorted(timeline, key=lambda s: s.cycle)
        self.lead = lead_cycles
        self.period_s = period_s
        self.command_from = 0  # FromCycle of the latest command / operating point sent
        self.operating_from = 0
        self.sent_steps = 0
        self._cycle_bits = self.rx.contract.cycle_signal(
            self.rx.contract.message("EngineState")).length
        self.engine_cycle = 0  # the latest engine cycle seen (EngineState), extended
        self.engine_seen = False

    def start(self, now: float):
        # Steps at cycle 0 are part of the initial state.
        while self.timeline and self.timeline[0].cycle <= 0:
            self.state = self.timeline.pop(0).apply(self.state)
        self.timers.set("repeat", now + self.period_s)
        # Commands first, heartbeat last: a peer that waits for the heartbeat
        # has then already seen the initial commands.
        return [*self._frames(), self._schedule(), self.start_heartbeat(now)]

    def on_timer(self, now: float):
        out = []
        if "Plant" in self.peers_gone(now):
            self.stop("the plant's heartbeat stopped")
            return out
        if self.timers.pop_due(now):  # the periodic repeat of the present state
            self.timers.set("repeat", now + self.period_s)
            out += [*self._frames(), self._schedule()]
        return out + self.heartbeat_due(now)

    def on_frame(self, msg, now: float):
        rx = self.rx.check(msg)
        if rx is None or not rx.ok or self.heard(rx, now) or rx.name != "EngineState":
            return []
        # frames carry the cycle modulo 2**16; the timeline counts on past that
        cycle = extend_cycle(int(rx.signals["Cycle"]), self.engine_cycle, self._cycle_bits)
        self.engine_cycle = max(self.engine_cycle, cycle)
        self.engine_seen = True  # the next schedule says so (see TestCellSchedule)
        out, sent = [], False
        while self.timeline and self.timeline[0].cycle - self.lead <= cycle:
            step = self.timeline.pop(0)
            changed = {n for n in COMMAND_FIELDS + OPERATING_FIELDS
                       if getattr(step, n) is not None}
            self.state = step.apply(self.state)
            if changed & set(COMMAND_FIELDS):
                self.command_from = step.cycle
            if changed & set(OPERATING_FIELDS):
                self.operating_from = step.cycle
            self.sent_steps += 1
            sent = True
            out += self._frames(changed)
        if sent:  # after the step's frames: a lockstep plant holding for it goes on
            out.append(self._schedule())
        return out

    def summary(self) -> dict:
        return {"node": self.name, "steps_sent": self.sent_steps,
                "faults": self.faults.as_dict()}

    def _schedule(self):
        pending = bool(self.timeline)
        return self.enc.encode("TestCellSchedule", {
            "NextStepCycle": self.timeline[0].cycle if pending else 0,  # encoder wraps it
            "StepPending": int(pending), "EngineSeen": int(self.engine_seen),
            "StepsLeft": min(len(self.timeline), 0xFFFF)})

    def _frames(self, which: set[str] | None = None):
        """The present state's frames (``which``: of the fields a step changed; None:
        all of them, a repeat). A repeat is dated no earlier than the latest engine
        cycle seen: the same state from a later cycle, so the 16-bit FromCycle never
        ages past what receivers can place (dbc.extend_from_cycle)."""
        s = self.state
        out = []
        command_from, operating_from = self.command_from, self.operating_from
        if which is None:
            command_from = max(command_from, self.engine_cycle)
            operating_from = max(operating_from, self.engine_cycle)
        if which is None or which & set(COMMAND_FIELDS):
            out.append(self.enc.encode("TestCellCommand", {
                "ClosedLoopEnable": int(s.controller), "FeedbackSource": s.feedback,
                "FromCycle": command_from, "PppReference": s.ppp_ref_deg,
                "WaterInjection": 100.0 * s.water}))
        if which is None or which & set(OPERATING_FIELDS):
            out.append(self.enc.encode("TestCellOperatingPoint", {
                "FromCycle": operating_from, "SpeedDemand": s.rpm,
                "ManifoldPressureDemand": s.map_kpa}))
        return out

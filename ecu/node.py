"""The ECU node: spark actuator and closed-loop switch, between plant and host.

Reacts to ``EngineState`` (the crank trigger of a cylinder's next combustion)
with ``EcuSpark``: base map at the reported speed and manifold pressure plus
the host's latest correction, clamped and rate limited (:mod:`ecu.logic`).
``HostCorrection`` frames go through the E2E checker; one for a cycle the ECU
does not expect is dropped and counted. ``TestCellCommand`` switches the
closed loop from its FromCycle on.

In lockstep, when the host's correction of the cylinder's previous cycle has
not arrived yet, the ECU waits for it up to ``lockstep_timeout_s`` before it
fires; in real time it never waits (a missing correction is a deadline miss).

A silent host is the watchdog's (base map after ``watchdog_cycles``); a plant
whose heartbeat has stopped (:mod:`dbc.peers`) ends the ECU: nothing is left to
fire.
"""

from __future__ import annotations

from dataclasses import dataclass

from dbc import extend_cycle
from dbc.runtime import NodeBase
from ecu.base_map import BaseMap
from ecu.config import EcuConfig
from ecu.logic import SparkLogic


@dataclass
class _Request:
    cylinder: int
    cycle: int
    rpm: float
    map_kpa: float


class EcuNode(NodeBase):
    name = "ecu"
    dbc_node = "ECU"

    def __init__(self, config: EcuConfig, pace: str = "lockstep", classic: bool = False,
                 base_map: BaseMap | None = None, cylinders: tuple[int, ...] | None = None):
        super().__init__(classic, config.heartbeat_period_s, pace=pace, cylinders=cylinders)
        self.cfg = config
        self.pace = pace
        self.logic = SparkLogic(config, base_map or BaseMap.load(config.base_map))
        self.waiting: dict[int, _Request] = {}
        self.pending_switch: list[tuple[int, bool]] = []
        self.sparks = 0
        self.deadline_misses = 0
        self.late_corrections = 0
        self.fallbacks = 0
        self.corrections = 0
        self.in_fallback: dict[int, bool] = {}
        self.engine_cycle = 0  # the latest cycle of any EngineState, extended
        self._cycle_bits = self.rx.contract.cycle_signal(
            self.rx.contract.message("HostCorrection")).length

    def start(self, now: float):
        return [self.start_heartbeat(now)]

    def on_timer(self, now: float):
        out = self.heartbeat_due(now, "degraded" if any(self.in_fallback.values()) else "running")
        if "Plant" in self.peers_gone(now):
            self.stop("the plant's heartbeat stopped")
            return out
        for key in self.timers.pop_due(now):
            req = self.waiting.pop(key, None)
            if req is not None:  # lockstep wait for the host ran out
                out.append(self._fire(req))
        return out

    def on_frame(self, msg, now: float):
        rx = self.rx.check(msg, expect_cycle=self._expect)
        if rx is None or not rx.ok:
            return []
        if self.heard(rx, now):
            return []
        s = rx.signals
        if rx.name == "EngineState":
            req = _Request(int(s["Cylinder"]), int(s["Cycle"]), float(s["EngineSpeed"]),
                           float(s["ManifoldPressure"]))
            req.cycle = self._full_cycle(req.cylinder, req.cycle)
            self.engine_cycle = max(self.engine_cycle, req.cycle)
            if self._must_wait(req):
                self.waiting[req.cylinder] = req
                self.timers.set(req.cylinder, now + self.cfg.lockstep_timeout_s)
                return []
            return [self._fire(req)]
        if rx.name == "HostCorrection":
            cyl = int(s["Cylinder"])
            cycle = self._full_cycle(cyl, int(s["Cycle"]))
            if cycle != self.logic.state(cyl).last_cycle:
                self.late_corrections += 1
            self.corrections += 1
            self.logic.on_correction(cyl, cycle, float(s["Correction"]))
            req = self.waiting.pop(cyl, None)
            if req is not None:
                self.timers.cancel(cyl)
                return [self._fire(req)]
        elif rx.name == "TestCellCommand":
            from_cycle = self.from_cycle(rx.name, int(s["FromCycle"]), self.engine_cycle)
            self.pending_switch.append((from_cycle, bool(s["ClosedLoopEnable"])))
        return []

    def summary(self) -> dict:
        return {
            "node": self.name,
            "sparks": self.sparks,
            "deadline_misses": self.deadline_misses,
            "late_corrections": self.late_corrections,
            "fallback_cycles": self.fallbacks,
            "corrections_accepted": self.corrections,
            "faults": self.faults.as_dict(),
        }

    # ------------------------------------------------------------ internals
    def _full_cycle(self, cylinder: int, raw: int) -> int:
        last = self.logic.state(cylinder).last_cycle
        return extend_cycle(raw, last if last is not None else raw, self._cycle_bits)

    def _expect(self, name: str, cylinder: int | None, raw: int) -> bool:
        if name != "HostCorrection" or cylinder is None:
            return True
        return self.logic.expects_correction_for(cylinder, self._full_cycle(cylinder, raw))

    def _must_wait(self, req: _Request) -> bool:
        st = self.logic.state(req.cylinder)
        return (self.pace == "lockstep" and self.logic.closed_loop
                and st.last_cycle == req.cycle - 1 and not st.fresh)

    def _fire(self, req: _Request):
        keep = []
        for from_cycle, on in self.pending_switch:
            if from_cycle <= req.cycle:
                self.logic.set_closed_loop(on)
            else:
                keep.append((from_cycle, on))
        self.pending_switch = keep
        d = self.logic.decide(req.cylinder, req.cycle, req.rpm, req.map_kpa)
        self.sparks += 1
        self.deadline_misses += d.deadline_miss
        self.fallbacks += d.fallback
        self.in_fallback[d.cylinder] = d.fallback
        return self.enc.encode("EcuSpark", {
            "Cylinder": d.cylinder, "Cycle": d.cycle, "SparkAdvance": d.spark_advance_deg,
            "Correction": d.correction_deg, "ClosedLoop": int(d.closed_loop),
            "Fallback": int(d.fallback), "ClampActive": int(d.clamped),
            "RateLimitActive": int(d.rate_limited), "DeadlineMiss": int(d.deadline_miss)})

"""The host node: the PC that reads the ion current and sends spark corrections.

Per cylinder-cycle it collects the ``IonBuffer`` (and ``PressureBuffer``)
segments, the ``EcuSpark`` the ECU applied and the ``EngineState`` speed, then
windows the ignition ringing away, estimates the PPP from the ion current,
runs the controller and sends ``HostCorrection`` for that cycle, to be applied
by the ECU at the cylinder's next cycle. The PPP from the pressure buffer is
computed for validation only and is fed back only in the explicitly selected
pressure-feedback mode (Publ. 2 Sec. 3).

A buffer that does not complete within ``buffer_timeout_s`` of its first
segment is dropped and counted, never estimated; the host then answers with
status ``incomplete_buffer`` and an unchanged correction, so the ECU and a
lockstep plant are not left waiting. A silent ECU is counted (the host goes on
answering: the plant's cycles without a spark are misfires); a plant whose
heartbeat has stopped (:mod:`dbc.peers`) ends the host.

Every answer carries the cylinder's loop state (:mod:`pc_host.loop_state`):
``open``, ``closed``, ``holding`` (no usable ion estimate for
``fallback_after_cycles``: the correction is held) or pressure feedback,
selected by the test cell or, with ``fallback = "pressure"``, fallen back to
by the host on its own; the summary counts the cycles in each.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from dbc import BufferAssembler, extend_cycle, load_contract
from dbc.runtime import NodeBase, acceptance_filters
from pc_host.controller import CONTROLLERS, ControlInput, get_controller
from pc_host.estimators import get_estimator
from pc_host.loop_state import LoopStates
from pc_host.stats import DESCRIPTION as LATENCY_METHOD
from pc_host.stats import LogHistogram, RunningMoments
from pc_host.thermal_trim import ThermalWindows, load_calibration
from pc_host.truth import burned_from_pressure, ppp_from_pressure

PA_PER_BAR = 1e5
LOCKSTEP_BUFFER_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class HostConfig:
    """Settings of the host (the ``[host]`` section of a scenario)."""

    estimator: str = "kullback"
    controller: str = "thesis"
    gain: float = 0.1
    ppp_ref_deg: float = 16.0
    feedback: str = "ion"  # "pressure": the lab's pressure-feedback mode
    buffer_timeout_s: float = 0.05
    heartbeat_period_s: float = 0.1
    trim_calibration: str = ""  # adaptive controller: a calibration file ("" = the package's)
    # A cylinder without a usable ion estimate for this many cycles in a row is
    # "holding" (pc_host.loop_state); with fallback = "pressure" it then feeds its
    # cylinder pressure back until the ion current gives as many usable ones in a row.
    fallback: str = "hold"
    fallback_after_cycles: int = 10

    def validate(self) -> None:
        get_estimator(self.estimator)
        get_controller(self.controller, self.gain)
        if self.feedback not in ("ion", "pressure"):
            raise ValueError(f"host: feedback must be 'ion' or 'pressure', not {self.feedback!r}")
        lo, hi = load_contract(None).signal_range("TestCellCommand", "PppReference")
        if not lo <= self.ppp_ref_deg <= hi:  # what the test cell may command, too
            raise ValueError(f"host: ppp_ref_deg must be within {lo:g}..{hi:g} deg ATDC")
        if self.trim_calibration:
            if not getattr(CONTROLLERS.get(self.controller), "uses_thermal_features", False):
                raise ValueError(f"host: trim_calibration is for the adaptive controller, "
                                 f"not {self.controller!r}")
            load_calibration(self.trim_calibration)
        try:
            LoopStates(self.fallback, self.fallback_after_cycles)
        except ValueError as exc:
            raise ValueError(f"host: {exc}") from None


@dataclass
class _Cycle:
    cylinder: int
    cycle: int
    first_seen: float
    spark: dict | None = None
    rpm: float | None = None
    ion: np.ndarray | None = None
    angles: np.ndarray | None = None
    pressure_pa: np.ndarray | None = None
    answered: bool = False
    extra: dict = field(default_factory=dict)


class HostNode(NodeBase):
    name = "host"
    dbc_node = "Host"

    def __init__(self, config: HostConfig, classic: bool = False, clock=time.perf_counter,
                 pace: str = "realtime", cylinders: tuple[int, ...] | None = None):
        config.validate()
        super().__init__(classic, config.heartbeat_period_s, pace=pace, cylinders=cylinders)
        self.cfg = config
        # In lockstep the segments of a buffer always come, only perhaps slowly
        # on a loaded machine: give up on them only after a dead-peer delay.
        self.buffer_timeout_s = (config.buffer_timeout_s if pace == "realtime"
                                 else max(config.buffer_timeout_s, LOCKSTEP_BUFFER_TIMEOUT_S))
        self.asm = BufferAssembler(self.faults, classic=classic, window=self.window)
        self.estimators: dict = {}  # one per cylinder: each keeps its own charge history
        options = ({"calibration": load_calibration(config.trim_calibration)}
                   if config.trim_calibration else {})
        self.controller = get_controller(config.controller, config.gain, **options)
        self._report_limits = self._reference_report_limits()
        # the feature windows on the DBC's ion buffer angles (checked here, once)
        self._thermal = (ThermalWindows.on(self.rx.contract.buffer("ion", classic=classic)
                                           .angles())
                         if self.controller.uses_thermal_features else None)
        self.ppp_ref = config.ppp_ref_deg
        self.feedback = config.feedback
        self.pending_ref: list[tuple[int, float, str]] = []
        self.cycles: dict[tuple[int, int], _Cycle] = {}
        # bounded however long the run: a histogram of the latency (percentiles
        # within one bin, max exact) and running sums of the validation error
        self.latency_ms = LogHistogram()
        self.estimates = 0
        self.status_counts: dict[str, int] = {}
        self.truth_error = RunningMoments()  # ion estimate - pressure PPP, for validation
        self.last_cycle: dict[int, int] = {}
        self.applied: dict[int, float] = {}  # the correction each cylinder's ECU last applied
        self.loops = LoopStates(config.fallback, config.fallback_after_cycles)
        self.pressure_seen: set[int] = set()  # cylinders whose pressure buffers come
        # estimates while the ECU applied corrections, and the usable ones (progress line)
        self.applied_estimates = self.applied_ok = 0
        self._bits = self.rx.contract.cycle_signal(self.rx.contract.message("EcuSpark")).length
        self.perf = clock

    def start(self, now: float):
        self._warm_up()
        return [self.start_heartbeat(now)]

    def _warm_up(self) -> None:
        """Run the estimator once on a made-up cycle before announcing itself, so
        that numba's compilation (or cache load) is not paid on the first
        combustion, where it would be a deadline miss."""
        theta = np.arange(-33.0, 95.0)
        ion = 20 * np.exp(-((theta + 5) / 3) ** 2) + 10 * np.exp(-((theta - 16) / 8) ** 2)
        get_estimator(self.cfg.estimator).estimate(theta, ion, 20.0, 1500.0)
        ppp_from_pressure(theta, 1e6 * np.exp(-((theta - 15) / 20) ** 2))

    def on_timer(self, now: float):
        out = self.heartbeat_due(now)
        if "Plant" in self.peers_gone(now):
            self.stop("the plant's heartbeat stopped")
            return out
        for key in self.timers.pop_due(now):
            cyc = self.cycles.get(key)
            if cyc is not None and not cyc.answered:
                self.faults.count("incomplete_buffer", "IonBuffer")
                out += self._answer(cyc, math.nan, "incomplete_buffer", self.perf())
        return out

    def on_frame(self, msg, now: float):
        t_rx = self.perf()
        if self.asm.accepts(msg):
            spec = self.asm.contract.buffer_for_id(msg.arbitration_id)
            buf = self.asm.feed(msg, cycle_hint=None)
            if buf is None:
                self._note_segment(msg, spec, now)
                return []
            cyc = self._cycle(buf.cylinder, buf.cycle, now)
            if buf.kind == "ion":
                cyc.ion, cyc.angles = buf.physical(), buf.angles
            else:
                cyc.pressure_pa = buf.physical() * PA_PER_BAR
                self.pressure_seen.add(buf.cylinder)
                self._validate(cyc, buf.angles)
            return self._maybe_answer(cyc, t_rx)
        rx = self.rx.check(msg)
        if rx is None or not rx.ok:
            return []
        if self.heard(rx, now):
            return []
        s = rx.signals
        if rx.name == "EcuSpark":
            cyc = self._cycle(int(s["Cylinder"]), self._full(int(s["Cylinder"]), int(s["Cycle"])),
                              now)
            cyc.spark = s
            return self._maybe_answer(cyc, t_rx)
        if rx.name == "EngineState":
            cyc = self._cycle(int(s["Cylinder"]), self._full(int(s["Cylinder"]), int(s["Cycle"])),
                              now)
            cyc.rpm = float(s["EngineSpeed"])
            cyc.extra["map_kpa"] = float(s["ManifoldPressure"])
        elif rx.name == "TestCellCommand":
            source = "pressure" if str(s["FeedbackSource"]) == "pressure" else "ion"
            from_cycle = self.from_cycle(rx.name, int(s["FromCycle"]),
                                         max(self.last_cycle.values(), default=0))
            self.pending_ref.append((from_cycle, float(s["PppReference"]), source))
        return []

    def can_filters(self) -> list[dict]:
        return acceptance_filters(self.rx, [b.message.frame_id for b in self.asm.contract.buffers])

    def summary(self) -> dict:
        lat, err = self.latency_ms, self.truth_error
        return {
            "node": self.name,
            "estimates": self.estimates,
            "status": dict(self.status_counts),
            "host_latency_ms_p50": lat.percentile(50),
            "host_latency_ms_p99": lat.percentile(99),
            "host_latency_ms_max": lat.max if lat.n else math.nan,
            "host_latency_method": LATENCY_METHOD,
            "estimate_minus_pressure_ppp_mean_deg": err.mean,
            "estimate_minus_pressure_ppp_rms_deg": err.rms,
            "loop_state": self.loops.summary(),
            "faults": self.faults.as_dict(),
            **({"reference_trim": learnt} if (learnt := self.controller.summary()) else {}),
        }

    # ------------------------------------------------------------ internals
    def _full(self, cylinder: int, raw: int) -> int:
        ref = self.last_cycle.get(cylinder, raw)
        return extend_cycle(raw, ref, self._bits)

    def _cycle(self, cylinder: int, cycle: int, now: float) -> _Cycle:
        key = (cylinder, cycle)
        cyc = self.cycles.get(key)
        if cyc is None:
            cyc = self.cycles[key] = _Cycle(cylinder, cycle, now)
            self.last_cycle[cylinder] = max(cycle, self.last_cycle.get(cylinder, cycle))
            # forget cycles far behind (answered or abandoned)
            for old in [k for k in self.cycles if k[0] == cylinder and k[1] < cycle - 4]:
                self.cycles.pop(old)
                self.timers.cancel(old)
        return cyc

    def _note_segment(self, msg, spec, now: float) -> None:
        """First segment of a buffer: start the timeout that gives up on it (not for a
        check frame, and not for a segment the assembler found implausible)."""
        if spec is None:
            return
        try:
            _, cylinder, raw = spec.codec.header(bytes(msg.data))  # not the samples
        except ValueError:
            return
        if not self.window.frame_ok(cylinder, raw, spec.cycle_signal.length):
            return
        cyc = self._cycle(cylinder, self._full(cylinder, raw), now)
        key = (cyc.cylinder, cyc.cycle)
        if key not in self.timers and not cyc.answered and cyc.ion is None:
            self.timers.set(key, now + self.buffer_timeout_s)

    def _maybe_answer(self, cyc: _Cycle, t_rx: float):
        if cyc.answered or cyc.ion is None:
            return []
        need_pressure = self.feedback == "pressure" or self.loops.on_pressure(cyc.cylinder)
        if need_pressure and cyc.pressure_pa is None:
            return []
        if cyc.spark is None:
            # Buffers without a spark command: the cylinder had no spark (misfire).
            return self._answer(cyc, math.nan, "misfire", t_rx)
        self._apply_reference(cyc.cycle)
        sa = float(cyc.spark["SparkAdvance"])
        rpm = cyc.rpm if cyc.rpm is not None else 1500.0
        estimator = self.estimators.get(cyc.cylinder)
        if estimator is None:
            estimator = self.estimators[cyc.cylinder] = get_estimator(self.cfg.estimator)
        est = estimator.estimate(cyc.angles, cyc.ion, sa, rpm)
        ppp, status = est.ppp_deg, est.status
        if est.status == "ok":
            cyc.extra["ion_ppp_deg"] = est.ppp_deg
            cyc.extra["ion_usable"] = True
        if need_pressure:  # a motored trace's peak is the compression's: not fed back
            ppp, status = ((ppp_from_pressure(cyc.angles, cyc.pressure_pa), "ok")
                           if burned_from_pressure(cyc.angles, cyc.pressure_pa)
                           else (math.nan, "misfire"))
            cyc.extra["fed_pressure"] = True
        out = self._answer(cyc, ppp, status, t_rx)
        self._validate(cyc, cyc.angles)
        return out

    def _validate(self, cyc: _Cycle, angles) -> None:
        """Validation only, as in the lab: the ion estimate against the PPP of the
        pressure buffer, once both are in (the pressure buffer usually comes
        after the answer was sent)."""
        ion_ppp = cyc.extra.pop("ion_ppp_deg", None) if cyc.pressure_pa is not None else None
        if ion_ppp is not None:
            self.truth_error.add(ion_ppp - ppp_from_pressure(angles, cyc.pressure_pa))

    def _apply_reference(self, cycle: int) -> None:
        keep = []
        for from_cycle, ref, source in self.pending_ref:
            if from_cycle <= cycle:
                self.ppp_ref, self.feedback = ref, source
            else:
                keep.append((from_cycle, ref, source))
        self.pending_ref = keep

    def _answer(self, cyc: _Cycle, ppp: float, status: str, t_rx: float):
        cyc.answered = True
        self.timers.cancel((cyc.cylinder, cyc.cycle))
        if cyc.spark is not None:
            applied = self.applied[cyc.cylinder] = float(cyc.spark["Correction"])
        else:  # no spark command came (a missed latch): the ECU still holds the last one
            applied = self.applied.get(cyc.cylinder, 0.0)
        ok = status == "ok" and math.isfinite(ppp)
        fed_pressure = self.feedback == "pressure" or cyc.extra.get("fed_pressure", False)
        closed_loop = (cyc.spark is not None and bool(cyc.spark["ClosedLoop"])
                       and not cyc.spark["Fallback"])
        loop_state = self.loops.update(cyc.cylinder, cyc.extra.get("ion_usable", False),
                                       closed_loop, pressure_selected=self.feedback == "pressure",
                                       pressure_available=cyc.cylinder in self.pressure_seen)
        if closed_loop:
            self.applied_estimates += 1
            self.applied_ok += ok
        thermal = None
        if ok and cyc.ion is not None and self._thermal is not None:
            estimator = self.estimators.get(cyc.cylinder)
            thermal = self._thermal.features(
                cyc.ion, estimator.baseline_ua if estimator is not None else 0.0)
        correction = self.controller.update(ControlInput(
            cyc.cylinder, cyc.cycle, ppp, ok, self.ppp_ref, applied,
            rpm=cyc.rpm if cyc.rpm is not None else math.nan,
            map_kpa=cyc.extra.get("map_kpa", math.nan), thermal=thermal,
            closed_loop=closed_loop))
        self.estimates += 1
        self.status_counts[status] = self.status_counts.get(status, 0) + 1
        msg = self.enc.encode("HostCorrection", {
            "Cylinder": cyc.cylinder, "Cycle": cyc.cycle, "Correction": correction,
            "PppEstimate": ppp if math.isfinite(ppp) else 0.0, "EstimateStatus": status,
            "FeedbackSource": "pressure" if fed_pressure else "ion", "LoopState": loop_state})
        self.latency_ms.add((self.perf() - t_rx) * 1e3)
        return [msg, *self._reference_report(cyc)]

    def _reference_report_limits(self) -> dict[str, tuple[float, float]]:
        """The DBC's ranges of HostReference's values: what is sent is clamped to
        them (it is a report, not a command; a calibration's max_trim_deg is
        checked against ReferenceTrim's when the calibration is read)."""
        return {name: self.rx.contract.signal_range("HostReference", name)
                for name in ("PppReferenceUsed", "ReferenceTrim", "TrimCycles")}

    def _reference_report(self, cyc: _Cycle) -> list:
        """``HostReference``: what the controller held this cycle's PPP to
        (none while the reference itself is not a number)."""
        used = self.controller.reference_used(cyc.cylinder)
        used = self.ppp_ref if used is None else used
        if not math.isfinite(used):
            return []
        trim, state, averaged = self.controller.trim_report(cyc.cylinder)

        def clamp(name: str, value: float) -> float:
            lo, hi = self._report_limits[name]
            return min(max(value, lo), hi)

        return [self.enc.encode("HostReference", {
            "Cylinder": cyc.cylinder, "CycleLow": cyc.cycle,
            "PppReferenceUsed": clamp("PppReferenceUsed", used),
            "ReferenceTrim": clamp("ReferenceTrim", trim), "TrimState": state,
            "TrimCycles": clamp("TrimCycles", averaged)})]

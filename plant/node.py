"""The plant node: the engine on its dynamometer plus the crank-synchronous DAQ.

The engine has N cylinders (1-8, each the SAAB 2.3 l cylinder, firing every
720/N deg in the configured firing order: :func:`plant.params.engine_of`), all
monitored. For each combustion event of each cylinder:

1. ``EngineState`` (cylinder, cycle, speed, manifold pressure): the crank
   trigger, 270 deg before the cylinder's TDC (the ECU's spark calculation
   for that firing; on four cylinders 1.5 firing intervals ahead, on eight
   three, so several combustions are in flight at once). The ECU answers with
   ``EcuSpark``.
2. The spark of that cycle is latched 60 deg before TDC; none means no spark,
   a misfire (motored pressure, no ions), as on a real engine.
3. At the end of the DAQ window (94 deg ATDC) the cycle is simulated and
   published: ``IonBuffer`` and ``PressureBuffer`` segments, ``PlantTruth``.

Pacing: ``realtime`` places these steps on the clock at the engine speed;
``lockstep`` does them as soon as the previous answer arrived (the spark, then
the host's correction of the cycle), with timeouts, so a seeded run repeats
frame for frame. The test cell changes speed, load and water from a given
cycle on (``TestCellCommand`` / ``TestCellOperatingPoint`` carry FromCycle); in
lockstep the plant holds the cycle of the test cell's next change
(``TestCellSchedule``) until the change has arrived, so a late test cell
delays the loop instead of moving its step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from dbc import extend_next_cycle, segment_buffer
from dbc.runtime import NodeBase, Timers
from plant.engine import EngineConfig, check_inputs, run_cycle
from plant.ion_sense import IonSenseParams, cylinder_drifts
from plant.measurement import measure_cycle
from plant.params import EngineGeometry, engine_of, parse_firing_order

# Wide enough that a real-time ECU in a busy process (GIL hand-over up to
# 5 ms) still answers before the latch at 6000 rpm (210 deg = 5.8 ms), and
# late enough that the host's correction of the cylinder's previous cycle
# (published at 94 deg ATDC, 450 deg earlier) is normally in.
REQUEST_BTDC_DEG = 270.0
LATCH_BTDC_DEG = 60.0
PUBLISH_ATDC_DEG = 94.0
#: Crank angle of each real-time step relative to the cylinder's TDC.
STEP_ANGLES_DEG = {"request": -REQUEST_BTDC_DEG, "latch": -LATCH_BTDC_DEG,
                   "publish": PUBLISH_ATDC_DEG}
#: Cylinder-to-cylinder pattern of burn-rate and heat-transfer deviations
#: (scaled by ``cylinder_spread``): cylinder 1 and 4 slower, 2 and 3 faster; 5-8
#: (larger engines) the same spread again, summing to 0 over 4, 6 and 8 cylinders.
CYLINDER_PATTERN = {1: 1.0, 2: -0.6, 3: -1.0, 4: 0.6, 5: 0.8, 6: -0.8, 7: -0.3, 8: 0.3}
_ENGINE_CACHE_SIZE = 64  # (cylinder, rpm, map, water) conditions kept


@dataclass(frozen=True)
class PlantNodeConfig:
    """Settings of the plant node (the ``[plant]`` section of a scenario)."""

    preset: str = "saab"
    cylinders: int = 1  # an engine of this many SAAB cylinders (1-8), all monitored
    firing_order: str = ""  # e.g. "1-5-3-6-2-4"; "" is the usual order of the count
    # cylinders with the validation pressure sensor ("all", or e.g. "1" as in the
    # thesis's lab, Publ. 2 Sec. 2.4: only cylinder one had one): the others publish
    # no PressureBuffer (a third of the bus load of eight cylinders on CAN FD 500k/2M)
    pressure_cylinders: str = "all"
    cycles: int = 200
    rpm: float = 1500.0
    map_kpa: float = 55.0
    water: float = 0.0
    seed: int = 0
    cylinder_spread: float = 0.0  # relative burn-rate / heat-transfer spread
    misfire_probability: float = 0.0  # a spark that lights nothing
    # the ion-sense circuit's DC offset and slow drift, per cylinder (plant.ion_sense)
    ion_offset_ua: float = IonSenseParams.dc_offset_ua
    ion_drift_ua: float = IonSenseParams.drift_sd_ua
    ion_drift_tau_s: float = IonSenseParams.drift_tau_s
    # Lockstep waits. A peer that has not answered in this long is taken as
    # dead (counted, and the run goes on); generous, because a loaded machine
    # can stall a healthy thread for a second and a timeout costs the
    # reproducibility that lockstep is for.
    spark_timeout_s: float = 5.0
    answer_timeout_s: float = 5.0  # the host's correction; also a held test-cell step
    peer_timeout_s: float = 10.0  # how long to wait for the other nodes at start
    max_lateness_s: float = 0.002  # real time: later than this is an overrun
    heartbeat_period_s: float = 0.1

    def geometry(self) -> EngineGeometry:
        """The engine: ``cylinders`` SAAB cylinders in ``firing_order``
        (:class:`plant.params.FiringOrderError` if that is not a permutation of them)."""
        order = parse_firing_order(self.firing_order) if self.firing_order else None
        return engine_of(self.cylinders, order)

    def ion_sense(self) -> IonSenseParams:
        return IonSenseParams(self.ion_offset_ua, self.ion_drift_ua, self.ion_drift_tau_s)

    def monitored_cylinders(self) -> tuple[int, ...]:
        """The cylinders the plant simulates and publishes, in firing order: all of
        the engine's. Every node rejects frames about any other."""
        return self.geometry().firing_order

    def pressure_sensed(self) -> tuple[int, ...]:
        """The cylinders that publish a ``PressureBuffer``, in firing order."""
        order = self.geometry().firing_order
        if self.pressure_cylinders.strip() == "all":
            return order
        try:
            chosen = {int(c) for c in self.pressure_cylinders.split(",") if c.strip()}
        except ValueError:
            raise ValueError(f"plant: pressure_cylinders {self.pressure_cylinders!r} is not "
                             f"'all' or cylinder numbers joined by ',' (e.g. 1 or 1,5)") from None
        if not chosen or not chosen <= set(order):
            raise ValueError(f"plant: pressure_cylinders {self.pressure_cylinders!r}: the engine"
                             f" has cylinders 1-{len(order)}, at least one of them")
        return tuple(c for c in order if c in chosen)

    def validate(self) -> None:
        try:
            self.geometry()
        except ValueError as exc:
            raise ValueError(f"plant: {exc}") from None
        self.pressure_sensed()
        if self.cycles < 1:
            raise ValueError("plant: cycles must be at least 1")
        if not 0.0 <= self.water <= 1.0:
            raise ValueError("plant: water must be within 0..1")
        if not 0.0 <= self.misfire_probability < 1.0:
            raise ValueError("plant: misfire_probability must be within [0, 1)")
        if not 0.0 <= self.cylinder_spread <= 0.3:
            raise ValueError("plant: cylinder_spread must be within 0..0.3")
        if self.seed < 0:
            raise ValueError("plant: seed must be 0 or more")
        try:
            self.ion_sense().validate({"dc_offset_ua": "ion_offset_ua",
                                       "drift_sd_ua": "ion_drift_ua",
                                       "drift_tau_s": "ion_drift_tau_s"})
        except ValueError as exc:
            raise ValueError(f"plant: {exc}") from None
        from plant.params import PRESETS

        if self.preset not in PRESETS:
            raise ValueError(f"plant: unknown preset {self.preset!r} "
                             f"(known: {', '.join(PRESETS)})")
        from plant.engine import check_inputs

        check_inputs(self.rpm, self.map_kpa, None)


@dataclass
class _Event:
    index: int
    cylinder: int
    cycle: int
    tdc_angle_deg: float  # crank angle of this cylinder's TDC, since start
    spark_deg: float | None = None
    latched: bool = False


class PlantNode(NodeBase):
    name = "plant"
    dbc_node = "Plant"

    def __init__(self, config: PlantNodeConfig, pace: str = "lockstep", classic: bool = False,
                 peers: tuple[str, ...] = ()):
        """``peers``: nodes ("ECU", "Host", "TestCell", ...) whose heartbeat the
        plant waits for before the first combustion, so nobody misses it."""
        config.validate()
        if pace not in ("lockstep", "realtime"):
            raise ValueError(f"unknown pace {pace!r} (lockstep, realtime)")
        super().__init__(classic, config.heartbeat_period_s, pace=pace,
                         cylinders=config.monitored_cylinders())
        self.cfg = config
        self.pace = pace
        # frames carry the cycle modulo their field; matched once per frame
        self._cycle_modulo = 1 << self.rx.contract.cycle_signal(
            self.rx.contract.message("EcuSpark")).length
        self.geometry = config.geometry()
        self.monitored = list(self.geometry.firing_order)
        self.slot = {c: i for i, c in enumerate(self.monitored)}
        self.pressure_sensed = frozenset(config.pressure_sensed())
        # the preset's physics on this engine (its cylinder count sets the torque)
        self.engine = replace(EngineConfig.from_preset(config.preset), geometry=self.geometry)
        seeds = np.random.SeedSequence(config.seed).spawn(len(self.monitored))
        self.rng = {c: np.random.default_rng(s) for c, s in zip(self.monitored, seeds,
                                                                strict=True)}
        # each circuit's drift on a generator of its own (every other draw unchanged)
        self.ion_offset = dict(zip(self.monitored, cylinder_drifts(
            config.ion_sense(), config.seed, len(self.monitored)), strict=True))
        self.rpm, self.map_kpa, self.water = config.rpm, config.map_kpa, config.water
        self._engines: dict[tuple, EngineConfig] = {}  # see _cylinder_engine
        self.pending: list[tuple[int, dict]] = []  # (from_cycle, changes)
        self.events: dict[int, _Event] = {}
        self.next_index = 0
        self.total = config.cycles * len(self.monitored)
        self.published = 0
        self.misfires = 0
        self.spark_missing = 0
        self.answer_timeouts = 0
        # Lockstep hold for the test cell: the first cycle whose scheduled change has
        # not arrived yet (None: nothing scheduled), and the event held for it.
        self.step_hold: int | None = None
        self.held: _Event | None = None
        self.triggered_cycle = -1  # the latest cycle whose EngineState went out
        self.step_holds = 0  # times the plant waited for the test cell
        self.step_timeouts = 0
        self.late_steps = 0  # changes announced for a cycle already triggered
        self._late_step: int | None = None
        # whether the test cell follows the engine (sees every EngineState, so a hold
        # for it ends): see _follow
        self.cell_follows = False
        self._cell_said_seen = False
        self._next_step_bits = self.rx.contract.message(
            "TestCellSchedule").get_signal_by_name("NextStepCycle").length
        self.overruns = 0
        self.overrun_s = 0.0
        self._angle0 = 0.0
        self._t0 = 0.0
        self._t_begin: float | None = None  # first crank trigger scheduled
        self._t_end: float | None = None  # last cycle answered (lockstep) or published
        self.waiting_for = {self.rx.contract.heartbeat(p).name for p in peers}
        self.peers_missing: list[str] = []

    # ------------------------------------------------------------ schedule
    def _event(self, index: int) -> _Event:
        k, j = divmod(index, len(self.monitored))
        c = self.monitored[j]
        return _Event(index, c, k, k * 720.0 + self.slot[c] * self.geometry.firing_interval_deg)

    def _time_at(self, angle_deg: float) -> float:
        """Clock time when the crank reaches ``angle_deg`` at the present speed."""
        return self._t0 + (angle_deg - self._angle0) / (6.0 * self.rpm)

    def _set_speed(self, now: float, rpm: float) -> None:
        """Re-anchor the crank-angle clock so that a speed change keeps the angle."""
        self._angle0 += (now - self._t0) * 6.0 * self.rpm
        self._t0 = now
        self.rpm = rpm

    def _schedule_realtime(self, ev: _Event, pending_only: bool = False) -> None:
        """Set the event's timers at the present speed and crank anchor
        (``pending_only``: only those not yet fired)."""
        for kind, offset in STEP_ANGLES_DEG.items():
            key = (kind, ev.index)
            if not pending_only or key in self.timers:
                self.timers.set(key, self._time_at(ev.tdc_angle_deg + offset))

    # ------------------------------------------------------------ node API
    def start(self, now: float):
        self._warm_up()
        out = [self.start_heartbeat(now, "init")]
        if self.waiting_for:
            self.timers.set(("peers", -1), now + self.cfg.peer_timeout_s)
            return out
        return out + self._begin(now)

    def _warm_up(self) -> None:
        """Simulate, sample and frame one throw-away cycle (its own generator, so
        the seeded draws are untouched): the first cycle's one-off costs (numba
        cache load, lazy imports) are paid before the crank clock starts."""
        rng = np.random.default_rng(0)
        cycle = run_cycle(self._cylinder_engine(self.monitored[0]), 20.0, rng)
        channels = measure_cycle(cycle, rng)
        segment_buffer("ion", 1, 0, channels.ion_counts, self.classic)

    def _reanchor_if_late(self, scheduled: float, now: float) -> None:
        """Real time, but the simulation fell behind the crank (a busy machine):
        shift the crank clock by the lateness instead of firing the rest of the
        schedule in a burst, and count the overrun."""
        late = now - scheduled
        if late <= self.cfg.max_lateness_s:
            return
        self.overruns += 1
        self.overrun_s += late
        self._t0 += late
        for ev in self.events.values():
            self._schedule_realtime(ev, pending_only=True)

    def _begin(self, now: float):
        self.timers.cancel(("peers", -1))
        self._t0 = self._t_begin = now
        # The first trigger comes a quarter turn after start, whatever the pace.
        self._angle0 = -REQUEST_BTDC_DEG - 90.0
        out = []
        if self.pace == "realtime":
            self._open_next(now)
        else:
            out += self._request_or_hold(self._open_next(now), now)
        return out

    def _open_next(self, now: float) -> _Event:
        ev = self._event(self.next_index)
        self.next_index += 1
        self.events[ev.index] = ev
        if self.pace == "realtime":
            self._schedule_realtime(ev)
        return ev

    def on_timer(self, now: float):
        out = self.heartbeat_due(now, "init" if self.waiting_for else "running")
        self.peers_gone(now)  # counted (summary "peers"): the cycles show what a lost node costs
        for kind, index in self.timers.pop_due(now):
            if kind == "peers":  # some peer never came: run without it, say so
                self.peers_missing = sorted(self.waiting_for)
                self.waiting_for = set()
                out += self._begin(now)
                continue
            ev = self.events.get(index)
            if ev is None:
                continue
            if kind == "request":
                self._reanchor_if_late(self._time_at(ev.tdc_angle_deg - REQUEST_BTDC_DEG), now)
                out += self._request(ev, now)
                if self.next_index < self.total:
                    self._open_next(now)
            elif kind == "latch":
                ev.latched = True
            elif kind == "publish":
                out += self._publish(ev, now)
            elif kind == "spark_timeout":  # lockstep: the ECU did not answer
                ev.latched = True
                out += self._publish(ev, now)
            elif kind == "answer_timeout":  # lockstep: the host did not answer
                self.answer_timeouts += 1
                out += self._advance(now)
            elif kind == "step_timeout":  # lockstep: the test cell's change never came
                self.step_timeouts += 1
                self.step_hold = None
                if self.held is not None:
                    out += self._release(now)
        return out

    def on_frame(self, msg, now: float):
        rx = self.rx.check(msg)
        if rx is None or not rx.ok:
            return []
        self.heard(rx, now)
        s = rx.signals
        if self.waiting_for:
            if rx.name in self.waiting_for:
                self.waiting_for.discard(rx.name)
                if not self.waiting_for:
                    return self._begin(now)
            if rx.name.startswith("TestCell"):
                self._on_testcell(rx.name, s, now)  # nothing is held before the start
            return []
        if rx.name == "EcuSpark":
            ev = self._match(int(s["Cylinder"]), int(s["Cycle"]))
            if ev is None or ev.latched:
                return []  # late or unknown: the latch decides (a miss is a misfire)
            ev.spark_deg = float(s["SparkAdvance"])
            if self.pace == "lockstep":
                self.timers.cancel(("spark_timeout", ev.index))
                ev.latched = True
                return self._publish(ev, now)
        elif rx.name == "HostCorrection" and self.pace == "lockstep":
            ev = self._match(int(s["Cylinder"]), int(s["Cycle"]))
            if ev is not None and ("answer_timeout", ev.index) in self.timers:
                self.timers.cancel(("answer_timeout", ev.index))
                return self._advance(now)
        elif rx.name.startswith("TestCell"):
            return self._on_testcell(rx.name, s, now)
        return []

    def summary(self) -> dict:
        return {
            "node": self.name,
            "cylinder_cycles": self.published,
            "misfires": self.misfires,
            "spark_missing": self.spark_missing,
            "answer_timeouts": self.answer_timeouts,
            "step_holds": self.step_holds,
            "step_timeouts": self.step_timeouts,
            "late_steps": self.late_steps,
            "peers_missing": self.peers_missing,
            "realtime_overruns": self.overruns,
            "realtime_overrun_ms_total": 1e3 * self.overrun_s,
            # the loop's own duration: the first trigger to the last cycle, without the
            # nodes' start-up and the recorder's drain that the run's wall time includes
            "loop_s": (self._t_end - self._t_begin
                       if self._t_end is not None and self._t_begin is not None else None),
            "faults": self.faults.as_dict(),
        }

    # ------------------------------------------------------------ steps
    def _match(self, cylinder: int, cycle_raw: int) -> _Event | None:
        for ev in self.events.values():
            if ev.cylinder == cylinder and ev.cycle % self._cycle_modulo == cycle_raw:
                return ev
        return None

    def _apply_pending(self, cycle: int, now: float) -> None:
        keep = []
        for from_cycle, changes in self.pending:
            if from_cycle > cycle:
                keep.append((from_cycle, changes))
                continue
            if "rpm" in changes and changes["rpm"] != self.rpm:
                self._set_speed(now, changes["rpm"])
            self.map_kpa = changes.get("map_kpa", self.map_kpa)
            self.water = changes.get("water", self.water)
        self.pending = keep

    def _request(self, ev: _Event, now: float):
        self._apply_pending(ev.cycle, now)
        self.triggered_cycle = max(self.triggered_cycle, ev.cycle)
        self.window.note_cycle(ev.cylinder, ev.cycle)  # the engine's present cycle: ours
        if self.pace == "lockstep":
            self.timers.set(("spark_timeout", ev.index), now + self.cfg.spark_timeout_s)
        env = self.engine.environment
        map_seen = self.map_kpa * (1.0 + env.water_map_rise * self.water)
        return [self.enc.encode("EngineState", {
            "Cylinder": ev.cylinder, "Cycle": ev.cycle, "EngineSpeed": self.rpm,
            "ManifoldPressure": map_seen, "WaterInjection": 100.0 * self.water})]

    def _cylinder_engine(self, cylinder: int) -> EngineConfig:
        """The cylinder's engine at the present speed, load and water. The record
        is frozen and the test cell changes these only in steps, so it is built
        once per condition (two ``dataclasses.replace`` per cycle were ~40 us) and
        the same object comes back, which the identity-keyed caches downstream use."""
        key = (cylinder, self.rpm, self.map_kpa, self.water)
        cfg = self._engines.get(key)
        if cfg is None:
            dev = self.cfg.cylinder_spread * CYLINDER_PATTERN[cylinder]
            env = replace(self.engine.environment, water=self.water, burn_scale=1.0 + dev,
                          c1_scale=1.0 + 0.5 * dev)
            cfg = replace(self.engine, environment=env).with_operating_point(self.rpm,
                                                                               self.map_kpa)
            if len(self._engines) >= _ENGINE_CACHE_SIZE:  # a long ramp of set points
                self._engines.clear()
            self._engines[key] = cfg
        return cfg

    def _publish(self, ev: _Event, now: float):
        self.events.pop(ev.index, None)
        rng = self.rng[ev.cylinder]
        sa = ev.spark_deg
        if sa is None:
            self.spark_missing += 1
        burned = sa is not None and rng.random() >= self.cfg.misfire_probability
        cycle = run_cycle(self._cylinder_engine(ev.cylinder), sa if burned else None, rng)
        if sa is not None and not burned:
            # the spark fired but nothing burned: the ECU's spark is still known
            cycle = replace(cycle, trace=replace(cycle.trace, ignition_deg=-sa))
        # one engine cycle (720 deg) since this cylinder's last combustion
        offset = self.ion_offset[ev.cylinder].advance(120.0 / self.rpm)
        channels = measure_cycle(cycle, rng, burned=burned, ion_offset_ua=offset)
        r = cycle.result
        self.misfires += r.misfire
        self.published += 1
        # one buffer of each kind per cycle: the cycle is the buffers' alive counter
        out = segment_buffer("ion", ev.cylinder, ev.cycle, channels.ion_counts, self.classic,
                             counter=ev.cycle)
        if ev.cylinder in self.pressure_sensed:
            out += segment_buffer("pressure", ev.cylinder, ev.cycle, channels.pressure_counts,
                                  self.classic, counter=ev.cycle)
        out.append(self.enc.encode("PlantTruth", {
            "Cylinder": ev.cylinder, "CycleLow": ev.cycle, "Misfire": int(r.misfire),
            "PppTrue": _finite(r.ppp_deg), "Imep": r.imep_bar, "BrakeTorque": r.torque_nm}))
        out.append(self.enc.encode("PlantTruthBurn", {
            "Cylinder": ev.cylinder, "CycleLow": ev.cycle, "Mfb50": _finite(r.mfb50_deg),
            "FlameDevelopmentAngle": _finite(r.dtd_deg), "RapidBurnAngle": _finite(r.dtb_deg)}))
        if self.pace == "lockstep":
            self.timers.set(("answer_timeout", ev.index), now + self.cfg.answer_timeout_s)
            self.events[ev.index] = ev  # kept until the host's answer or its timeout
        elif self.published >= self.total:
            out += self._finish(now)
        return out

    def _advance(self, now: float):
        """Lockstep: the previous event is answered (or timed out); trigger the next."""
        for index in [i for i, e in self.events.items() if e.latched]:
            self.events.pop(index)
        if self.next_index >= self.total:
            return self._finish(now)
        return self._request_or_hold(self._open_next(now), now)

    def _request_or_hold(self, ev: _Event, now: float):
        """Lockstep: trigger ``ev``, unless the test cell's next change takes effect
        at or before its cycle and has not arrived: then hold it (with a timeout)."""
        if self._holds(ev):
            self.step_holds += 1
            self.held = ev
            self.timers.set(("step_timeout", ev.index), now + self.cfg.answer_timeout_s)
            return []
        return self._request(ev, now)

    def _holds(self, ev: _Event) -> bool:
        """``ev`` is the first event of the announced step's cycle. A step for a cycle
        already triggered cannot be put back on time: it is late, not waited for."""
        return (self.step_hold is not None
                and self.triggered_cycle < self.step_hold <= ev.cycle)

    def _release(self, now: float):
        """Trigger the held event (its change arrived, or the wait timed out)."""
        ev, self.held = self.held, None
        self.timers.cancel(("step_timeout", ev.index))
        return self._request(ev, now)

    def _finish(self, now: float):
        self._stopped = True
        self._t_end = now
        self.timers = Timers()
        return [self.heartbeat.frame(now, "stopping", self.faults.total)]

    def _on_testcell(self, name: str, s: dict, now: float):
        if name == "TestCellSchedule":
            self.step_hold = None
            self._follow(bool(int(s["EngineSeen"])))
            if int(s["StepPending"]):
                step = extend_next_cycle(int(s["NextStepCycle"]), max(self.triggered_cycle, 0),
                                         self._next_step_bits)
                if step <= self.triggered_cycle:  # too late to wait for
                    if step != self._late_step:  # counted once, not per repeat
                        self.late_steps += 1
                        self._late_step = step
                elif self.cell_follows:
                    self.step_hold = step
            # A repeat that still announces the held cycle keeps the wait (and its timeout).
            if self.held is not None and not self._holds(self.held):
                return self._release(now)
            return []
        changes: dict = {}
        if name == "TestCellCommand":
            changes["water"] = float(s["WaterInjection"]) / 100.0
        else:
            changes["rpm"] = float(s["SpeedDemand"])
            changes["map_kpa"] = float(s["ManifoldPressureDemand"])
            try:  # a demand the engine model does not cover is not one a test cell sends
                check_inputs(changes["rpm"], changes["map_kpa"], None)
            except ValueError:
                self.faults.count("implausible", name)
                return []
        self.pending.append((self.from_cycle(name, int(s["FromCycle"]), self._cycle_now()),
                             changes))
        return []

    def _follow(self, engine_seen: bool) -> None:
        """A test cell follows the engine if it was there before the first cycle or
        says it has seen an EngineState; one that said so and then says it has not
        has restarted, and is not waited for until it has seen the engine again
        (waiting for a test cell that never sees the EngineState it acts on would
        end only in the timeout)."""
        if self.triggered_cycle < 0 or engine_seen:
            self.cell_follows = True
        elif self._cell_said_seen:
            self.cell_follows = False
        self._cell_said_seen = engine_seen

    def _cycle_now(self) -> int:
        """The cycle of the latest event opened (0 before the first)."""
        return max(self.next_index - 1, 0) // len(self.monitored)


def _finite(x: float) -> float:
    """NaN (a misfire has no MFB) goes on the bus as 0; the Misfire flag says why."""
    return 0.0 if not math.isfinite(x) else x

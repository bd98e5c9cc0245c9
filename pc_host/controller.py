"""Spark-advance controllers of the host, chosen by name.

The thesis law (Publ. 5 eq. 4, Publ. 3 Sec. 5) in the sign convention of this
project (SA positive = earlier):

    SA[n+1] = SA[n] - C (PPP_ref[n] - PPP_est[n]),   C = 0.1

A PPP later than the reference gives more advance. The host sends the
*correction* to the ECU's base map; SA[n] is the spark the ECU reports it
applied, so the correction integrates from the correction the ECU actually
applied (after its clamps and rate limit), which is the anti-windup. A cycle
whose estimate is not ``ok`` (misfire, no post-flame phase, poor fit) does not
move the correction.

The other controllers are :class:`LoopController` with parts switched on (each
part is kept because ``bench/control_quality.py`` measures that it helps):

``normalised``  the same integrator with its gain given as the loop gain g
                (closed-loop pole 1 - g): C = g / K, K = 0.8 deg PPP per deg
                of spark at MBT (Publ. 7 Sec. 9.3).
``robust``      + estimates that are far from the running median of the
                cylinder's recent ones are ignored.
``scheduled``   + reference feed-forward (a step of the reference moves the
                spark by -step/K at once, Publ. 3 Fig. 11) with a Smith-type
                correction of the error for spark not yet applied, and a
                decreasing gain max(g, 1/(n - 1 + n0)) after a disturbance
                that a CUSUM test on the error detects: a running mean of the
                error that hands over to the slow gain g in steady state.
``mapped``      + the reference follows the optimum over speed and load
                (:mod:`pc_host.reference_map`, Publ. 3 Sec. 2.1): the
                commanded reference is the one at 1500 rpm, 55 kPa.
``adaptive``    + each cylinder's reference is trimmed by its heat loss,
                observed in the thermal phase of its ion current
                (:mod:`pc_host.thermal_trim`): the optimal PPP moves with
                heat transfer (Publ. 7 Table 4), which no fixed map sees.

For these ``gain`` is g (default 0.1). Every one keeps its state per cylinder.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

from pc_host.reference_map import DEFAULT_REFERENCE_MAP, ReferenceMap
from pc_host.thermal_trim import DEFAULT_TRIM, ReferenceTrim, TrimCalibration


@dataclass(frozen=True)
class ControlInput:
    cylinder: int
    cycle: int
    ppp_est_deg: float
    estimate_ok: bool
    ppp_ref_deg: float
    applied_correction_deg: float  # what the ECU reported for this cycle
    rpm: float = math.nan  # operating point of the cycle (NaN: not known)
    map_kpa: float = math.nan
    # pc_host.thermal_trim.thermal_features of the cycle's ion current (None: not
    # computed, or the estimate is not ok); only the ``adaptive`` controller reads it
    thermal: tuple[float, float] | None = None
    closed_loop: bool = True  # the ECU ran this cycle on the loop's correction (no fallback)


class Controller:
    """One small interface: ``update`` returns the correction for the next cycle."""

    name = "base"

    def update(self, u: ControlInput) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def reference_used(self, cylinder: int) -> float | None:
        """The PPP reference the last update of ``cylinder`` held it to (None:
        the commanded one as it came)."""
        return None

    def trim_report(self, cylinder: int) -> tuple[float, str, int]:
        """(thermal trim deg, its state, cycles averaged): see ``adaptive``."""
        return 0.0, "none", 0

    #: whether ``update`` reads ``ControlInput.thermal`` (the host computes it only then)
    uses_thermal_features = False

    def summary(self) -> dict:
        """What the controller learnt, for summary.json (nothing, for most)."""
        return {}


class ThesisController(Controller):
    """The PI-like law with gain C, one integrator per cylinder (in the ECU's
    applied correction, so no separate state is needed)."""

    name = "thesis"

    def __init__(self, gain: float = 0.1):
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"controller gain must be in (0, 1], got {gain}")
        self.gain = gain

    def update(self, u: ControlInput) -> float:
        if not u.estimate_ok:
            return u.applied_correction_deg
        return u.applied_correction_deg - self.gain * (u.ppp_ref_deg - u.ppp_est_deg)


# ---------------------------------------------------------------- the parts
PPP_SPARK_GAIN = 0.8  # deg PPP per deg spark advance at MBT (Publ. 7 Sec. 9.3)


@dataclass(frozen=True)
class LoopSettings:
    """Tuning of :class:`LoopController` (measured in bench/control_quality.py).

    ``outlier_deg``: an estimate whose spark-compensated PPP is further than
    this from the median of the last ``median_len`` accepted ones is ignored
    (the plant's true PPP scatter is ~2.6 deg sd, gross estimator errors are
    10-25 deg); after ``max_rejects`` rejections in a row the next one is
    accepted, so a real shift is followed. A disturbance is declared by a
    two-sided CUSUM test on the error e (Page): S+ = max(0, S+ + e - k),
    S- = max(0, S- - e - k), k = ``cusum_drift_deg``, alarm when either
    exceeds ``cusum_alarm_deg`` (a 5 deg shift is found in ~3 cycles; none
    in 4,200 steady cycles of the saab plant). The gain after an alarm is
    1/n0, 1/(n0 + 1), ... down to g.
    ``carry_cycles``: for this many cycles after a step, spark the ECU's rate
    limit has not let through yet is asked for again (later, the applied
    correction is the anti-windup, as in the thesis law).
    """

    ppp_spark_gain: float = PPP_SPARK_GAIN
    reject_outliers: bool = False
    median_len: int = 9
    outlier_deg: float = 9.0
    max_rejects: int = 3
    feedforward: bool = False
    schedule: bool = False
    n0: float = 2.0
    cusum_drift_deg: float = 1.5
    cusum_alarm_deg: float = 12.0
    carry_cycles: int = 6
    step_min_deg: float = 0.5  # smaller reference changes (a map followed) only feed forward


@dataclass
class _CylinderState:
    ref: float | None = None
    last_cmd: float | None = None
    carry_left: int = 0
    n: int = 0  # accepted estimates since the schedule restarted
    scheduled: bool = False
    cusum_hi: float = 0.0
    cusum_lo: float = 0.0
    phasing: deque = field(default_factory=deque)  # est + K * applied: PPP at zero correction
    rejects: int = 0


class LoopController(Controller):
    """Integrating PPP controller with gain g / K and optional parts (see module doc)."""

    name = "loop"
    settings = LoopSettings()

    def __init__(self, gain: float = 0.1):
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"controller loop gain must be in (0, 1], got {gain}")
        self.gain = gain
        self._cyl: dict[int, _CylinderState] = {}

    def state(self, cylinder: int) -> _CylinderState:
        return self._cyl.setdefault(cylinder, _CylinderState())

    def reference_used(self, cylinder: int) -> float | None:
        st = self._cyl.get(cylinder)
        return None if st is None else st.ref

    def update(self, u: ControlInput) -> float:
        s, st = self.settings, self.state(u.cylinder)
        k = s.ppp_spark_gain
        applied = u.applied_correction_deg
        carry = 0.0
        if st.carry_left > 0 and st.last_cmd is not None:
            carry = st.last_cmd - applied  # not yet let through by the rate limit
            st.carry_left -= 1
        ff = 0.0
        if st.ref is not None and u.ppp_ref_deg != st.ref:
            if s.feedforward:
                # what is left is the error of K times the step: small against
                # the estimate's scatter, so the slow gain stays
                ff = -(u.ppp_ref_deg - st.ref) / k
                if abs(u.ppp_ref_deg - st.ref) >= s.step_min_deg:
                    st.carry_left = s.carry_cycles
                    st.cusum_hi = st.cusum_lo = 0.0
            else:
                self._restart(st)
        st.ref = u.ppp_ref_deg
        cmd = applied + carry + ff
        if self._accept(u, st, k):
            # PPP expected once ``cmd`` is applied (only differs from the
            # estimate while a feed-forward is under way)
            predicted = u.ppp_est_deg - k * (cmd - applied) if s.feedforward else u.ppp_est_deg
            err = u.ppp_ref_deg - predicted
            cmd -= self._gain(st, err) / k * err
        st.last_cmd = cmd
        return cmd

    # -------------------------------------------------------------- parts
    def _restart(self, st: _CylinderState) -> None:
        if self.settings.schedule:
            st.scheduled, st.n, st.cusum_hi, st.cusum_lo = True, 0, 0.0, 0.0

    def _gain(self, st: _CylinderState, err: float) -> float:
        s = self.settings
        if not s.schedule:
            return self.gain
        if not st.scheduled:
            st.cusum_hi = max(0.0, st.cusum_hi + err - s.cusum_drift_deg)
            st.cusum_lo = max(0.0, st.cusum_lo - err - s.cusum_drift_deg)
            if max(st.cusum_hi, st.cusum_lo) > s.cusum_alarm_deg:
                self._restart(st)
        st.n += 1
        if not st.scheduled:
            return self.gain
        g = 1.0 / (st.n - 1 + s.n0)
        if g <= self.gain:
            st.scheduled = False
            return self.gain
        return g

    def _accept(self, u: ControlInput, st: _CylinderState, k: float) -> bool:
        if not u.estimate_ok or not math.isfinite(u.ppp_est_deg):
            return False
        s = self.settings
        if not s.reject_outliers:
            return True
        # the PPP the cylinder would have at zero correction: our own spark
        # moves do not look like outliers
        phasing = u.ppp_est_deg + k * u.applied_correction_deg
        hist = st.phasing
        if len(hist) >= 3 and st.rejects < s.max_rejects:
            median = sorted(hist)[len(hist) // 2]
            if abs(phasing - median) > s.outlier_deg:
                st.rejects += 1
                return False
        st.rejects = 0
        hist.append(phasing)
        if len(hist) > s.median_len:
            hist.popleft()
        return True


class NormalisedController(LoopController):
    name = "normalised"
    settings = LoopSettings()


class RobustController(LoopController):
    name = "robust"
    settings = LoopSettings(reject_outliers=True)


class ScheduledController(LoopController):
    name = "scheduled"
    settings = LoopSettings(reject_outliers=True, feedforward=True, schedule=True)


class MappedController(ScheduledController):
    name = "mapped"
    reference_map: ReferenceMap = DEFAULT_REFERENCE_MAP

    def update(self, u: ControlInput) -> float:
        if math.isfinite(u.rpm) and math.isfinite(u.map_kpa):
            u = replace(u, ppp_ref_deg=u.ppp_ref_deg
                        + self.reference_map.shift(u.rpm, u.map_kpa))
        return super().update(u)


SETTLE_SKIP_CYCLES = 20  # after a switch-on or a reference step: the PPP is still moving


class AdaptiveController(MappedController):
    """``mapped`` + each cylinder's reference trimmed by its heat loss as the
    thermal ion current shows it (:mod:`pc_host.thermal_trim`). It learns
    from ok cycles that the ECU ran on the loop's correction (closed loop, no
    fallback), not in the ``SETTLE_SKIP_CYCLES`` after a switch-on or a step of
    the commanded reference, where the PPP is far from where it settles."""

    name = "adaptive"
    uses_thermal_features = True

    def __init__(self, gain: float = 0.1, calibration: TrimCalibration | None = None):
        super().__init__(gain)
        self.calibration = DEFAULT_TRIM if calibration is None else calibration
        self.trims: dict[int, ReferenceTrim] = {}
        self._settling: dict[int, int] = {}  # cycles still skipped, per cylinder
        self._last: dict[int, tuple[bool, float]] = {}  # (closed loop, commanded reference)

    def _learns(self, u: ControlInput) -> bool:
        was_closed, was_ref = self._last.get(u.cylinder, (False, u.ppp_ref_deg))
        self._last[u.cylinder] = (u.closed_loop, u.ppp_ref_deg)
        left = self._settling.get(u.cylinder, 0)
        if (u.closed_loop and not was_closed) or \
                abs(u.ppp_ref_deg - was_ref) >= self.settings.step_min_deg:
            left = SETTLE_SKIP_CYCLES
        self._settling[u.cylinder] = max(left - 1, 0)
        return u.estimate_ok and u.closed_loop and left == 0

    def update(self, u: ControlInput) -> float:
        trim = self.trims.get(u.cylinder)
        if trim is None:
            trim = self.trims[u.cylinder] = ReferenceTrim(self.calibration)
        learn = self._learns(u)
        shift = trim.update(u.thermal if learn else None, u.ppp_est_deg, u.rpm, u.map_kpa)
        return super().update(replace(u, ppp_ref_deg=u.ppp_ref_deg + shift))

    def trim_report(self, cylinder: int) -> tuple[float, str, int]:
        t = self.trims.get(cylinder)
        if t is None:
            return 0.0, "learning", 0
        state = ("off_point" if t.off_point else
                 "active" if t.count >= t.cal.min_cycles else "learning")
        return t.trim_deg, state, t.count

    def summary(self) -> dict:
        """Per cylinder: the trim now, the cycles it averages, the cycles held
        off the calibrated grid (for summary.json)."""
        return {str(c): {"thermal_trim_deg": t.trim_deg, "cycles_averaged": t.count,
                         "off_point_cycles": t.off_point_cycles}
                for c, t in sorted(self.trims.items())}


CONTROLLERS: dict[str, type[Controller]] = {
    c.name: c for c in (ThesisController, NormalisedController, RobustController,
                        ScheduledController, MappedController, AdaptiveController)}


def get_controller(name: str, gain: float | None = None, **options) -> Controller:
    """The controller ``name``; ``options`` go to its constructor (the
    ``adaptive`` one takes ``calibration``)."""
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ValueError(
            f"unknown controller {name!r} (known: {', '.join(sorted(CONTROLLERS))})") from None
    return cls(**options) if gain is None else cls(gain, **options)


def lp_filter(values, a: float = 0.9):
    """First-order LP with unity static gain, y[n+1] = a y[n] + (1-a) u[n]
    (Publ. 5 Sec. 6.2), started at the first sample; NaNs hold the output."""
    out = []
    y = None
    for u in values:
        if u == u:  # not NaN
            y = u if y is None else a * y + (1.0 - a) * u
        out.append(float("nan") if y is None else y)
    return out

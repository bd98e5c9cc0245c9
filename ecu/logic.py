"""The ECU's spark decision: base map + host correction, clamped and rate limited.

Pure state machine, no CAN: :class:`SparkLogic` is told what arrived (host
corrections, test-cell switch) and asked for the spark of the next combustion
of a cylinder. The node around it does the frames and the pacing.

Per cylinder it keeps the correction it last applied. A correction the host
computed from cycle k is used for cycle k+1 ("next cycle"); one that arrives
after the spark of k+1 was decided is a deadline miss and is used at k+2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ecu.base_map import BaseMap
from ecu.config import EcuConfig


@dataclass(frozen=True)
class SparkDecision:
    cylinder: int
    cycle: int
    spark_advance_deg: float
    base_deg: float
    correction_deg: float  # what was applied: spark - base
    closed_loop: bool
    fallback: bool  # watchdog: no valid correction for too long
    clamped: bool
    rate_limited: bool
    deadline_miss: bool  # the correction of the previous cycle had not arrived


@dataclass
class _CylinderState:
    target_correction_deg: float = 0.0
    held_correction_deg: float = 0.0
    last_spark_deg: float | None = None
    last_correction_deg: float = 0.0
    last_cycle: int | None = None
    last_valid_cycle: int | None = None  # cycle the latest valid correction came from
    fresh: bool = False  # a correction for the cycle just fired has arrived


@dataclass
class SparkLogic:
    config: EcuConfig
    base_map: BaseMap
    closed_loop: bool = False
    _cyl: dict[int, _CylinderState] = field(default_factory=dict)

    def __post_init__(self):
        self.config.validate()
        self.closed_loop = self.config.closed_loop

    def state(self, cylinder: int) -> _CylinderState:
        return self._cyl.setdefault(cylinder, _CylinderState())

    def set_closed_loop(self, on: bool) -> None:
        """The thesis's switch: off holds the correction applied at that moment;
        on starts from the held value (bumpless), not from what the host sent
        while its corrections were being ignored."""
        if self.closed_loop and not on:
            for st in self._cyl.values():
                st.held_correction_deg = st.last_correction_deg
        if on and not self.closed_loop:
            for st in self._cyl.values():
                st.target_correction_deg = st.held_correction_deg
        self.closed_loop = on

    def expects_correction_for(self, cylinder: int, cycle: int) -> bool:
        """A correction is accepted for the cycle just fired or the one before it
        (the latter is late: a deadline miss already counted, used next time)."""
        last = self.state(cylinder).last_cycle
        return last is not None and cycle in (last, last - 1)

    def on_correction(self, cylinder: int, cycle: int, correction_deg: float) -> None:
        st = self.state(cylinder)
        if self.closed_loop:
            st.target_correction_deg = correction_deg
        if st.last_valid_cycle is None or cycle > st.last_valid_cycle:
            st.last_valid_cycle = cycle
        if cycle == st.last_cycle:
            st.fresh = True

    def decide(self, cylinder: int, cycle: int, rpm: float, map_kpa: float) -> SparkDecision:
        cfg = self.config
        st = self.state(cylinder)
        base = self.base_map.lookup(rpm, map_kpa) + cfg.base_offset_deg
        deadline_miss = False
        fallback = False
        if self.closed_loop:
            deadline_miss = st.last_cycle is not None and not st.fresh
            silent = cycle - (st.last_valid_cycle if st.last_valid_cycle is not None else -1)
            if st.last_valid_cycle is None and st.last_cycle is None:
                silent = 1  # first combustion: nothing could have arrived yet
            fallback = silent > cfg.watchdog_cycles
            wanted = 0.0 if fallback else st.target_correction_deg
        else:
            wanted = st.held_correction_deg
        correction = min(max(wanted, cfg.correction_min_deg), cfg.correction_max_deg)
        clamped = correction != wanted
        spark = base + correction
        rate_limited = False
        if st.last_spark_deg is not None:
            lo, hi = st.last_spark_deg - cfg.rate_limit_deg, st.last_spark_deg + cfg.rate_limit_deg
            if not lo <= spark <= hi:
                spark = min(max(spark, lo), hi)
                rate_limited = True
        bounded = min(max(spark, cfg.spark_min_deg), cfg.spark_max_deg)
        clamped = clamped or bounded != spark
        spark = bounded
        st.last_spark_deg = spark
        st.last_correction_deg = spark - base
        st.last_cycle = cycle
        st.fresh = False
        return SparkDecision(cylinder, cycle, spark, base, spark - base, self.closed_loop,
                             fallback, clamped, rate_limited, deadline_miss)

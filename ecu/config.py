"""The ECU's settings and their defaults (the one place they are written)."""

from __future__ import annotations

from dataclasses import dataclass


def dbc_range(signal: str) -> tuple[float, float]:
    """The range of an ``EcuSpark`` signal in the DBC, deg (what the ECU can report)."""
    from dbc import load_contract

    return load_contract(None).signal_range("EcuSpark", signal)


@dataclass(frozen=True)
class EcuConfig:
    """Spark actuation limits, the closed-loop switch and the watchdog.

    * ``base_map`` names the feed-forward spark map: a path to a CSV written by
      ``ionspark study base-map``, or "" for the map shipped in ``ecu/data``.
    * ``base_offset_deg`` shifts the whole map (a detuned or conservative map,
      e.g. the late spark of Publ. 2 Fig. 4).
    * The correction from the host is clamped to ``correction_*``, the total
      spark to ``spark_*``, and the spark moves at most ``rate_limit_deg``
      per cycle of a cylinder, whatever the host sends.
    * With the closed loop switched off the ECU holds the correction it had
      (Publ. 4). The watchdog falls back to the base map when no valid
      correction has arrived for ``watchdog_cycles`` cycles of a cylinder, and
      recovers on the next valid one.
    * In lockstep the ECU waits ``lockstep_timeout_s`` for the host's answer
      to the previous combustion before it fires the next; a timeout is a
      counted deadline miss.
    """

    base_map: str = ""
    base_offset_deg: float = 0.0
    correction_min_deg: float = -15.0
    correction_max_deg: float = 15.0
    spark_min_deg: float = -5.0
    spark_max_deg: float = 50.0
    rate_limit_deg: float = 3.0
    watchdog_cycles: int = 5
    closed_loop: bool = False
    lockstep_timeout_s: float = 5.0
    heartbeat_period_s: float = 0.1

    def validate(self) -> None:
        # what EcuSpark can carry is the outer bound of every limit (the DBC's ranges)
        spark_lo, spark_hi = dbc_range("SparkAdvance")
        corr_lo, corr_hi = dbc_range("Correction")
        for key, value, lo, hi in (
                ("spark_min_deg", self.spark_min_deg, spark_lo, spark_hi),
                ("spark_max_deg", self.spark_max_deg, spark_lo, spark_hi),
                ("correction_min_deg", self.correction_min_deg, corr_lo, corr_hi),
                ("correction_max_deg", self.correction_max_deg, corr_lo, corr_hi),
                ("base_offset_deg", self.base_offset_deg, corr_lo, corr_hi),
                ("rate_limit_deg", self.rate_limit_deg, 0.0, spark_hi - spark_lo)):
            if not lo <= value <= hi:  # also False for NaN
                raise ValueError(f"ecu: {key} = {value!r} is outside {lo:g}..{hi:g} deg")
        if self.correction_min_deg > self.correction_max_deg:
            raise ValueError("ecu: correction_min_deg is above correction_max_deg")
        if self.spark_min_deg > self.spark_max_deg:
            raise ValueError("ecu: spark_min_deg is above spark_max_deg")
        if self.rate_limit_deg <= 0:
            raise ValueError("ecu: rate_limit_deg must be positive")
        if self.watchdog_cycles < 1:
            raise ValueError("ecu: watchdog_cycles must be at least 1")
        if self.lockstep_timeout_s <= 0:
            raise ValueError("ecu: lockstep_timeout_s must be positive")
        if self.base_map:  # read it now: a bad file is refused before anything starts
            from ecu.base_map import BaseMap

            BaseMap.load(self.base_map)

"""The settings of every offline study and their defaults, in one place.

Kept free of numerics so that the command line can show the defaults in its
help without importing numpy, scipy or numba; the studies import them from here.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from pathlib import Path


# ------------------------------------------------------------------ efficiency
@dataclass(frozen=True)
class Disturbance:
    water: float = 0.0  # water injection / humidity level 0..1
    burn_scale: float = 1.0  # both burn angles times this (< 1: faster burn)
    c1_scale: float = 1.0  # Woschni heat-transfer coefficient times this

    def apply(self, engine):
        env = replace(engine.environment, water=self.water, burn_scale=self.burn_scale,
                      c1_scale=self.c1_scale)
        return replace(engine, environment=env)


@dataclass(frozen=True)
class StudyConfig:
    controller: str = "scheduled"
    gain: float = 0.1
    ppp_ref_deg: float | str | None = None  # None: the nominal MBT PPP; "calibrated"
    rpm: float = 1500.0
    map_kpa: float = 55.0
    preset: str = "saab"
    cycles: int = 500  # averaged, after ``warmup`` cycles that are not
    warmup: int = 100
    seed: int = 0
    water: tuple[float, ...] = (0.0, 1.0)
    burn_scale: tuple[float, ...] = (0.85, 1.0, 1.15)
    c1_scale: tuple[float, ...] = (0.5, 1.0, 2.0)

    def grid(self) -> list[Disturbance]:
        return [Disturbance(w, b, c) for w, b, c in
                itertools.product(self.water, self.burn_scale, self.c1_scale)]


# ------------------------------------------------------------------ operating range
RPM_GRID = (1000.0, 1500.0, 2500.0, 3500.0, 4500.0, 5500.0, 6500.0)
MAP_GRID_KPA = (35.0, 55.0, 80.0, 100.0)
DEFAULT_CYCLES = 600  # the loop on at 50, settled by ~110, then the 400-cycle window
DEFAULT_LOOP_ON_CYCLE = 50
# the last controller-on cycles the metrics are taken over: 400, because the
# PPP scatters ~3 deg from cycle to cycle at light load, so the mean error of
# 100 cycles has a standard error of ~0.3 deg, too coarse for a +-0.5 deg goal
DEFAULT_WINDOW = 400
DEFAULT_BASE_OFFSET_DEG = -6.0
MIN_CLOSED_CYCLES = 20  # cycles with the loop on, at the least, for a settle and a window


class RangeStudyError(ValueError):
    """A study that cannot be run as asked (one-line message)."""


@dataclass(frozen=True)
class RangeConfig:
    rpm: tuple[float, ...] = RPM_GRID
    map_kpa: tuple[float, ...] = MAP_GRID_KPA
    cycles: int = DEFAULT_CYCLES
    loop_on_cycle: int = DEFAULT_LOOP_ON_CYCLE
    window_cycles: int = DEFAULT_WINDOW
    base_offset_deg: float = DEFAULT_BASE_OFFSET_DEG
    seed: int = 0
    cylinders: int = 1

    def validate(self) -> None:
        from plant.engine import check_inputs

        if not self.rpm or not self.map_kpa:
            raise RangeStudyError("the grid needs at least one speed and one manifold pressure")
        for rpm in self.rpm:
            for map_kpa in self.map_kpa:
                try:
                    check_inputs(rpm, map_kpa, None)
                except ValueError as exc:
                    raise RangeStudyError(str(exc)) from None
        for name, values in (("speeds", self.rpm), ("manifold pressures", self.map_kpa)):
            if len(set(values)) != len(values):
                raise RangeStudyError(f"the {name} of the grid repeat a value")
        if self.loop_on_cycle < 1:
            raise RangeStudyError("the loop must switch on after at least one open-loop cycle")
        if self.window_cycles < 1:
            raise RangeStudyError("the metrics window needs at least one cycle")
        if self.cycles < self.loop_on_cycle + MIN_CLOSED_CYCLES:
            raise RangeStudyError(
                f"{self.cycles} cycles leave fewer than {MIN_CLOSED_CYCLES} with the loop on "
                f"(it switches on at cycle {self.loop_on_cycle})")
        self.check_scenario()

    def check_scenario(self) -> None:
        """Build the first point's scenario: the nodes' settings (cylinders, detune)
        are refused here, before any run, in the nodes' own words."""
        from ionspark.studies.range_point import build_scenario
        from ionspark.studies.range_study import point_tasks

        task = point_tasks(self, Path("."))[0]
        try:
            build_scenario(task)
        except ValueError as exc:  # a ScenarioError, or the plant's own
            raise RangeStudyError(str(exc)) from None

    def points(self) -> list[tuple[float, float]]:
        """(rpm, MAP) in grid order: speed outer, load inner."""
        return [(r, m) for r in self.rpm for m in self.map_kpa]


# ------------------------------------------------------------------ descriptors at optimal spark
DEFAULT_POINTS = 31  # grid points per parameter range (and per figure line)
MIN_POINTS = 2
MAX_POINTS = 401
MIN_CCV_ORDER = 3
MAX_CCV_ORDER = 21
DEFAULT_CCV_ORDER = 9  # Gauss-Hermite nodes per burn angle (plant.optimal_spark's default)


# ------------------------------------------------------------------ ECU base map
DEFAULT_RPM = (1000, 1500, 2000, 2500, 3000, 3500, 4000, 5000, 6000, 7000)
DEFAULT_MAP_KPA = (30, 40, 50, 60, 70, 80, 100)
DEFAULT_MARGIN_DEG = 2.0
# Retard from MBT: 0 is the MBT map itself; beyond ~15 deg the work is lost
# (several per cent) and the map is no longer a base map but a misfire risk.
MARGIN_RANGE_DEG = (0.0, 15.0)


# ------------------------------------------------------------------ thermal-trim calibration grid
TRIM_MAP_RPM = (1000.0, 1500.0, 2000.0, 3000.0)
TRIM_MAP_KPA = (40.0, 55.0, 75.0)


# ------------------------------------------------------------------ estimator accuracy
#: Where ``ionspark evaluate-estimator`` measures the estimators (Publ. 3 Figs. 8 and 10).
OPERATING_POINTS = ((1500.0, 55.0), (2300.0, 50.0), (3000.0, 70.0))  # rpm, kPa
SPARK_ADVANCES = (35.0, 31.0, 27.0, 23.0, 19.0, 15.0, 11.0, 7.0, 4.0)  # deg BTDC
#: Estimators too slow for every cycle run on every K-th one (lsq3: ~20 ms per fit).
DEFAULT_EVERY = {"lsq3": 3}

"""The simulated engine: one cycle, a spark sweep and the MBT search.

This is the layer that turns an operating point, an environment and a spark
advance into burn angles, model parameters, a pressure trace and its
descriptors. The numerics live in :mod:`plant.pressure`; this module only
assembles parameter records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
from scipy import optimize

from plant.combustion import draw_burn_angles, mean_burn_angles
from plant.descriptors import CycleResult, describe
from plant.params import (
    LIMITS,
    BurnModel,
    EngineGeometry,
    Environment,
    FrictionModel,
    HeatReleaseParams,
    OperatingPoint,
    SolverParams,
    get_preset,
)
from plant.pressure import CycleSetup, CycleTrace, cycle_setup, simulate_prepared

MBT_BRACKET_IG_DEG = (-70.0, 15.0)
MBT_TOL_DEG = 0.01
# The MBT search compares works that differ by ~1e-8 near the optimum, so it
# runs on a finer grid than the real-time plant to keep solver noise below that.
MBT_STEP_DEG = 0.25


@dataclass(frozen=True)
class EngineConfig:
    """Everything that defines the simulated engine apart from the spark."""

    geometry: EngineGeometry
    heat_release: HeatReleaseParams
    burn: BurnModel
    operating_point: OperatingPoint
    environment: Environment = field(default_factory=Environment)
    friction: FrictionModel = field(default_factory=FrictionModel)
    solver: SolverParams = field(default_factory=SolverParams)
    reference_map_kpa: float = 50.0  # the load at which heat_release.qin_j holds

    @classmethod
    def from_preset(cls, name: str = "table3") -> EngineConfig:
        preset = get_preset(name)
        return cls(
            geometry=preset.geometry,
            heat_release=preset.heat_release,
            burn=preset.burn,
            operating_point=preset.operating_point,
            reference_map_kpa=preset.operating_point.map_kpa,
        )

    def with_operating_point(self, rpm: float | None = None, map_kpa: float | None = None):
        op = self.operating_point
        rpm = op.rpm if rpm is None else rpm
        map_kpa = op.map_kpa if map_kpa is None else map_kpa
        if rpm == op.rpm and map_kpa == op.map_kpa:
            return self  # frozen: the same point is this very config
        return replace(self, operating_point=OperatingPoint(rpm=rpm, map_kpa=map_kpa))

    def deterministic(self) -> EngineConfig:
        """The same engine without cycle-to-cycle variation: every cycle burns at the
        mean burn angles (the engine MBT searches and calibrations run on)."""
        return replace(self, burn=replace(self.burn, ccv=False))

    def cycle_heat_release(self) -> HeatReleaseParams:
        """Model parameters at this operating point and environment.

        p_ivc follows the manifold pressure (Publ. 6 Sec. 2.3), raised by the
        water vapour; Q_in follows the trapped air, less what the water takes.
        """
        env = self.environment
        return _cycle_heat_release(self.heat_release, self.operating_point.map_kpa,
                                   self.reference_map_kpa, env.water, env.water_map_rise,
                                   env.water_qin_loss, env.c1_scale)


@lru_cache(maxsize=256)
def _cycle_heat_release(hr: HeatReleaseParams, map_kpa: float, reference_map_kpa: float,
                        water: float, water_map_rise: float, water_qin_loss: float,
                        c1_scale: float) -> HeatReleaseParams:
    """:meth:`EngineConfig.cycle_heat_release`, once per condition (the record is frozen)."""
    load = map_kpa / reference_map_kpa
    return replace(
        hr,
        p_ivc_pa=map_kpa * 1e3 * (1.0 + water_map_rise * water),
        qin_j=hr.qin_j * load * (1.0 - water_qin_loss * water),
        c1=hr.c1 * c1_scale,
    )


def check_inputs(rpm: float, map_kpa: float, spark_advance_deg: float | None) -> None:
    """Refuse what the model does not cover, with one line saying why."""
    for name, value in (("rpm", rpm), ("map_kpa", map_kpa), ("spark advance", spark_advance_deg)):
        if value is not None and not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value}")
    if not LIMITS.rpm_min <= rpm <= LIMITS.rpm_max:
        raise ValueError(
            f"engine speed {rpm:g} rpm is outside the model's range "
            f"{LIMITS.rpm_min:g}-{LIMITS.rpm_max:g} rpm")
    if not LIMITS.map_kpa_min <= map_kpa <= LIMITS.map_kpa_max:
        raise ValueError(
            f"manifold pressure {map_kpa:g} kPa is outside the model's range "
            f"{LIMITS.map_kpa_min:g}-{LIMITS.map_kpa_max:g} kPa")
    if spark_advance_deg is not None and not (
            LIMITS.sa_min_deg <= spark_advance_deg <= LIMITS.sa_max_deg):
        raise ValueError(
            f"spark advance {spark_advance_deg:g} deg BTDC is outside what the model covers "
            f"({LIMITS.sa_min_deg:g} to {LIMITS.sa_max_deg:g} deg BTDC)")


class ModelRangeError(ValueError):
    """The model has no usable answer at these parameters (one-line message)."""


class ModelDiverged(ModelRangeError):
    """The solver's pressure or temperature trace is not finite and positive."""


def check_finite(trace: CycleTrace, spark_advance_deg: float | None) -> None:
    """Refuse a cycle whose pressure or temperature left the positive finite numbers:
    the fixed-step solver diverged (e.g. at a heat-transfer scale of 1e9)."""
    p, t = trace.pressure_pa, trace.temperature_k
    if np.all(np.isfinite(p) & (p > 0.0)) and np.all(np.isfinite(t) & (t > 0.0)):
        return
    at = "without spark" if spark_advance_deg is None else (
        f"at spark advance {spark_advance_deg:g} deg BTDC")
    raise ModelDiverged(f"non-finite pressure/temperature {at}")


@dataclass(frozen=True)
class Cycle:
    trace: CycleTrace
    result: CycleResult


_PREPARED_SIZE = 64
_prepared_cycles: dict[tuple[int, float, bool], tuple[EngineConfig, HeatReleaseParams,
                                                      CycleSetup]] = {}


def _prepared(config: EngineConfig, step_deg: float, motored: bool
              ) -> tuple[HeatReleaseParams, CycleSetup]:
    """The cycle's heat-release record and simulation setup, kept per config
    object (by identity; the config is kept so that its id stays its own). The
    plant runs thousands of cycles on one config object; the value-keyed caches
    behind this hash every parameter record on each call, this does not."""
    key = (id(config), step_deg, motored)
    hit = _prepared_cycles.get(key)
    if hit is not None and hit[0] is config:
        return hit[1], hit[2]
    hr = config.cycle_heat_release()
    setup = cycle_setup(config.geometry, hr, config.operating_point.rpm, motored, step_deg)
    if len(_prepared_cycles) >= _PREPARED_SIZE:
        _prepared_cycles.clear()
    _prepared_cycles[key] = (config, hr, setup)
    return hr, setup


def run_cycle(
    config: EngineConfig,
    spark_advance_deg: float | None,
    rng: np.random.Generator | None = None,
    step_deg: float | None = None,
    burn_angles: tuple[float, float] | None = None,
) -> Cycle:
    """Simulate one cycle with the given spark (None: no spark, a misfire).

    Burn angles come from ``burn_angles`` if given, else from the burn model;
    with ``config.burn.ccv`` and an ``rng`` they carry cycle-to-cycle variation.
    """
    op = config.operating_point
    step = config.solver.step_deg if step_deg is None else step_deg
    hr, setup = _prepared(config, step, spark_advance_deg is None)
    if spark_advance_deg is None:
        trace = simulate_prepared(setup, None)
        dtd = dtb = math.nan
    else:
        ignition = -spark_advance_deg
        if burn_angles is None:
            dtd, dtb = mean_burn_angles(config.burn, ignition, op.rpm, hr.p_ivc_pa,
                                        config.environment)
            if config.burn.ccv and rng is not None:
                dtd, dtb = draw_burn_angles(config.burn, ignition, dtd, dtb, rng)
        else:
            dtd, dtb = burn_angles
        trace = simulate_prepared(setup, ignition, dtd, dtb)
    result = describe(trace, config.geometry, config.friction, op.map_kpa, dtd, dtb)
    return Cycle(trace, result)


def sweep(config: EngineConfig, spark_advances_deg) -> list[CycleResult]:
    """Deterministic spark sweep (no CCV): one result per spark advance.

    A cycle the solver could not follow is a :class:`ModelRangeError`, not NaN rows."""
    results = []
    for sa in spark_advances_deg:
        cycle = run_cycle(config, float(sa), step_deg=MBT_STEP_DEG)
        check_finite(cycle.trace, float(sa))
        results.append(cycle.result)
    return results


def maximise_over_ignition(objective, tol_deg: float = MBT_TOL_DEG) -> float:
    """Ignition angle (deg ATDC) in ``MBT_BRACKET_IG_DEG`` that maximises
    ``objective(ignition_deg)``: a coarse 5-deg grid brackets the maximum, then
    golden section narrows it to ``tol_deg`` (Publ. 7 Sec. 6, the search that
    stops when the interval is below 0.01 deg)."""
    lo, hi = MBT_BRACKET_IG_DEG

    def neg(ignition_deg: float) -> float:
        return -objective(ignition_deg)

    grid = np.arange(lo, hi + 1e-9, 5.0)
    values = [neg(x) for x in grid]
    k = int(np.clip(np.argmin(values), 1, len(grid) - 2))
    a, c = grid[k - 1], grid[k + 1]
    # scipy's golden stops when the bracket is below tol * (|x1| + |x2|); the
    # bracket here never straddles 0 by more than 10 deg, so an absolute bound
    # is kept by giving a tolerance relative to the bracket position.
    scale = max(abs(a), abs(c), 1.0)
    try:
        return float(optimize.golden(neg, brack=(a, grid[k], c), tol=tol_deg / (2.0 * scale)))
    except ModelRangeError:  # the objective's own complaint (a diverged cycle) stands
        raise
    except ValueError:  # the grid's best is on its edge: the maximum lies outside
        raise ModelRangeError(
            f"the work has no maximum for spark advances {-hi:g} to {-lo:g} deg BTDC "
            "(the MBT search range) at these parameters") from None


def mbt(config: EngineConfig, tol_deg: float = MBT_TOL_DEG) -> CycleResult:
    """Spark advance for maximum work IVC->EVO by golden-section search (Publ. 7 Sec. 6).

    The burn model is evaluated at each trial ignition angle, so with the eq. 5
    model the burn angles move with the spark as they do on the engine.
    """

    def work(ignition_deg: float) -> float:
        cycle = run_cycle(config, -ignition_deg, step_deg=MBT_STEP_DEG)
        check_finite(cycle.trace, -ignition_deg)  # NaN work would fool the search
        return cycle.result.work_j

    best = maximise_over_ignition(work, tol_deg)
    return run_cycle(config, -best, step_deg=MBT_STEP_DEG).result

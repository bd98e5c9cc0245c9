"""Offline calibration of the ECU's base spark map from the plant model.

Like a calibration engineer on the dynamometer: at each speed and manifold
pressure find MBT (golden-section search of the simulated engine, no
cycle-to-cycle variation) and retard it by a conservative margin, since an
open-loop map must stay safe over the unmeasured conditions (humidity, fuel,
ageing) it cannot see (Publ. 7 Sec. 2). This offline tool may use the plant's
physics; the ECU node itself only reads the resulting table.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from ecu.base_map import BaseMap

DEFAULT_RPM = (1000, 1500, 2000, 2500, 3000, 3500, 4000, 5000, 6000, 7000)
DEFAULT_MAP_KPA = (30, 40, 50, 60, 70, 80, 100)
DEFAULT_MARGIN_DEG = 2.0
# Retard from MBT: 0 is the MBT map itself; beyond ~15 deg the work is lost
# (several per cent) and the map is no longer a base map but a misfire risk.
MARGIN_RANGE_DEG = (0.0, 15.0)


def check_request(preset: str, margin_deg: float) -> None:
    """Refuse an unknown preset or a margin outside MARGIN_RANGE_DEG in one line
    (:class:`ionspark.UsageError`), before the long calibration starts."""
    from ionspark import UsageError
    from plant.params import PRESETS

    if preset not in PRESETS:
        raise UsageError(f"--preset: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    lo, hi = MARGIN_RANGE_DEG
    if not (math.isfinite(margin_deg) and lo <= margin_deg <= hi):
        raise UsageError(f"--margin {margin_deg:g} deg is outside {lo:g} to {hi:g} deg "
                         "(retard from MBT)")


def calibrate_map(
    preset: str = "saab",
    rpm: Sequence[float] = DEFAULT_RPM,
    map_kpa: Sequence[float] = DEFAULT_MAP_KPA,
    margin_deg: float = DEFAULT_MARGIN_DEG,
    progress: Callable[[int, int], None] | None = None,
) -> BaseMap:
    """MBT minus ``margin_deg`` at each grid point (see :func:`check_request`)."""
    from plant.engine import EngineConfig, mbt

    check_request(preset, margin_deg)

    cfg0 = EngineConfig.from_preset(preset)
    cfg0 = replace(cfg0, burn=replace(cfg0.burn, ccv=False))
    table = np.empty((len(map_kpa), len(rpm)))
    total = table.size
    for i, m in enumerate(map_kpa):
        for j, n in enumerate(rpm):
            table[i, j] = mbt(cfg0.with_operating_point(float(n), float(m))).spark_advance_deg
            table[i, j] -= margin_deg
            if progress:
                progress(i * len(rpm) + j + 1, total)
    return BaseMap(np.asarray(rpm, float), np.asarray(map_kpa, float), table)

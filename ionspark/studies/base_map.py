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

import numpy as np

from ecu.base_map import BaseMap
from ionspark.studies.settings import (
    DEFAULT_MAP_KPA,
    DEFAULT_MARGIN_DEG,
    DEFAULT_RPM,
    MARGIN_RANGE_DEG,
)


def check_request(preset: str, margin_deg: float) -> None:
    """Refuse an unknown preset or a margin outside MARGIN_RANGE_DEG in one line
    (``ValueError``), before the long calibration starts."""
    from plant.params import PRESETS

    if preset not in PRESETS:
        raise ValueError(f"--preset: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    lo, hi = MARGIN_RANGE_DEG
    if not (math.isfinite(margin_deg) and lo <= margin_deg <= hi):
        raise ValueError(f"--margin {margin_deg:g} deg is outside {lo:g} to {hi:g} deg "
                         "(retard from MBT)")


def base_map_from_mbt(
    preset: str = "saab",
    rpm: Sequence[float] = DEFAULT_RPM,
    map_kpa: Sequence[float] = DEFAULT_MAP_KPA,
    margin_deg: float = DEFAULT_MARGIN_DEG,
    progress: Callable[[int, int], None] | None = None,
) -> BaseMap:
    """MBT minus ``margin_deg`` at each grid point (see :func:`check_request`)."""
    from plant.engine import EngineConfig, mbt

    check_request(preset, margin_deg)

    cfg0 = EngineConfig.from_preset(preset).deterministic()
    table = np.empty((len(map_kpa), len(rpm)))
    total = table.size
    for i, m in enumerate(map_kpa):
        for j, n in enumerate(rpm):
            table[i, j] = mbt(cfg0.with_operating_point(float(n), float(m))).spark_advance_deg
            table[i, j] -= margin_deg
            if progress:
                progress(i * len(rpm) + j + 1, total)
    return BaseMap(np.asarray(rpm, float), np.asarray(map_kpa, float), table)

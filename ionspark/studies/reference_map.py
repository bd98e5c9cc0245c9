"""The host's PPP reference map, calibrated offline from the plant's MBT search.

The host keeps the result as data (:mod:`pc_host.reference_map`) and never
imports the plant; this is where the table comes from (``ionspark study
reference-map`` prints it in that module's layout).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pc_host.reference_map import MAP_KPA, RPM, ReferenceMap


def reference_map_from_mbt(rpm: Sequence[float] = RPM, map_kpa: Sequence[float] = MAP_KPA,
              preset: str = "saab") -> ReferenceMap:
    """Offline: the PPP at MBT (plant.engine.mbt, no CCV) on a speed-load grid."""
    from plant.engine import EngineConfig, mbt

    cfg = EngineConfig.from_preset(preset).deterministic()
    table = [[mbt(cfg.with_operating_point(float(n), float(m))).ppp_deg for n in rpm]
             for m in map_kpa]
    return ReferenceMap(np.asarray(rpm, float), np.asarray(map_kpa, float), np.array(table))

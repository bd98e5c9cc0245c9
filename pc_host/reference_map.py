"""PPP reference over engine speed and load (Publ. 3 Sec. 2.1, Publ. 5 Fig. 13).

"The reference value for the PPP gives a possibility to have different spark
schedules for different operating points": here the PPP at MBT of the nominal
engine. At 55 kPa it moves from 18 deg ATDC at 1000 rpm to 13 deg at
4000-5000 rpm (heat transfer per degree of crank falls with speed, Publ. 7
Sec. 7), and back to 13.5 deg at 6000 rpm, where the burn is longer (a
longer burn puts the optimum later, Publ. 7 Fig. 21); it moves by 1-2 deg
over the load range at low speed, more at high speed and light load. A
constant 16 deg costs work away from the anchor (``ionspark study efficiency
--rpm ...``).

The table is calibrated offline from the plant's MBT search
(:func:`ionspark.studies.reference_map.reference_map_from_mbt`; ``ionspark study
reference-map`` prints it) and kept here as data, so the host does not
import the plant. Lookup is
bilinear, held constant outside the grid (as the ECU's base map). The
reference the test cell commands is read as the reference at the anchor
point (1500 rpm, 55 kPa, the thesis's operating point); the map adds how the
optimum moves away from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbc.maps import bilinear

ANCHOR_RPM = 1500.0
ANCHOR_MAP_KPA = 55.0

RPM = (1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 3500.0, 4000.0, 5000.0, 6000.0, 7000.0)
MAP_KPA = (30.0, 40.0, 50.0, 55.0, 60.0, 70.0, 80.0, 100.0)
#: PPP at MBT, deg ATDC, saab preset without cycle-to-cycle variation (rows: MAP_KPA).
MBT_PPP_DEG = (
    (18.79, 16.96, 16.04, 15.42, 14.79, 14.17, 14.35, 16.20, 18.58, 20.77),
    (18.39, 16.55, 15.52, 14.80, 14.19, 13.65, 13.55, 14.06, 15.79, 17.76),
    (18.09, 16.25, 15.19, 14.45, 13.86, 13.35, 13.17, 13.19, 14.01, 15.62),
    (17.95, 16.13, 15.06, 14.32, 13.73, 13.22, 13.03, 12.96, 13.47, 14.79),
    (17.83, 16.00, 14.94, 14.20, 13.62, 13.12, 12.91, 12.78, 13.09, 14.10),
    (17.62, 15.81, 14.75, 14.00, 13.41, 12.92, 12.72, 12.52, 12.62, 13.14),
    (17.42, 15.63, 14.58, 13.84, 13.25, 12.77, 12.56, 12.33, 12.32, 12.60),
    (17.12, 15.35, 14.30, 13.56, 13.00, 12.51, 12.30, 12.04, 11.95, 12.01),
)


@dataclass(frozen=True)
class ReferenceMap:
    rpm: np.ndarray
    map_kpa: np.ndarray
    ppp_deg: np.ndarray  # shape (len(map_kpa), len(rpm))

    def __post_init__(self):
        if self.ppp_deg.shape != (len(self.map_kpa), len(self.rpm)):
            raise ValueError("reference map: table shape does not match its axes")
        if np.any(np.diff(self.rpm) <= 0) or np.any(np.diff(self.map_kpa) <= 0):
            raise ValueError("reference map: axes must be strictly increasing")
        # Python floats for the per-cycle lookup
        object.__setattr__(self, "_grid", (self.ppp_deg.astype(float).tolist(),
                                           self.map_kpa.astype(float).tolist(),
                                           self.rpm.astype(float).tolist()))

    def lookup(self, rpm: float, map_kpa: float) -> float:
        """Bilinear, clamped to the grid."""
        table, map_axis, rpm_axis = self._grid
        return bilinear(table, map_axis, rpm_axis, map_kpa, rpm)

    def shift(self, rpm: float, map_kpa: float) -> float:
        """How far the optimum at (rpm, MAP) lies from the anchor's, deg."""
        return self.lookup(rpm, map_kpa) - self.lookup(ANCHOR_RPM, ANCHOR_MAP_KPA)


DEFAULT_REFERENCE_MAP = ReferenceMap(np.array(RPM), np.array(MAP_KPA), np.array(MBT_PPP_DEG))

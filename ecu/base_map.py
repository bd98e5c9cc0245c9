"""The ECU's feed-forward spark map over engine speed and manifold pressure.

Stored as a CSV: a header ``map_kpa\\rpm,<rpm_1>,<rpm_2>,...`` and one row per
manifold pressure with the spark advance (deg BTDC) at each speed. Looked up by
bilinear interpolation, held constant outside the calibrated grid (the usual
ECU table behaviour: no extrapolation). The lookup runs every cycle, so it is
plain float arithmetic on the small table (the numbers of scipy's
``RegularGridInterpolator``, linear, without its per-call overhead).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from dbc.maps import bilinear

DEFAULT_MAP = "base_map.csv"


@dataclass(frozen=True)
class BaseMap:
    rpm: np.ndarray
    map_kpa: np.ndarray
    spark_advance_deg: np.ndarray  # shape (len(map_kpa), len(rpm))

    def __post_init__(self):
        if self.spark_advance_deg.shape != (len(self.map_kpa), len(self.rpm)):
            raise ValueError("base map: table shape does not match its axes")
        if len(self.rpm) < 2 or len(self.map_kpa) < 2:
            raise ValueError("base map: each axis needs at least 2 points")
        if np.any(np.diff(self.rpm) <= 0) or np.any(np.diff(self.map_kpa) <= 0):
            raise ValueError("base map: axes must be strictly increasing")
        if not np.all(np.isfinite(self.spark_advance_deg)):
            raise ValueError("base map: table has non-finite values")
        from ecu.config import dbc_range

        lo, hi = dbc_range("SparkAdvance")  # what the ECU can report, deg BTDC
        if not np.all((lo <= self.spark_advance_deg) & (self.spark_advance_deg <= hi)):
            raise ValueError(f"base map: spark advance outside {lo:g}..{hi:g} deg BTDC "
                             f"(max {np.max(self.spark_advance_deg):g}, "
                             f"min {np.min(self.spark_advance_deg):g})")
        # Python floats for the per-cycle lookup
        object.__setattr__(self, "_axes", (self.map_kpa.astype(float).tolist(),
                                           self.rpm.astype(float).tolist()))
        object.__setattr__(self, "_table", self.spark_advance_deg.astype(float).tolist())

    def lookup(self, rpm: float, map_kpa: float) -> float:
        """Bilinear interpolation, the point clamped to the grid."""
        ms, rs = self._axes
        return bilinear(self._table, ms, rs, map_kpa, rpm)

    def save(self, path: str | Path) -> None:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["map_kpa\\rpm", *[f"{r:g}" for r in self.rpm]])
            for m, row in zip(self.map_kpa, self.spark_advance_deg, strict=True):
                w.writerow([f"{m:g}", *[f"{v:.2f}" for v in row]])

    @classmethod
    def load(cls, path: str | Path = "") -> BaseMap:
        """Read a map; "" reads the one shipped with the package. ValueError naming
        the file for one that cannot be read or is not a spark table."""
        if path:
            name = str(path)
            try:
                text = Path(path).read_text()
            except (OSError, UnicodeDecodeError) as exc:
                why = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
                raise ValueError(f"base map {name}: cannot read it ({why})") from None
        else:
            text = resources.files("ecu").joinpath("data", DEFAULT_MAP).read_text()
            name = DEFAULT_MAP
        rows = [r for r in csv.reader(text.splitlines()) if r]
        for line, r in enumerate(rows[1:], 2):
            if len(r) != len(rows[0]):
                raise ValueError(f"base map {name}: line {line} has {len(r) - 1} spark "
                                 f"value(s) for the header's {len(rows[0]) - 1} speeds")
        try:
            rpm = np.array([float(x) for x in rows[0][1:]])
            map_kpa = np.array([float(r[0]) for r in rows[1:]])
            table = np.array([[float(x) for x in r[1:]] for r in rows[1:]])
        except (ValueError, IndexError) as exc:
            raise ValueError(f"base map {name}: not a spark table ({exc})") from None
        try:
            return cls(rpm, map_kpa, table)
        except ValueError as exc:  # its checks say "base map: ..."
            raise ValueError(str(exc).replace("base map:", f"base map {name}:", 1)) from None

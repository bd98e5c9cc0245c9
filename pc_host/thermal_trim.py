"""PPP-reference trim from the thermal phase of the ion current.

Why: the PPP at MBT is nearly constant under the disturbances the ECU cannot
see, except heat transfer (Publ. 7 Table 4: the Woschni coefficient C1 moves
it by several degrees), so a constant PPP reference loses work when the
cylinder's heat loss differs from the calibration. The loss of heat shows in
the peak pressure and temperature at a given PPP, and the post-flame (thermal)
ion current is thermal ionisation of the burned gas near the plug, which grows
steeply with that temperature and pressure (Publ. 1 eq. 1, Saha). Averaged
over a couple of hundred cycles, the post-flame current at the PPP the loop
holds tells a cylinder that loses more heat (less current: the optimum is
later) from one that loses less.

The observer, per cylinder:

    f_k        = thermal_features(theta, ion)   (ln of post-flame peak and late charge)
    f_bar      = feature_level of f over the last ``window`` ok closed-loop cycles
    p_bar      = mean PPP estimate of those cycles
    f_corr     = f_bar - s (p_bar - p0)          (the PPP itself moves f by s per deg)
    trim_deg   = clip(b . (f_corr - f0), +-max_trim_deg)

The correction uses the PPP the cylinder had (its estimate), not the
reference: right through a switch-on, a clamp that keeps the loop off its
reference, or a reference step. ``p0`` and ``f0`` (the nominal engine held at
the calibration's reference), ``s`` and ``b`` come from
:func:`pc_host.trim_calibration.calibrate`, which runs the closed loop on the
plant over a calibration set of disturbances (not the study's grid) and
regresses the optimal PPP on the features, as a test-cell calibration would.
They are kept here as data, so the host does not import the plant. The
calibration holds at its operating point: elsewhere (outside the speed and load
tolerances) the trim holds off, its history is cleared and the cycles are counted.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

PEAK_WINDOW_DEG = (8.0, 30.0)  # deg ATDC: where the post-flame hump peaks
LATE_FROM_DEG = 25.0  # deg ATDC: the post-flame tail, flame front long gone
FLOOR_UA = 1e-2  # below the ADC's resolution: a missing hump is "very small", not -inf


TRIM_FRACTION = 0.2  # cut from each end before averaging: weak humps are the low tail


def feature_level(samples) -> np.ndarray:
    """The level of each feature over many cycles: the mean of the middle 60 %
    (a weak or missing post-flame hump gives a far outlier low; the median
    would need ~1.4x the cycles of this for the same scatter)."""
    from scipy.stats import trim_mean

    return np.asarray(trim_mean(np.asarray(samples, dtype=float), TRIM_FRACTION, axis=0))


def thermal_features(theta_deg: np.ndarray, ion_ua: np.ndarray) -> tuple[float, float]:
    """(ln peak uA, ln late charge uA*deg) of one cycle's post-flame current.

    Peak: the largest sample in :data:`PEAK_WINDOW_DEG`; late charge: the sum
    of the positive current after :data:`LATE_FROM_DEG` times the sample
    spacing. Both floored at :data:`FLOOR_UA` before the log."""
    theta = np.asarray(theta_deg, dtype=float)
    ion = np.asarray(ion_ua, dtype=float)
    lo, hi = np.searchsorted(theta, PEAK_WINDOW_DEG[0]), np.searchsorted(theta, PEAK_WINDOW_DEG[1],
                                                                           side="right")
    late = np.searchsorted(theta, LATE_FROM_DEG, side="right")
    if hi <= lo or late >= theta.size:
        raise ValueError(f"ion buffer {theta[0]:g}..{theta[-1]:g} deg does not cover "
                         f"the post-flame windows")
    step = (theta[-1] - theta[0]) / (theta.size - 1)
    peak = float(np.max(ion[lo:hi]))
    charge = float(np.sum(np.maximum(ion[late:], 0.0))) * step
    return math.log(max(peak, FLOOR_UA)), math.log(max(charge, FLOOR_UA))


@dataclass(frozen=True)
class TrimPoint:
    """The calibration at one operating point (see the module doc)."""

    ppp0_deg: float  # mean PPP estimate of the nominal engine held at the reference, deg ATDC
    f0: tuple[float, float]  # features of the nominal engine held there
    slope_per_deg: tuple[float, float]  # d f / d PPP (estimate) at the nominal engine
    gain_deg: tuple[float, float]  # b: deg of optimal PPP per unit of feature

    def trim(self, f_bar, p_bar: float) -> float:
        return float(sum(b * (f - s * (p_bar - self.ppp0_deg) - f0) for b, f, s, f0 in
                         zip(self.gain_deg, f_bar, self.slope_per_deg, self.f0, strict=True)))


_POINT_FIELDS = ("ppp0_deg", "f0", "slope_per_deg", "gain_deg")


@dataclass(frozen=True)
class TrimCalibration:
    """Trim points over speed x load (rows: ``map_kpa``), looked up bilinearly,
    as :func:`pc_host.trim_calibration.calibrate_map` found them.

    The trim holds off outside the grid (by more than ``rpm_tol`` /
    ``map_tol_kpa``). Within it, a cylinder's history restarts when its
    operating point has moved by more than those tolerances from where the
    history began: the features' levels belong to an operating point."""

    rpm: tuple[float, ...]
    map_kpa: tuple[float, ...]
    points: tuple[tuple[TrimPoint, ...], ...]
    rpm_tol: float = 150.0
    map_tol_kpa: float = 6.0
    window: int = 400  # ok cycles averaged
    min_cycles: int = 60  # before this many the trim stays 0
    max_trim_deg: float = 6.0

    def __post_init__(self):
        if not (self.window >= self.min_cycles >= 1):
            raise ValueError("thermal trim: need window >= min_cycles >= 1")
        if not self.max_trim_deg > 0.0:
            raise ValueError("thermal trim: max_trim_deg must be positive")
        if (len(self.points) != len(self.map_kpa)
                or any(len(row) != len(self.rpm) for row in self.points)):
            raise ValueError("thermal trim: points do not match the speed x load axes")
        if any(np.diff(self.rpm) <= 0) or any(np.diff(self.map_kpa) <= 0):
            raise ValueError("thermal trim: axes must be strictly increasing")

    def covers(self, rpm: float, map_kpa: float) -> bool:
        return (self.rpm[0] - self.rpm_tol <= rpm <= self.rpm[-1] + self.rpm_tol
                and self.map_kpa[0] - self.map_tol_kpa <= map_kpa
                <= self.map_kpa[-1] + self.map_tol_kpa)

    def moved(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        return abs(a[0] - b[0]) > self.rpm_tol or abs(a[1] - b[1]) > self.map_tol_kpa

    def at(self, rpm: float, map_kpa: float) -> TrimPoint:
        """Every field bilinear in speed and load, clamped to the grid."""
        (i, u), (j, v) = _cell(self.rpm, rpm), _cell(self.map_kpa, map_kpa)
        corners = [(self.points[jj][ii], (1 - u if ii == i else u) * (1 - v if jj == j else v))
                   for jj in {j, min(j + 1, len(self.map_kpa) - 1)}
                   for ii in {i, min(i + 1, len(self.rpm) - 1)}]
        return TrimPoint(**{
            name: _weighted([getattr(p, name) for p, _ in corners], [w for _, w in corners])
            for name in _POINT_FIELDS})

    def to_json(self) -> dict:
        return {**{k: getattr(self, k) for k in ("rpm", "map_kpa", "rpm_tol", "map_tol_kpa",
                                                 "window", "min_cycles", "max_trim_deg")},
                "points": [[{k: getattr(p, k) for k in _POINT_FIELDS} for p in row]
                           for row in self.points]}

    @classmethod
    def from_json(cls, data: dict) -> TrimCalibration:
        try:
            points = tuple(tuple(TrimPoint(float(p["ppp0_deg"]), tuple(map(float, p["f0"])),
                                           tuple(map(float, p["slope_per_deg"])),
                                           tuple(map(float, p["gain_deg"]))) for p in row)
                           for row in data["points"])
            return cls(rpm=tuple(map(float, data["rpm"])),
                       map_kpa=tuple(map(float, data["map_kpa"])), points=points,
                       **{k: data[k] for k in ("rpm_tol", "map_tol_kpa", "window",
                                               "min_cycles", "max_trim_deg") if k in data})
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"thermal trim calibration: {exc}") from None


def _cell(axis: tuple[float, ...], x: float) -> tuple[int, float]:
    """Lower index and weight of ``x`` on ``axis`` (clamped)."""
    if len(axis) == 1:
        return 0, 0.0
    x = min(max(x, axis[0]), axis[-1])
    i = min(int(np.searchsorted(axis, x, side="right")) - 1, len(axis) - 2)
    return i, (x - axis[i]) / (axis[i + 1] - axis[i])


def _weighted(values: list, weights: list[float]):
    if isinstance(values[0], tuple):
        return tuple(float(sum(w * v[k] for v, w in zip(values, weights, strict=True)))
                     for k in range(len(values[0])))
    return float(sum(w * v for v, w in zip(values, weights, strict=True)))


@dataclass
class ReferenceTrim:
    """The observer of one cylinder: feed every cycle, read the trim."""

    cal: TrimCalibration
    features: deque = field(default_factory=deque)
    ppps: deque = field(default_factory=deque)
    trim_deg: float = 0.0
    off_point_cycles: int = 0
    off_point: bool = False  # the last cycle was outside the calibrated grid
    anchor: tuple[float, float] | None = None  # operating point the history is of
    point: TrimPoint | None = None  # the calibration there

    def _restart(self, anchor: tuple[float, float] | None) -> None:
        self.features.clear()
        self.ppps.clear()
        self.trim_deg = 0.0
        self.anchor = anchor
        self.point = None if anchor is None else self.cal.at(*anchor)

    def update(self, features: tuple[float, float] | None, ppp_est_deg: float,
               rpm: float, map_kpa: float) -> float:
        """Take one cycle (``features`` None: not an ok closed-loop cycle) with
        its PPP estimate, and return the trim to add to the next reference."""
        cal = self.cal
        self.off_point = not (math.isfinite(rpm) and math.isfinite(map_kpa)
                              and cal.covers(rpm, map_kpa))
        if self.off_point:
            # Off the calibrated grid: nothing learnt applies.
            self.off_point_cycles += 1
            self._restart(None)
            return 0.0
        if self.anchor is None or cal.moved(self.anchor, (rpm, map_kpa)):
            self._restart((rpm, map_kpa))
        if (features is not None and math.isfinite(ppp_est_deg)
                and all(math.isfinite(x) for x in features)):
            self.features.append(features)
            self.ppps.append(ppp_est_deg)
            if len(self.features) > cal.window:
                self.features.popleft()
                self.ppps.popleft()
        if len(self.features) < cal.min_cycles:
            return self.trim_deg
        trim = self.point.trim(feature_level(self.features), float(np.mean(self.ppps)))
        self.trim_deg = min(max(trim, -cal.max_trim_deg), cal.max_trim_deg)
        return self.trim_deg


def load(path=None) -> TrimCalibration:
    """A calibration file (default: the package's ``data/thermal_trim.json``,
    written by ``python -m pc_host.trim_calibration --write``; ``--out FILE``
    writes one of your own). Any problem is one ``ValueError`` line naming it."""
    import json
    from importlib import resources

    where = "the package's data/thermal_trim.json" if path is None else str(path)
    try:
        if path is None:
            text = resources.files("pc_host").joinpath("data", "thermal_trim.json").read_text()
        else:
            with open(path) as f:
                text = f.read()
        return TrimCalibration.from_json(json.loads(text))
    except (OSError, ValueError) as exc:
        raise ValueError(f"thermal trim calibration {where}: {exc}") from None


DEFAULT = load()

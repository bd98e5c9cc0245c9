"""PPP-reference trim from the thermal phase of the ion current.

Why: the PPP at MBT is nearly constant under the disturbances the ECU cannot
see, except heat transfer (Publ. 7 Table 4: the Woschni coefficient C1 moves
it by several degrees), so a constant PPP reference loses work when the
cylinder's heat loss differs from the calibration. The loss of heat shows in
the peak pressure and temperature at a given PPP, and the post-flame (thermal)
ion current is thermal ionisation of the burned gas near the plug, which grows
steeply with that temperature and pressure (Publ. 1 eq. 1, Saha). Averaged
over a few hundred cycles, the post-flame current at the PPP the cylinder had
tells a cylinder that loses more heat (less current: the optimum is later)
from one that loses less.

The observer, per cylinder, with the calibration point P(op) of the cycle's
speed and load:

    f_k      = thermal_features(theta, ion)   (ln post-flame peak, ln late charge)
    d_k      = f_k - f0(op_k) - s(op_k) (p_k - p0(op_k))
               (p_k: the cycle's PPP estimate; the PPP itself moves f by s per deg)
    d_bar    = feature_level of d over the last ``window`` learning cycles (n of them)
    trim_deg = clip(shrink(n) * b(op) . d_bar, +-max_trim_deg)

Each cycle is compared with the nominal engine *at its own* operating point and
PPP, so a drift of load or speed, a switch-on transient or a reference step
does not read as heat loss. ``f0``, ``p0`` (the nominal engine held at its MBT
PPP), ``s``, ``b`` and the scatter ratio behind ``shrink`` come from
:func:`ionspark.studies.trim_calibration.calibrate_trim_map`, which runs the closed loop on
the plant over a calibration set of disturbances and regresses the optimal PPP
on ``d_bar``, as a test-cell calibration would. They are data here
(``data/thermal_trim.json``), so the host does not import the plant.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

import numpy as np

from dbc.maps import bilinear_weights

PEAK_WINDOW_DEG = (8.0, 30.0)  # deg ATDC: where the post-flame hump peaks
LATE_FROM_DEG = 25.0  # deg ATDC: the post-flame tail, flame front long gone
FLOOR_UA = 1e-2  # below the ADC's resolution: a missing hump is "very small", not -inf
N_FEATURES = 2
TRIM_FRACTION = 0.2  # cut from each end before averaging: weak humps are the low tail


def feature_level(samples: np.ndarray) -> np.ndarray:
    """The level of each column over many cycles: the mean of the middle 60 %
    (the same cut as ``scipy.stats.trim_mean(x, 0.2)``; a weak or missing
    post-flame hump gives a far outlier low, and the median would need ~1.4x
    the cycles of this for the same scatter)."""
    a = np.asarray(samples, dtype=float)
    n = a.shape[0]
    cut = int(TRIM_FRACTION * n)
    return np.sort(a, axis=0)[cut:n - cut].mean(axis=0)


@dataclass(frozen=True)
class ThermalWindows:
    """Where the features are read on one buffer's sample angles: found (and
    the angles checked) once per buffer layout, not once per cycle."""

    peak: slice  # samples in PEAK_WINDOW_DEG
    late: int  # first sample after LATE_FROM_DEG
    step_deg: float  # sample spacing
    size: int  # samples per buffer

    @classmethod
    def on(cls, theta_deg: np.ndarray) -> ThermalWindows:
        """ValueError unless a buffer on these angles covers both windows."""
        theta = np.asarray(theta_deg, dtype=float)
        if not (theta.size >= 2 and theta[0] <= PEAK_WINDOW_DEG[0]
                and theta[-1] >= PEAK_WINDOW_DEG[1] and theta[-1] > LATE_FROM_DEG):
            raise ValueError(f"ion buffer {theta[0]:g}..{theta[-1]:g} deg does not cover the "
                             f"post-flame windows ({PEAK_WINDOW_DEG[0]:g}.."
                             f"{PEAK_WINDOW_DEG[1]:g} and after {LATE_FROM_DEG:g} deg ATDC)")
        lo = int(np.searchsorted(theta, PEAK_WINDOW_DEG[0]))
        hi = int(np.searchsorted(theta, PEAK_WINDOW_DEG[1], side="right"))
        return cls(slice(lo, hi), int(np.searchsorted(theta, LATE_FROM_DEG, side="right")),
                   float((theta[-1] - theta[0]) / (theta.size - 1)), int(theta.size))

    def features(self, ion_ua: np.ndarray, baseline_ua: float = 0.0) -> tuple[float, float]:
        """(ln peak uA, ln late charge uA*deg) of one cycle's post-flame current.

        Peak: the largest sample in :data:`PEAK_WINDOW_DEG`; late charge: the
        sum of the positive current after :data:`LATE_FROM_DEG` times the
        sample spacing. Both floored at :data:`FLOOR_UA` before the log.
        ``baseline_ua``: the ion-sense circuit's offset, taken off first (the
        estimator's :attr:`~pc_host.estimators.Estimator.baseline_ua`): over
        the ~70 samples of the late charge an offset of 3 % of the peak would
        read as a third more heat in the gas."""
        ion = np.asarray(ion_ua, dtype=float)
        if ion.shape != (self.size,):
            raise ValueError(f"ion buffer: {ion.size} samples on {self.size} angles")
        if baseline_ua:
            ion = ion - baseline_ua
        peak = float(np.max(ion[self.peak]))
        charge = float(np.sum(np.maximum(ion[self.late:], 0.0))) * self.step_deg
        return math.log(max(peak, FLOOR_UA)), math.log(max(charge, FLOOR_UA))


def thermal_features(theta_deg: np.ndarray, ion_ua: np.ndarray) -> tuple[float, float]:
    """:meth:`ThermalWindows.features` of one cycle on its own angles."""
    return ThermalWindows.on(theta_deg).features(ion_ua)


def _finite_pair(name: str, value) -> tuple[float, ...]:
    v = tuple(float(x) for x in value)
    if len(v) != N_FEATURES or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{name} must be {N_FEATURES} finite numbers, got {value!r}")
    return v


@dataclass(frozen=True)
class TrimPoint:
    """The calibration at one operating point (see the module doc)."""

    ppp0_deg: float  # mean PPP estimate of the nominal engine held at its MBT PPP, deg ATDC
    f0: tuple[float, ...]  # feature levels of the nominal engine held there
    slope_per_deg: tuple[float, ...]  # d f / d PPP (estimate) at the nominal engine
    gain_deg: tuple[float, ...]  # b: deg of optimal PPP per unit of feature offset
    noise_cycles: float = 0.0  # per-cycle scatter over engine-to-engine spread of b.d

    def __post_init__(self):
        for name in ("f0", "slope_per_deg", "gain_deg"):
            object.__setattr__(self, name, _finite_pair(name, getattr(self, name)))
        for name in ("ppp0_deg", "noise_cycles"):
            value = float(getattr(self, name))
            if not math.isfinite(value) or (name == "noise_cycles" and value < 0.0):
                raise ValueError(f"{name} must be finite (noise_cycles >= 0), got {value!r}")
            object.__setattr__(self, name, value)

    def offset(self, features, ppp_est_deg) -> np.ndarray:
        """d_k: a cycle's features (or n cycles', n x 2 with n PPPs) against
        the nominal engine's at its PPP."""
        dp = np.asarray(ppp_est_deg, dtype=float)[..., None] - self.ppp0_deg
        return (np.asarray(features, dtype=float) - np.asarray(self.f0)
                - np.asarray(self.slope_per_deg) * dp)

    def trim(self, level: np.ndarray, n: int, window: int) -> float:
        """b . level, shrunk for averaging n cycles instead of ``window``: the
        gains are least squares for the scatter of a ``window``-cycle level;
        with fewer cycles the scatter is larger and the best gain smaller
        (b_n = b (1 + r/window) / (1 + r/n), r = ``noise_cycles``)."""
        r = self.noise_cycles
        shrink = (1.0 + r / window) / (1.0 + r / n)
        return shrink * float(np.dot(self.gain_deg, level))


_POINT_FIELDS = tuple(f.name for f in fields(TrimPoint))
MAX_WINDOW = 100_000  # learning cycles: hours of running, and a ring buffer of that size


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _reference_trim_max() -> float:
    from dbc import load_contract

    return load_contract(None).signal_range("HostReference", "ReferenceTrim")[1]


@dataclass(frozen=True)
class TrimCalibration:
    """Trim points over speed x load (rows: ``map_kpa``), looked up bilinearly,
    as :func:`ionspark.studies.trim_calibration.calibrate_trim_map` found them.

    The trim holds off outside the grid (by more than ``rpm_tol`` /
    ``map_tol_kpa``). Within it, a cylinder's history restarts when its
    operating point has moved by more than those tolerances from where the
    history began (each cycle is normalised at its own point; the restart is
    for the heat loss itself, which is not the same everywhere)."""

    rpm: tuple[float, ...]
    map_kpa: tuple[float, ...]
    points: tuple[tuple[TrimPoint, ...], ...]
    rpm_tol: float = 150.0
    map_tol_kpa: float = 6.0
    window: int = 400  # learning cycles averaged
    min_cycles: int = 60  # before this many the trim stays 0
    max_trim_deg: float = 6.0

    def __post_init__(self):
        if not self.rpm or not self.map_kpa:
            raise ValueError("thermal trim: empty speed or load axis")
        axes = (*self.rpm, *self.map_kpa, self.rpm_tol, self.map_tol_kpa, self.max_trim_deg)
        if not all(math.isfinite(x) for x in axes):
            raise ValueError("thermal trim: axes, tolerances and max_trim_deg must be finite")
        if not (self.rpm_tol > 0.0 and self.map_tol_kpa > 0.0 and self.max_trim_deg > 0.0):
            raise ValueError("thermal trim: tolerances and max_trim_deg must be positive")
        if not (_is_int(self.window) and _is_int(self.min_cycles)
                and MAX_WINDOW >= self.window >= self.min_cycles >= 1):
            raise ValueError(f"thermal trim: need integers {MAX_WINDOW} >= window >= "
                             f"min_cycles >= 1")
        trim_hi = _reference_trim_max()
        if self.max_trim_deg > trim_hi:  # the host reports the trim in HostReference
            raise ValueError(f"thermal trim: max_trim_deg {self.max_trim_deg:g} exceeds "
                             f"HostReference.ReferenceTrim's {trim_hi:g}")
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
        corners = [(self.points[jj][ii], w)
                   for jj, ii, w in bilinear_weights(self.map_kpa, self.rpm, map_kpa, rpm)]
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
        if not isinstance(data, dict):
            raise ValueError("thermal trim calibration: not a JSON object")
        missing = [k for k in ("rpm", "map_kpa", "points") if k not in data]
        if missing:
            raise ValueError(f"thermal trim calibration: missing {', '.join(missing)}")
        for key in ("rpm", "map_kpa", "points"):
            if not isinstance(data[key], list | tuple):
                raise ValueError(f"thermal trim calibration: {key} must be a list")
        rows = data["points"]
        if not all(isinstance(r, list | tuple) and all(isinstance(p, dict) for p in r)
                   for r in rows):
            raise ValueError("thermal trim calibration: points must be rows (lists) of "
                             "objects, one per speed")
        required = [f.name for f in fields(TrimPoint) if f.default is MISSING]
        for j, row in enumerate(rows):
            for i, p in enumerate(row):
                lacks = [k for k in required if k not in p]
                if lacks:
                    raise ValueError(f"thermal trim calibration: point [{j}][{i}] lacks "
                                     f"{', '.join(lacks)}")
        try:
            points = tuple(tuple(TrimPoint(**{k: p[k] for k in _POINT_FIELDS if k in p})
                                 for p in row) for row in rows)
            return cls(rpm=tuple(map(float, data["rpm"])),
                       map_kpa=tuple(map(float, data["map_kpa"])), points=points,
                       **{k: data[k] for k in ("rpm_tol", "map_tol_kpa", "window",
                                               "min_cycles", "max_trim_deg") if k in data})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"thermal trim calibration: {exc}") from None


def _weighted(values: list, weights: list[float]) -> float | tuple[float, ...]:
    if isinstance(values[0], tuple):
        return tuple(float(sum(w * v[k] for v, w in zip(values, weights, strict=True)))
                     for k in range(len(values[0])))
    return float(sum(w * v for v, w in zip(values, weights, strict=True)))


_POINT_CACHE = 16  # operating points remembered per cylinder (EngineState is quantised)


@dataclass
class ReferenceTrim:
    """The observer of one cylinder: feed every cycle, read the trim."""

    cal: TrimCalibration
    trim_deg: float = 0.0
    off_point_cycles: int = 0
    off_point: bool = False  # the last cycle with a known operating point was off the grid
    anchor: tuple[float, float] | None = None  # operating point the history began at
    count: int = 0  # learning cycles in the window
    _ring: np.ndarray = field(init=False)  # the window's offsets, oldest overwritten
    _head: int = 0
    _points: dict = field(default_factory=dict)

    def __post_init__(self):
        self._ring = np.empty((self.cal.window, N_FEATURES))

    def _restart(self, anchor: tuple[float, float] | None) -> None:
        self.count = self._head = 0
        self.trim_deg = 0.0
        self.anchor = anchor

    def _point(self, rpm: float, map_kpa: float) -> TrimPoint:
        key = (rpm, map_kpa)
        point = self._points.get(key)
        if point is None:
            if len(self._points) >= _POINT_CACHE:
                self._points.clear()
            point = self._points[key] = self.cal.at(rpm, map_kpa)
        return point

    def update(self, features: tuple[float, float] | None, ppp_est_deg: float,
               rpm: float, map_kpa: float) -> float:
        """Take one cycle (``features`` None: not a cycle to learn from) with
        its PPP estimate and operating point, and return the trim to add to the
        next reference. An unknown operating point (NaN) teaches nothing and
        changes nothing: one lost EngineState frame must not undo 400 cycles."""
        cal = self.cal
        if not (math.isfinite(rpm) and math.isfinite(map_kpa)):
            return self.trim_deg
        self.off_point = not cal.covers(rpm, map_kpa)
        if self.off_point:
            # Off the calibrated grid: nothing learnt applies.
            self.off_point_cycles += 1
            self._restart(None)
            return 0.0
        if self.anchor is None or cal.moved(self.anchor, (rpm, map_kpa)):
            self._restart((rpm, map_kpa))
        if (features is None or not math.isfinite(ppp_est_deg)
                or not all(math.isfinite(x) for x in features)):
            return self.trim_deg
        point = self._point(rpm, map_kpa)
        self._ring[self._head] = point.offset(features, ppp_est_deg)
        self._head = (self._head + 1) % cal.window
        self.count = min(self.count + 1, cal.window)
        if self.count >= cal.min_cycles:
            trim = point.trim(feature_level(self._ring[:self.count]), self.count, cal.window)
            self.trim_deg = min(max(trim, -cal.max_trim_deg), cal.max_trim_deg)
        return self.trim_deg


#: The calibration shipped with the package (``ionspark study trim-calibration
#: --write-package`` writes it; ``--out FILE`` writes one of your own).
PACKAGE_CALIBRATION = Path(__file__).with_name("data") / "thermal_trim.json"


def load_calibration(path=None) -> TrimCalibration:
    """A calibration file (default: :data:`PACKAGE_CALIBRATION`). Any problem is one
    ``ValueError`` line naming it."""
    import json

    where = "the package's data/thermal_trim.json" if path is None else str(path)
    try:
        with open(PACKAGE_CALIBRATION if path is None else path) as f:
            text = f.read()
        return TrimCalibration.from_json(json.loads(text))
    except RecursionError:  # json nests arbitrarily deep
        raise ValueError(f"thermal trim calibration {where}: nested too deep") from None
    except (OSError, ValueError) as exc:
        why = str(exc).removeprefix("thermal trim calibration: ")
        raise ValueError(f"thermal trim calibration {where}: {why}") from None


DEFAULT_TRIM = load_calibration()

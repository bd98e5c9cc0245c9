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
class TrimCalibration:
    """What :func:`pc_host.trim_calibration.calibrate` found (see module doc)."""

    ppp0_deg: float  # mean PPP estimate of the nominal engine held at the reference, deg ATDC
    f0: tuple[float, float]  # features of the nominal engine held at r0
    slope_per_deg: tuple[float, float]  # d f / d PPP at the nominal engine
    gain_deg: tuple[float, float]  # b: deg of optimal PPP per unit of feature
    rpm: float  # operating point of the calibration
    map_kpa: float
    rpm_tol: float = 150.0  # the trim holds off further than this from the point
    map_tol_kpa: float = 6.0
    window: int = 400  # ok cycles averaged
    min_cycles: int = 60  # before this many the trim stays 0
    max_trim_deg: float = 6.0

    def __post_init__(self):
        if not (self.window >= self.min_cycles >= 1):
            raise ValueError("thermal trim: need window >= min_cycles >= 1")
        if not self.max_trim_deg > 0.0:
            raise ValueError("thermal trim: max_trim_deg must be positive")

    def covers(self, rpm: float, map_kpa: float) -> bool:
        return (abs(rpm - self.rpm) <= self.rpm_tol
                and abs(map_kpa - self.map_kpa) <= self.map_tol_kpa)


@dataclass
class ReferenceTrim:
    """The observer of one cylinder: feed every cycle, read the trim."""

    cal: TrimCalibration
    features: deque = field(default_factory=deque)
    ppps: deque = field(default_factory=deque)
    trim_deg: float = 0.0
    off_point_cycles: int = 0
    off_point: bool = False  # the last cycle was away from the calibrated point

    def update(self, features: tuple[float, float] | None, ppp_est_deg: float,
               rpm: float, map_kpa: float) -> float:
        """Take one cycle (``features`` None: not an ok closed-loop cycle) with
        its PPP estimate, and return the trim to add to the next reference."""
        cal = self.cal
        self.off_point = not (math.isfinite(rpm) and math.isfinite(map_kpa)
                              and cal.covers(rpm, map_kpa))
        if self.off_point:
            # Another operating point: what was learnt is not about it.
            self.off_point_cycles += 1
            self.features.clear()
            self.ppps.clear()
            self.trim_deg = 0.0
            return 0.0
        if (features is not None and math.isfinite(ppp_est_deg)
                and all(math.isfinite(x) for x in features)):
            self.features.append(features)
            self.ppps.append(ppp_est_deg)
            if len(self.features) > cal.window:
                self.features.popleft()
                self.ppps.popleft()
        if len(self.features) < cal.min_cycles:
            return self.trim_deg
        f_bar = feature_level(self.features)
        p_bar = float(np.mean(self.ppps))
        trim = sum(b * (f - s * (p_bar - cal.ppp0_deg) - f0) for b, f, s, f0 in
                   zip(cal.gain_deg, f_bar, cal.slope_per_deg, cal.f0, strict=True))
        self.trim_deg = min(max(float(trim), -cal.max_trim_deg), cal.max_trim_deg)
        return self.trim_deg


#: ``python -m pc_host.trim_calibration`` (saab preset, 1500 rpm, 55 kPa; 24
#: calibration engines x 3 runs of 400 cycles: residual sd 1.18 deg of a 1.78 deg
#: spread of their optimal PPP).
DEFAULT = TrimCalibration(
    ppp0_deg=16.003, f0=(2.5091, 3.9927), slope_per_deg=(-0.02879, 0.07504),
    gain_deg=(-32.95, -8.412), rpm=1500.0, map_kpa=55.0, window=400)

"""True PPP from the sampled cylinder pressure (validation only, as in the lab).

The host's pressure buffer holds 128 samples 1 deg apart (Publ. 2 Sec. 2.4).
The PPP is refined below the sample spacing by a quadratic fitted in the
least-squares sense to the largest sample and its ``half_width`` neighbours on
each side; the vertex of the parabola is the PPP. With ``half_width=1`` this is
the classic three-point parabolic interpolation. The default of 2 (five
points) averages the measurement noise and the 0.025 bar ADC steps, which
dominate the error near the flat top of the pressure curve.

Accuracy against the plant's exact PPP (cubic Hermite peak on the solver
grid), measured on plant cycles through the pressure-sensor chain of
``plant.sensors`` (offset, noise, charge-amplifier drift) and the DAQ's 12-bit
quantisation, saab preset, spark advance 35..5 deg BTDC, true PPP 5-30 deg:

    five points (default): RMS 0.07 deg, bias +0.02 deg, 99th pct 0.22 deg
    three points:          RMS 0.14 deg, bias  0.00 deg, 99th pct 0.48 deg

(2300 rpm, 50 kPa; 0.08 / 0.16 deg RMS over 1500-4000 rpm, 30-90 kPa). On a
noise-free trace the three-point vertex is the better one (0.007 against
0.027 deg RMS: the five-point fit feels the peak's asymmetry), so the default
is chosen for measured buffers.
tests/test_estimators.py asserts 0.15 deg RMS for the default. At very late
spark, where the combustion peak is about as high as the compression peak at
TDC, the larger of the two is returned, as the plant's truth does.

Fed back (the pressure-feedback mode of Publ. 2 Sec. 3), a misfired cycle's
PPP would be its compression peak at TDC: :func:`burned_from_pressure` tells
the two apart first.
"""

from __future__ import annotations

import math

import numpy as np

from pc_host.parabola import least_squares_parabola


def ppp_from_pressure(theta_deg: np.ndarray, pressure_pa: np.ndarray,
                      half_width: int = 2) -> float:
    """Crank angle (deg) of the pressure maximum: vertex of the least-squares
    parabola through the largest sample and ``half_width`` samples each side
    (fewer at the ends of the buffer); the sample itself when the points are
    not concave."""
    th = np.asarray(theta_deg, dtype=float)
    p = np.asarray(pressure_pa, dtype=float)
    if th.shape != p.shape or th.ndim != 1 or th.size == 0:
        raise ValueError(f"theta {th.shape} and pressure {p.shape} must be equal 1-D shapes")
    if half_width < 1:
        raise ValueError(f"half_width must be >= 1, got {half_width}")
    if not np.all(np.isfinite(p)):
        return math.nan
    k = int(np.argmax(p))
    lo, hi = max(k - half_width, 0), min(k + half_width + 1, th.size)
    if hi - lo < 3 or k in (0, th.size - 1):
        return float(th[k])
    x = th[lo:hi] - th[k]
    a, b = least_squares_parabola(x, p[lo:hi] - p[k])
    if not a < 0.0:
        return float(th[k])
    vertex = -b / (2.0 * a)
    # The vertex of a concave fit around the largest sample lies within the fit.
    return float(th[k] + min(max(vertex, x[0]), x[-1]))


#: Mean pressure over ``BURN_TEST_DEG`` after TDC over that at the same angles
#: before TDC, above which a cycle burned. A motored cycle is nearly symmetric
#: about TDC, a little lower after it (heat loss, crevice and blow-by): 0.97-0.99
#: on the plant's measured buffers (360 motored cycles, 800-6500 rpm, 25-100 kPa);
#: a fired one is well above 1 (the pressure ratio of Publ. 7 Sec. 3, with the
#: compression stroke as the motored pressure): >= 1.11 for spark at or before
#: TDC, >= 1.035 even at the ECU's latest spark, 5 deg ATDC.
BURNED_PRESSURE_RATIO = 1.015
BURN_TEST_DEG = (20.0, 33.0)  # the buffer starts at 33 deg BTDC


def burned_from_pressure(theta_deg: np.ndarray, pressure_pa: np.ndarray) -> bool:
    """Whether the cycle burned: the expansion stroke's pressure above the
    compression stroke's at the same crank angles (see ``BURNED_PRESSURE_RATIO``).
    False for a buffer that does not cover the angles or holds a non-number."""
    th = np.asarray(theta_deg, dtype=float)
    p = np.asarray(pressure_pa, dtype=float)
    lo, hi = BURN_TEST_DEG
    if th.size < 2 or th[0] > -hi or th[-1] < hi or not np.all(np.isfinite(p)):
        return False
    grid = np.arange(lo, hi + 0.5)
    before = float(np.interp(-grid, th, p).mean())
    return before > 0.0 and float(np.interp(grid, th, p).mean()) > BURNED_PRESSURE_RATIO * before

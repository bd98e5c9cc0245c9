"""Least-squares parabola through a few points (numba: the kernels call it too)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def least_squares_parabola(x, y):
    """``(a, b)`` of the least-squares ``a x^2 + b x + c`` through the points
    ``(x, y)`` (float arrays, a few points, ``x`` best centred), from the
    normal equations by Cramer's rule: the fit of ``np.polyfit(x, y, 2)`` at a
    fraction of its cost. NaNs when the points do not fix a parabola."""
    s0 = float(x.shape[0])
    s1 = s2 = s3 = s4 = t0 = t1 = t2 = 0.0
    for i in range(x.shape[0]):
        xi, yi = x[i], y[i]
        x2 = xi * xi
        s1 += xi
        s2 += x2
        s3 += x2 * xi
        s4 += x2 * x2
        t0 += yi
        t1 += xi * yi
        t2 += x2 * yi
    # | s4 s3 s2 | |a|   |t2|
    # | s3 s2 s1 | |b| = |t1|
    # | s2 s1 s0 | |c|   |t0|
    m00, m01, m02 = s2 * s0 - s1 * s1, s3 * s0 - s1 * s2, s3 * s1 - s2 * s2
    det = s4 * m00 - s3 * m01 + s2 * m02
    if det == 0.0:
        return np.nan, np.nan
    a = (t2 * m00 - s3 * (t1 * s0 - s1 * t0) + s2 * (t1 * s1 - s2 * t0)) / det
    b = (s4 * (t1 * s0 - s1 * t0) - t2 * m01 + s2 * (s3 * t0 - t1 * s2)) / det
    return a, b

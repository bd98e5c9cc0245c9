"""Two-dimensional calibration maps: values over a grid of two axes, looked up bilinearly.

The ECU's base spark map, the host's PPP reference map and its thermal-trim map are
all such maps (the MAP characteristic of an A2L file: a table over two axes, here
speed and manifold pressure). One lookup serves them all: the point is clamped to
the grid (the map holds its edge values outside it, as an engine map does), and an
axis of one point is a constant along it.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence


def grid_cell(axis: Sequence[float], x: float) -> tuple[int, float]:
    """Lower index of the cell of ``axis`` holding ``x`` (clamped to the axis) and the
    normalised distance 0..1 from that index; ``(0, 0.0)`` on a one-point axis.

    ``axis`` is strictly increasing (the maps check it when they are built)."""
    if len(axis) == 1:
        return 0, 0.0
    x = min(max(float(x), axis[0]), axis[-1])
    i = min(max(bisect.bisect_left(axis, x) - 1, 0), len(axis) - 2)
    return i, (x - axis[i]) / (axis[i + 1] - axis[i])


def bilinear_weights(row_axis: Sequence[float], col_axis: Sequence[float],
                     row: float, col: float) -> tuple[tuple[int, int, float], ...]:
    """The grid points that weigh in at ``(row, col)``: ``(row index, column index,
    weight)``, weights summing to 1 (one or two points where an axis has one)."""
    (j, v), (i, u) = grid_cell(row_axis, row), grid_cell(col_axis, col)
    rows = ((j, 1.0 - v), (j + 1, v)) if len(row_axis) > 1 else ((0, 1.0),)
    cols = ((i, 1.0 - u), (i + 1, u)) if len(col_axis) > 1 else ((0, 1.0),)
    return tuple((jj, ii, wr * wc) for jj, wr in rows for ii, wc in cols)


def bilinear(table: Sequence[Sequence[float]], row_axis: Sequence[float],
             col_axis: Sequence[float], row: float, col: float) -> float:
    """``table[row][col]`` interpolated bilinearly at ``(row, col)``, clamped to the grid.

    ``table`` holds one row per ``row_axis`` value, one column per ``col_axis`` value
    (Python floats: this runs once per cycle per cylinder, where numpy's per-call
    overhead would dominate)."""
    (j, v), (i, u) = grid_cell(row_axis, row), grid_cell(col_axis, col)
    if len(row_axis) == 1 or len(col_axis) == 1:
        return sum(w * table[jj][ii] for jj, ii, w in bilinear_weights(row_axis, col_axis,
                                                                       row, col))
    t = table
    return (t[j][i] * (1.0 - v) * (1.0 - u) + t[j][i + 1] * (1.0 - v) * u
            + t[j + 1][i] * v * (1.0 - u) + t[j + 1][i + 1] * v * u)

"""Calibration maps: one bilinear lookup (dbc.maps) behind the ECU's base map and the
host's reference and thermal-trim maps, checked against scipy's interpolator."""

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from dbc.maps import bilinear, bilinear_weights, grid_cell
from ecu.base_map import BaseMap
from pc_host.reference_map import DEFAULT_REFERENCE_MAP as REFERENCE
from pc_host.thermal_trim import DEFAULT_TRIM as TRIM


def _scipy(rows, cols, table, r, c):
    """scipy's bilinear with the point clamped to the grid (the maps hold their edges)."""
    f = RegularGridInterpolator((np.asarray(rows), np.asarray(cols)), np.asarray(table))
    return float(f([[np.clip(r, rows[0], rows[-1]), np.clip(c, cols[0], cols[-1])]])[0])


def _points(rng, rows, cols, n=200):
    """Random points inside and outside the grid, plus every node and every edge."""
    span_r, span_c = rows[-1] - rows[0], cols[-1] - cols[0]
    pts = list(zip(rng.uniform(rows[0] - 0.3 * span_r, rows[-1] + 0.3 * span_r, n),
                   rng.uniform(cols[0] - 0.3 * span_c, cols[-1] + 0.3 * span_c, n),
                   strict=True))
    return pts + [(r, c) for r in rows for c in cols]


def test_bilinear_is_scipys_clamped():
    rng = np.random.default_rng(3)
    rows, cols = [30.0, 40.0, 55.0, 100.0], [1000.0, 1500.0, 4000.0]
    table = rng.normal(size=(4, 3)).tolist()
    for r, c in _points(rng, rows, cols):
        assert bilinear(table, rows, cols, r, c) == pytest.approx(
            _scipy(rows, cols, table, r, c), abs=1e-12)


def test_one_point_axes_are_constant_along_them():
    assert bilinear([[1.0, 3.0]], [50.0], [1000.0, 2000.0], 80.0, 1500.0) == 2.0
    assert bilinear([[1.0], [3.0]], [40.0, 60.0], [1000.0], 50.0, 9000.0) == 2.0
    assert bilinear([[7.0]], [50.0], [1000.0], -5.0, 1e9) == 7.0
    assert grid_cell([5.0], 9.0) == (0, 0.0)
    weights = bilinear_weights([40.0, 60.0], [1000.0, 2000.0], 45.0, 1750.0)
    assert sum(w for *_, w in weights) == pytest.approx(1.0)


def test_the_ecu_and_host_maps_all_look_up_the_same_way():
    """The three maps of the loop, at random points, against scipy on their own tables."""
    rng = np.random.default_rng(11)
    base = BaseMap.load()
    for r, c in _points(rng, base.map_kpa, base.rpm, 100):
        assert base.lookup(c, r) == pytest.approx(
            _scipy(base.map_kpa, base.rpm, base.spark_advance_deg, r, c), abs=1e-9)
    for r, c in _points(rng, REFERENCE.map_kpa, REFERENCE.rpm, 100):
        assert REFERENCE.lookup(c, r) == pytest.approx(
            _scipy(REFERENCE.map_kpa, REFERENCE.rpm, REFERENCE.ppp_deg, r, c), abs=1e-9)
    ppp0 = [[p.ppp0_deg for p in row] for row in TRIM.points]  # one field of the trim
    for r, c in _points(rng, TRIM.map_kpa, TRIM.rpm, 100):
        assert TRIM.at(c, r).ppp0_deg == pytest.approx(
            _scipy(TRIM.map_kpa, TRIM.rpm, ppp0, r, c), abs=1e-9)

"""Pressure feedback never feeds a misfire's compression peak back (pc_host.truth)."""

import numpy as np
import pytest

from pc_host.truth import burned_from_pressure
from plant.engine import EngineConfig, run_cycle
from plant.measurement import measure_cycle

BASE = EngineConfig.from_preset("saab")


@pytest.mark.parametrize("rpm, map_kpa", [(1000, 30), (1500, 55), (3500, 80), (6500, 100)])
def test_burned_and_motored_buffers_are_told_apart(rpm, map_kpa):
    rng = np.random.default_rng(rpm)
    cfg = BASE.with_operating_point(rpm, map_kpa)
    for sa in (45.0, 25.0, 10.0, 0.0, -5.0):  # the ECU's range of spark, to 5 deg ATDC
        for _ in range(4):
            ch = measure_cycle(run_cycle(cfg, sa, rng), rng)
            assert burned_from_pressure(ch.theta_deg, ch.pressure_measured_pa), sa
    for _ in range(10):  # a spark that lit nothing, and no spark at all
        ch = measure_cycle(run_cycle(cfg, None, rng), rng, burned=False)
        assert not burned_from_pressure(ch.theta_deg, ch.pressure_measured_pa)


def test_a_buffer_that_cannot_tell_is_not_called_burned():
    th = np.arange(-33.0, 95.0)
    p = 1e6 * np.exp(-((th - 15) / 20) ** 2)
    assert burned_from_pressure(th, p)
    assert not burned_from_pressure(th[40:], p[40:])  # starts after TDC
    assert not burned_from_pressure(th, np.where(th == 3, np.nan, p))
    assert not burned_from_pressure(th, np.zeros_like(th))

"""The ECU's spark decision: map, next-cycle corrections, switch, clamps, watchdog."""

import numpy as np
import pytest

from ecu.base_map import BaseMap
from ecu.config import EcuConfig
from ecu.logic import SparkLogic


def flat_map(sa=20.0):
    return BaseMap(np.array([1000.0, 6000.0]), np.array([20.0, 110.0]), np.full((2, 2), sa))


def logic(**kw):
    return SparkLogic(EcuConfig(closed_loop=True, **kw), flat_map())


def fire(lg, cyl, cycle, correction=None):
    d = lg.decide(cyl, cycle, 2000.0, 50.0)
    if correction is not None:
        assert lg.expects_correction_for(cyl, cycle)
        lg.on_correction(cyl, cycle, correction)
    return d


def test_shipped_map_loads_and_interpolates(tmp_path):
    m = BaseMap.load()
    assert m.lookup(m.rpm[2], m.map_kpa[1]) == pytest.approx(m.spark_advance_deg[1, 2])
    mid = m.lookup(0.5 * (m.rpm[2] + m.rpm[3]), m.map_kpa[1])
    assert mid == pytest.approx(0.5 * (m.spark_advance_deg[1, 2] + m.spark_advance_deg[1, 3]))
    # held constant outside the grid, not extrapolated
    assert m.lookup(100.0, 5.0) == pytest.approx(m.spark_advance_deg[0, 0])
    m.save(tmp_path / "m.csv")
    again = BaseMap.load(tmp_path / "m.csv")
    assert np.allclose(again.spark_advance_deg, m.spark_advance_deg, atol=0.005)


def test_bad_map_file_is_one_clear_error(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("map_kpa\\rpm,1000,2000\n50,10,banana\n")
    with pytest.raises(ValueError, match="not a spark table"):
        BaseMap.load(p)


@pytest.mark.parametrize("content,needle", [
    (b"map_kpa\\rpm,1000,2000\n40,10\n55,12,14\n", "line 2 has 1 spark value(s) for the "
                                                   "header's 2 speeds"),
    (b"map_kpa\\rpm,1000,2000\n40,10,11\n30,12,14\n", "axes must be strictly increasing"),
    (b"\xff\xfe\x00", "cannot read it"),
    (None, "cannot read it (No such file or directory)"),
])
def test_a_bad_map_is_refused_when_the_scenario_loads_naming_the_file(tmp_path, content,
                                                                      needle):
    """The ECU's config reads its map when it is checked, before any node starts: a
    map that cannot be used is a one-line error (exit 2) naming the file, not a
    traceback when the ECU node is built."""
    import subprocess
    import sys

    m = tmp_path / "map.csv"
    if content is not None:
        m.write_bytes(content)
    (tmp_path / "s.toml").write_text(f"cycles = 5\n[ecu]\nbase_map = {str(m)!r}\n")
    proc = subprocess.run([sys.executable, "-m", "ionspark", "run", "--scenario",
                           str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    [line] = proc.stderr.strip().splitlines()
    assert f"base map {m}: " in line and needle in line


def test_calibrated_map_is_mbt_minus_the_margin():
    from dataclasses import replace

    from ionspark.studies.base_map import base_map_from_mbt
    from plant.engine import EngineConfig, mbt

    m = base_map_from_mbt(rpm=(2000.0, 3000.0), map_kpa=(50.0, 60.0), margin_deg=2.0)
    cfg = EngineConfig.from_preset("saab").with_operating_point(3000.0, 60.0)
    best = mbt(replace(cfg, burn=replace(cfg.burn, ccv=False)))
    assert m.lookup(3000.0, 60.0) == pytest.approx(best.spark_advance_deg - 2.0, abs=0.02)


def test_correction_of_cycle_k_is_applied_at_k_plus_1():
    lg = logic()
    d0 = fire(lg, 1, 0, correction=2.0)
    assert d0.correction_deg == 0.0
    d1 = fire(lg, 1, 1)
    assert d1.correction_deg == pytest.approx(2.0)
    assert d1.spark_advance_deg == pytest.approx(22.0)
    assert not d1.deadline_miss


def test_missing_correction_is_a_deadline_miss_and_a_late_one_is_used_next():
    lg = logic()
    fire(lg, 1, 0, correction=1.0)
    fire(lg, 1, 1)  # no correction for cycle 1 arrives in time
    d2 = lg.decide(1, 2, 2000.0, 50.0)
    assert d2.deadline_miss
    assert lg.expects_correction_for(1, 1)  # late, still accepted
    lg.on_correction(1, 1, 2.5)
    assert not lg.expects_correction_for(1, 0)  # too old
    d3 = lg.decide(1, 3, 2000.0, 50.0)
    assert d3.correction_deg == pytest.approx(2.5)


def test_cylinders_are_independent():
    lg = logic()
    fire(lg, 1, 0, correction=3.0)
    fire(lg, 3, 0, correction=-2.0)
    assert fire(lg, 1, 1).correction_deg == pytest.approx(3.0)
    assert fire(lg, 3, 1).correction_deg == pytest.approx(-2.0)


def test_clamps_and_rate_limit_whatever_the_host_sends():
    lg = logic(correction_max_deg=5.0, rate_limit_deg=2.0)
    fire(lg, 1, 0, correction=40.0)
    sparks = [fire(lg, 1, k, correction=40.0) for k in range(1, 6)]
    assert sparks[0].rate_limited and sparks[0].correction_deg == pytest.approx(2.0)
    assert sparks[1].correction_deg == pytest.approx(4.0)
    assert sparks[2].correction_deg == pytest.approx(5.0) and sparks[2].clamped
    assert all(s.correction_deg <= 5.0 for s in sparks)
    lg2 = logic(spark_max_deg=21.0)
    fire(lg2, 1, 0, correction=3.0)
    d = fire(lg2, 1, 1)
    assert d.spark_advance_deg == pytest.approx(21.0) and d.clamped


def test_switch_off_holds_the_present_value_and_ignores_the_host():
    lg = logic()
    fire(lg, 1, 0, correction=2.0)
    fire(lg, 1, 1, correction=4.0)
    fire(lg, 1, 2)
    lg.set_closed_loop(False)
    held = [fire(lg, 1, k, correction=-9.0).correction_deg for k in range(3, 8)]
    assert held == pytest.approx([4.0] * 5)
    lg.set_closed_loop(True)
    assert fire(lg, 1, 8).correction_deg == pytest.approx(4.0)  # resumes from the held value


def test_watchdog_falls_back_to_the_base_map_and_recovers():
    lg = logic(watchdog_cycles=3, rate_limit_deg=10.0)
    fire(lg, 1, 0, correction=5.0)
    decisions = [fire(lg, 1, k) for k in range(1, 7)]  # host goes quiet
    assert decisions[0].correction_deg == pytest.approx(5.0) and not decisions[0].fallback
    assert [d.fallback for d in decisions] == [False, False, False, True, True, True]
    assert decisions[-1].correction_deg == pytest.approx(0.0)
    lg.on_correction(1, 6, 1.5)
    back = fire(lg, 1, 7)
    assert not back.fallback and back.correction_deg == pytest.approx(1.5)

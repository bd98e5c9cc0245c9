"""The closed loop on python-can's virtual bus, as `ionspark run` runs it.

Each test runs a shipped scenario in lockstep (all five nodes as threads) and
checks what the thesis's figures show, from the files a user gets.
"""

import csv
import json

import numpy as np
import pytest

import ionspark.cli

pytestmark = pytest.mark.slow


def run(tmp_path, *argv):
    out = tmp_path / "out"
    assert ionspark.cli.main(["run", *argv, "--out", str(out), "--quiet", "--no-plots"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {k: np.array([float(r[k]) if r[k] not in ("",) else np.nan for r in rows])
            for k in rows[0] if k not in ("estimate_status", "ecu_status", "loop_state")}
    cols["estimate_status"] = np.array([r["estimate_status"] for r in rows])
    return out, summary, cols


def window(c, key, lo, hi, cylinder=None):
    sel = (c["cycle"] >= lo) & (c["cycle"] < hi)
    if cylinder is not None:
        sel &= c["cylinder"] == cylinder
    return c[key][sel]


@pytest.fixture(scope="module")
def water(tmp_path_factory):
    return run(tmp_path_factory.mktemp("water"), "--scenario", "water-injection")


def test_water_injection_every_cycle_is_accounted_for(water):
    out, summary, c = water
    assert summary["complete"] and summary["cycles"] == 750
    assert np.array_equal(c["cycle"], np.arange(750))  # no gaps, in order
    assert summary["deadline_misses"] == 0
    # its three timeline steps all arrived in time: no wait timed out, none was late
    assert summary["test_cell"]["step_timeouts"] == summary["test_cell"]["late_steps"] == 0
    assert summary["nodes"]["testcell"]["steps_sent"] == 3
    assert summary["faults"]["host"]["total"] == 0
    assert (out / "can.log").stat().st_size > 0


def test_water_injection_reproduces_publ5_fig16(water):
    _, _, c = water
    ppp = lambda lo, hi: np.nanmean(window(c, "ppp_true_deg", lo, hi))  # noqa: E731
    torque = lambda lo, hi: np.nanmean(window(c, "torque_nm", lo, hi))  # noqa: E731
    dry_off, wet_off, wet_on = ppp(100, 250), ppp(300, 500), ppp(560, 750)
    assert 3.0 <= wet_off - dry_off <= 6.0  # water, controller off: PPP later
    assert abs(wet_on - 17.0) <= 1.0  # controller back on: PPP at the reference
    assert torque(560, 750) > torque(300, 500)  # ... and the torque recovers
    # the switch held the spark while off (Publ. 4): it only moves with the MAP feed-forward
    sa_off = window(c, "spark_advance_deg", 60, 500)
    assert np.ptp(sa_off) < 0.6
    assert np.all(window(c, "controller_on", 60, 500) == 0)


def test_water_injection_reaches_the_reference_within_60_cycles(water):
    from pc_host.controller import lp_filter

    _, _, c = water
    lp = np.array(lp_filter(c["ppp_true_deg"]))  # Publ. 5 Sec. 6.2 filter, whole run
    assert np.all(lp[490:500] > 20.0)  # water on, controller off: well off the reference
    settled = lp[560:]
    # the filter's own noise is ~0.7 deg (sd 3 deg / sqrt(19)); 2 deg is 3 sigma
    assert np.all(np.abs(settled - 17.0) < 2.0)
    assert abs(np.mean(settled) - 17.0) < 1.0


def test_reference_steps_settle_within_one_degree(tmp_path):
    _, summary, c = run(tmp_path, "--scenario", "reference-steps")
    assert summary["complete"] and summary["cycles"] == 1500
    for k, ref in enumerate([16, 14, 16, 19, 21, 16]):
        settled = window(c, "ppp_true_deg", 250 * k + 100, 250 * (k + 1))
        assert abs(np.nanmean(settled) - ref) <= 1.0, (ref, np.nanmean(settled))
        assert np.all(window(c, "ppp_ref_deg", 250 * k, 250 * (k + 1)) == ref)


def test_controller_on_brings_a_late_engine_to_the_reference(tmp_path):
    _, _, c = run(tmp_path, "--scenario", "controller-on")
    before = np.nanmean(window(c, "ppp_true_deg", 20, 70))
    after = np.nanmean(window(c, "ppp_true_deg", 140, 200))
    assert 25.0 <= before <= 36.0  # Publ. 2 Fig. 4: late spark, PPP near 30
    assert abs(after - 16.0) <= 1.5
    assert np.nanmean(window(c, "spark_advance_deg", 140, 200)) > \
        np.nanmean(window(c, "spark_advance_deg", 20, 70)) + 5.0


def test_lockstep_is_reproducible_frame_for_frame(tmp_path):
    """Same seed: the same cycle table and the same loop frames in the same order."""
    a, _, ca = run(tmp_path / "a", "--scenario", "square-wave", "--cycles", "80")
    b, _, cb = run(tmp_path / "b", "--scenario", "square-wave", "--cycles", "80")
    d, _, cd = run(tmp_path / "d", "--scenario", "square-wave", "--cycles", "80",
                   "--seed", "99")
    assert (a / "cycles.csv").read_text() == (b / "cycles.csv").read_text()
    assert loop_frames(a) == loop_frames(b)
    assert not np.allclose(ca["ppp_true_deg"], cd["ppp_true_deg"], equal_nan=True)


def loop_frames(out_dir):
    """(id, data) of the closed-loop frames in can.log, in order. Heartbeats and
    the test cell's periodic repeats run on the wall clock, so they are left out."""
    import can

    from dbc import load_database

    db = load_database(None)
    skip = {m.frame_id for m in db.messages
            if m.name.startswith(("Heartbeat", "TestCell", "EngineTemps"))}
    return [(m.arbitration_id, bytes(m.data))
            for m in can.LogReader(str(out_dir / "can.log")) if m.arbitration_id not in skip]


def test_four_cylinders_each_with_its_own_loop(tmp_path):
    _, summary, c = run(tmp_path, "--scenario", "controller-on", "--cylinders", "4",
                        "--cycles", "160")
    assert summary["cycles"] == 640
    for cyl in (1, 2, 3, 4):
        rows = c["cylinder"] == cyl
        assert np.array_equal(c["cycle"][rows], np.arange(160))
        late = np.nanmean(window(c, "ppp_true_deg", 120, 160, cyl))
        assert abs(late - 16.0) < 2.5


def test_realtime_follows_the_engine_speed_and_counts_what_it_misses(tmp_path):
    """Real time: 120 engine cycles at 3000 rpm take 2.4 s of crank time whatever
    the load; nothing waits, so lateness shows up only as counted misses."""
    out, summary, c = run(tmp_path, "--scenario", "square-wave", "--pace", "realtime",
                          "--rpm", "3000", "--cycles", "120")
    plant = summary["nodes"]["plant"]
    assert summary["complete"] and summary["cycles"] == 120
    crank_s = 120 * 120 / 3000
    assert crank_s <= summary["wall_s"] <= crank_s + 3.0 + plant["realtime_overrun_ms_total"] / 1e3
    assert np.array_equal(c["cycle"], np.arange(120))
    # a quiet machine misses nothing; a loaded CI box may miss a few, never most
    assert summary["deadline_misses"] <= 6
    assert plant["spark_missing"] <= 6
    assert summary["host_latency_ms_p99"] < 20.0
    assert summary["threads_cpu"] is None  # real time is not pinned to one CPU
    # the loop's own duration is the crank time; the run's wall time adds start and drain
    assert crank_s * 0.95 <= summary["loop_s"] <= summary["wall_s"]


def test_lockstep_threads_run_pinned_to_one_cpu_and_the_launcher_gets_its_cpus_back():
    """one_cpu: threads started inside inherit a single CPU; afterwards the caller has
    all its CPUs again (the launcher is also a library: benches and tests call it)."""
    import os
    import threading

    import ionspark.lab.buses

    if not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2:
        pytest.skip("needs Linux and at least two CPUs")
    before = os.sched_getaffinity(0)
    seen = []
    with ionspark.lab.gateway.one_cpu() as cpu:
        t = threading.Thread(target=lambda: seen.append(os.sched_getaffinity(0)))
        t.start()
        t.join()
    assert cpu in before and seen == [{cpu}]
    assert os.sched_getaffinity(0) == before
    with ionspark.lab.gateway.one_cpu(enabled=False) as cpu:
        assert cpu is None and os.sched_getaffinity(0) == before


def test_per_cylinder_loops_remove_cylinder_to_cylinder_differences(tmp_path):
    _, _, c = run(tmp_path, "--scenario", "cylinder-spread")
    open_loop = [np.nanmean(window(c, "ppp_true_deg", 10, 50, k)) for k in (1, 2, 3, 4)]
    closed = [np.nanmean(window(c, "ppp_true_deg", 150, 250, k)) for k in (1, 2, 3, 4)]
    sparks = [np.nanmean(window(c, "spark_advance_deg", 150, 250, k)) for k in (1, 2, 3, 4)]
    assert max(open_loop) - min(open_loop) > 5.0  # one base map, four different engines
    assert all(abs(p - 16.0) < 1.0 for p in closed)
    assert max(sparks) - min(sparks) > 5.0  # each cylinder got the spark it needs

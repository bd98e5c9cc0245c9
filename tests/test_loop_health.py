"""loop_health on made-up cycle tables whose answer is known, and on a real run."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ionspark.results.analysis import loop_health, read_cycles
from pc_host.estimators import KullbackRaw


def table(n=200, cylinders=(1,), on_from=50, status="ok", misfire=0.0, ppp_true=16.0,
          ref=16.0, correction=None, spark=None):
    """A cycle table of ``n`` cycles per cylinder; scalars or per-cycle arrays."""
    rows = {k: [] for k in ("cycle", "cylinder", "controller_on", "estimate_status", "misfire",
                            "ppp_true_deg", "ppp_ref_deg", "ppp_ref_used_deg",
                            "correction_deg", "spark_advance_deg")}
    k = np.arange(n)
    corr = np.where(k >= on_from, np.linspace(0, 2, n), 0.0) if correction is None else correction
    sa = 20.0 + np.asarray(corr) if spark is None else spark
    for cyl in cylinders:
        rows["cycle"] += list(k)
        rows["cylinder"] += [cyl] * n
        rows["controller_on"] += list((k >= on_from).astype(float))
        rows["estimate_status"] += list(np.broadcast_to(np.asarray(status, object), n))
        rows["misfire"] += list(np.broadcast_to(misfire, n))
        rows["ppp_true_deg"] += list(np.broadcast_to(ppp_true, n))
        rows["ppp_ref_deg"] += list(np.broadcast_to(ref, n))
        rows["ppp_ref_used_deg"] += list(np.broadcast_to(ref, n))
        rows["correction_deg"] += list(np.broadcast_to(corr, n))
        rows["spark_advance_deg"] += list(np.broadcast_to(sa, n))
    return {key: np.array(v, dtype=object if key == "estimate_status" else float)
            for key, v in rows.items()}


def test_a_loop_with_usable_estimates_is_effective():
    h = loop_health(table())["cylinder_1"]
    assert h["controller_on_cycles"] == 150 and h["window_cycles"] == 100
    assert h["ok_share"] == 1.0 and h["status_counts"] == {"ok": 100}
    assert h["closed_loop_effective"] is True and h["reason"] is None
    assert h["spark_moved"] is True
    assert h["false_misfire_share"] == 0.0
    assert abs(h["ppp_error_deg"]) < 1e-12


def test_controller_never_on():
    h = loop_health(table(on_from=10**6))["cylinder_1"]
    assert h["controller_on_cycles"] == 0 and h["window_cycles"] == 0
    assert h["ok_share"] is None and h["closed_loop_effective"] is False
    assert h["reason"] == "controller never on"
    assert h["spark_moved"] is False


def test_mostly_unusable_estimates_are_not_effective_and_the_reason_names_them():
    n = 200
    status = np.array(["ok"] * n, object)
    status[100:181] = "no_post_flame"  # 81 of the last 100
    status[181:198] = "misfire"  # 17
    h = loop_health(table(n=n, status=status))["cylinder_1"]
    assert h["ok_share"] == pytest.approx(0.02)
    assert h["status_counts"] == {"ok": 2, "no_post_flame": 81, "misfire": 17}
    assert h["closed_loop_effective"] is False
    assert h["reason"] == ("only 2 % of the last 100 estimates usable "
                           "(no_post_flame 81 %, misfire 17 %)")
    # the window is the last 100: the 50 ok cycles before it do not count
    assert loop_health(table(n=n, status=status), last=150)["cylinder_1"]["ok_share"] > 0.3


def test_half_usable_is_the_threshold():
    status = np.array(["ok", "poor_fit"] * 100, object)
    assert loop_health(table(status=status))["cylinder_1"]["closed_loop_effective"] is True
    status[-1] = status[-2] = "poor_fit"  # 49 of 100
    h = loop_health(table(status=status))["cylinder_1"]
    assert h["closed_loop_effective"] is False and h["ok_share"] == pytest.approx(0.49)


def test_false_misfires_are_host_misfires_on_fired_cycles_only():
    n = 200
    status = np.array(["ok"] * n, object)
    misfire = np.zeros(n)
    status[150:160] = "misfire"  # the plant fired: false
    status[160:170] = "misfire"
    misfire[160:170] = 1  # the plant misfired too: a true detection
    h = loop_health(table(n=n, status=status, misfire=misfire))["cylinder_1"]
    assert h["false_misfire_share"] == pytest.approx(10 / 90)  # of the 90 fired cycles


def test_without_plant_truth_the_truth_figures_are_none():
    c = table()
    c["misfire"][:] = np.nan
    c["ppp_true_deg"][:] = np.nan
    h = loop_health(c)["cylinder_1"]
    assert h["false_misfire_share"] is None and h["ppp_error_deg"] is None
    del c["misfire"], c["ppp_true_deg"]
    h = loop_health(c)["cylinder_1"]
    assert h["false_misfire_share"] is None and h["ppp_error_deg"] is None
    assert h["closed_loop_effective"] is True  # judged on the estimates, not on truth


def test_tracking_error_is_against_the_reference_used_over_fired_rows():
    n = 200
    true = np.full(n, 18.0)
    misfire = np.zeros(n)
    true[-10:], misfire[-10:] = 60.0, 1  # misfired cycles' "PPP" is not the loop's error
    c = table(n=n, ppp_true=true, misfire=misfire)
    c["ppp_ref_used_deg"][:] = 17.0  # a trim of +1 deg on the commanded 16
    assert loop_health(c)["cylinder_1"]["ppp_error_deg"] == pytest.approx(1.0)


def test_a_spark_that_never_moved_and_its_sd():
    n = 200
    flat = loop_health(table(n=n, correction=np.full(n, 0.3)))["cylinder_1"]
    assert flat["spark_moved"] is False and flat["sa_sd_deg"] == pytest.approx(0.0)
    # a correction that moved before the controller came on does not count
    early = np.where(np.arange(n) < 50, np.linspace(-5, 5, n), 0.0)
    assert loop_health(table(n=n, correction=early))["cylinder_1"]["spark_moved"] is False
    wobble = 20 + np.where(np.arange(n) % 2, 1.0, -1.0)
    h = loop_health(table(n=n, spark=wobble))["cylinder_1"]
    assert h["sa_sd_deg"] == pytest.approx(1.0)


def test_every_cylinder_present_is_judged_on_its_own_rows():
    c = table(cylinders=(1, 2, 3, 5, 8))
    bad = c["cylinder"] == 3
    c["estimate_status"][bad] = "no_post_flame"
    h = loop_health(c)
    assert list(h) == ["cylinder_1", "cylinder_2", "cylinder_3", "cylinder_5", "cylinder_8"]
    assert [v["closed_loop_effective"] for v in h.values()] == [True, True, False, True, True]
    assert all(v["window_cycles"] == 100 for v in h.values())


def test_rows_out_of_cycle_order_and_missing_statuses():
    c = table()
    c["estimate_status"][-5:] = ""  # no HostCorrection recorded
    perm = np.random.default_rng(1).permutation(len(c["cycle"]))
    h = loop_health({k: v[perm] for k, v in c.items()})["cylinder_1"]
    assert h["status_counts"] == {"ok": 95, "missing": 5}
    with pytest.raises(ValueError, match="last"):
        loop_health(c, last=0)
    assert loop_health({}) == {}


def test_loop_health_of_a_real_run(tmp_path):
    import ionspark.cli

    out = tmp_path / "out"
    assert ionspark.cli.main(["run", "--scenario", "controller-on", "--cycles", "160", "--out",
                          str(out), "--quiet", "--no-plots"]) == 0
    h = loop_health(read_cycles(out / "cycles.csv"))["cylinder_1"]
    assert h["closed_loop_effective"] is True and h["spark_moved"] is True
    assert h["window_cycles"] == 90  # the controller comes on at cycle 70
    assert h["ok_share"] > 0.6 and h["false_misfire_share"] < 0.05
    assert sum(h["status_counts"].values()) == 90
    json.dumps(h)  # summary.json material


# ------------------------------------------------------------ a run says so
SCENARIO = (Path(__file__).parents[1] / "ionspark" / "scenarios" / "controller-on.toml"
            ).read_text()


def run_cli(tmp_path, capsys, extra_toml="", *argv):
    """``ionspark run --json`` of the controller-on scenario plus ``extra_toml``:
    (exit code, the JSON on stdout, the stderr lines, cycles.csv's columns)."""
    import ionspark.cli

    scenario = tmp_path / "sc.toml"
    scenario.write_text(SCENARIO + extra_toml)
    out = tmp_path / "out"
    code = ionspark.cli.main(["run", "--scenario", str(scenario), "--out", str(out), "--quiet",
                          "--no-plots", "--json", *argv])
    captured = capsys.readouterr()
    return (code, json.loads(captured.out), captured.err.splitlines(),
            read_cycles(out / "cycles.csv"))


def test_a_loop_that_cannot_close_says_so_on_stderr_and_in_the_summary(tmp_path, capsys):
    """95 % of the sparks light nothing (the plant misfires): there is nothing to
    estimate, the host holds its correction, and the run says so."""
    code, summary, err, c = run_cli(tmp_path, capsys, "\n[plant]\nmisfire_probability = 0.95\n")
    assert code == 0 and summary["complete"]  # nothing crashed, nothing was lost...
    assert summary["closed_loop_effective"] is False  # ...and still the loop did not close
    h = summary["loop_health"]["cylinder_1"]
    assert h["closed_loop_effective"] is False and h["ok_share"] < 0.2
    assert h["reason"].startswith(f"only {100 * h['ok_share']:.0f} % of the last 100 estimates")
    assert err == [f"ionspark run: warning: the loop did not close on cylinder 1: "
                   f"{100 * h['ok_share']:.0f} % of the last 100 estimates usable (misfire); "
                   f"holding the map correction"]
    # the state reaches cycles.csv and the host's summary, one per cylinder-cycle
    states = set(c["loop_state"])
    assert {"open", "holding"} <= states <= {"open", "closed", "holding"}
    counted = summary["nodes"]["host"]["loop_state"]["cycles"]["cylinder_1"]
    assert sum(counted.values()) == summary["cycles"] and counted["holding"] > 50
    assert h["loop_state_counts"]["holding"] > 50


def test_a_run_whose_controller_never_came_on_has_nothing_to_judge(tmp_path, capsys):
    code, summary, err, c = run_cli(tmp_path, capsys, "", "--cycles", "40")  # on at 70
    assert code == 0 and summary["closed_loop_effective"] is None and err == []
    assert summary["loop_health"]["cylinder_1"]["reason"] == "controller never on"
    assert set(c["loop_state"]) == {"open"}


class DeadIonSensor(KullbackRaw):
    """An ion-sense chain that sees no post-flame phase in any cycle (a fouled plug,
    a broken bias circuit): every estimate is ``no_post_flame``. Registered like any
    estimator and chosen by name in the scenario's [host] section."""

    name = "test-dead-ion-sensor"

    def _estimate(self, cyc):
        return math.nan, math.nan, False


@pytest.fixture
def dead_ion_sensor(monkeypatch):
    """DeadIonSensor's name, registered for this test only (the registry's list is
    what the CLI's help shows)."""
    from pc_host import estimators

    monkeypatch.setitem(estimators._REGISTRY, DeadIonSensor.name, DeadIonSensor)
    return DeadIonSensor.name


def test_fallback_to_pressure_keeps_the_loop_closed_and_is_announced(tmp_path, capsys,
                                                                     dead_ion_sensor):
    """A dead ion sensor, and 10 % of the sparks light nothing: the pressure is fed
    back, except on the misfires (their compression peak at TDC would pull the
    spark 1.6 deg late each)."""
    name = dead_ion_sensor
    toml = (f'\n[host]\nestimator = "{name}"\nfallback = "pressure"\n'
            '\n[plant]\nmisfire_probability = 0.1\n')
    code, summary, err, c = run_cli(tmp_path, capsys, toml, "--cycles", "250")
    h = summary["loop_health"]["cylinder_1"]
    assert code == 0 and summary["closed_loop_effective"] is True
    assert h["loop_state_counts"] == {"pressure_fallback": 100}
    assert abs(h["ppp_error_deg"]) < 0.5 and h["spark_moved"]  # closed, on the pressure
    fed = c["loop_state"] == "pressure_fallback"
    misfired = c["misfire"] == 1
    assert misfired[fed].sum() >= 10
    assert (c["estimate_status"][fed & misfired] == "misfire").all()
    assert (c["estimate_status"][fed & ~misfired] == "ok").all()
    assert err == ["ionspark run: warning: ion estimates unusable on cylinder 1: fell back to "
                   "pressure feedback in 100 % of the last 100 cycles"]
    # the same engine with the default policy: the loop holds, and says so
    code, summary, err, c = run_cli(tmp_path, capsys, f'\n[host]\nestimator = "{name}"\n',
                                    "--cycles", "250")
    assert summary["closed_loop_effective"] is False
    assert err[0].endswith("(no_post_flame); holding the map correction")
    assert summary["loop_health"]["cylinder_1"]["spark_moved"] is False


def test_a_text_column_keeps_one_object_per_distinct_value(tmp_path):
    path = tmp_path / "c.csv"
    path.write_text("cycle,estimate_status\n" + "".join(
        f"{k},{'ok' if k % 3 else 'misfire'}\n" for k in range(5000)))
    status = read_cycles(path)["estimate_status"]
    assert list(status[:3]) == ["misfire", "ok", "ok"]
    assert len({id(v) for v in status}) == 2  # 8 bytes a row, not a str object each


def test_only_a_cylinder_with_a_pressure_sensor_falls_back(tmp_path, capsys, dead_ion_sensor):
    """Two cylinders, the pressure sensor on the first: it falls back, the other holds
    (and the run is not slowed by waits for pressure buffers that never come)."""
    toml = f'\n[host]\nestimator = "{dead_ion_sensor}"\nfallback = "pressure"\n'
    code, summary, err, c = run_cli(tmp_path, capsys, toml, "--cycles", "200",
                                    "--cylinders", "2", "--pressure-cylinders", "1")
    health = summary["loop_health"]
    assert code == 0 and summary["complete"] and summary["closed_loop_effective"] is False
    assert health["cylinder_1"]["loop_state_counts"] == {"pressure_fallback": 100}
    assert health["cylinder_1"]["closed_loop_effective"] is True
    assert health["cylinder_2"]["loop_state_counts"] == {"holding": 100}
    assert summary["nodes"]["host"]["status"].get("incomplete_buffer", 0) == 0
    assert [line.split(": ")[2] for line in err] == [
        "the loop did not close on cylinder 2", "ion estimates unusable on cylinder 1"]

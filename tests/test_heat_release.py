"""The single-zone model run backwards (Publ. 6 eq. 6, Publ. 7 Sec. 4.1) and the trace
readers: round trips on plant cycles with the plant's sensor chain, CLI contract,
one-line errors."""

import json
import math
import sys
from dataclasses import replace

import numpy as np
import pytest

import ionspark.cli
from plant.engine import EngineConfig
from plant.heat_release import (
    SensorModel,
    analyse,
    cumulative,
    measured_plant_trace,
    undo_leakage,
)
from plant.sensors import PressureSensorParams, leakage_drift_pa
from plant.traces import PressureTrace, TraceError, read_trace, select_cycles

CFG = EngineConfig.from_preset("table3")
# Round-trip tolerances: burn angles 0.5 deg, MFB50 0.3 deg
TOL_BURN_DEG = 0.5
TOL_MFB50_DEG = 0.3


def _errors(m, r):
    truth = m.cycle.result
    return (r.dtd_deg - truth.dtd_deg, r.dtb_deg - truth.dtb_deg,
            r.mfb_deg[0.5] - truth.mfb50_deg)


@pytest.mark.parametrize(("rpm", "map_kpa", "sa", "theta0", "gain"), [
    (2300.0, 50.0, 22.0, 0.0, 1.0),
    (2300.0, 50.0, 40.0, 0.4, 1.0),
    (1000.0, 30.0, 10.0, -0.3, 0.95),
    (4000.0, 90.0, 30.0, 0.7, 1.0),
])
def test_round_trip_recovers_burn_angles_under_the_plant_sensor_chain(rpm, map_kpa, sa, theta0,
                                                                       gain):
    """Plant cycles (CCV burn angles) through gain, per-cycle offset, charge leakage
    (tau_c 2.2 s) and 0.01 bar noise; the offset is pegged, gain and phasing given."""
    cfg = CFG.with_operating_point(rpm, map_kpa)
    sensor = replace(PressureSensorParams(), gain=gain)
    for seed in range(3):
        m = measured_plant_trace(cfg, sa, np.random.default_rng(seed), sensor, theta0)
        r = analyse(m.trace, cfg.geometry, cfg.cycle_heat_release(), rpm,
                    SensorModel(gain=gain, theta0_deg=theta0), ignition_deg=-sa)
        e_dtd, e_dtb, e_50 = _errors(m, r)
        assert abs(e_dtd) < TOL_BURN_DEG and abs(e_dtb) < TOL_BURN_DEG, (seed, e_dtd, e_dtb)
        assert abs(e_50) < TOL_MFB50_DEG, (seed, e_50)
        assert r.qch_total_j == pytest.approx(cfg.cycle_heat_release().qin_j, rel=0.03)
        assert r.offset_pa == pytest.approx(m.offset_pa, abs=3000.0)


def test_both_pegging_methods_and_the_dynamic_sensor_model_round_trip():
    m = measured_plant_trace(CFG, 25.0, np.random.default_rng(7))
    hr = CFG.cycle_heat_release()
    for sensor in (SensorModel(peg="polytropic"), SensorModel(tau_c_s=2.2),
                   SensorModel(offset_pa=m.offset_pa)):
        r = analyse(m.trace, CFG.geometry, hr, 2300.0, sensor, ignition_deg=-25.0)
        e_dtd, e_dtb, e_50 = _errors(m, r)
        assert max(abs(e_dtd), abs(e_dtb)) < TOL_BURN_DEG and abs(e_50) < TOL_MFB50_DEG


def test_phasing_matters_and_is_undone():
    """A 1 deg phasing error left in the data moves MFB50 by about a degree; giving
    theta0 brings it back."""
    m = measured_plant_trace(CFG, 22.0, np.random.default_rng(3), theta0_deg=1.0)
    hr = CFG.cycle_heat_release()
    wrong = analyse(m.trace, CFG.geometry, hr, 2300.0, SensorModel(), ignition_deg=-22.0)
    right = analyse(m.trace, CFG.geometry, hr, 2300.0, SensorModel(theta0_deg=1.0),
                    ignition_deg=-22.0)
    truth = m.cycle.result.mfb50_deg
    assert abs(right.mfb_deg[0.5] - truth) < TOL_MFB50_DEG
    assert abs(wrong.mfb_deg[0.5] - truth) > 0.6


def test_motored_cycle_releases_no_heat_and_the_zero_follows_sec_2_7():
    m = measured_plant_trace(CFG, None, np.random.default_rng(1))
    r = analyse(m.trace, CFG.geometry, CFG.cycle_heat_release(), 2300.0, SensorModel(),
                motored=True)
    assert np.max(np.abs(r.qch_j)) < 6.0  # J, against 600 J of a firing cycle
    assert all(math.isnan(v) for v in r.mfb_deg.values())
    first = r.theta_deg <= r.theta_deg[0] + 80.0
    assert abs(np.mean(r.qch_j[first])) < 1e-9
    q = cumulative(np.arange(5.0), np.ones(5), zero_window_deg=80.0)
    assert q.tolist() == [-2.0, -1.0, 0.0, 1.0, 2.0]


def test_undo_leakage_inverts_the_plant_amplifier():
    tr = CFG.with_operating_point(1000.0, 30.0)
    cycle = measured_plant_trace(tr, 20.0, np.random.default_rng(0)).cycle.trace
    drift = leakage_drift_pa(cycle.theta_deg, cycle.pressure_pa, cycle.rpm, 2.2)
    assert np.ptp(drift) > 1000.0  # the effect is there: > 0.01 bar at 1000 rpm
    back = undo_leakage(cycle.theta_deg, cycle.pressure_pa - drift, cycle.rpm, 2.2)
    assert np.max(np.abs(back - cycle.pressure_pa)) < 20.0


# --- the command line ------------------------------------------------------------------

def run_json(capsys, *argv):
    assert ionspark.cli.main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def one_line_error(capsys, *argv) -> str:
    assert ionspark.cli.main(list(argv)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error" in err and "Traceback" not in err
    return err


def test_cli_on_the_cycle_commands_csv(tmp_path, capsys):
    trace = tmp_path / "c.csv"
    truth = run_json(capsys, "cycle", "--sa", "22", "--seed", "4", "--csv", str(trace))
    png = tmp_path / "hr.png"
    out = run_json(capsys, "heat-release", "--input", str(trace), "--sa", "22", "--plot",
                   str(png))
    assert {"mfb10_deg", "mfb45_deg", "mfb50_deg", "mfb85_deg", "dtd_deg", "dtb_deg",
            "qch_total_j"} <= out.keys()
    assert abs(out["dtd_deg"] - truth["dtd_deg"]) < TOL_BURN_DEG
    assert abs(out["dtb_deg"] - truth["dtb_deg"]) < TOL_BURN_DEG
    assert abs(out["mfb50_deg"] - truth["mfb50_deg"]) < TOL_MFB50_DEG
    assert out["mfb45_deg"] < out["mfb50_deg"] < out["mfb85_deg"]
    assert png.read_bytes()[:4] == b"\x89PNG"
    no_sa = run_json(capsys, "heat-release", "--input", str(trace))
    assert no_sa["dtd_deg"] is None and no_sa["mfb50_deg"] == pytest.approx(out["mfb50_deg"],
                                                                             abs=0.05)


def _write_test_cell_csv(path, traces, unit="bar"):
    """A ';'-separated export with a units row and decimal commas, several cycles."""
    scale = {"bar": 1e-5, "pa": 1.0}[unit]
    lines = ["Cycle;CrankAngle;CylPress1;Other", f";deg;{unit};-"]
    for k, tr in enumerate(traces):
        for th, p in zip(tr.theta_deg, tr.pressure_pa, strict=True):
            lines.append(f"{k};{th:.2f};{p * scale:.7g};x".replace(".", ","))
    path.write_text("\n".join(lines) + "\n")


def test_cli_reads_a_test_cell_csv_by_channel_name(tmp_path, capsys):
    ms = [measured_plant_trace(CFG, 20.0, np.random.default_rng(s)) for s in range(2)]
    path = tmp_path / "cell.csv"
    _write_test_cell_csv(path, [m.trace for m in ms])
    out = run_json(capsys, "heat-release", "--input", str(path), "--pressure-channel",
                   "CylPress1", "--angle-channel", "CrankAngle", "--cycle-channel", "Cycle",
                   "--sa", "20")
    assert out["n_cycles"] == 2 and len(out["cycles"]) == 2
    for row, m in zip(out["cycles"], ms, strict=True):
        assert abs(row["mfb50_deg"] - m.cycle.result.mfb50_deg) < TOL_MFB50_DEG
    one = run_json(capsys, "heat-release", "--input", str(path), "--pressure-channel",
                   "CylPress1", "--angle-channel", "CrankAngle", "--cycle-channel", "Cycle",
                   "--sa", "20", "--cycles", "1")
    assert one["n_cycles"] == 1 and one["mfb50_deg"] == out["cycles"][1]["mfb50_deg"]


def _csv(path, header, rows):
    path.write_text("\n".join([header] + [",".join(map(str, r)) for r in rows]) + "\n")
    return str(path)


def test_cli_errors_are_one_line(tmp_path, capsys):
    good = [(th, 1e5 + 1e4 * math.cos(math.radians(th))) for th in range(-130, 135)]
    err = one_line_error(capsys, "heat-release", "--input",
                         _csv(tmp_path / "a.csv", "angle_x,pressure_pa", good))
    assert "crank-angle" in err
    err = one_line_error(capsys, "heat-release", "--input",
                         _csv(tmp_path / "b.csv", "crank_angle_deg,p", good))
    assert "pressure" in err
    back = good[:100] + [(good[98][0], good[100][1])] + good[101:]
    err = one_line_error(capsys, "heat-release", "--input",
                         _csv(tmp_path / "c.csv", "crank_angle_deg,pressure_pa", back))
    assert "not increasing" in err
    err = one_line_error(capsys, "heat-release", "--input",
                         _csv(tmp_path / "d.csv", "crank_angle_deg,pressure_pa", good[90:200]))
    assert "too short" in err
    err = one_line_error(capsys, "heat-release", "--input",
                         _csv(tmp_path / "e.csv", "crank_angle_deg,pressure_pa", good[:10]))
    assert "too short" in err
    err = one_line_error(capsys, "heat-release", "--input",
                         _csv(tmp_path / "f.csv", "crank_angle_deg,pressure_pa",
                              [(th, "oops" if th == 0 else p) for th, p in good]))
    assert "not a number" in err
    bar = [(th, p * 1e-5) for th, p in good]
    err = one_line_error(capsys, "heat-release", "--input",
                         _csv(tmp_path / "g.csv", "crank_angle_deg,pressure_pa", bar))
    assert "--unit" in err
    coarse = [(th, p) for th, p in good if th % 5 == 0]
    err = one_line_error(capsys, "heat-release", "--input",
                         _csv(tmp_path / "h.csv", "crank_angle_deg,pressure_pa", coarse))
    assert "resolved" in err
    one_line_error(capsys, "heat-release", "--input", str(tmp_path / "missing.csv"))
    (tmp_path / "empty.csv").write_text("")
    one_line_error(capsys, "heat-release", "--input", str(tmp_path / "empty.csv"))
    one_line_error(capsys, "heat-release", "--input", str(tmp_path / "a.csv"), "--sa", "90")
    one_line_error(capsys, "heat-release", "--input", str(tmp_path / "a.csv"), "--gain", "0")


def test_daq_buffer_csv_is_too_short_with_the_right_channel(tmp_path, capsys):
    trace = tmp_path / "c.csv"
    assert ionspark.cli.main(["cycle", "--sa", "22", "--csv", str(trace)]) == 0
    capsys.readouterr()
    err = one_line_error(capsys, "heat-release", "--input", str(tmp_path / "c_daq.csv"),
                         "--pressure-channel", "pressure_measured_pa")
    assert "too short" in err


def test_wrapping_angle_splits_cycles_and_select_cycles(tmp_path):
    th = np.r_[np.arange(-360.0, 360.0), np.arange(-360.0, 360.0)]
    f = tmp_path / "w.csv"
    f.write_text("crank_angle_deg,pressure_pa\n" + "\n".join(f"{a},2e5" for a in th) + "\n")
    cycles = read_trace(f)
    assert len(cycles) == 2 and all(len(c) == 720 for c in cycles)
    assert [c.cycle for c in select_cycles(cycles, "1")] == [1]
    with pytest.raises(TraceError, match="does not exist"):
        select_cycles(cycles, "0-2")
    with pytest.raises(TraceError):
        select_cycles(cycles, "x")


def test_mdf4_without_asammdf_says_so_in_one_line(tmp_path, monkeypatch, capsys):
    f = tmp_path / "t.mf4"
    f.write_bytes(b"MDF     4.10    ")
    monkeypatch.setitem(sys.modules, "asammdf", None)
    err = one_line_error(capsys, "heat-release", "--input", str(f))
    assert "asammdf" in err


def test_mdf4_channels_by_name(tmp_path, capsys):
    asammdf = pytest.importorskip("asammdf")
    ms = [measured_plant_trace(CFG, 18.0, np.random.default_rng(s)) for s in range(2)]
    # one time raster, the angle channel running -360..360 per cycle (wraps), pressure in bar
    ang, p = [], []
    for m in ms:
        ang.append(m.trace.theta_deg)
        p.append(m.trace.pressure_pa * 1e-5)
    ang, p = np.concatenate(ang), np.concatenate(p)
    t = np.arange(len(ang)) * 1e-4
    mdf = asammdf.MDF(version="4.10")
    mdf.append([asammdf.Signal(p, t, name="CylPress1", unit="bar"),
                asammdf.Signal(ang, t, name="CrankAngle", unit="deg")])
    path = tmp_path / "cell.mf4"
    mdf.save(str(path), overwrite=True)
    mdf.close()
    out = run_json(capsys, "heat-release", "--input", str(path), "--pressure-channel",
                   "CylPress1", "--angle-channel", "CrankAngle", "--sa", "18")
    assert out["n_cycles"] == 2
    for row, m in zip(out["cycles"], ms, strict=True):
        assert abs(row["dtb_deg"] - m.cycle.result.dtb_deg) < TOL_BURN_DEG
    err = one_line_error(capsys, "heat-release", "--input", str(path), "--pressure-channel",
                         "Nope", "--angle-channel", "CrankAngle")
    assert "Nope" in err
    # the angle on its own, faster raster: interpolated onto the pressure's time stamps
    n0 = len(ms[0].trace)
    t0 = t[:n0]
    t_fast = np.linspace(t0[0], t0[-1], 2 * n0 - 1)
    mdf = asammdf.MDF(version="4.10")
    mdf.append([asammdf.Signal(p[:n0], t0, name="CylPress1", unit="bar")])
    mdf.append([asammdf.Signal(np.interp(t_fast, t0, ang[:n0]), t_fast, name="CrankAngle",
                               unit="deg")])
    path2 = tmp_path / "raster.mf4"
    mdf.save(str(path2), overwrite=True)
    mdf.close()
    traces = read_trace(path2, "CylPress1", "CrankAngle")
    assert len(traces) == 1
    np.testing.assert_allclose(traces[0].theta_deg, ms[0].trace.theta_deg, atol=1e-9)
    np.testing.assert_allclose(traces[0].pressure_pa, ms[0].trace.pressure_pa, rtol=1e-12)


def test_pressure_trace_is_plain_data():
    tr = PressureTrace(np.arange(3.0), np.ones(3))
    assert len(tr) == 3 and tr.extra == {}

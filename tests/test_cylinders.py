"""Engines of 1 to 8 cylinders: firing orders, the schedule, every node, the files."""

import argparse
import csv
import json
from pathlib import Path

import can
import numpy as np
import pytest

import ionspark.cli
import ionspark.lab.buses
from dbc import Encoder, load_database
from plant.params import FIRING_ORDERS, SAAB_23, FiringOrderError, engine_of

ENC = Encoder()
# the loop is switched on at cycle 10 on a map 8 deg late; it has 70 cycles to close
SCENARIO = """cycles = 80
seed = 4
[testcell]
rpm = 1500.0
map_kpa = 55.0
ppp_ref_deg = 16.0
controller = false
[ecu]
base_offset_deg = -8.0
[[timeline]]
cycle = 10
controller = true
"""


def run(tmp_path: Path, *argv: str):
    scenario = tmp_path / "late-map.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "out"
    assert ionspark.cli.main(["run", "--scenario", str(scenario), *argv, "--out", str(out),
                          "--quiet", "--no-plots"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return out, summary, rows


def engine_state_cylinders(out: Path) -> list[tuple[float, int]]:
    """(time, cylinder) of every EngineState in can.log: the crank triggers."""
    msg = load_database(None).get_message_by_name("EngineState")
    return [(m.timestamp, int(msg.decode(m.data)["Cylinder"]))
            for m in can.LogReader(str(out / "can.log")) if m.arbitration_id == msg.frame_id]


def test_the_usual_firing_orders_are_permutations_and_four_is_the_saab():
    for n, order in FIRING_ORDERS.items():
        assert sorted(order) == list(range(1, n + 1)) and order[0] == 1
        engine = engine_of(n)
        assert engine.firing_order == order and engine.firing_interval_deg == 720.0 / n
        # every engine is N of the same cylinder: per-cylinder geometry as the SAAB's
        assert engine.displacement_m3 == SAAB_23.displacement_m3
        assert (engine.ivc_deg, engine.evo_deg) == (SAAB_23.ivc_deg, SAAB_23.evo_deg)
    assert engine_of(4) == SAAB_23


@pytest.mark.parametrize("order,cylinders,needle", [
    ((1, 5, 3, 6, 2, 2), 6, "not a permutation of 1..6: 2 twice; 4 missing"),
    ((1, 9, 3, 4), 4, "9 not in 1..4; 2 missing"),
    ((1, 3, 2), 4, "has 3 cylinders, the engine 4"),
])
def test_a_bad_firing_order_is_refused_saying_what_is_wrong(order, cylinders, needle):
    with pytest.raises(FiringOrderError, match=needle):
        engine_of(cylinders, order)


@pytest.mark.parametrize("argv,needle", [
    (["--cylinders", "6", "--firing-order", "1-5-3-6-2-2"], "2 twice; 4 missing"),
    (["--cylinders", "8", "--firing-order", "1-8-4-3"], "has 4 cylinders, the engine 8"),
    (["--cylinders", "4", "--firing-order", "1-x-3-2"], "is not cylinder numbers joined"),
    (["--cylinders", "9"], "cylinders must be 1-8, not 9"),
    (["--cylinders", "0"], "cylinders must be 1-8, not 0"),
    (["--cylinders", "4", "--pressure-cylinders", "5"], "the engine has cylinders 1-4"),
])
def test_bad_engines_on_the_command_line_are_one_line(tmp_path, capsys, argv, needle):
    assert ionspark.cli.main(["run", *argv, "--cycles", "5", "--out", str(tmp_path),
                          "--quiet", "--no-plots"]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert needle in line
    assert not (tmp_path / "summary.json").exists()


def test_every_node_rejects_frames_about_cylinders_the_engine_has_not(tmp_path):
    args = argparse.Namespace(scenario="controller-on", cycles=3, seed=None, pace=None,
                              rpm=None, controller=None, gain=None, cylinders=6,
                              firing_order=None, pressure_cylinders=None)
    sc, configs = ionspark.lab.config.load_run(args)
    for role in ("ecu", "host", "testcell", "recorder"):
        node = ionspark.lab.nodes.make_node(role, sc, configs, False, tmp_path, "vcan0", ())
        node.start(0.0)
        for cylinder, faults in ((6, 0), (7, 1), (8, 2)):
            node.on_frame(ENC.encode("EngineState", {
                "Cylinder": cylinder, "Cycle": 0, "EngineSpeed": 1500.0,
                "ManifoldPressure": 55.0}), 0.01)
            assert node.faults["implausible"] == faults, (role, cylinder)


@pytest.mark.slow
def test_eight_cylinders_close_the_loop_on_every_cylinder(tmp_path):
    out, summary, rows = run(tmp_path, "--cylinders", "8")
    assert summary["complete"] and summary["cycles"] == 8 * 80
    assert summary["recording"]["rows_missing"] == 0
    # the crank triggers go round the engine in its firing order, cycle after cycle
    fired = [c for _, c in engine_state_cylinders(out)]
    assert fired == list(FIRING_ORDERS[8]) * 80
    for cyl in range(1, 9):
        mine = [r for r in rows if int(r["cylinder"]) == cyl]
        assert [int(r["cycle"]) for r in mine] == list(range(80)), cyl
        late = [r for r in mine if int(r["cycle"]) >= 60]
        # the spark moved (the map is 8 deg late) and the PPP is at the reference
        assert np.mean([float(r["correction_deg"]) for r in late]) > 4.0, cyl
        assert abs(np.nanmean([float(r["ppp_true_deg"]) for r in late]) - 16.0) < 2.5, cyl
        assert sum(r["estimate_status"] == "ok" for r in late) >= 8, cyl


@pytest.mark.slow
def test_six_cylinders_fire_in_the_order_given(tmp_path):
    order = (1, 4, 2, 6, 3, 5)
    out, summary, rows = run(tmp_path, "--cylinders", "6", "--firing-order", "1-4-2-6-3-5",
                             "--cycles", "12")
    assert summary["complete"] and summary["cycles"] == 6 * 12
    assert [c for _, c in engine_state_cylinders(out)] == list(order) * 12
    assert sorted({int(r["cylinder"]) for r in rows}) == [1, 2, 3, 4, 5, 6]
    assert len(rows) == 72
    # whole-engine torque is six cylinders': half as much again as four
    torque = np.nanmean([float(r["torque_nm"]) for r in rows])
    (tmp_path / "four").mkdir()
    four = run(tmp_path / "four", "--cylinders", "4", "--cycles", "12")[2]
    assert torque / np.nanmean([float(r["torque_nm"]) for r in four]) == pytest.approx(1.5,
                                                                                     rel=0.1)


@pytest.mark.slow
def test_realtime_fires_every_720_over_n_degrees(tmp_path):
    """Eight cylinders at 1500 rpm in real time: a crank trigger every 90 deg, 10 ms."""
    out, summary, _ = run(tmp_path, "--cylinders", "8", "--pace", "realtime", "--cycles", "8")
    assert summary["cycles"] == 64
    times, cylinders = zip(*engine_state_cylinders(out), strict=True)
    assert list(cylinders) == list(FIRING_ORDERS[8]) * 8
    assert np.median(np.diff(times)) == pytest.approx(90.0 / (6.0 * 1500.0), rel=0.15)


def test_a_realtime_run_the_bus_cannot_carry_is_refused_before_it_starts(tmp_path, capsys):
    base = ["run", "--scenario", "controller-on", "--pace", "realtime", "--cylinders", "8",
            "--rpm", "6500", "--cycles", "5", "--interface", "socketcan", "--channel",
            "nocan7", "--out", str(tmp_path), "--quiet", "--no-plots"]
    assert ionspark.cli.main([*base, "--bitrate", "500000", "--data-bitrate", "2000000"]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert "FD 500k/2M cannot carry 8 cylinders at 6500 rpm in real time" in line
    assert "FD 1M/4M (76 %) with --pressure-cylinders 1" in line
    # on the bus it names, with one pressure buffer, the run goes on to open the interface
    assert ionspark.cli.main([*base, "--bitrate", "1000000", "--data-bitrate", "4000000",
                          "--pressure-cylinders", "1"]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert "cannot carry" not in line and "nocan7" in line


@pytest.mark.slow
def test_pressure_on_one_cylinder_only_takes_frames_off_the_bus_and_changes_no_result(
        tmp_path):
    (tmp_path / "all").mkdir()
    out, summary, rows = run(tmp_path, "--cylinders", "4", "--cycles", "12",
                             "--pressure-cylinders", "1")
    full_out, _, full_rows = run(tmp_path / "all", "--cylinders", "4", "--cycles", "12")
    assert summary["complete"] and rows == full_rows  # the same draws, the same loop

    def pressure_cylinders(where: Path) -> set[int]:
        msg = load_database(None).get_message_by_name("PressureBuffer")
        return {int(msg.decode(m.data)["Cylinder"]) for m in can.LogReader(str(where / "can.log"))
                if m.arbitration_id == msg.frame_id}

    assert pressure_cylinders(out) == {1} and pressure_cylinders(full_out) == {1, 2, 3, 4}


def test_pressure_feedback_needs_the_pressure_of_every_cylinder(tmp_path, capsys):
    scenario = tmp_path / "pressure.toml"
    scenario.write_text(SCENARIO.replace("[[timeline]]", '[[timeline]]\nfeedback = "pressure"'))
    assert ionspark.cli.main(["run", "--scenario", str(scenario), "--cylinders", "4",
                          "--pressure-cylinders", "1,3", "--out", str(tmp_path / "o"),
                          "--quiet", "--no-plots"]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert "pressure feedback needs the pressure of every cylinder" in line and "'1,3'" in line

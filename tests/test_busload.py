"""Bus load from the DBC's frames and the per-combustion schedule."""

from __future__ import annotations

import pytest

from dbc import bus_load, busload_report, classic_frame_bits, fd_frame_bits


def test_classic_frame_worst_case_bits():
    assert classic_frame_bits(8) == 135  # 47 + 64 + floor(97 / 4)
    assert classic_frame_bits(0) == 55  # 47 + floor(33 / 4)
    assert classic_frame_bits(8, worst_case=False) == 111


def test_fd_frame_bits_hand_computed():
    # nominal: SOF+ID+RRS+IDE+FDF+res+BRS = 17, 3 stuff bits before BRS ends, 13 tail bits
    # data (64 bytes): ESI+DLC 5, 512 data, floor((22 + 512 - 1) / 4) - 3 = 130 stuff,
    # stuff count 4, CRC-21, 7 fixed stuff bits
    assert fd_frame_bits(64) == (33, 5 + 512 + 130 + 4 + 21 + 7)
    # 16 bytes still uses CRC-17 with 6 fixed stuff bits, 20 bytes CRC-21 with 7
    assert fd_frame_bits(16) == (33, 5 + 128 + (149 // 4 - 3) + 4 + 17 + 6)
    assert fd_frame_bits(20) == (33, 5 + 160 + (181 // 4 - 3) + 4 + 21 + 7)
    assert fd_frame_bits(64, worst_case=False) == (30, 5 + 512 + 4 + 21 + 7)


def test_hand_computed_load_classic_500k():
    r = bus_load(1000, 1, classic=True, bitrate=500_000)
    # per combustion: EngineState, EcuSpark, HostCorrection, HostReference, PlantTruth,
    # PlantTruthBurn + 2 x (32 classic buffer segments + their check frame) = 72 frames;
    # cyclic: TestCellCommand,
    # TestCellOperatingPoint and TestCellSchedule 10/s each, EngineTemps 1/s, 5 heartbeats
    # x 10/s = 81 frames/s; every frame 135 bits
    frames = 72 * 1000 / 120 + 81
    assert r["frames_per_s"] == pytest.approx(frames)
    assert r["bits_per_s"]["nominal"] == pytest.approx(135 * frames)
    assert r["bits_per_s"]["data"] == 0
    assert r["load"] == pytest.approx(135 * frames / 500_000)


def test_hand_computed_load_fd_500k_2m():
    r = bus_load(1000, 1)
    classic_t, fd_t = 135 / 500e3, 33 / 500e3 + 679 / 2e6
    per_combustion = 6 * classic_t + 8 * fd_t  # 4 ion + 4 pressure segments
    expected = per_combustion * 1000 / 120 + 81 * classic_t
    assert r["load"] == pytest.approx(expected)
    assert r["messages"]["IonBuffer"]["frames_per_s"] == pytest.approx(4 * 1000 / 120)
    assert r["messages"]["IonBuffer"]["bits_data"] == 679


def _dynamic(r):
    return r["load"] - sum(
        v["load"]
        for k, v in r["messages"].items()
        if k.startswith(("Heartbeat", "TestCell", "EngineTemps"))
    )


@pytest.mark.parametrize("classic", [False, True])
def test_load_linear_in_rpm_and_cylinders(classic):
    base = bus_load(1000, 1, classic)
    assert _dynamic(bus_load(3000, 1, classic)) == pytest.approx(3 * _dynamic(base))
    assert _dynamic(bus_load(1000, 4, classic)) == pytest.approx(4 * _dynamic(base))
    assert _dynamic(bus_load(6000, 4, classic)) == pytest.approx(24 * _dynamic(base))
    fixed = base["load"] - _dynamic(base)
    assert bus_load(0, 4, classic)["load"] == pytest.approx(fixed)
    # the rpm at which the load reaches 1 is where it does
    full = bus_load(base["rpm_at_full_load"], 1, classic)
    assert full["load"] == pytest.approx(1.0)


def test_fd_cheaper_than_classic_for_buffers():
    fd, cl = bus_load(3000, 4), bus_load(3000, 4, classic=True)
    assert fd["messages"]["IonBuffer"]["load"] < 0.25 * cl["messages"]["IonBufferClassic"]["load"]
    assert fd["load"] < cl["load"]
    assert "IonBufferClassic" not in fd["messages"] and "IonBuffer" not in cl["messages"]
    assert bus_load(3000, 4, classic=True, bitrate=1_000_000)["load"] == pytest.approx(
        cl["load"] / 2
    )


def test_worst_case_stuffing_is_an_upper_bound():
    assert bus_load(3000, 4, worst_case=False)["load"] < bus_load(3000, 4)["load"]


def test_report_lists_every_case():
    text = busload_report(detail=True)
    rows = [ln for ln in text.splitlines() if ln.startswith(("FD ", "classic "))]
    assert len([r for r in rows if r.split()[-1].isdigit()]) == 3 * 4 * 3  # 1, 4, 6, 8 cyl
    assert "IonBuffer" in text and "load %" in text


@pytest.mark.parametrize("argv,needle", [
    (["busload", "--rpm", "-100"], "--rpm: '-100' is not positive"),
    (["busload", "--cylinders", "0"], "--cylinders: invalid choice: 0"),
    (["busload", "--cylinders", "9"], "--cylinders: invalid choice: 9"),
    (["busload", "--cylinders", "4", "--pressure-cylinders", "5"],
     "--pressure-cylinders must be within 0..4"),
    (["busload", "--bitrate", "-1"], "--bitrate: -1 is not positive"),
    (["busload", "--classic", "--data-bitrate", "5000000"], "a classic bus has one bit rate"),
    (["study", "base-map", "--preset", "nope"], "--preset: invalid choice: 'nope'"),
])
def test_bad_bus_and_map_options_are_one_line(argv, needle, capsys):
    import ionspark.cli

    try:
        rc = ionspark.cli.main(argv)
    except SystemExit as exc:  # argparse's errors exit from the parser
        rc = exc.code
    assert rc == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert needle in line


def test_a_bus_of_ones_own_gets_the_whole_table(capsys):
    import ionspark.cli

    assert ionspark.cli.main(["busload", "--classic", "--bitrate", "1000000"]) in (0, None)
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("classic 1000k")]
    assert len(rows) == 12  # 1, 4, 6 and 8 cylinders x 1000, 3000, 6000 rpm


def test_calibrate_map_refuses_an_output_it_cannot_write_before_it_starts(tmp_path, capsys):
    import ionspark.cli

    for out, needle in ((tmp_path, "is a directory"), (tmp_path / "no" / "m.csv", "no directory")):
        assert ionspark.cli.main(["study", "base-map", "--out", str(out)]) == 2
        [line] = capsys.readouterr().err.strip().splitlines()
        assert needle in line
    assert list(tmp_path.iterdir()) == []  # nothing left behind


def test_pressure_on_fewer_cylinders_takes_only_their_pressure_frames_off():
    full, one = bus_load(6500, 8), bus_load(6500, 8, pressure_cylinders=1)
    assert one["messages"]["IonBuffer"] == full["messages"]["IonBuffer"]
    assert one["messages"]["PressureBuffer"]["frames_per_s"] == pytest.approx(
        full["messages"]["PressureBuffer"]["frames_per_s"] / 8)
    # its own full-load speed is where its load reaches 1
    assert bus_load(one["rpm_at_full_load"], 8, pressure_cylinders=1)["load"] == pytest.approx(1)
    classic = bus_load(3000, 4, classic=True, pressure_cylinders=0)
    assert classic["messages"]["PressureBufferClassicCheck"]["frames_per_s"] == 0
    with pytest.raises(ValueError, match="pressure_cylinders must be within 0..4"):
        bus_load(3000, 4, pressure_cylinders=5)


def test_a_bus_that_cannot_carry_a_run_says_what_would():
    from dbc.bus_capacity import verdict

    assert verdict(6000, 4, 4, False, 500_000, 2_000_000) is None  # 99.5 %: it fits
    line = verdict(6500, 8, 8, False, 500_000, 2_000_000)
    assert line.startswith("FD 500k/2M cannot carry 8 cylinders at 6500 rpm in real time "
                           "(bus load 213 %")
    # what it carries, and the buses that carry the run, each checked by the load itself
    assert "3 cylinders at that speed" in line and "8 up to 3,016 rpm" in line
    assert bus_load(6500, 3)["load"] <= 1 < bus_load(6500, 4)["load"]
    assert "FD 1M/5M (95 %)" in line and "FD 1M/4M (76 %) with --pressure-cylinders 1" in line
    assert bus_load(6500, 8, bitrate=1e6, data_bitrate=5e6)["load"] <= 1
    assert bus_load(6500, 8, bitrate=1e6, data_bitrate=4e6, pressure_cylinders=1)["load"] <= 1
    assert "\n" not in line
    # where one pressure buffer is enough on the same bus, it says so
    assert "(--pressure-cylinders 1, 81 %)" in verdict(6500, 4, 4, False, 500_000, 2_000_000)

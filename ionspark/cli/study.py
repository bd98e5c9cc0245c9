"""``ionspark study KIND``: the offline studies and calibrations over the plant's physics.

Kinds: ``efficiency`` (what the closed loop is worth in work), ``descriptors``
(optimal spark, Publ. 7), ``range`` (the loop over speed x load), ``base-map``
(the ECU's map from MBT), ``reference-map`` (the host's PPP reference from MBT),
``trim-calibration`` (the adaptive controller's thermal trim), ``heat-release``
and ``identification`` (the validation figures of Publ. 6). The work is
:mod:`ionspark.studies`'; the settings and their defaults come from
:mod:`ionspark.studies.settings`, which imports no numerics.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from ionspark.cli import study_descriptors, study_range
from ionspark.cli.args import (
    OneLineParser,
    check_output_file,
    finite_float,
    float_list,
    positive_float,
    positive_int,
    seed_int,
    write_atomically,
)
from ionspark.studies.settings import (
    DEFAULT_MAP_KPA,
    DEFAULT_MARGIN_DEG,
    DEFAULT_RPM,
    TRIM_MAP_KPA,
    TRIM_MAP_RPM,
    StudyConfig,
)
from plant.params import PRESETS


def add_subparser(sub) -> None:
    study = sub.add_parser("study", help="offline studies and calibrations: the closed loop's "
                                         "efficiency, optimal spark (Publ. 7), the operating "
                                         "range, the ECU and host maps, the thermal trim")
    kinds = study.add_subparsers(dest="kind", required=True, metavar="KIND",
                                 parser_class=OneLineParser)
    p = kinds.add_parser("efficiency", help="the closed loop's work under disturbances "
                                            "against MBT and the open loop")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--plot", metavar="DIR",
                   help="write DIR/efficiency_<controller>.png (optimum, PPP held, losses)")
    p.add_argument("--controller",
                   help=f"host controller (default {StudyConfig.controller})")
    p.add_argument("--gain", type=positive_float,
                   help=f"controller gain (default {StudyConfig.gain:g})")
    p.add_argument("--ppp-ref", type=_reference,
                   help="PPP reference, deg ATDC, or 'calibrated': the least grid-mean "
                        "loss on the deterministic engine (default: nominal MBT PPP)")
    p.add_argument("--rpm", type=finite_float, help=f"engine speed (default {StudyConfig.rpm:g})")
    p.add_argument("--map-kpa", type=finite_float,
                   help=f"manifold pressure (default {StudyConfig.map_kpa:g})")
    p.add_argument("--cycles", type=int, help="cycles averaged per condition "
                                                f"(default {StudyConfig.cycles})")
    p.add_argument("--warmup", type=int,
                   help=f"cycles before averaging (default {StudyConfig.warmup})")
    p.add_argument("--seed", type=seed_int, help=f"random seed (default {StudyConfig.seed})")
    p.add_argument("--water", type=float_list, help="water levels, e.g. 0,1")
    p.add_argument("--burn", type=float_list, help="burn-angle scale factors, e.g. 0.85,1,1.15")
    p.add_argument("--c1", type=float_list, help="heat-transfer C1 scale factors, e.g. 0.5,1,2")
    p.set_defaults(handler=_do_efficiency)
    study_descriptors.add_kind(kinds)
    study_range.add_kind(kinds)
    p = kinds.add_parser("base-map", help="the ECU's base spark map: MBT minus a margin at "
                                          "every speed x load point")
    p.add_argument("--preset", default="saab", choices=list(PRESETS))
    p.add_argument("--margin", type=finite_float, default=DEFAULT_MARGIN_DEG,
                   help=f"retard from MBT, deg (default {DEFAULT_MARGIN_DEG:g})")
    p.add_argument("--out", default="base_map.csv", help="the map's CSV (default base_map.csv)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_do_base_map)
    p = kinds.add_parser("reference-map", help="the host's PPP reference map: the PPP at MBT "
                                               "over speed x load (Publ. 3 Sec. 2.1)")
    p.add_argument("--preset", default="saab", choices=list(PRESETS))
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_do_reference_map)
    p = kinds.add_parser("trim-calibration", help="the adaptive controller's thermal-trim "
                                                  "calibration (about 5 minutes on two cores)")
    p.add_argument("--jobs", type=positive_int, default=2,
                   help="worker processes (default 2)")
    p.add_argument("--out", metavar="FILE",
                   help="write the calibration to FILE (else print its JSON); use it with "
                        "ionspark run --trim-calibration FILE")
    p.add_argument("--write-package", action="store_true",
                   help="write the package's own calibration (pc_host/data/thermal_trim.json)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_do_trim_calibration)
    p = kinds.add_parser("heat-release", help="round trip of the heat-release analysis "
                                              "through the plant's pressure sensor (figure)")
    p.add_argument("--plot", metavar="FILE", default="heat_release_roundtrip.png")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_do_heat_release_roundtrip)
    p = kinds.add_parser("identification", help="motored-cycle parameter identification "
                                                "and its elimination steps (Publ. 6, figure)")
    p.add_argument("--plot", metavar="FILE", default="heat_release_identify.png")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_do_identification)




def _efficiency_config(args: argparse.Namespace):
    from ionspark.studies.efficiency import check_config

    changes = {k: v for k, v in {
        "controller": args.controller, "gain": args.gain, "ppp_ref_deg": args.ppp_ref,
        "rpm": args.rpm, "map_kpa": args.map_kpa, "cycles": args.cycles,
        "warmup": args.warmup, "seed": args.seed, "water": args.water,
        "burn_scale": args.burn, "c1_scale": args.c1}.items() if v is not None}
    cfg = replace(StudyConfig(), **changes)
    check_config(cfg)
    return cfg


def _print_efficiency(res: dict) -> None:
    print(f"efficiency study: controller {res['controller']} (g {res['gain']:g}), "
          f"{res['rpm']:g} rpm, {res['map_kpa']:g} kPa, reference {res['ppp_ref_deg']:.2f} "
          f"deg ATDC ({res['reference']}); {res['cycles']} cycles after {res['warmup']}")
    print(f"{'water':>5s} {'burn':>5s} {'C1':>5s} {'MBT SA':>7s} {'MBT PPP':>7s} "
          f"{'loop SA':>7s} {'open SA':>7s} {'closed %':>9s} {'+-se':>5s} {'open %':>7s}")
    for r in res["rows"]:
        print(f"{r['water']:5.2f} {r['burn_scale']:5.2f} {r['c1_scale']:5.2f} "
              f"{r['mbt_sa_deg']:7.2f} {r['mbt_ppp_deg']:7.2f} "
              f"{r['closed_loop_sa_mean_deg']:7.2f} {r['open_loop_sa_deg']:7.2f} "
              f"{r['closed_loop_loss_pct']:9.3f} {r['closed_loop_loss_se_pct']:5.3f} "
              f"{r['open_loop_loss_pct']:7.3f}")
    for factor, levels in res["means_by"].items():
        text = ", ".join(f"{lv}: {m['closed_loop_loss_pct']:.3f} / {m['open_loop_loss_pct']:.3f}"
                         for lv, m in levels.items())
        print(f"  mean by {factor} (closed / open %): {text}")
    cal = res.get("reference_calibration")
    if cal:
        print(f"reference calibration (deterministic engine, grid mean): "
              f"{cal['ppp_ref_deg']:.2f} deg -> {cal['expected_loss_pct']:.3f} %, nominal "
              f"{cal['nominal_ppp_ref_deg']:.2f} deg -> {cal['nominal_expected_loss_pct']:.3f} %")
    print(f"mean loss against MBT: closed loop {res['closed_loop_loss_pct']:.3f} % "
          f"(max {res['closed_loop_loss_max_pct']:.3f} %), open loop "
          f"{res['open_loop_loss_pct']:.3f} % (max {res['open_loop_loss_max_pct']:.3f} %)")


def _do_efficiency(args: argparse.Namespace):
    from ionspark.studies.efficiency import efficiency

    cfg = _efficiency_config(args)
    grid = cfg.grid()
    if not args.quiet:
        print(f"study efficiency: {len(grid)} conditions x {cfg.warmup + cfg.cycles} cycles "
              f"({cfg.controller})", file=sys.stderr)
    res = efficiency(cfg, progress=None if args.quiet else
                     lambda line: print(line, file=sys.stderr, flush=True))
    if not args.json:
        _print_efficiency(res)
    if args.plot:
        from ionspark.studies.efficiency_plots import plot_efficiency

        path = plot_efficiency(res, args.plot)
        print(f"wrote {path}", file=sys.stderr)
    return res


def _reference(text: str) -> float | str:
    return "calibrated" if text == "calibrated" else finite_float(text)


# ------------------------------------------------------------------ maps and calibrations
def _do_base_map(args: argparse.Namespace):
    from ionspark.lab.progress import Progress
    from ionspark.studies.base_map import base_map_from_mbt, check_request

    check_request(args.preset, args.margin)  # before the progress bar and the searches

    out = Path(args.out)
    check_output_file("--out", out)  # before minutes of MBT searches

    bar = Progress(len(DEFAULT_RPM) * len(DEFAULT_MAP_KPA), not args.json)
    table = base_map_from_mbt(preset=args.preset, margin_deg=args.margin,
                          progress=lambda i, n: bar.update(i))
    bar.close(len(DEFAULT_RPM) * len(DEFAULT_MAP_KPA))
    tmp = out.with_name(f".{out.name}.partial")
    try:
        table.save(tmp)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)  # never a half map, under either name
    if not args.json:
        print(out.read_text())
    return {"file": str(out), "rpm": table.rpm.tolist(), "map_kpa": table.map_kpa.tolist(),
            "spark_advance_deg": table.spark_advance_deg.round(2).tolist()}


def _do_reference_map(args: argparse.Namespace):
    from ionspark.studies.reference_map import reference_map_from_mbt

    table = reference_map_from_mbt(preset=args.preset)
    if not args.json:
        print("#: PPP at MBT, deg ATDC, " + args.preset + " preset without cycle-to-cycle "
              "variation (rows: MAP_KPA)")
        print("RPM = (" + ", ".join(f"{v:g}" for v in table.rpm) + ")")
        print("MAP_KPA = (" + ", ".join(f"{v:g}" for v in table.map_kpa) + ")")
        print("MBT_PPP_DEG = (")
        for row in table.ppp_deg:
            print("    (" + ", ".join(f"{v:.2f}" for v in row) + "),")
        print(")")
    return {"rpm": table.rpm.tolist(), "map_kpa": table.map_kpa.tolist(),
            "ppp_deg": table.ppp_deg.round(2).tolist()}


def _do_trim_calibration(args: argparse.Namespace):
    from ionspark.studies.trim_calibration import calibrate_trim_map, calibration_json
    from pc_host.thermal_trim import PACKAGE_CALIBRATION

    if args.out:
        check_output_file("--out", args.out)  # before minutes of closed-loop runs
    cal, results = calibrate_trim_map(TRIM_MAP_RPM, TRIM_MAP_KPA, jobs=args.jobs,
                                 progress=lambda line: print(line, file=sys.stderr, flush=True))
    text = json.dumps(calibration_json(cal, results), indent=1) + "\n"
    paths = ([PACKAGE_CALIBRATION] if args.write_package else []) + (
        [Path(args.out)] if args.out else [])
    for path in paths:
        write_atomically(path, text)
        print(f"wrote {path}", file=sys.stderr)
    if not paths and not args.json:
        print(text, end="")
    return json.loads(text)


def _do_heat_release_roundtrip(args: argparse.Namespace):
    from ionspark.results.heat_release_figures import roundtrip_figure

    check_output_file("--plot", args.plot)
    errors = roundtrip_figure(args.plot)
    if not args.json:
        for key, value in errors.items():
            print(f"{key:>14}  {value:.4g}")
        print(f"wrote {args.plot}", file=sys.stderr)
    return errors


def _do_identification(args: argparse.Namespace):
    from ionspark.results.heat_release_figures import identification_figure

    check_output_file("--plot", args.plot)
    steps = identification_figure(args.plot)
    if not args.json:
        print("free  rcond      loss        removed")
        for step in steps:
            print(f"{len(step['free']):4d}  {step['rcond']:<9.3g}  {step['loss']:<10.5g}  "
                  f"{step['removed'] or ''}")
        print(f"wrote {args.plot}", file=sys.stderr)
    return {"steps": steps}

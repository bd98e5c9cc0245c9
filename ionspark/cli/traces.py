"""Subcommands over measured pressure traces: ``heat-release`` and ``identify``.

Each is a few lines over :mod:`plant.heat_release` and :mod:`plant.identify`;
traces are read by :mod:`plant.traces` (CSV, or MDF4 with asammdf). The
engine's geometry and the model constants come from a preset and can be
overridden one by one.
"""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING

from ionspark.cli.args import UsageError, finite_float
from ionspark.cli.engine import (
    HEAT_RELEASE_OPTIONS,
    OPTION_RANGES,
    TEMPERATURE_OPTIONS,
    add_range_options,
    check_option_ranges,
    check_plot_option,
)
from plant.params import (
    COMPRESSION_RATIO_RANGE,
    IDENTIFY_PARAMETERS,
    IDENTIFY_RESIDUALS,
    IDENTIFY_VALUE_RANGES,
    LIMITS,
    PA_PER_UNIT,
    PEG_METHODS,
    PRESETS,
    EngineGeometry,
    HeatReleaseParams,
    get_preset,
    override,
)

if TYPE_CHECKING:  # annotations only: the command imports the modules when it runs
    from plant.traces import PressureTrace

GEOMETRY_MM = (20.0, 1000.0)  # bore, stroke and rod lengths the options accept
#: The plant's option ranges, and those of the options only the analysis has: a
#: cylinder from a motorcycle's to a large diesel's (the rod is checked below), the
#: compression ratio and the sensor's gain.
ANALYSIS_RANGES: dict[str, tuple[float, float, str, bool]] = {
    **OPTION_RANGES,
    **{name: (*GEOMETRY_MM, "mm", False) for name in ("--bore-mm", "--stroke-mm",
                                                       "--conrod-mm")},
    "--compression-ratio": (*COMPRESSION_RATIO_RANGE, "", False),
    "--gain": (*IDENTIFY_VALUE_RANGES["gain"][:2], "", False),
}
HR_KEYS = ("mfb10_deg", "mfb45_deg", "mfb50_deg", "mfb85_deg", "dtd_deg", "dtb_deg",
           "qch_total_j")


def add_input_options(p: argparse.ArgumentParser, many: bool) -> None:
    g = p.add_argument_group("input trace (CSV or MDF4)")
    g.add_argument("--input", required=True, nargs="+" if many else None, metavar="FILE",
                   help="pressure trace(s): CSV, or MDF4 (.mf4/.mdf, needs asammdf)")
    g.add_argument("--pressure-channel", metavar="NAME",
                   help="pressure column/channel (default: pressure_pa, pressure_bar, pressure)")
    g.add_argument("--angle-channel", metavar="NAME",
                   help="crank-angle column/channel (default: crank_angle_deg, ...)")
    g.add_argument("--cycle-channel", metavar="NAME",
                   help="cycle-index column/channel (default: 'cycle' if present, else a "
                        "wrapping crank angle starts a new cycle)")
    g.add_argument("--unit", type=str.lower, choices=sorted(PA_PER_UNIT),
                   help="pressure unit of the trace (default: from the file, else Pa)")
    g.add_argument("--cycles", metavar="SPEC", help="which cycles of the input: 0-9, 1,3,5, all")


def add_model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("engine and model (defaults: the preset)")
    g.add_argument("--preset", default="table3", help=f"parameter preset ({', '.join(PRESETS)})")
    g.add_argument("--rpm", type=finite_float, help="engine speed of the trace, rpm")
    g.add_argument("--bore-mm", type=finite_float, help="bore, mm (20-1000)")
    g.add_argument("--stroke-mm", type=finite_float, help="stroke, mm (20-1000)")
    g.add_argument("--conrod-mm", type=finite_float, help="connecting-rod length, mm (20-1000)")
    g.add_argument("--compression-ratio", type=finite_float,
                   help="r_c, sets V_c ({:g}-{:g})".format(*COMPRESSION_RATIO_RANGE))
    g.add_argument("--ivc", type=finite_float, help="intake valve closing, deg ATDC (-127)")
    g.add_argument("--evo", type=finite_float, help="exhaust valve opening, deg ATDC (130)")
    add_range_options(g, (("--gamma300", "gamma at 300 K"),))
    add_range_options(g, HEAT_RELEASE_OPTIONS)
    add_range_options(g, TEMPERATURE_OPTIONS)
    s = p.add_argument_group("pressure sensor (Publ. 6 Sec. 3)")
    s.add_argument("--gain", type=finite_float,
                   help="sensor gain C (default 1, {:g}-{:g})".format(
                       *IDENTIFY_VALUE_RANGES["gain"]))
    s.add_argument("--theta0", type=finite_float,
                   help="crank-angle phasing: true angle = recorded + THETA0, deg (default 0)")
    s.add_argument("--tau-c", type=finite_float, metavar="S",
                   help="charge-amplifier leakage time constant to undo, s (Publ. 6 eq. 9; "
                        "default: static sensor model, eq. 8)")


def _positive(**values: float | None) -> None:
    for name, v in values.items():
        if v is not None and not v > 0.0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {v:g}")


def model_from_args(args: argparse.Namespace
                    ) -> tuple[EngineGeometry, HeatReleaseParams, float]:
    """(geometry, heat-release constants, rpm): preset + overrides, validated."""
    if args.preset not in PRESETS:
        raise UsageError(f"unknown preset {args.preset!r} (known: {', '.join(PRESETS)})")
    preset = get_preset(args.preset)
    _positive(tau_c=args.tau_c)
    check_option_ranges({"--bore-mm": args.bore_mm, "--stroke-mm": args.stroke_mm,
                         "--conrod-mm": args.conrod_mm, "--c1": args.c1, "--c2": args.c2,
                         "--vcr-pct": args.vcr_pct, "--t-ivc": args.t_ivc,
                         "--t-wall": args.t_wall, "--compression-ratio": args.compression_ratio,
                         "--gain": args.gain, "--gamma300": args.gamma300}, ANALYSIS_RANGES)
    if args.theta0 is not None and abs(args.theta0) > 30.0:
        raise UsageError(f"--theta0 {args.theta0:g} deg is not a phasing error (|theta0| <= 30)")
    mm = 1e-3
    geo = override(preset.geometry,
                   bore_m=None if args.bore_mm is None else args.bore_mm * mm,
                   stroke_m=None if args.stroke_mm is None else args.stroke_mm * mm,
                   conrod_m=None if args.conrod_mm is None else args.conrod_mm * mm,
                   compression_ratio=args.compression_ratio, ivc_deg=args.ivc,
                   evo_deg=args.evo)
    if not -180.0 <= geo.ivc_deg < geo.evo_deg <= 180.0 or geo.evo_deg - geo.ivc_deg < 90.0:
        raise UsageError(f"IVC {geo.ivc_deg:g} / EVO {geo.evo_deg:g} deg: need "
                         "-180 <= IVC < EVO <= 180 and at least 90 deg between them")
    if geo.conrod_m <= geo.crank_radius_m:
        raise UsageError("the connecting rod must be longer than the crank radius")
    vcr = None if args.vcr_pct is None else args.vcr_pct / 100.0
    hr = override(preset.heat_release, gamma300=args.gamma300, c1=args.c1, c2=args.c2,
                  vcr_frac=vcr, t_ivc_k=args.t_ivc, t_w_k=args.t_wall)
    rpm = preset.operating_point.rpm if args.rpm is None else args.rpm
    if not LIMITS.rpm_min <= rpm <= LIMITS.rpm_max:
        raise UsageError(f"engine speed {rpm:g} rpm is outside the model's range "
                         f"{LIMITS.rpm_min:g}-{LIMITS.rpm_max:g} rpm")
    return geo, hr, rpm


def read_inputs(args: argparse.Namespace) -> list[PressureTrace]:
    from plant.traces import TraceError, read_trace, select_cycles

    paths = args.input if isinstance(args.input, list) else [args.input]
    traces: list[PressureTrace] = []
    try:
        for path in paths:
            traces.extend(read_trace(path, args.pressure_channel, args.angle_channel, args.unit,
                                     args.cycle_channel))
        return select_cycles(traces, args.cycles)
    except TraceError as exc:
        raise UsageError(str(exc)) from None


def _mean_summary(rows: list[dict], keys: tuple[str, ...]) -> dict:
    import numpy as np

    out = {}
    for k in keys:
        vals = [r[k] for r in rows if r[k] is not None and math.isfinite(r[k])]
        out[k] = float(np.mean(vals)) if len(vals) == len(rows) else math.nan
    return out


def _do_heat_release(args: argparse.Namespace):
    import plant.heat_release as hrm
    from plant.traces import TraceError

    geo, hr, rpm = model_from_args(args)
    if args.sa is not None and not LIMITS.sa_min_deg <= args.sa <= LIMITS.sa_max_deg:
        raise UsageError(f"--sa {args.sa:g} deg BTDC is outside {LIMITS.sa_min_deg:g} to "
                         f"{LIMITS.sa_max_deg:g}")
    if args.sa is not None and args.motored:
        raise UsageError("--sa and --motored exclude each other")
    _positive(pivc=args.pivc)
    check_plot_option("--plot", args.plot)
    sensor = hrm.SensorModel(gain=1.0 if args.gain is None else args.gain, offset_pa=args.p0,
                             theta0_deg=args.theta0 or 0.0, peg=args.peg, tau_c_s=args.tau_c)
    ignition = None if args.sa is None else -args.sa
    traces = read_inputs(args)
    results = []
    for tr in traces:
        try:
            results.append(hrm.analyse(tr, geo, hr, rpm, sensor, ignition, args.motored,
                                       args.pivc))
        except (TraceError, ValueError) as exc:
            raise UsageError(str(exc)) from None
    rows = [r.summary() for r in results]
    out = dict(rows[0]) if len(rows) == 1 else {**rows[0], **_mean_summary(rows, HR_KEYS),
                                                "p0_pa": None, "pivc_pa": None}
    out.update(rpm=rpm, n_cycles=len(rows))
    if len(rows) > 1:
        out["cycles"] = rows
    if args.plot:
        tr, r = traces[0], results[0]
        truth = None
        if "mass_fraction_burned" in tr.extra:
            truth = {"theta_deg": tr.theta_deg + r.theta0_deg,
                     "xb": tr.extra["mass_fraction_burned"]}
        from ionspark.results.heat_release_figures import plot_heat_release

        plot_heat_release(args.plot, r, truth, title=f"{tr.source}: {rpm:.0f} rpm"
                          + (f", SA {args.sa:g}° BTDC" if args.sa is not None else ""))
    if not args.json:
        for k in (*HR_KEYS, "p0_pa", "pivc_pa", "n_cycles"):
            v = out[k]
            print(f"{k:>14}  {'-' if v is None or (isinstance(v, float) and math.isnan(v)) else v}")
    return out


def parse_free(text: str | None, residual: str) -> tuple[str, ...]:
    import plant.identify as idm

    allowed = idm.residual_parameters(residual)
    if text is None or text == "identifiable":
        names = [n for n in idm.IDENTIFIABLE if n in allowed]
    elif text == "all":
        names = list(allowed)
    else:
        names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if n not in IDENTIFY_PARAMETERS:
            raise UsageError(f"--free: unknown parameter {n!r} "
                             f"(known: {', '.join(IDENTIFY_PARAMETERS)})")
        if n not in allowed:
            raise UsageError(f"--free: {n} is not a parameter of the {residual} residual "
                             "(its p_ivc is the corrected trace at IVC, Publ. 6 Sec. 5.2)")
    if not names:
        raise UsageError("--free: no parameters given")
    if len(set(names)) != len(names):
        raise UsageError("--free: a parameter is listed twice")
    return tuple(names)


def parse_set(items: list[str] | None) -> dict[str, float]:
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in IDENTIFY_PARAMETERS:
            raise UsageError(f"--set {item!r}: give NAME=VALUE with NAME one of "
                             f"{', '.join(IDENTIFY_PARAMETERS)}")
        try:
            out[name] = finite_float(value)
        except argparse.ArgumentTypeError as exc:
            raise UsageError(f"--set {name}: {exc}") from None
    return out


def _do_identify(args: argparse.Namespace):
    import plant.identify as idm
    from plant.traces import TraceError

    geo, hr, rpm = model_from_args(args)
    free = parse_free(args.free, args.residual)
    fixed = parse_set(args.set)
    given = {n: f"--set {n}=" for n in fixed}  # where each value came from, for messages
    for option, name, value in (("--gain ", "gain", args.gain),
                                ("--theta0 ", "theta0_deg", args.theta0)):
        if value is not None and name not in fixed:
            fixed[name], given[name] = value, option
    if args.step_deg is not None and not 0.05 <= args.step_deg <= 2.0:
        raise UsageError(f"--step-deg must be within 0.05-2 deg, got {args.step_deg:g}")
    model = idm.MotoredModel(geo, hr, rpm, args.step_deg or 1.0, args.tau_c)
    for name, value in fixed.items():
        lo, hi, unit = idm.value_range(name, model)
        if not lo <= value <= hi:
            raise UsageError(f"{given[name]}{value:g} is outside the model's range "
                             f"{lo:.4g} to {hi:.4g}{' ' + unit if unit else ''}")
    traces = read_inputs(args)
    try:
        if args.systematic:
            steps = idm.systematic(model, traces, None if args.free is None else free,
                                   args.residual, fixed)
        else:
            ident = idm.identify(model, traces, free, args.residual, fixed)
    except (TraceError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    if args.systematic:
        out = {"residual": args.residual, "cycles": len(traces),
               "steps": [s.to_dict() for s in steps]}
        if not args.json:
            print(f"{'free':>4}  {'rcond':>10}  {'loss':>11}  removed (largest components "
                  "of the weakest eigenvector)")
            for s in steps:
                top = sorted(s.identification.weakest.items(), key=lambda kv: -abs(kv[1]))[:3]
                comps = ", ".join(f"{n} {v:+.2f}" for n, v in top)
                print(f"{len(s.free):>4}  {s.rcond:10.3g}  {s.loss:11.5g}  "
                      f"{s.removed or '-'} ({comps})")
        return out
    out = ident.to_dict()
    if not args.json:
        for n in free:
            std = f" ± {ident.std[n]:.4g}" if len(traces) > 1 else ""
            print(f"{n:>12}  {ident.estimates[n]:.6g}{std}")
        print(f"{'loss':>12}  {ident.loss:.6g}")
        print(f"{'rcond':>12}  {ident.rcond:.3g}  (J^T J, scaled parameters)")
        weak = ", ".join(f"{n} {v:+.3f}" for n, v in ident.weakest.items())
        print(f"{'weakest':>12}  {weak}")
    return out


def add_subparser(sub) -> None:
    p = sub.add_parser("heat-release",
                       help="gross heat release and MFB angles from a measured pressure trace")
    add_input_options(p, many=False)
    add_model_options(p)
    p.add_argument("--sa", type=finite_float, help="spark advance of the cycle, deg BTDC "
                   "(gives the flame-development angle)")
    p.add_argument("--motored", action="store_true",
                   help="a motored cycle: motored gamma slope, no combustion term")
    p.add_argument("--p0", type=finite_float, metavar="PA",
                   help="sensor offset p0 in Pa (default: pegged, see --peg)")
    p.add_argument("--peg", choices=PEG_METHODS, default="model",
                   help="pegging: 'model' (flat heat release before the spark, default) or "
                        "'polytropic' (fixed exponent gamma300)")
    p.add_argument("--pivc", type=finite_float, metavar="PA",
                   help="IVC pressure datum of the temperature model (default: the trace)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="FILE", help="PNG of pressure, heat release and MFB")
    p.set_defaults(handler=_do_heat_release)

    p = sub.add_parser("identify",
                       help="heat-release model parameters from motored cycles (Publ. 6)")
    add_input_options(p, many=True)
    add_model_options(p)
    p.add_argument("--free", metavar="NAMES",
                   help="comma-separated free parameters, 'identifiable' (default: gamma300, "
                        "theta0_deg, p0_pa, pivc_pa) or 'all'; names: "
                        f"{', '.join(IDENTIFY_PARAMETERS)}")
    p.add_argument("--residual", choices=IDENTIFY_RESIDUALS, default="pressure",
                   help="pressure (Publ. 6 eq. 12, default) or heat-release (eq. 11)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="value of a parameter (fixed, or the start if free); repeatable")
    p.add_argument("--systematic", action="store_true",
                   help="the elimination procedure of Publ. 6 Sec. 4.3 (all parameters, or "
                        "--free, down to one)")
    p.add_argument("--step-deg", type=finite_float, help="RK4 step of the model, deg (1)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_do_identify)

"""Subcommands of the simulated engine: ``cycle``, ``sweep`` and ``mbt``.

Each is a few lines over :mod:`plant.engine`; options map one to one onto the
parameter records of :mod:`plant.params`.
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from ionspark.cli.args import UsageError, check_output_file, finite_float, seed_int
from plant.params import MIN_BURN_ANGLE_DEG, PRESETS, override

if TYPE_CHECKING:  # annotations only: the command imports the modules when it runs
    from plant.engine import Cycle, EngineConfig, ModelDiverged
    from plant.measurement import SampledChannels

# The range of each model option: the presets' values (plant/params.py) lie well
# inside, and beyond it the single-zone model is no longer an engine or its
# fixed-step solver diverges (C1 1e9, Q_in 1e9 or a 100 deg step give NaN
# pressures). (low, high, unit, low end excluded)
OPTION_RANGES: dict[str, tuple[float, float, str, bool]] = {
    # burn angles: the CCV draw's floor up to a burn as long as the compression
    "--dtd": (MIN_BURN_ANGLE_DEG, 90.0, "deg", False),
    "--dtb": (MIN_BURN_ANGLE_DEG, 90.0, "deg", False),
    # heat transfer and crevices: 10x (C1, C2) and 20x (V_cr) the presets' 1, 0.5, 0.5 %
    "--c1": (0.0, 10.0, "", False),
    "--c2": (0.0, 5.0, "", False),
    "--vcr-pct": (0.0, 10.0, "%", False),
    # 3x the presets' 600 J at their 50 kPa; it scales with MAP up to 110 kPa
    "--qin": (0.0, 1800.0, "J", True),
    "--t-ivc": (250.0, 600.0, "K", False),
    "--t-wall": (300.0, 700.0, "K", False),
    "--gamma300": (1.1, 1.45, "", False),
    # the presets' 1 deg passed the convergence test; 0.05 deg is ~7000 steps a cycle
    "--solver-step": (0.05, 2.0, "deg", False),
}


def range_help(option: str, text: str) -> str:
    lo, hi, unit, _ = OPTION_RANGES[option]
    return f"{text} ({lo:g}-{hi:g}{' ' + unit if unit else ''})".replace("%", "%%")


#: The heat-release constants both the simulation and the analysis take, with their help.
HEAT_RELEASE_OPTIONS = (
    ("--c1", "Woschni heat-transfer scale C1"),
    ("--c2", "Woschni combustion term C2"),
    ("--vcr-pct", "crevice volume as % of the clearance volume"),
)
TEMPERATURE_OPTIONS = (("--t-ivc", "charge temperature at IVC"), ("--t-wall", "wall temperature"))


def add_range_options(g, options: tuple[tuple[str, str], ...]) -> None:
    """Float options checked against :data:`OPTION_RANGES`, their range in the help."""
    for name, text in options:
        g.add_argument(name, type=finite_float, help=range_help(name, text))


def check_option_ranges(values: dict[str, float | None],
                        ranges: dict[str, tuple[float, float, str, bool]] = OPTION_RANGES
                        ) -> None:
    """Refuse a model option outside its range (:data:`OPTION_RANGES`, or a
    command's own table that extends it), in one line."""
    for name, value in values.items():
        if value is None:
            continue
        lo, hi, unit, open_low = ranges[name]
        if not (lo < value if open_low else lo <= value) or value > hi:
            raise UsageError(f"{name} {value:g} is outside the model's range {lo:g} to {hi:g}"
                             f"{' ' + unit if unit else ''}{f' ({lo:g} excluded)' * open_low}")


def add_engine_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("engine and model parameters (defaults: the preset)")
    g.add_argument("--preset", default="table3", help=f"parameter preset ({', '.join(PRESETS)})")
    g.add_argument("--rpm", type=finite_float, help="engine speed, rpm")
    g.add_argument("--map-kpa", type=finite_float, help="manifold pressure, kPa")
    g.add_argument("--dtd", type=finite_float,
                   help=range_help("--dtd", "flame-development angle (fixes burn)"))
    g.add_argument("--dtb", type=finite_float,
                   help=range_help("--dtb", "rapid-burn angle (fixes burn)"))
    g.add_argument("--burn-model", choices=["fixed", "eq5"], help="burn angles fixed or eq. 5")
    add_range_options(g, HEAT_RELEASE_OPTIONS)
    add_range_options(g, (("--qin", "input energy Q_in at the preset's load"),))
    add_range_options(g, (("--gamma300", "gamma at 300 K"),))
    add_range_options(g, TEMPERATURE_OPTIONS)
    g.add_argument("--water", type=finite_float, help="water injection / humidity level 0..1")
    g.add_argument("--solver-step", type=finite_float,
                   help=range_help("--solver-step", "RK4 step"))

def config_from_args(args: argparse.Namespace) -> EngineConfig:
    """Preset + command-line overrides, validated against the model's range."""
    from plant.engine import EngineConfig, check_inputs

    if args.preset not in PRESETS:
        raise UsageError(f"unknown preset {args.preset!r} (known: {', '.join(PRESETS)})")
    cfg = EngineConfig.from_preset(args.preset).with_operating_point(args.rpm, args.map_kpa)
    vcr = None if args.vcr_pct is None else args.vcr_pct / 100.0
    check_option_ranges({"--dtd": args.dtd, "--dtb": args.dtb, "--c1": args.c1, "--c2": args.c2,
                         "--vcr-pct": args.vcr_pct, "--qin": args.qin, "--t-ivc": args.t_ivc,
                         "--t-wall": args.t_wall, "--solver-step": args.solver_step,
                         "--gamma300": args.gamma300})
    if args.water is not None and not 0.0 <= args.water <= 1.0:
        raise UsageError(f"--water must be within 0..1, got {args.water:g}")
    hr = override(cfg.heat_release, c1=args.c1, c2=args.c2, vcr_frac=vcr, qin_j=args.qin,
                  gamma300=args.gamma300, t_ivc_k=args.t_ivc, t_w_k=args.t_wall)
    burn = cfg.burn
    if args.dtd is not None or args.dtb is not None:
        burn = override(burn, mode="fixed", dtd_deg=args.dtd, dtb_deg=args.dtb)
    burn = override(burn, mode=args.burn_model)
    cfg = replace(cfg, heat_release=hr, burn=burn,
                  environment=override(cfg.environment, water=args.water),
                  solver=override(cfg.solver, step_deg=args.solver_step))
    try:
        check_inputs(cfg.operating_point.rpm, cfg.operating_point.map_kpa, None)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return cfg


def _check_sa(cfg: EngineConfig, sa: float) -> None:
    from plant.engine import check_inputs

    try:
        check_inputs(cfg.operating_point.rpm, cfg.operating_point.map_kpa, sa)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _given(args: argparse.Namespace) -> str:
    """The model options on the command line, for a message about the model's failure."""
    names = [*OPTION_RANGES, "--gamma300", "--water", "--rpm", "--map-kpa"]
    values = {n: getattr(args, n[2:].replace("-", "_"), None) for n in names}
    given = [f"{n} {v:g}" for n, v in values.items() if v is not None]
    return ", ".join(given) or f"preset {args.preset}"


def _diverged(args: argparse.Namespace, exc: ModelDiverged) -> UsageError:
    return UsageError(f"the model diverged at these parameters: {_given(args)} ({exc})")


def check_plot_option(option: str, path: str | None) -> None:
    """Refuse an unusable image name before the simulation, not after it."""
    if path is None:
        return
    from ionspark.results.figure_io import check_figure_path

    try:
        check_figure_path(path)
    except ValueError as exc:
        raise UsageError(f"{option} {exc}") from None
    check_output_file(option, path)


def cycle_csv_paths(path: str) -> tuple[Path, Path]:
    """The two files of ``--csv PATH``: the trace and ``<stem>_daq<suffix>``, checked
    together, so that a bad second name does not leave the first file alone."""
    trace_path = Path(path)
    daq_path = trace_path.with_name(trace_path.stem + "_daq" + (trace_path.suffix or ".csv"))
    for target in (trace_path, daq_path):
        check_output_file("--csv", path, target)
    return trace_path, daq_path


def write_cycle_csv(path: str, cycle: Cycle, channels: SampledChannels) -> Path:
    """The crank-angle trace to ``path`` and the DAQ samples to ``<stem>_daq.csv``.

    Returns the path of the DAQ file. Both are written to temporary names first
    and renamed only when both are whole, so a failure never leaves a half file,
    half of the pair or a temporary file; its message names the user's path.
    """
    trace_path, daq_path = cycle_csv_paths(path)
    tr = cycle.trace
    trace_rows = zip(tr.theta_deg, tr.pressure_pa, tr.motored_pressure_pa, tr.temperature_k,
                     tr.xb, strict=True)
    daq_rows = zip(channels.theta_deg, channels.ion_current_ua, channels.ion_counts,
                   channels.pressure_measured_pa, channels.pressure_counts, strict=True)
    files = [(trace_path, ["crank_angle_deg", "pressure_pa", "motored_pressure_pa",
                           "temperature_k", "mass_fraction_burned"], trace_rows),
             (daq_path, ["crank_angle_deg", "ion_current_ua", "ion_counts",
                         "pressure_measured_pa", "pressure_counts"], daq_rows)]
    temps = [target.with_name(f".{target.name}.partial") for target, _, _ in files]
    k = 0  # the file an OSError is about, for the message
    try:
        for k, (_, header, rows) in enumerate(files):
            _write_rows(temps[k], header, rows)
        for k, (target, _, _) in enumerate(files):
            temps[k].replace(target)
    except OSError as exc:
        raise UsageError(f"--csv {path}: cannot write {files[k][0]}: "
                         f"{exc.strerror or type(exc).__name__}") from None
    finally:
        for tmp in temps:
            tmp.unlink(missing_ok=True)
    return daq_path


def _write_rows(path: Path, header: list[str], rows) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in rows:
            w.writerow([f"{v:.6g}" if isinstance(v, float) else int(v) for v in row])


CYCLE_KEYS = ("ppp_deg", "mfb10_deg", "mfb45_deg", "mfb50_deg", "mfb85_deg", "pr50_deg",
              "work_j", "imep_bar", "torque_nm", "pmax_bar", "dtd_deg", "dtb_deg")


def _do_cycle(args: argparse.Namespace):
    import numpy as np

    from plant.engine import ModelDiverged, check_finite, run_cycle
    from plant.measurement import measure_cycle

    cfg = config_from_args(args)
    if args.no_ccv:
        cfg = cfg.deterministic()
    sa = None if args.motored else args.sa
    if sa is None and not args.motored:
        raise UsageError("give --sa DEG (spark advance, deg BTDC) or --motored")
    if sa is not None:
        _check_sa(cfg, sa)
    if args.csv:
        cycle_csv_paths(args.csv)
    check_plot_option("--plot", args.plot)
    rng = np.random.default_rng(args.seed)
    cycle = run_cycle(cfg, sa, rng)
    try:
        check_finite(cycle.trace, sa)  # before the DAQ, which cannot sample NaN
    except ModelDiverged as exc:
        raise _diverged(args, exc) from None
    channels = measure_cycle(cycle, rng)
    if args.csv:
        write_cycle_csv(args.csv, cycle, channels)
    if args.plot:
        from ionspark.results.engine_plots import plot_cycle

        plot_cycle(args.plot, cycle, channels)
    out = {k: getattr(cycle.result, k) for k in CYCLE_KEYS}
    out.update(spark_advance_deg=sa, rpm=cfg.operating_point.rpm,
               map_kpa=cfg.operating_point.map_kpa, misfire=cycle.result.misfire,
               indicated_torque_nm=cycle.result.indicated_torque_nm)
    if not args.json:
        for k, v in out.items():
            print(f"{k:>20}  {v}")
    return out


SWEEP_KEYS = ("spark_advance_deg", "work_j", "ppp_deg", "mfb45_deg", "mfb50_deg", "pr50_deg",
              "imep_bar", "torque_nm")


def _do_sweep(args: argparse.Namespace):
    import numpy as np

    from plant.engine import ModelDiverged, sweep

    cfg = config_from_args(args)
    if args.step <= 0:
        raise UsageError(f"--step must be positive, got {args.step:g}")
    lo, hi = sorted((args.sa_from, args.sa_to))
    sas = np.arange(lo, hi + 1e-9, args.step)
    if len(sas) > 2000:
        raise UsageError(f"{len(sas)} sweep points is too many (at most 2000)")
    for sa in (lo, hi):
        _check_sa(cfg, sa)
    check_plot_option("--plot", args.plot)
    try:
        results = sweep(cfg, sas)
    except ModelDiverged as exc:
        raise _diverged(args, exc) from None
    points = [{k: getattr(r, k) for k in SWEEP_KEYS} for r in results]
    if args.plot:
        from ionspark.results.engine_plots import plot_sweep

        plot_sweep(args.plot, results, cfg)
    if not args.json:
        print("  ".join(f"{k:>17}" for k in SWEEP_KEYS))
        for pt in points:
            print("  ".join(f"{pt[k]:17.3f}" for k in SWEEP_KEYS))
    return {"points": points}


def _do_mbt(args: argparse.Namespace):
    from plant.engine import ModelDiverged, ModelRangeError, mbt

    cfg = config_from_args(args)
    try:
        r = mbt(cfg)
    except ModelDiverged as exc:
        raise _diverged(args, exc) from None
    except ModelRangeError as exc:  # e.g. MBT beyond the search range
        raise UsageError(str(exc)) from None
    out = {"spark_advance_deg": r.spark_advance_deg, "ppp_deg": r.ppp_deg,
           "mfb45_deg": r.mfb45_deg, "mfb50_deg": r.mfb50_deg, "work_j": r.work_j,
           "dtd_deg": r.dtd_deg, "dtb_deg": r.dtb_deg, "torque_nm": r.torque_nm}
    if not args.json:
        for k, v in out.items():
            print(f"{k:>20}  {v:.3f}")
    return out


def add_subparser(sub) -> None:
    p = sub.add_parser("cycle", help="simulate one cycle of one cylinder")
    add_engine_options(p)
    p.add_argument("--sa", type=finite_float, help="spark advance, deg BTDC")
    p.add_argument("--motored", action="store_true", help="no spark: motored / misfire cycle")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the cycle-to-cycle variation")
    p.add_argument("--no-ccv", action="store_true", help="mean burn angles, no CCV")
    p.add_argument("--json", action="store_true", help="print the descriptors as JSON")
    p.add_argument("--csv", help="write the crank-angle trace (and FILE_daq.csv, the DAQ samples)")
    p.add_argument("--plot", help="PNG of pressure, MFB and ion current")
    p.set_defaults(handler=_do_cycle)

    p = sub.add_parser("sweep", help="deterministic spark-advance sweep (Publ. 7 Fig. 29)")
    add_engine_options(p)
    p.add_argument("--sa-from", type=finite_float, default=0.0, help="first spark advance, deg")
    p.add_argument("--sa-to", type=finite_float, default=45.0, help="last spark advance, deg")
    p.add_argument("--step", type=finite_float, default=1.0, help="spark advance step, deg")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", help="PNG of work and PPP against spark advance")
    p.set_defaults(handler=_do_sweep)

    p = sub.add_parser("mbt", help="spark advance for maximum work (golden section, 0.01 deg)")
    add_engine_options(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_do_mbt)

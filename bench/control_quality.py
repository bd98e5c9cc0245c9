"""Control quality of the host's controllers in the live loop (lockstep, virtual bus).

For each controller and seed, runs through the library
(``ionspark.cli.main(["run", ...])``):

* ``square-wave``      Publ. 3 Fig. 14: reference 14 <-> 20 deg every 60 cycles;
* ``reference-steps``  Publ. 5 Fig. 14: 16 -> 14 -> 16 -> 19 -> 21 -> 16 deg;
* ``water-step``       not in the thesis: water on/off/on while the loop runs (an
                       unannounced 4-5 deg disturbance, which Publ. 3 Sec. 7
                       says the thesis law answers as slowly as a step).

Figures per reference step, from summary.json's ``control`` section
(ionspark/results/analysis.py): cycles until the engine's mean PPP (the true PPP
through the thesis's LP filter run forward and backward, zero phase, over the
step's own window) stays within +-1 deg of the new reference for 10 cycles,
and over the settled rest of the step the mean PPP error and the
spark-advance standard deviation; ``settle_cycles_causal_lp`` beside it is the
same with the causal filter as the thesis plots it (its lag alone is ~10
cycles). The first
segment of a run (the loop pulling the base map to the first reference) is
not a reference step and is left out. A step that never settles counts with
its length. Steps of all cylinders and seeds are pooled; ``ppp_error_deg`` is
the mean of |mean error| per step (the goal is a mean within +-0.5 deg).
For water-step the same figures after each water switch, from cycles.csv.
``floor``: the settle figures of a noise-free plant that jumps as fast as
the ECU's 3 deg/cycle rate limit allows, one cycle late, through the same
analysis (the zero-phase filter alone needs 10 cycles to bring an instant
6 deg step within 1 deg, the causal one 17).

Figures (thesis against the best controller) go to bench/figures/control_*.png:
square wave (Publ. 3 Fig. 14), reference steps (Publ. 3 Fig. 13, Publ. 5 Fig.
14), water step, and the water-injection scenario with the controller
switched off and on (Publ. 5 Fig. 16: PPP, spark, torque; two more runs).
Last line: a JSON object, one entry per controller. ~1 min with the defaults
on two cores.

    python bench/control_quality.py [--controllers thesis,scheduled] [--seeds 1,2,3]
                                    [--cylinders N] [--no-figures]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FIGURES = ROOT / "bench" / "figures"
SCENARIOS = ("square-wave", "reference-steps", "water-step")
WATER_STEP = """description = "water on at 150, off at 300, on at 450; loop on, reference 16 deg"
cycles = 600
pace = "lockstep"
seed = 1
[testcell]
rpm = 1500.0
map_kpa = 55.0
ppp_ref_deg = 16.0
controller = true
[[timeline]]
cycle = 150
water = 1.0
[[timeline]]
cycle = 300
water = 0.0
[[timeline]]
cycle = 450
water = 1.0
"""


def run_one(job: tuple[str, str, int, int, str]) -> dict:
    """One live run; returns its steps and, for the figures, its cycle table."""
    import ionspark.cli
    from ionspark.results.analysis import read_cycles

    scenario, controller, seed, cylinders, scenario_dir = job
    source = str(Path(scenario_dir) / "water-step.toml") if scenario == "water-step" else scenario
    with tempfile.TemporaryDirectory(prefix="ionspark-cq-") as out:
        argv = ["run", "--scenario", source, "--controller", controller, "--seed", str(seed),
                "--cylinders", str(cylinders), "--out", out, "--quiet", "--no-plots"]
        # one retry: a numba cache being rewritten by another process reads as truncated
        if ionspark.cli.main(argv) != 0 and ionspark.cli.main(argv) != 0:
            raise RuntimeError(f"run {scenario}/{controller}/seed {seed} failed")
        summary = json.loads((Path(out) / "summary.json").read_text())
        cycles = read_cycles(Path(out) / "cycles.csv")
    if scenario == "water-step":
        steps = water_steps(cycles)
    elif scenario == "water-injection":  # the switch-on at cycle 500
        steps = [s for per_cyl in summary["control"].values() for s in per_cyl
                 if s["from_cycle"] == 500]
    else:
        steps = [s for per_cyl in summary["control"].values() for s in per_cyl
                 if s["from_cycle"] > 0]
    keep = ("cycle", "cylinder", "ppp_ref_deg", "ppp_ref_used_deg", "ppp_true_deg", "ppp_est_deg",
            "spark_advance_deg", "estimate_status", "misfire", "water_on", "torque_nm",
            "controller_on")
    return {"job": job[:3], "steps": steps,
            "cycles": {k: cycles[k].tolist() for k in keep}}


def water_steps(c: dict) -> list[dict]:
    """Settle figures after each switch of the water, per cylinder: the step
    figures of the reference steps, with the water switches as the segments (the
    first segment, the loop pulling the base map in, is not a water step)."""
    from ionspark.results.analysis import step_metrics

    out = []
    for cyl in sorted(set(c["cylinder"].astype(int))):
        sel = c["cylinder"] == cyl
        cycle, water = c["cycle"][sel], c["water_on"][sel]
        steps = step_metrics(
            cycle, c["ppp_ref_deg"][sel],
            np.where(c["misfire"][sel] == 1, np.nan, c["ppp_true_deg"][sel]),
            c["spark_advance_deg"][sel], c["controller_on"][sel],
            ppp_ref_used=c["ppp_ref_used_deg"][sel] if "ppp_ref_used_deg" in c else None,
            starts=[0, *(np.flatnonzero(np.diff(water)) + 1).tolist()])
        out += [s for s in steps if s["from_cycle"] != int(cycle[0])]
    return out


def pool(steps: list[dict]) -> dict:
    def settle(key):
        return float(np.mean([s[key] if s[key] is not None else s["cycles"] for s in steps]))

    err = [abs(s["ppp_error_deg"]) for s in steps
           if s["ppp_error_deg"] is not None and math.isfinite(s["ppp_error_deg"])]
    sd = [s["sa_std_deg"] for s in steps
          if s["sa_std_deg"] is not None and math.isfinite(s["sa_std_deg"])]
    out = {"settle_cycles": settle("settle_cycles"),
           "settle_cycles_causal_lp": settle("settle_cycles_causal_lp"),
           "ppp_error_deg": float(np.mean(err)), "sa_std_deg": float(np.mean(sd)),
           "steps": len(steps), "unsettled": sum(s["settle_cycles"] is None for s in steps),
           "unsettled_causal_lp": sum(s["settle_cycles_causal_lp"] is None for s in steps)}
    peaks = [s["peak_deviation_deg"] for s in steps if "peak_deviation_deg" in s]
    if peaks:
        out["peak_deviation_deg"] = float(np.mean(peaks))
    return out


def floor_settle(scenario: str) -> dict:
    """Settle figures (zero-phase and causal) of a noise-free plant that follows
    the reference one cycle late through the rate limit (3 deg/cycle of
    spark, 0.9 deg PPP per deg)."""

    from ionspark.lab.config import load_run
    from ionspark.lab.options import RunOptions
    from ionspark.results.analysis import step_metrics

    sc, _ = load_run(RunOptions(scenario=scenario))
    ref = np.full(sc.cycles, sc.testcell.ppp_ref_deg)
    for ev in sc.timeline:
        if getattr(ev, "ppp_ref_deg", None) is not None:
            ref[ev.cycle:] = ev.ppp_ref_deg
    ppp, p = np.empty_like(ref), ref[0]
    for i in range(len(ref)):
        p += np.clip(ref[max(i - 1, 0)] - p, -2.7, 2.7)
        ppp[i] = p
    steps = step_metrics(np.arange(len(ref)), ref, ppp, np.zeros_like(ref), np.ones_like(ref))
    steps = [s for s in steps if s["from_cycle"] > 0]
    return {key: float(np.mean([s[key] for s in steps]))
            for key in ("settle_cycles", "settle_cycles_causal_lp")}


def figure(runs: dict, scenario: str, names: list[str], path: Path, span=None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ionspark.results.analysis import segment_starts, segment_zero_phase
    from ionspark.results.figure_io import save_figure
    from pc_host.controller import lp_filter

    fig, axes = plt.subplots(len(names) + 1, 1, figsize=(10, 2.6 * (len(names) + 1)),
                             sharex=True)
    for ax, name in zip(axes, names, strict=False):
        c = {k: np.asarray(v) for k, v in runs[name].items()}
        sel = c["cylinder"] == 1
        cyc, ref = c["cycle"][sel], c["ppp_ref_deg"][sel]
        true = np.where(c["misfire"][sel] == 1, np.nan, c["ppp_true_deg"][sel])
        est = np.where(c["estimate_status"][sel] == "ok", c["ppp_est_deg"][sel], np.nan)
        ax.plot(cyc, true, ".", color="0.75", ms=2, label="PPP (pressure), per cycle")
        ax.plot(cyc, ref, "-.", color="k", lw=1.2, label="reference")
        ax.plot(cyc, lp_filter(true), "-", color="tab:red", lw=1.4, label="PPP (pressure), LP")
        ax.plot(cyc, lp_filter(est), "--", color="tab:blue", lw=1.2,
                label="PPP estimate (ion), LP")
        ax.plot(cyc, segment_zero_phase(true, segment_starts(ref)), "-", color="k", lw=0.8,
                alpha=0.7, label="PPP (pressure), zero-phase LP (settle metric)")
        if "water_on" in c and np.any(c["water_on"][sel] > 0):
            w = c["water_on"][sel] > 0
            ax.fill_between(cyc, 0, 1, where=w, color="tab:blue", alpha=0.08,
                            transform=ax.get_xaxis_transform(), label="water on")
        ax.set_ylabel("PPP [deg ATDC]")
        ax.set_title(f"{scenario}: controller '{name}'", fontsize=10)
        ax.set_ylim(5, 28)
        ax.grid(alpha=0.3)
        axes[-1].plot(cyc, c["spark_advance_deg"][sel], lw=1.0, label=name)
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_ylabel("spark advance [deg BTDC]")
    axes[-1].set_xlabel("engine cycle")
    axes[-1].legend(fontsize=8)
    axes[-1].grid(alpha=0.3)
    if span:
        axes[-1].set_xlim(*span)
    save_figure(fig, path, dpi=80)


def figure_water_injection(runs: dict, names: list[str], path: Path) -> dict:
    """Publ. 5 Fig. 16: controller off at 50, water from 250, on again at 500;
    PPP and torque through the zero-phase Butterworth filter the thesis used
    for it (order 3, cut-off 0.3). Returns the torque gained by switching on."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ionspark.results.figure_io import save_figure
    from ionspark.results.plots import smooth_for_display

    fig, axes = plt.subplots(3, 1, figsize=(8, 6.4), sharex=True)
    gains = {}
    for name, color in zip(names, ("tab:gray", "tab:red"), strict=False):
        c = {k: np.asarray(v) for k, v in runs[name].items()}
        sel = c["cylinder"] == 1
        cyc = c["cycle"][sel]
        true = np.where(c["misfire"][sel] == 1, np.nan, c["ppp_true_deg"][sel])
        torque = c["torque_nm"][sel]
        axes[0].plot(cyc, smooth_for_display(true), color=color, lw=1.3, label=name)
        axes[1].plot(cyc, c["spark_advance_deg"][sel], color=color, lw=1.0, label=name)
        axes[2].plot(cyc, smooth_for_display(torque), color=color, lw=1.3, label=name)
        gains[name] = float(np.mean(torque[(cyc >= 600)]) - np.mean(torque[(cyc >= 350)
                                                                          & (cyc < 500)]))
    axes[0].plot(cyc, c["ppp_ref_deg"][sel], "-.", color="k", lw=1.0, label="reference")
    axes[0].set_ylabel("PPP [deg ATDC]")
    axes[1].set_ylabel("spark advance [deg BTDC]")
    axes[2].set_ylabel("torque [Nm]")
    axes[2].set_xlabel("engine cycle")
    on = c["controller_on"][sel] > 0
    for ax in axes:
        ax.axvspan(cyc[~on][0], cyc[~on][-1], color="k", alpha=0.08, lw=0)
        ax.axvline(250, color="tab:blue", ls=":", lw=1.0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left", ncol=3)
    axes[0].set_title("water-injection (Publ. 5 Fig. 16): controller off at 50 (grey), water "
                      "from 250 (dotted), on at 500; zero-phase filtered", fontsize=9)
    save_figure(fig, path, dpi=80)
    return gains


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="thesis,normalised,robust,scheduled,adaptive")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--cylinders", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args(argv)
    names = args.controllers.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    with tempfile.TemporaryDirectory(prefix="ionspark-cq-sc-") as scdir:
        (Path(scdir) / "water-step.toml").write_text(WATER_STEP)
        jobs = [(sc, n, s, args.cylinders, scdir) for sc in SCENARIOS for n in names
                for s in seeds]
        results = [run_one(jobs[0])]  # compiles (or loads) numba's cache once, before the pool
        print(f"\r  1/{len(jobs)} runs", end="", file=sys.stderr, flush=True)
        with ProcessPoolExecutor(max_workers=args.workers) as ex:
            for i, r in enumerate(ex.map(run_one, jobs[1:]), 2):
                results.append(r)
                print(f"\r  {i}/{len(jobs)} runs", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
    table: dict[str, dict] = {}
    for n in names:
        per = {sc: pool([st for r in results if r["job"][:2] == (sc, n) for st in r["steps"]])
               for sc in SCENARIOS}
        both = pool([st for r in results if r["job"][1] == n and r["job"][0] != "water-step"
                     for st in r["steps"]])
        table[n] = {k: both[k] for k in ("settle_cycles", "settle_cycles_causal_lp",
                                         "ppp_error_deg", "sa_std_deg")}
        table[n].update(per)
    floors = {sc: floor_settle(sc) for sc in SCENARIOS[:2]}
    print(f"lockstep, {args.cylinders} cylinder(s), seeds {seeds}; per reference step "
          "(first segment excluded), pooled over cylinders and seeds")
    print("settle: zero-phase LP (causal LP of the thesis's plots); unsettled steps count "
          "with their length")
    print(f"{'controller':12s} {'scenario':16s} {'settle':>14s} {'|err|':>6s} {'SA sd':>6s} "
          f"{'unsettled':>9s}")
    for n in names:
        for sc in SCENARIOS:
            p = table[n][sc]
            extra = (f"  peak {p['peak_deviation_deg']:.2f} deg"
                     if "peak_deviation_deg" in p else "")
            print(f"{n:12s} {sc:16s} {p['settle_cycles']:5.1f} "
                  f"({p['settle_cycles_causal_lp']:5.1f}) {p['ppp_error_deg']:6.2f} "
                  f"{p['sa_std_deg']:6.2f} "
                  f"{p['unsettled']:4d}/{p['steps']:<4d}{extra}")
        p = table[n]
        print(f"{n:12s} {'both':16s} {p['settle_cycles']:5.1f} "
              f"({p['settle_cycles_causal_lp']:5.1f}) {p['ppp_error_deg']:6.2f} "
              f"{p['sa_std_deg']:6.2f}")
    for sc, f in floors.items():
        print(f"{'floor':12s} {sc:16s} {f['settle_cycles']:5.1f} "
              f"({f['settle_cycles_causal_lp']:5.1f})   (noise-free plant, rate limit)")
    if not args.no_figures:
        best = min((n for n in names if n != "thesis"),
                   key=lambda n: table[n]["settle_cycles"], default=None)
        shown = ["thesis"] + ([best] if best else [])
        if "thesis" in names:
            FIGURES.mkdir(parents=True, exist_ok=True)
            for sc, span in (("square-wave", (0, 360)), ("reference-steps", None),
                             ("water-step", None)):
                runs = {r["job"][1]: r["cycles"] for r in results
                        if r["job"][0] == sc and r["job"][2] == seeds[0]}
                path = FIGURES / f"control_{sc.replace('-', '_')}.png"
                figure(runs, sc, shown, path, span)
                print(f"figure: {path.relative_to(ROOT)}")
            with tempfile.TemporaryDirectory() as scdir, ProcessPoolExecutor(2) as ex:
                wi = list(ex.map(run_one, [("water-injection", n, seeds[0], args.cylinders,
                                            scdir) for n in shown]))
            path = FIGURES / "control_water_injection.png"
            gains = figure_water_injection({r["job"][1]: r["cycles"] for r in wi}, shown, path)
            for r in wi:
                st = r["steps"][0] if r["steps"] else {}
                print(f"water-injection {r['job'][1]}: after switch-on settle "
                      f"{st.get('settle_cycles')} ({st.get('settle_cycles_causal_lp')} causal) "
                      f"cycles, torque +{gains[r['job'][1]]:.2f} Nm (600-750 vs 350-500)")
            print(f"figure: {path.relative_to(ROOT)}")
    out = {n: {k: round(v, 3) if isinstance(v, float) else v for k, v in table[n].items()
               if not isinstance(v, dict)} for n in names}
    print(json.dumps(out))
    return table


if __name__ == "__main__":
    main()

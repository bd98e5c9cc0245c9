"""Cylinder-cycles per second of the numba plant against the solve_ivp reference.

    python bench/plant_speed.py [--repeats 7] [--quick]

Measures, in one run and interleaved round by round so that a noisy shared
machine hits all of them alike:

* ``simulate_pressure_cycle``  the numba kernel and its wrapper at the default step
  (``SolverParams().step_deg``), one firing cycle IVC -> EVO;
* ``run_cycle``       the full plant cycle: burn model, CCV draw, kernel and
  descriptors (PPP, MFB, PR50, work, torque), preset "saab";
* ``reference``       bench/reference_solve_ivp.py (RK45 at its RTOL, PPP by event
  location) on the same grid and the same ignition angles;
* ``reference_loose`` the same at rtol 1e-5, the loosest tolerance that still
  passes the agreement bounds of tests/test_bench_reference.py (a lower bound
  for the speed-up);
* ``kernel_only``     the firing RK4 kernel alone (``_integrate_split``), to split kernel from
  wrapper time (skipped if the private kernel's signature has changed).

Numba compile time is excluded (everything is warmed up first); BLAS/numba
threads are limited to one. Each figure is the median over the rounds, in wall
time (the headline) and in this thread's CPU time (``*_cpu``, which does not
count the time other processes hold the core on a busy machine). The last
line printed is a JSON object with the figures.
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from plant import pressure  # noqa: E402
from plant.combustion import Wiebe  # noqa: E402
from plant.engine import EngineConfig, run_cycle  # noqa: E402
from plant.params import SAAB_23, HeatReleaseParams, SolverParams  # noqa: E402
from plant.pressure import simulate_pressure_cycle  # noqa: E402

RPM = 2300.0
HR = HeatReleaseParams()
STEP = SolverParams().step_deg
# A spread of ignition angles around MBT, as a running closed loop would ask for.
IGNITIONS = tuple(float(x) for x in np.linspace(-38.0, -8.0, 11))
LOOSE_RTOL = 1e-5
GOAL_CYCLES_PER_S = 5000.0
GOAL_RATIO = 50.0


def _load_reference():
    name = "ionspark_bench_reference_solve_ivp"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(
        name, Path(__file__).resolve().parent / "reference_solve_ivp.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


ref = _load_reference()


def per_cycle_s(fn, n_cycles: int) -> tuple[float, float]:
    """(wall, CPU) seconds per call of fn(i), i = 0..n_cycles-1. The CPU time of this
    thread does not count the time other processes hold the core."""
    w0, c0 = time.perf_counter(), time.thread_time()
    for i in range(n_cycles):
        fn(i)
    return (time.perf_counter() - w0) / n_cycles, (time.thread_time() - c0) / n_cycles


def make_workloads():
    """name -> (callable of the cycle index, cycles per round at full size)."""
    ig = IGNITIONS
    n_ig = len(ig)
    config = EngineConfig.from_preset("saab")
    rng = np.random.default_rng(20240601)
    spark = [-x for x in ig]

    def numba_cycle(i):
        simulate_pressure_cycle(SAAB_23, HR, RPM, ig[i % n_ig], 23.0, 17.0, step_deg=STEP)

    def plant_cycle(i):
        run_cycle(config, spark[i % n_ig], rng)

    def reference_cycle(i):
        ref.solve_reference(SAAB_23, HR, RPM, ig[i % n_ig], 23.0, 17.0, step_deg=STEP)

    def reference_loose_cycle(i):
        ref.solve_reference(SAAB_23, HR, RPM, ig[i % n_ig], 23.0, 17.0, step_deg=STEP,
                            rtol=LOOSE_RTOL)

    workloads = {
        "simulate_pressure_cycle": (numba_cycle, 1000),
        "run_cycle": (plant_cycle, 1000),
        "reference": (reference_cycle, n_ig),
        "reference_loose": (reference_loose_cycle, n_ig),
    }
    kernel = _kernel_only_workload()
    if kernel is not None:
        workloads["kernel_only"] = (kernel, 1000)
    return workloads


def _kernel_only_workload():
    """The firing part of the RK4 kernel as ``simulate_pressure_cycle`` runs it (from just
    before ignition, the motored companion read from the cached table); None if
    its interface moved."""
    try:
        g = SAAB_23
        span = g.evo_deg - g.ivc_deg
        n = int(round(span / STEP))
        step = span / n
        packed, table, stages, vol, dvol, area, _, _ = pressure._setup(g, HR, RPM, HR.b_firing, n)
        work = []
        for x in IGNITIONS:
            w = Wiebe.from_burn_angles(x, 23.0, 17.0)
            work.append((np.array([x, w.m, w.a, w.duration_deg, HR.qin_j]),
                         pressure._first_burning_node(g.ivc_deg, step, x, n)))

        def kernel(i):
            c, i0 = work[i % len(work)]
            out = table.copy()
            pressure._integrate_split(g.ivc_deg, step, i0, n, packed, c, vol, dvol, area, out,
                                      stages, False)

        kernel(0)
        return kernel
    except Exception as exc:  # noqa: BLE001 - a benchmark extra, never fatal
        print(f"(kernel_only skipped: {exc})", file=sys.stderr)
        return None


def measure(repeats: int, scale: float) -> tuple[dict, dict]:
    workloads = make_workloads()
    for fn, _ in workloads.values():  # warm-up: numba compilation, caches, imports
        fn(0)
        fn(1)
    simulate_pressure_cycle(SAAB_23, HR, RPM, None, step_deg=STEP)
    wall: dict[str, list[float]] = {name: [] for name in workloads}
    cpu: dict[str, list[float]] = {name: [] for name in workloads}
    names = list(workloads)
    for r in range(repeats):
        # rotate the order every round so no workload always runs first
        for name in names[r % len(names):] + names[:r % len(names)]:
            fn, n = workloads[name]
            w, c = per_cycle_s(fn, max(int(n * scale), 2))
            wall[name].append(w)
            cpu[name].append(c)
    return wall, cpu


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15, help="interleaved rounds (median)")
    parser.add_argument("--quick", action="store_true", help="a fifth of the cycles per round")
    args = parser.parse_args(argv)
    t_start = time.perf_counter()
    times, cpu_times = measure(args.repeats, 0.2 if args.quick else 1.0)
    med = {name: statistics.median(ts) for name, ts in times.items()}
    cpu = {name: statistics.median(ts) for name, ts in cpu_times.items()}

    print(f"plant speed, {RPM:g} rpm, step {STEP:g} deg, {len(IGNITIONS)} ignition angles "
          f"{IGNITIONS[0]:g}..{IGNITIONS[-1]:g} deg, median of {args.repeats} rounds")
    print(f"{'workload':<17}{'us/cycle':>10}{'cycles/s':>10}{'wall min..max us':>20}"
          f"{'CPU us':>10}{'CPU cyc/s':>11}")
    for name, ts in times.items():
        lo, hi = min(ts) * 1e6, max(ts) * 1e6
        print(f"{name:<17}{med[name] * 1e6:>10.1f}{1.0 / med[name]:>10.0f}"
              f"{f'{lo:.0f}..{hi:.0f}':>20}{cpu[name] * 1e6:>10.1f}{1.0 / cpu[name]:>11.0f}")
    if "kernel_only" in cpu:  # CPU medians: less disturbed by other processes than wall time
        sim = cpu["simulate_pressure_cycle"]
        print(f"CPU split: kernel {cpu['kernel_only'] * 1e6:.1f} us "
              f"({cpu['kernel_only'] / sim:.0%} of simulate_pressure_cycle), wrapper "
              f"{(sim - cpu['kernel_only']) * 1e6:.1f} us, burn model and "
              f"descriptors {(cpu['run_cycle'] - sim) * 1e6:.1f} us")
    numba_rate = 1.0 / med["simulate_pressure_cycle"]
    ratio = med["reference"] / med["simulate_pressure_cycle"]
    print(f"goal >= {GOAL_CYCLES_PER_S:g} cycles/s: "
          f"{'met' if numba_rate >= GOAL_CYCLES_PER_S else 'MISSED'}; goal >= {GOAL_RATIO:g}x "
          f"the reference: {'met' if ratio >= GOAL_RATIO else 'MISSED'} ({ratio:.0f}x); "
          f"benchmark took {time.perf_counter() - t_start:.0f} s")
    figures = {
        "numba_cycles_per_s": round(numba_rate, 1),
        "run_cycle_cycles_per_s": round(1.0 / med["run_cycle"], 1),
        "reference_cycles_per_s": round(1.0 / med["reference"], 2),
        "reference_loose_cycles_per_s": round(1.0 / med["reference_loose"], 2),
        "ratio": round(ratio, 1),
        "run_cycle_ratio": round(med["reference"] / med["run_cycle"], 1),
        "ratio_loose": round(med["reference_loose"] / med["simulate_pressure_cycle"], 1),
        "kernel_only_us_per_cycle": (round(med["kernel_only"] * 1e6, 2)
                                     if "kernel_only" in med else None),
        "numba_cycles_per_s_cpu": round(1.0 / cpu["simulate_pressure_cycle"], 1),
        "run_cycle_cycles_per_s_cpu": round(1.0 / cpu["run_cycle"], 1),
        "reference_cycles_per_s_cpu": round(1.0 / cpu["reference"], 2),
        "ratio_cpu": round(cpu["reference"] / cpu["simulate_pressure_cycle"], 1),
        "step_deg": STEP,
        "us_per_cycle": round(med["simulate_pressure_cycle"] * 1e6, 2),
        "repeats": args.repeats,
    }
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()

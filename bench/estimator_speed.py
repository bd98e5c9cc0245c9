"""Microseconds per PPP estimate, every method, on plant-generated buffers.

    python bench/estimator_speed.py [--cycles 400] [--repeats 5]

The buffers are what the host receives: saab preset at 2300 rpm / 50 kPa,
spark advance spread over 35..5 deg BTDC, through the plant's ion-current
model, pressure sensor, DAQ and the DBC's ADC scales (generated once, not
timed). Timed, interleaved round by round, median over the rounds:

* ``direct_numpy``      baseline: ``pc_host.kullback.kullback_direct``, the plain
                        numpy O(N^2) Kullback (every class recomputed per threshold),
                        on the windowed current;
* ``recursive_batch``   the numba recursive scan (Publ. 2 Sec. 5.3) over the whole
                        (cycles, 128) batch, ``kullback_batch``;
* ``corrected_batch``   the numba corrected kernel over the batch
                        (``kullback_corrected_batch_kernel``, noise sd included);
* ``batch_kullback``    ``get_estimator("kullback").estimate_batch`` on the batch: the
                        full host path (checks, window, noise, charge, misfire test
                        with its running median, kernel, statuses) over the batch in
                        one compiled pass, returning the ``EstimateBatch`` columns (PPP,
                        status, fit per cycle); the same estimates as ``est_kullback``;
* ``batch_records``     the same call, then one ``Estimate`` record per cycle built from
                        the columns (``list(...)``, what ``ionspark estimate`` does
                        with them);
* ``est_<name>``        ``get_estimator(name).estimate`` per cycle, the full host path
                        (checks, window, noise, misfire test, estimate, status),
                        for kullback-raw, kullback, lsq2 and lsq3 (the least-squares
                        methods on every 4th cycle).

Numba compile time is excluded (warm-up first); threads are limited to one.
Figures are medians in wall time and in this thread's CPU time (the speed-ups
use CPU time), with the range of the CPU time over the rounds. The goal line
checks the goal for ``kullback``: <= 5 us per estimate in a batch
(``batch_kullback``, CPU time). The last line is a JSON object with the
figures.
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from pc_host import kullback as kb  # noqa: E402
from pc_host.estimators import get_estimator  # noqa: E402
from pc_host.window import DEFAULT_EXTRA_DEG, ignition_window_end_deg, window_ion_batch  # noqa: E402
from plant.daq import DAQ_THETA_DEG  # noqa: E402
from plant.engine import EngineConfig, run_cycle  # noqa: E402
from plant.measurement import adc_scales_from_dbc, measure_cycle  # noqa: E402

TH = np.asarray(DAQ_THETA_DEG, dtype=float)
RPM = 2300.0
LSQ_EVERY = 4
GOAL_US = 5.0  # kullback, us per estimate in a batch: 1 % of a cycle at 6000 rpm


def make_buffers(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(ion uA (n, 128), spark advance (n,)) as the host receives them."""
    cfg = EngineConfig.from_preset("saab")
    rng = np.random.default_rng(seed)
    scales = adc_scales_from_dbc()
    sa = rng.uniform(5.0, 35.0, n)
    ion = np.array([measure_cycle(run_cycle(cfg, float(s), rng), rng, scales).ion_adc_ua
                    for s in sa])
    return ion, sa


def timed(fn) -> tuple[float, float]:
    """(wall, CPU) seconds of one call; the CPU time of this thread does not
    count the time other processes hold the core on a busy machine."""
    w0, c0 = time.perf_counter(), time.thread_time()
    fn()
    return time.perf_counter() - w0, time.thread_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    n = args.cycles
    ion, sa = make_buffers(n)
    rpm = np.full(n, RPM)
    windowed = window_ion_batch(TH, ion, sa, rpm)
    start = -sa + 8.0 * rpm / 1500.0 + DEFAULT_EXTRA_DEG
    assert np.allclose(start, [ignition_window_end_deg(s, RPM) + DEFAULT_EXTRA_DEG for s in sa])
    i0 = np.searchsorted(TH, start).astype(np.int64)
    lone = TH[np.minimum(i0, TH.size - 1)] + sa >= 15.0
    params = kb.corr_params()
    out = np.empty((n, kb.N_CORR))
    lsq_rows = range(0, n, LSQ_EVERY)

    def per_estimate(name: str, rows) -> callable:
        def run() -> None:
            est = get_estimator(name)
            for k in rows:
                est.estimate(TH, ion[k], float(sa[k]), RPM)
        return run

    cases = {
        "direct_numpy": (lambda: [kb.kullback_direct(TH, w) for w in windowed], n),
        "recursive_batch": (lambda: kb.kullback_batch(TH, windowed), n),
        "corrected_batch": (lambda: kb.kullback_corrected_batch_kernel(
            TH, ion, i0, lone, params, out), n),
        "batch_kullback": (lambda: get_estimator("kullback").estimate_batch(TH, ion, sa, rpm), n),
        "batch_records": (lambda: list(get_estimator("kullback").estimate_batch(TH, ion, sa, rpm)),
                          n),
        "est_kullback-raw": (per_estimate("kullback-raw", range(n)), n),
        "est_kullback": (per_estimate("kullback", range(n)), n),
        "est_lsq2": (per_estimate("lsq2", lsq_rows), len(lsq_rows)),
        "est_lsq3": (per_estimate("lsq3", lsq_rows), len(lsq_rows)),
    }
    for fn, _ in cases.values():  # warm-up: numba compilation, caches
        fn()
    one = get_estimator("kullback")
    same = all(a == b or (a.status == b.status and all(
        x == y or (x != x and y != y) for x, y in ((a.ppp_deg, b.ppp_deg), (a.fit, b.fit))))
        for a, b in zip([one.estimate(TH, ion[k], float(sa[k]), RPM) for k in range(n)],
                        get_estimator("kullback").estimate_batch(TH, ion, sa, rpm), strict=True))
    wall: dict[str, list[float]] = {k: [] for k in cases}
    cpu: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(args.repeats):
        for key, (fn, count) in cases.items():
            w, c = timed(fn)
            wall[key].append(w / count * 1e6)
            cpu[key].append(c / count * 1e6)
    us = {k: statistics.median(v) for k, v in wall.items()}
    us_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    base = us_cpu["direct_numpy"]
    print(f"{n} plant buffers (saab, {RPM:.0f} rpm, SA 5-35 deg BTDC), "
          f"median of {args.repeats} rounds")
    print(f"{'method':20s} {'us/est wall':>12s} {'us/est CPU':>11s} {'CPU range':>19s} "
          f"{'CPU vs direct':>14s}")
    for k in cases:
        span = f"{min(cpu[k]):.2f}-{max(cpu[k]):.2f}"
        print(f"{k:20s} {us[k]:12.2f} {us_cpu[k]:11.2f} {span:>19s} {base / us_cpu[k]:13.1f}x")
    goal_met = us_cpu["batch_kullback"] <= GOAL_US
    print(f"goal: kullback <= {GOAL_US:g} us per estimate in a batch: "
          f"{us_cpu['batch_kullback']:.2f} us CPU ({min(cpu['batch_kullback']):.2f}-"
          f"{max(cpu['batch_kullback']):.2f}; {us['batch_kullback']:.2f} wall) -> "
          f"{'met' if goal_met else 'NOT met'}; batch estimates identical to per-cycle: {same}")
    print(json.dumps({
        "bench": "estimator_speed", "cycles": n, "repeats": args.repeats, "rpm": RPM,
        "us_per_estimate": {k: round(v, 3) for k, v in us.items()},
        "us_per_estimate_cpu": {k: round(v, 3) for k, v in us_cpu.items()},
        "us_per_estimate_cpu_range": {k: [round(min(v), 3), round(max(v), 3)]
                                      for k, v in cpu.items()},
        "speedup_vs_direct_numpy_cpu": {k: round(base / v, 2) for k, v in us_cpu.items()},
        "goal_us": GOAL_US, "goal_met": goal_met, "batch_identical": same}))


if __name__ == "__main__":
    main()

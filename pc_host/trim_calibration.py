"""Calibrate the thermal-ion-current reference trim (:mod:`pc_host.thermal_trim`).

What a test cell would do, on the plant: hold the PPP at ``r0`` with the
closed loop (the ``scheduled`` controller, the real ECU and host nodes of
:class:`pc_host.study.OfflineLoop`) on engines with a calibration set of
disturbances, record the levels of the thermal features of the ion buffers, find
each engine's MBT by a spark search (the pressure sensor's job in a real
cell), and regress how far the optimal PPP is from the nominal engine's on
how far the features are from the nominal engine's (least squares through the
origin: the nominal engine gets no trim). The features' own dependence on the
PPP (``s``, per degree of the PPP estimate) comes from the nominal engine
held at r0 - 4 and r0 + 4 deg; the engines' features are corrected by it for
where their estimated PPP sat.

The calibration set is not the efficiency study's grid: water 0/0.5/1, burn
x0.9/x1.1, C1 x0.6/0.8/1.25/1.6, three runs each on its own seeds; the study's grid (water 0/1,
burn x0.85/1/1.15, C1 x0.5/1/2) then measures the trim out of sample.

``python -m pc_host.trim_calibration --write`` calibrates every point of a
speed x load grid (about 6 minutes on two cores) and writes the package's
``pc_host/data/thermal_trim.json``, which :data:`pc_host.thermal_trim.DEFAULT`
loads.
"""

from __future__ import annotations

import itertools
import json
import sys
from dataclasses import replace

import numpy as np

CAL_WATER = (0.0, 0.5, 1.0)
CAL_BURN = (0.9, 1.1)
CAL_C1 = (0.6, 0.8, 1.25, 1.6)
SLOPE_SPAN_DEG = 4.0
SLOPE_CYCLES = 3000  # the slope is a small difference of two medians: average long
SEED = 7919  # not the study's seeds
MAP_RPM = (1000.0, 1500.0, 2000.0, 3000.0)
MAP_KPA = (40.0, 55.0, 75.0)


def held_features(cfg, dist, ppp_ref: float, key: int, cycles: int | None = None
                  ) -> tuple[np.ndarray, float]:
    """Feature levels, and the mean PPP estimate, over the ok cycles after
    warm-up with the loop holding ``ppp_ref``."""
    from pc_host.study import _engine, closed_loop_run
    from pc_host.thermal_trim import feature_level

    cfg = replace(cfg, controller="scheduled", cycles=cfg.cycles if cycles is None else cycles)
    run = closed_loop_run(cfg, dist.apply(_engine(cfg)),
                          ppp_ref, key, seeds=np.random.SeedSequence([SEED, key]).spawn(2))
    win = slice(cfg.warmup, None)
    ok = run["ok"][win]
    return (feature_level(np.asarray(run["features"])[win][ok]),
            float(np.mean(run["est"][win][ok])))


def calibrate(cycles: int | None = None, warmup: int = 100, repeats: int = 3,
              slope_cycles: int = SLOPE_CYCLES, rpm: float = 1500.0,
              map_kpa: float = 55.0) -> dict:
    """The trim point at one operating point, and its data. ``cycles`` per run
    defaults to the trim's window: regressing on features averaged as long as
    the live observer averages them gives the least-squares predictor *for
    that scatter* (its gains shrink as they should; a longer average here
    would give gains too large for the live noise)."""
    from pc_host.study import Disturbance, StudyConfig, _deterministic, _engine
    from pc_host.thermal_trim import TrimCalibration, TrimPoint
    from plant.engine import mbt

    cycles = TrimCalibration.window if cycles is None else cycles
    cfg = StudyConfig(cycles=cycles, warmup=warmup, rpm=rpm, map_kpa=map_kpa)
    nominal = mbt(_deterministic(_engine(cfg)))
    r0 = nominal.ppp_deg
    f0, p0 = held_features(cfg, Disturbance(), r0, 0, slope_cycles)
    f_lo, p_lo = held_features(cfg, Disturbance(), r0 - SLOPE_SPAN_DEG, 1, slope_cycles)
    f_hi, p_hi = held_features(cfg, Disturbance(), r0 + SLOPE_SPAN_DEG, 2, slope_cycles)
    slope = (f_hi - f_lo) / (p_hi - p_lo)
    rows, dy, df = [], [], []
    for k, (w, b, c) in enumerate(itertools.product(CAL_WATER, CAL_BURN, CAL_C1)):
        dist = Disturbance(w, b, c)
        best = mbt(_deterministic(dist.apply(_engine(cfg))))
        for rep in range(repeats):
            f, p = held_features(cfg, dist, r0, 100 + repeats * k + rep)
            dy.append(best.ppp_deg - r0)
            df.append(f - slope * (p - p0) - f0)
            rows.append({"water": w, "burn_scale": b, "c1_scale": c,
                         "mbt_ppp_deg": best.ppp_deg, "features": f.tolist(),
                         "ppp_est_mean_deg": p})
    dy, df = np.asarray(dy), np.asarray(df)
    gain, *_ = np.linalg.lstsq(df, dy, rcond=None)
    point = TrimPoint(ppp0_deg=round(p0, 4), f0=_rounded(f0), slope_per_deg=_rounded(slope),
                      gain_deg=_rounded(gain))
    return {"rpm": rpm, "map_kpa": map_kpa, "point": point, "rows": rows,
            "residual_sd_deg": float(np.std(dy - df @ gain)), "spread_sd_deg": float(np.std(dy)),
            "cycles": cycles, "warmup": warmup}


def _rounded(x) -> tuple[float, ...]:
    return tuple(float(f"{v:.5g}") for v in x)


def _calibrate_at(point: tuple[float, float]) -> dict:
    return calibrate(rpm=point[0], map_kpa=point[1])


def calibrate_map(rpm=MAP_RPM, map_kpa=MAP_KPA, jobs: int = 2, progress=None):
    """:func:`calibrate` at every speed x load point, on a process pool;
    returns the calibration record and the per-point results."""
    from concurrent.futures import ProcessPoolExecutor

    from pc_host.thermal_trim import TrimCalibration

    grid = [(r, m) for m in map_kpa for r in rpm]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        results = []
        for res in pool.map(_calibrate_at, grid):
            results.append(res)
            if progress:
                progress(f"  {len(results)}/{len(grid)} {res['rpm']:g} rpm {res['map_kpa']:g} "
                         f"kPa: residual {res['residual_sd_deg']:.2f} of "
                         f"{res['spread_sd_deg']:.2f} deg")
    points = tuple(tuple(results[j * len(rpm) + i]["point"] for i in range(len(rpm)))
                   for j in range(len(map_kpa)))
    return TrimCalibration(rpm=tuple(rpm), map_kpa=tuple(map_kpa), points=points), results


def main(argv=None) -> None:
    import argparse
    from pathlib import Path

    ap = argparse.ArgumentParser(description="calibrate the thermal reference trim")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--write", action="store_true",
                    help="write the package's pc_host/data/thermal_trim.json")
    ap.add_argument("--out", metavar="FILE", help="write FILE (else print the JSON)")
    args = ap.parse_args(argv)
    cal, results = calibrate_map(jobs=args.jobs,
                                 progress=lambda line: print(line, file=sys.stderr, flush=True))
    text = json.dumps({"source": "python -m pc_host.trim_calibration (saab preset; per point "
                                 "24 calibration engines x 3 runs of 400 cycles)",
                       "residual_sd_deg": [[round(r["residual_sd_deg"], 3) for r in results]],
                       "spread_sd_deg": [[round(r["spread_sd_deg"], 3) for r in results]],
                       **cal.to_json()}, indent=1) + "\n"
    paths = ([Path(__file__).parent / "data" / "thermal_trim.json"] if args.write else []) + (
        [Path(args.out)] if args.out else [])
    for path in paths:
        tmp = path.with_name(f".{path.name}.partial")
        tmp.write_text(text)
        tmp.replace(path)  # never a half file under the real name
        print(f"wrote {path}", file=sys.stderr)
    if not paths:
        print(text, end="")


if __name__ == "__main__":
    main()

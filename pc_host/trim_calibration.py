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

``python -m pc_host.trim_calibration`` prints the calibration record that
:data:`pc_host.thermal_trim.DEFAULT` keeps.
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
              slope_cycles: int = SLOPE_CYCLES) -> dict:
    """The calibration record and its data. ``cycles`` per run defaults to the
    trim's window: regressing on features averaged as long as the live
    observer averages them gives the least-squares predictor *for that
    scatter* (its gains shrink as they should; a longer average here would
    give gains too large for the live noise)."""
    from pc_host.study import Disturbance, StudyConfig, _deterministic, _engine
    from pc_host.thermal_trim import TrimCalibration
    from plant.engine import mbt

    cycles = TrimCalibration.window if cycles is None else cycles
    cfg = StudyConfig(cycles=cycles, warmup=warmup)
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
    fitted = df @ gain
    record = TrimCalibration(ppp0_deg=p0, f0=tuple(map(float, f0)),
                             slope_per_deg=tuple(map(float, slope)),
                             gain_deg=tuple(map(float, gain)), rpm=cfg.rpm, map_kpa=cfg.map_kpa,
                             window=cycles)
    return {"calibration": record, "rows": rows,
            "residual_sd_deg": float(np.std(dy - fitted)), "spread_sd_deg": float(np.std(dy)),
            "cycles": cycles, "warmup": warmup}


def main() -> None:
    res = calibrate()
    cal = res["calibration"]
    print(f"residual sd {res['residual_sd_deg']:.2f} deg of a {res['spread_sd_deg']:.2f} deg "
          f"spread over {len(res['rows'])} calibration engines", file=sys.stderr)
    print(json.dumps(res["rows"], indent=1), file=sys.stderr)
    print(repr(cal))


if __name__ == "__main__":
    main()

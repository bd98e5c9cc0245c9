"""Calibrate the thermal-ion-current reference trim (:mod:`pc_host.thermal_trim`).

What a test cell would do, on the plant, at each point of a speed x load grid:
hold the PPP at the nominal engine's MBT PPP with the closed loop (the
``scheduled`` controller, the real ECU and host nodes of
:class:`ionspark.studies.efficiency.OfflineLoop`) on engines with a calibration set of
disturbances, record each ok cycle's thermal features and PPP estimate, find
each engine's MBT by a spark search (the pressure sensor's job in a real cell),
and regress how far the optimal PPP is from the nominal engine's on the level
of the cycles' feature offsets d_k (least squares through the origin: the
nominal engine gets no trim). The nominal engine held 4 deg either side gives
the features' own slope in the PPP, ``s``; repeats of each engine on other
seeds give the scatter ratio ``noise_cycles`` (see ``TrimPoint.trim``) and a
leave-one-engine-out residual; where that is no smaller than the spread of the
optimal PPP itself, the point gets no trim (zero gains).

The calibration engines are not the efficiency study's: water 0.25/0.75, burn
x0.9/x1.1, C1 x0.6/0.8/1.25/1.6, three runs each on seeds of their own; the
study's grid (water 0/1, burn x0.85/1/1.15, C1 x0.5/1/2: C1 outside the
calibration's range) measures the trim out of sample. Shared by construction:
the nominal engine, which defines "no trim".

``ionspark study trim-calibration --write-package`` calibrates every grid point
(about 5 minutes on two cores) and writes the package's
``pc_host/data/thermal_trim.json``, which :data:`pc_host.thermal_trim.DEFAULT_TRIM`
loads; ``--out FILE`` writes another file.
"""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np

from ionspark.studies.settings import TRIM_MAP_KPA, TRIM_MAP_RPM

CAL_WATER = (0.25, 0.75)
CAL_BURN = (0.9, 1.1)
CAL_C1 = (0.6, 0.8, 1.25, 1.6)
SLOPE_SPAN_DEG = 4.0
SLOPE_CYCLES = 3000  # the slope is a small difference of two medians: average long
SEED = 7919  # not the study's seeds


def held_cycles(cfg, dist, ppp_ref: float, key: int, cycles: int | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per ok cycle after warm-up, with the loop holding ``ppp_ref``: the
    thermal features (n x 2) and the PPP estimate (n)."""
    from ionspark.studies.efficiency import closed_loop_run, study_engine

    cfg = replace(cfg, controller="scheduled", cycles=cfg.cycles if cycles is None else cycles)
    run = closed_loop_run(cfg, dist.apply(study_engine(cfg)),
                          ppp_ref, key, seeds=np.random.SeedSequence([SEED, key]).spawn(2))
    win = slice(cfg.warmup, None)
    ok = run["ok"][win]
    return np.asarray(run["features"])[win][ok], np.asarray(run["est"])[win][ok]


def collect(cycles: int | None = None, warmup: int = 100, repeats: int = 3,
            slope_cycles: int = SLOPE_CYCLES, rpm: float = 1500.0,
            map_kpa: float = 55.0) -> dict:
    """The calibration runs at one operating point (the slow part): the nominal
    engine's trim point without gains, and per run of each calibration engine its
    optimal-PPP shift ``dy`` and feature-offset level ``dd``. ``cycles`` per run
    defaults to the trim's window: regressing on levels of as many cycles as the
    live observer averages gives the least-squares predictor *for that scatter*
    (gains shrunk as they should be; ``TrimPoint.trim`` shrinks them further
    while fewer cycles are in)."""
    from ionspark.studies.efficiency import Disturbance, StudyConfig, study_engine
    from pc_host.thermal_trim import TrimCalibration, TrimPoint, feature_level
    from plant.engine import mbt

    cycles = TrimCalibration.window if cycles is None else cycles
    cfg = StudyConfig(cycles=cycles, warmup=warmup, rpm=rpm, map_kpa=map_kpa)
    r0 = mbt(study_engine(cfg).deterministic()).ppp_deg
    f_nom, p_nom = held_cycles(cfg, Disturbance(), r0, 0, slope_cycles)
    f_lo, p_lo = held_cycles(cfg, Disturbance(), r0 - SLOPE_SPAN_DEG, 1, slope_cycles)
    f_hi, p_hi = held_cycles(cfg, Disturbance(), r0 + SLOPE_SPAN_DEG, 2, slope_cycles)
    slope = (feature_level(f_hi) - feature_level(f_lo)) / (np.mean(p_hi) - np.mean(p_lo))
    base = TrimPoint(ppp0_deg=float(np.mean(p_nom)), f0=tuple(feature_level(f_nom)),
                     slope_per_deg=tuple(slope), gain_deg=(0.0, 0.0))
    rows, dy, dd, engine = [], [], [], []
    for k, (w, b, c) in enumerate(itertools.product(CAL_WATER, CAL_BURN, CAL_C1)):
        dist = Disturbance(w, b, c)
        best = mbt(dist.apply(study_engine(cfg)).deterministic())
        for rep in range(repeats):
            f, p = held_cycles(cfg, dist, r0, 100 + repeats * k + rep)
            dy.append(best.ppp_deg - r0)
            dd.append(feature_level(base.offset(f, p)))  # as the live observer takes it
            engine.append(k)
            rows.append({"water": w, "burn_scale": b, "c1_scale": c,
                         "mbt_ppp_deg": best.ppp_deg, "offset_level": dd[-1].tolist(),
                         "ppp_est_mean_deg": float(np.mean(p))})
    return {"rpm": rpm, "map_kpa": map_kpa, "base": base, "rows": rows,
            "dy": np.asarray(dy), "dd": np.asarray(dd), "engine": np.asarray(engine),
            "cycles": cycles, "warmup": warmup, "repeats": repeats}


def fit_trim(data: dict) -> dict:
    """The trim point from :func:`collect`'s runs: least squares through the
    origin (the nominal engine gets no trim), the scatter ratio ``noise_cycles``
    from the repeats, and a leave-one-engine-out residual; where that is no
    smaller than the spread of the optimal PPP, zero gains."""
    from pc_host.thermal_trim import TrimPoint

    dy, dd, engine, base = data["dy"], data["dd"], data["engine"], data["base"]
    cycles, repeats = data["cycles"], data["repeats"]
    gain, *_ = np.linalg.lstsq(dd, dy, rcond=None)
    # scatter of b.d between repeats of one engine (noise of a ``cycles`` level)
    # against its spread between engines (signal): r = cycles * noise / signal
    t = dd @ gain
    groups = [t[engine == k] for k in np.unique(engine)]
    noise = float(np.mean([np.var(g, ddof=1) for g in groups])) if repeats > 1 else 0.0
    signal = float(np.var([np.mean(g) for g in groups], ddof=1)) - noise / repeats
    noise_cycles = cycles * noise / signal if signal > 0.0 else 0.0
    loo = []
    for k in np.unique(engine):
        keep = engine != k
        g_k, *_ = np.linalg.lstsq(dd[keep], dy[keep], rcond=None)
        loo.extend(dy[~keep] - dd[~keep] @ g_k)
    loo_sd, spread_sd = float(np.sqrt(np.mean(np.square(loo)))), float(np.std(dy))
    if loo_sd >= spread_sd:
        # the features do not predict an engine they were not fitted on better
        # than no trim at all: no trim at this point
        gain, noise_cycles = np.zeros(2), 0.0
    point = TrimPoint(ppp0_deg=round(base.ppp0_deg, 4), f0=_rounded(base.f0),
                      slope_per_deg=_rounded(base.slope_per_deg), gain_deg=_rounded(gain),
                      noise_cycles=round(noise_cycles, 1))
    return {"rpm": data["rpm"], "map_kpa": data["map_kpa"], "point": point,
            "rows": data["rows"], "residual_sd_deg": float(np.std(dy - t)),
            "loo_residual_sd_deg": loo_sd, "spread_sd_deg": spread_sd, "cycles": cycles,
            "warmup": data["warmup"], "repeats": repeats, "engines": len(groups)}


def calibrate_trim_point(**kwargs) -> dict:
    """The trim point at one operating point, and its data (:func:`collect`'s
    arguments; :func:`fit_trim`'s result)."""
    return fit_trim(collect(**kwargs))


def _rounded(x) -> tuple[float, ...]:
    return tuple(float(f"{v:.5g}") for v in x)


def _calibrate_at(point: tuple[float, float]) -> dict:
    return calibrate_trim_point(rpm=point[0], map_kpa=point[1])


def calibrate_trim_map(rpm=TRIM_MAP_RPM, map_kpa=TRIM_MAP_KPA, jobs: int = 2, progress=None):
    """:func:`calibrate_trim_point` at every speed x load point, on a process pool;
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
                         f"kPa: residual {res['residual_sd_deg']:.2f} (leave one engine out "
                         f"{res['loo_residual_sd_deg']:.2f}) of {res['spread_sd_deg']:.2f} deg, "
                         f"noise {res['point'].noise_cycles:g} cycles")
    points = tuple(tuple(results[j * len(rpm) + i]["point"] for i in range(len(rpm)))
                   for j in range(len(map_kpa)))
    return TrimCalibration(rpm=tuple(rpm), map_kpa=tuple(map_kpa), points=points), results


def calibration_json(cal, results: list[dict]) -> dict:
    """The calibration file's content: the record of :func:`calibrate_trim_map` with how
    each point was calibrated and how well (residual, leave-one-engine-out, spread)."""
    first = results[0]
    n_rpm, n_map = len(cal.rpm), len(cal.map_kpa)

    def per_point(key: str) -> list[list[float]]:
        return [[round(results[j * n_rpm + i][key], 3) for i in range(n_rpm)]
                for j in range(n_map)]

    return {"source": f"ionspark study trim-calibration (saab preset; per point "
                      f"{first['engines']} calibration engines x {first['repeats']} "
                      f"runs of {first['cycles']} cycles after {first['warmup']})",
            "residual_sd_deg": per_point("residual_sd_deg"),
            "loo_residual_sd_deg": per_point("loo_residual_sd_deg"),
            "spread_sd_deg": per_point("spread_sd_deg"),
            **cal.to_json()}

"""How well each PPP estimator follows the true PPP (Publ. 3 Sec. 4-5, Figs. 8 and 10).

The experiment of Publ. 3 Fig. 8 on the simulated engine: at fixed speed and
load the spark advance is stepped from 35 to 4 deg BTDC, a block of cycles at
each (with cycle-to-cycle variation), at several operating points. The
buffers are what the host receives (plant ion-current model, DAQ, the DBC's ADC
scales); the truth is the plant's noise-free PPP of each cycle. Each method
runs through :func:`pc_host.estimate_io.estimate_buffers`, the host's path.

Figures per method (:func:`error_figures`), on the cycles the method calls
``ok``, error = estimate - true:

``bias_deg``, ``rms_deg``     mean and RMS of the per-cycle error;
``rms10_deg``                 RMS of the error of 10-cycle means (consecutive
                              ok cycles of one block, non-overlapping);
``corr``                      correlation of estimate and truth;
``outlier_rate``              share of ok cycles with |error| > 5 deg;
``frac_ok``                   ok cycles / cycles;
``moving_average``            correlation and RMS error of L-cycle moving
                              averages of both (Publ. 3 Fig. 10), L = 1, 3, 6, 9, 12,

each over the cycles whose true PPP is 5-30 deg ATDC (``in_range``) and over
all cycles (``all``). A method can be run on every k-th cycle of each block
(the least-squares fits take milliseconds); its 10-cycle means are then means
of 10 of those cycles.

At the latest sparks (4-7 deg BTDC) about a fifth of the cycles have their
pressure maximum at the compression peak at TDC (the PPP ambiguity of Publ. 7
Sec. 9.1): the plant's truth is then ~0 deg while the ion current follows the
combustion peak near 40 deg. Those cycles dominate the ``all`` figures; the
5-30 deg range leaves them out.

The plant is only needed to make buffers (:func:`simulate_buffers`, an
offline tool); it is imported there, not by this module.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ionspark.studies.settings import DEFAULT_EVERY
from pc_host.estimate_io import THETA_DEG, Buffers, estimate_buffers
from pc_host.estimators import STATUSES, Estimator, get_estimator

PPP_RANGE_DEG = (5.0, 30.0)
OUTLIER_DEG = 5.0
MEAN_LENGTH = 10
AVERAGE_LENGTHS = (1, 3, 6, 9, 12)

Progress = Callable[[str], None]


def simulate_buffers(points: Sequence[tuple[float, float]], spark_advances: Sequence[float],
                     cycles_per_point: int, seed: int = 1, preset: str = "saab",
                     cylinders: int = 1, misfire_every: int = 0,
                     progress: Progress | None = None, ion_sense=None) -> Buffers:
    """Plant buffers: for each (rpm, kPa) of ``points``, ``cycles_per_point``
    cycles at each spark advance in turn, the cylinders firing in turn (cycle
    counter per cylinder). Every ``misfire_every``-th cycle of a cylinder is a
    spark that lights nothing, as the plant node makes one. ``ion_sense``
    (a :class:`plant.ion_sense.IonSenseParams`) gives each cylinder's ion
    channel that offset and drift; None, none. Raises ValueError outside the
    model's range."""
    from dataclasses import replace

    from plant.engine import EngineConfig, check_inputs, run_cycle
    from plant.ion_sense import IonOffsetDrift
    from plant.measurement import adc_scales_from_dbc, measure_cycle

    if cycles_per_point < 1 or cylinders < 1 or misfire_every < 0:
        raise ValueError("cycles per point and cylinders must be >= 1, misfire_every >= 0")
    base = EngineConfig.from_preset(preset)
    rng = np.random.default_rng(seed)
    scales = adc_scales_from_dbc()
    cols: dict[str, list] = {k: [] for k in ("cycle", "sa", "rpm", "map", "cyl", "ppp", "ion")}
    count = [0] * cylinders
    drift_rng = np.random.default_rng([seed, 1])
    drift = [None if ion_sense is None else IonOffsetDrift(ion_sense, drift_rng)
             for _ in range(cylinders)]
    for j, (rpm, map_kpa) in enumerate(points):
        for sa in spark_advances:
            check_inputs(rpm, map_kpa, sa)
        cfg = base.with_operating_point(rpm, map_kpa)
        if progress:
            progress(f"plant: {rpm:g} rpm {map_kpa:g} kPa, SA {spark_advances[0]:g}.."
                     f"{spark_advances[-1]:g} deg, {cycles_per_point} cycles each "
                     f"({j + 1}/{len(points)})")
        for sa in spark_advances:
            for _ in range(cycles_per_point):
                c = len(cols["cycle"]) % cylinders
                misfire = misfire_every > 0 and count[c] % misfire_every == misfire_every - 1
                cyc = run_cycle(cfg, None if misfire else float(sa), rng)
                if misfire:  # the spark fired (spike, ringing), nothing burned
                    cyc = replace(cyc, trace=replace(cyc.trace, ignition_deg=-float(sa)))
                offset = 0.0 if drift[c] is None else drift[c].advance(120.0 / rpm)
                ch = measure_cycle(cyc, rng, scales, burned=not misfire, ion_offset_ua=offset)
                for key, v in (("cycle", count[c]), ("sa", sa), ("rpm", rpm), ("map", map_kpa),
                               ("cyl", c + 1), ("ppp", cyc.result.ppp_deg),
                               ("ion", ch.ion_adc_ua)):
                    cols[key].append(v)
                count[c] += 1
    return Buffers(cycle=np.array(cols["cycle"]), spark_advance_deg=np.array(cols["sa"], float),
                   rpm=np.array(cols["rpm"], float), ion=np.array(cols["ion"]),
                   cylinder=np.array(cols["cyl"]), ppp_true_deg=np.array(cols["ppp"], float),
                   map_kpa=np.array(cols["map"], float))


# --- figures ------------------------------------------------------------------------

def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _corr(x: np.ndarray, y: np.ndarray) -> float:
    if x.size < 3 or np.std(x) == 0.0 or np.std(y) == 0.0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


def moving_average(x: np.ndarray, length: int) -> np.ndarray:
    """Means of ``length`` consecutive values (the full windows only)."""
    if x.size < length:
        return np.empty(0)
    c = np.cumsum(np.r_[0.0, x])
    return (c[length:] - c[:-length]) / length


def error_figures(est: np.ndarray, true: np.ndarray, status: np.ndarray, block: np.ndarray,
                  lengths: Sequence[int] = AVERAGE_LENGTHS) -> dict:
    """The figures of the module docstring for these cycles (in run order)."""
    ok = status == "ok"
    e = est[ok] - true[ok]
    means, ma_est, ma_true = [], {n: [] for n in lengths}, {n: [] for n in lengths}
    for b in np.unique(block[ok]):
        sel = ok & (block == b)
        eb = est[sel] - true[sel]
        m = eb.size // MEAN_LENGTH * MEAN_LENGTH
        means.append(eb[:m].reshape(-1, MEAN_LENGTH).mean(axis=1))
        for n in lengths:
            ma_est[n].append(moving_average(est[sel], n))
            ma_true[n].append(moving_average(true[sel], n))
    means_all = np.concatenate(means) if means else np.empty(0)
    ma = {}
    for n in lengths:
        x = np.concatenate(ma_est[n]) if ma_est[n] else np.empty(0)
        y = np.concatenate(ma_true[n]) if ma_true[n] else np.empty(0)
        ma[str(n)] = {"n": int(x.size), "corr": _corr(x, y), "rms_deg": _rms(x - y)}
    return {
        "cycles": int(status.size), "ok": int(ok.sum()),
        "frac_ok": float(ok.mean()) if status.size else math.nan,
        "status_counts": {s: int(np.sum(status == s)) for s in STATUSES},
        "bias_deg": float(np.mean(e)) if e.size else math.nan,
        "rms_deg": _rms(e), "sd_deg": float(np.std(e)) if e.size else math.nan,
        "rms10_deg": _rms(means_all), "means10": int(means_all.size),
        "corr": _corr(est[ok], true[ok]),
        "outlier_rate": float(np.mean(np.abs(e) > OUTLIER_DEG)) if e.size else math.nan,
        "moving_average": ma,
    }


@dataclass(frozen=True)
class MethodRun:
    """One method on (a subsample of) the buffers: rows estimated, in order.
    :meth:`summary` counts only the rows whose true PPP is known."""

    name: str
    every: int
    rows: np.ndarray
    ppp_deg: np.ndarray
    status: np.ndarray
    seconds: np.ndarray  # (rows, 2): wall and CPU seconds per estimate

    def summary(self, buffers: Buffers, ppp_range: tuple[float, float] = PPP_RANGE_DEG) -> dict:
        true = buffers.ppp_true_deg[self.rows]
        block = buffers.blocks()[self.rows]
        inside = (true >= ppp_range[0]) & (true <= ppp_range[1])
        known = np.isfinite(true)  # a recorded file may lack the truth of some rows
        wall, cpu = self.seconds[:, 0] * 1e6, self.seconds[:, 1] * 1e6
        some = wall.size > 0
        return {
            "every": self.every, "estimates": int(self.rows.size),
            "us_per_estimate": float(np.mean(cpu)) if some else math.nan,
            "us_per_estimate_median": float(np.median(cpu)) if some else math.nan,
            "us_per_estimate_wall": float(np.mean(wall)) if some else math.nan,
            "in_range": error_figures(self.ppp_deg[inside], true[inside], self.status[inside],
                                      block[inside]),
            "all": error_figures(self.ppp_deg[known], true[known], self.status[known],
                                 block[known]),
        }


def subsample(buffers: Buffers, every: int) -> np.ndarray:
    """Rows 0, k, 2k, ... of each block (steady-state point)."""
    block = buffers.blocks()
    rank = np.zeros(len(buffers), dtype=int)
    for b in np.unique(block):
        idx = np.flatnonzero(block == b)
        rank[idx] = np.arange(idx.size)
    return np.flatnonzero(rank % every == 0)


def run_method(buffers: Buffers, method: str | Callable[[], Estimator], every: int = 1,
               name: str | None = None) -> MethodRun:
    """Estimate every ``every``-th row of each block, after one warm-up
    estimate (numba's compiled code loaded) on a throw-away estimator."""
    make = (lambda: get_estimator(method)) if isinstance(method, str) else method
    make().estimate(THETA_DEG, buffers.ion[0], float(buffers.spark_advance_deg[0]),
                    float(buffers.rpm[0]))
    rows = subsample(buffers, every)
    estimates, seconds = estimate_buffers(buffers, make, rows)
    return MethodRun(name or (method if isinstance(method, str) else "custom"), every, rows,
                     np.array([e.ppp_deg for e in estimates], dtype=float),
                     np.array([e.status for e in estimates]), seconds)


def evaluate(buffers: Buffers, methods: Sequence[str], every: dict[str, int] | None = None,
             progress: Progress | None = None) -> tuple[dict, dict[str, MethodRun]]:
    """``{"methods": {name: summary}}`` and the runs (for the plots)."""
    every = DEFAULT_EVERY if every is None else every
    runs: dict[str, MethodRun] = {}
    for name in methods:
        k = every.get(name, 1)
        if progress:
            rows = len(subsample(buffers, k)) if k > 1 else len(buffers)
            note = f" (every {ordinal(k)} cycle of each point)" if k > 1 else ""
            progress(f"{name}: {rows} estimates{note}")
        runs[name] = run_method(buffers, name, k)
    return {"methods": {n: r.summary(buffers) for n, r in runs.items()}}, runs


def ordinal(k: int) -> str:
    return f"{k}{'th' if 10 <= k % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(k % 10, 'th')}"


# --- plots (Publ. 3 Figs. 8 and 10) ---------------------------------------------------

def _points(buffers: Buffers) -> tuple[np.ndarray, list[str]]:
    """Index of each row's operating point and the labels."""
    load = buffers.map_kpa if buffers.map_kpa is not None else np.zeros(len(buffers))
    pairs = list(dict.fromkeys(zip(buffers.rpm.tolist(), load.tolist(), strict=True)))
    index = {p: j for j, p in enumerate(pairs)}
    which = np.array([index[p] for p in zip(buffers.rpm.tolist(), load.tolist(), strict=True)])
    return which, [f"{r:g} rpm, {m:g} kPa" for r, m in pairs]


def _save(fig, path: Path) -> Path:
    from ionspark.results.figure_io import save_figure

    return save_figure(fig, path, dpi=80)


def _unity(ax, lo: float, hi: float) -> None:
    ax.plot([lo, hi], [lo, hi], "k-", lw=1.0)
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)


def plot_figures(outdir: str | Path, buffers: Buffers, runs: dict[str, MethodRun],
                 summaries: dict[str, dict], detail: str = "kullback") -> list[Path]:
    """estimator_scatter.png (Fig. 8, per method), estimator_moving_average.png
    (Fig. 10 for ``detail``: moving averages of 3, 6, 9, 12 cycles) and
    estimator_averaging.png (correlation and RMS error against the averaging
    length, every method). Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    which, labels = _points(buffers)
    block = buffers.blocks()
    true_all = buffers.ppp_true_deg
    lo, hi = -5.0, max(45.0, float(np.ceil(np.nanpercentile(true_all, 99.5) / 5.0) * 5.0))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    paths = []

    n = len(runs)
    ncol = min(n, 2)
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.0 * ncol, 4.8 * nrow), squeeze=False)
    for ax, (name, run) in zip(axes.flat, runs.items(), strict=False):
        ok = run.status == "ok"
        for j, label in enumerate(labels):
            sel = ok & (which[run.rows] == j)
            ax.plot(true_all[run.rows][sel], run.ppp_deg[sel], ".", ms=3, alpha=0.5,
                    color=colors[j % len(colors)], label=label)
        _unity(ax, lo, hi)
        for edge in PPP_RANGE_DEG:
            ax.axvline(edge, color="0.6", ls=":", lw=1.0)
        f = summaries[name]["in_range"]
        sub = f", every {ordinal(run.every)} cycle" if run.every > 1 else ""
        ax.set_title(f"{name}: bias {f['bias_deg']:+.2f}, RMS {f['rms_deg']:.2f} deg, "
                     f"r {f['corr']:.2f}\n{100 * f['frac_ok']:.0f} % ok (true PPP 5-30 deg)"
                     f"{sub}", fontsize=9)
        ax.set_xlabel("true PPP [deg ATDC]")
        ax.set_ylabel("estimated PPP [deg ATDC]")
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=8, loc="upper left", markerscale=3)
    fig.suptitle("PPP from the ion current against the true PPP, one point per ok cycle, "
                 "SA 35-4 deg BTDC (Publ. 3 Fig. 8)", fontsize=10)
    paths.append(_save(fig, outdir / "estimator_scatter.png"))

    if detail in runs:
        run = runs[detail]
        true = true_all[run.rows]
        ok = (run.status == "ok") & (true >= PPP_RANGE_DEG[0]) & (true <= PPP_RANGE_DEG[1])
        fig, axes = plt.subplots(2, 2, figsize=(9.0, 9.0))
        for ax, length in zip(axes.flat, (3, 6, 9, 12), strict=True):
            for j, label in enumerate(labels):
                xs, ys = [], []
                for b in np.unique(block[run.rows][ok]):
                    sel = ok & (block[run.rows] == b) & (which[run.rows] == j)
                    xs.append(moving_average(true[sel], length))
                    ys.append(moving_average(run.ppp_deg[sel], length))
                ax.plot(np.concatenate(xs), np.concatenate(ys), ".", ms=3, alpha=0.5,
                        color=colors[j % len(colors)], label=label)
            _unity(ax, lo, hi)
            f = summaries[detail]["in_range"]["moving_average"].get(str(length))
            stats = f", r {f['corr']:.3f}, RMS {f['rms_deg']:.2f} deg" if f else ""
            ax.set_title(f"moving average of {length} cycles{stats}", fontsize=9)
            ax.set_xlabel("true PPP, moving average [deg ATDC]")
            ax.set_ylabel("estimate, moving average [deg ATDC]")
        axes.flat[0].legend(fontsize=8, loc="upper left", markerscale=3)
        fig.suptitle(f"{detail}: moving averages of the true and the estimated PPP over the "
                     "ok cycles of each point\nwhose true PPP is 5-30 deg ATDC "
                     "(Publ. 3 Fig. 10)", fontsize=10)
        paths.append(_save(fig, outdir / "estimator_moving_average.png"))

    fig, (ax_r, ax_e) = plt.subplots(1, 2, figsize=(10.0, 4.0))
    for name, s in summaries.items():
        ma = s["in_range"]["moving_average"]
        lengths = [int(k) for k in ma]
        ax_r.plot(lengths, [ma[k]["corr"] for k in ma], "o-", label=name)
        ax_e.plot(lengths, [ma[k]["rms_deg"] for k in ma], "o-", label=name)
    ax_r.set_ylabel("correlation, estimate vs true")
    ax_e.set_ylabel("RMS error of the moving average [deg]")
    for ax in (ax_r, ax_e):
        ax.set_xlabel("averaging length [cycles]")
        ax.set_xticks(AVERAGE_LENGTHS)
        ax.grid(alpha=0.3)
    ax_e.set_ylim(bottom=0.0)
    ax_r.legend(fontsize=8)
    fig.suptitle("Moving averages of the PPP estimate, true PPP 5-30 deg ATDC "
                 "(Publ. 3 Sec. 5.1)", fontsize=10)
    paths.append(_save(fig, outdir / "estimator_averaging.png"))
    return paths

"""``ionspark study efficiency``: what the closed loop is worth in work.

Under disturbances the ECU's map cannot see (humidity / water injection, a
faster or slower burn, more or less heat transfer, Publ. 7 Sec. 5 and Table 4),
the mean closed-cycle work (IVC to EVO, ``work_j``, what ``plant.engine.mbt``
maximises and what Publ. 7 Sec. 6.5 compares) of

* the closed loop: the real ECU and host nodes (``ecu.node.EcuNode``,
  ``pc_host.node.HostNode``: E2E, codecs, Kullback estimator, the chosen
  controller, clamps and rate limit) fed frame by frame in lockstep by a
  plant stand-in that simulates each cycle through ``plant.engine`` and
  ``plant.measurement``, without threads or a bus;
* the open loop: the ECU's base map (``ecu.logic.SparkLogic`` with the loop
  off) at the speed and manifold pressure the ECU sees;
* MBT: the spark of ``plant.engine.mbt`` on the same disturbed engine,

all three with cycle-to-cycle variation and the *same* burn-angle draws
(common random numbers: burn angles and the ion/sensor chain draw from
separate generators), so the losses are paired differences. The pumping loop
does not depend on the spark: on net indicated work the percentages are
W_closed / W_net (about 1.13) times larger.

The reference is the PPP at MBT of the nominal engine at 1500 rpm, 55 kPa
(``plant.engine.mbt`` without disturbance or cycle-to-cycle variation: 16.1
deg ATDC), the thesis's operating point and choice (Publ. 5 Sec. 6.4: 16-17
deg, "close to MBT"). The optimum is then exact for every disturbance the
loop sees in the PPP (humidity, burn rate). At another ``--rpm`` the same
reference is commanded: the ``mapped`` controller moves it over speed and
load (:mod:`pc_host.reference_map`), the others hold it. A heat-transfer
change moves the optimal PPP itself (Publ. 7 Table 4), which no loop on a
fixed PPP reference follows; the ``adaptive`` controller trims its reference
by the heat loss it reads from the thermal ion current
(:mod:`pc_host.thermal_trim`).

``--ppp-ref calibrated`` picks the reference the way the thesis picks its
14 deg (Publ. 7 Sec. 6.5, Fig. 30: the best trade-off over the disturbances
expected), as a computation: :func:`calibrate_reference` sweeps the spark on
the deterministic engine of every grid point, and a bounded scalar
minimisation finds the PPP whose grid-mean loss against MBT is least.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, replace

import numpy as np

from ionspark.studies.settings import Disturbance, StudyConfig


# ------------------------------------------------------------------ the loop
class OfflineLoop:
    """The ECU and host nodes of the live loop, driven frame by frame.

    ``step(cylinder, cycle, simulate)`` plays one combustion in lockstep order:
    ``EngineState`` -> ECU -> ``EcuSpark`` -> ``simulate(spark)`` -> ``IonBuffer``
    segments -> host -> ``HostCorrection`` -> ECU. Every frame goes to both
    nodes, as on the bus; the stand-in decodes what a plant hears.
    """

    def __init__(self, controller: str, gain: float, ppp_ref_deg: float,
                 closed_loop: bool = True):
        from dbc import Checker, Encoder
        from ecu.config import EcuConfig
        from ecu.node import EcuNode
        from pc_host.node import HostConfig, HostNode

        self.ecu = EcuNode(EcuConfig(closed_loop=closed_loop), "lockstep")
        self.host = HostNode(HostConfig(controller=controller, gain=gain,
                                        ppp_ref_deg=ppp_ref_deg))
        self.rx = Checker("Plant")
        self.enc = Encoder()
        self.now = 0.0
        self.heard: dict[str, dict] = {}
        for node in (self.ecu, self.host):
            self._route(list(node.start(self.now)), node)

    def _route(self, frames: list, sender) -> None:
        queue = [(m, sender) for m in frames]
        while queue:
            msg, src = queue.pop(0)
            rx = self.rx.check(msg)
            if rx is not None and rx.ok:
                self.heard[rx.name] = rx.signals
            for node in (self.ecu, self.host):
                if node is not src:
                    queue += [(m, node) for m in node.on_frame(msg, self.now)]

    def baseline_ua(self, cylinder: int) -> float:
        """The ion-sense offset the host's estimator of ``cylinder`` takes off."""
        estimator = self.host.estimators.get(cylinder)
        return estimator.baseline_ua if estimator is not None else 0.0

    def step(self, cylinder: int, cycle: int, rpm: float, map_kpa: float, water: float,
             simulate: Callable[[float], np.ndarray]) -> tuple[float, float, str]:
        """One combustion; returns (spark applied, host's PPP estimate, status)."""
        from dbc import segment_buffer

        self.now += 1e-3
        self.heard.clear()
        self._route([self.enc.encode("EngineState", {
            "Cylinder": cylinder, "Cycle": cycle, "EngineSpeed": rpm,
            "ManifoldPressure": map_kpa, "WaterInjection": 100.0 * water})], None)
        spark = self.heard.get("EcuSpark")
        if spark is None:
            raise RuntimeError(f"the ECU did not fire cylinder {cylinder} cycle {cycle}")
        sa = float(spark["SparkAdvance"])
        self._route(segment_buffer("ion", cylinder, cycle, simulate(sa), counter=cycle), None)
        ans = self.heard.get("HostCorrection")
        if ans is None:
            raise RuntimeError(f"the host did not answer cylinder {cylinder} cycle {cycle}")
        return sa, float(ans["PppEstimate"]), str(ans["EstimateStatus"])


# ------------------------------------------------------------------ one condition
def study_engine(cfg: StudyConfig):
    from plant.engine import EngineConfig

    return EngineConfig.from_preset(cfg.preset).with_operating_point(cfg.rpm, cfg.map_kpa)



def nominal_mbt(cfg: StudyConfig, anchor: bool = False):
    """MBT of the undisturbed engine at the study's operating point, or at the
    reference's anchor point (1500 rpm, 55 kPa)."""
    from pc_host.reference_map import ANCHOR_MAP_KPA, ANCHOR_RPM
    from plant.engine import mbt

    if anchor:
        cfg = replace(cfg, rpm=ANCHOR_RPM, map_kpa=ANCHOR_MAP_KPA)
    return mbt(study_engine(cfg).deterministic())


def _seeds(cfg: StudyConfig, row: int) -> list[np.random.SeedSequence]:
    """Burn-angle and ion/sensor seeds of grid row ``row``."""
    return np.random.SeedSequence([cfg.seed, row]).spawn(2)


def closed_loop_run(cfg: StudyConfig, engine, ppp_ref: float, row: int,
                    seeds: list[np.random.SeedSequence] | None = None) -> dict:
    """Per-cycle spark, work, PPP, estimate and thermal ion features
    (:class:`pc_host.thermal_trim.ThermalWindows` on the buffer the host
    gets) of the closed loop on ``engine``; ``seeds`` (burn, ion) replace
    grid row ``row``'s."""
    from pc_host.thermal_trim import ThermalWindows
    from plant.engine import run_cycle
    from plant.ion_sense import IonOffsetDrift, IonSenseParams
    from plant.measurement import DAQ_THETA_DEG, measure_cycle

    burn_seed, ion_seed = _seeds(cfg, row) if seeds is None else seeds
    burn_rng, ion_rng = np.random.default_rng(burn_seed), np.random.default_rng(ion_seed)
    # the ion-sense circuit's offset and drift, as the plant node gives it
    # (from the ion seed's state, which reading does not advance: a second run
    # on the same seeds gets the same offsets, as common random numbers need)
    drift = IonOffsetDrift(IonSenseParams(),
                           np.random.default_rng([*ion_seed.generate_state(4).tolist(), 1]))
    loop = OfflineLoop(cfg.controller, cfg.gain, ppp_ref)
    env = engine.environment
    map_seen = cfg.map_kpa * (1.0 + env.water_map_rise * env.water)  # as the plant reports
    out = {"sa": [], "work": [], "ppp": [], "est": [], "ok": [], "features": []}
    windows = ThermalWindows.on(DAQ_THETA_DEG)

    def simulate(sa: float) -> np.ndarray:
        c = run_cycle(engine, sa, burn_rng)
        out["work"].append(c.result.work_j)
        out["ppp"].append(c.result.ppp_deg)
        m = measure_cycle(c, ion_rng, ion_offset_ua=drift.advance(120.0 / cfg.rpm))
        out["features"].append(m.ion_adc_ua)  # read after the host saw it (its baseline)
        return m.ion_counts

    for k in range(cfg.warmup + cfg.cycles):
        sa, est, status = loop.step(1, k, cfg.rpm, map_seen, env.water, simulate)
        out["features"][-1] = windows.features(out["features"][-1], loop.baseline_ua(1))
        out["sa"].append(sa)
        out["est"].append(est)
        out["ok"].append(status == "ok")
    return {key: np.asarray(v) for key, v in out.items()}


def fixed_spark_works(cfg: StudyConfig, engine, sa: float, row: int) -> np.ndarray:
    """Work per cycle at a fixed spark, with the closed loop's burn-angle draws."""
    from plant.engine import run_cycle

    rng = np.random.default_rng(_seeds(cfg, row)[0])
    return np.array([run_cycle(engine, sa, rng).result.work_j
                     for _ in range(cfg.warmup + cfg.cycles)])


def open_loop_spark(cfg: StudyConfig, engine) -> float:
    """What the ECU fires with its loop off: the base map at the MAP it sees."""
    from ecu.base_map import BaseMap
    from ecu.config import EcuConfig
    from ecu.logic import SparkLogic

    env = engine.environment
    logic = SparkLogic(EcuConfig(closed_loop=False), BaseMap.load(""))
    map_seen = cfg.map_kpa * (1.0 + env.water_map_rise * env.water)
    return logic.decide(1, 0, cfg.rpm, map_seen).spark_advance_deg


def loss_pct(work: np.ndarray, work_mbt: np.ndarray) -> float:
    """Loss of mean work against MBT in per cent (paired: same cycles)."""
    return 100.0 * (1.0 - float(np.mean(work)) / float(np.mean(work_mbt)))


def paired_se_pct(work: np.ndarray, work_mbt: np.ndarray, batches: int = 10) -> float:
    """Standard error of :func:`loss_pct` by batch means (the loop's spark is
    correlated from cycle to cycle)."""
    d = (np.asarray(work_mbt) - np.asarray(work)) / float(np.mean(work_mbt))
    n = len(d) // batches * batches
    if n < batches * 2:
        return math.nan
    means = d[:n].reshape(batches, -1).mean(axis=1)
    return 100.0 * float(np.std(means, ddof=1) / math.sqrt(batches))


def study_row(cfg: StudyConfig, dist: Disturbance, ppp_ref: float, row: int) -> dict:
    from plant.engine import mbt

    engine = dist.apply(study_engine(cfg))
    best = mbt(engine.deterministic())
    loop = closed_loop_run(cfg, engine, ppp_ref, row)
    w_mbt = fixed_spark_works(cfg, engine, best.spark_advance_deg, row)
    sa_open = open_loop_spark(cfg, engine)
    w_open = fixed_spark_works(cfg, engine, sa_open, row)
    win = slice(cfg.warmup, None)
    w_cl, w_mbt, w_open = loop["work"][win], w_mbt[win], w_open[win]
    return {
        **asdict(dist),
        "mbt_sa_deg": best.spark_advance_deg,
        "mbt_ppp_deg": best.ppp_deg,
        "open_loop_sa_deg": sa_open,
        "closed_loop_sa_mean_deg": float(np.mean(loop["sa"][win])),
        "closed_loop_sa_std_deg": float(np.std(loop["sa"][win])),
        "closed_loop_ppp_mean_deg": float(np.mean(loop["ppp"][win])),
        "work_mbt_j": float(np.mean(w_mbt)),
        "work_closed_loop_j": float(np.mean(w_cl)),
        "work_open_loop_j": float(np.mean(w_open)),
        "closed_loop_loss_pct": loss_pct(w_cl, w_mbt),
        "closed_loop_loss_se_pct": paired_se_pct(w_cl, w_mbt),
        "open_loop_loss_pct": loss_pct(w_open, w_mbt),
    }


CALIBRATION_SPAN_DEG = (-12.0, 20.0)  # spark swept around each MBT, 1 deg apart
MIN_PPP_GAIN = 0.25  # deg PPP per deg spark below which a PPP is not held (see loss_curves)


def loss_curves(cfg: StudyConfig) -> list[dict]:
    """Per grid point, on the deterministic engine (no cycle-to-cycle
    variation): PPP and work over a spark sweep around MBT, MBT's work, and
    the work where the loop ends when the reference cannot be reached.

    Only the branch where more advance gives an earlier PPP by at least
    ``MIN_PPP_GAIN`` deg per deg is kept: with a slow burn the PPP has a
    minimum (Publ. 7 Fig. 35), and a reference below it sends an integrating
    loop up to the ECU's correction clamp (more advance only makes the PPP
    later), which is the ``work_clamp`` charged for it. Near the minimum the
    gain is too small for the loop to hold a PPP against the cycle-to-cycle
    variation (the scatter of the PPP, ~2.6 deg, moves the spark 1/gain times
    as much), so the branch ends there too."""
    from ecu.config import EcuConfig
    from plant.engine import MBT_STEP_DEG, mbt, run_cycle, sweep

    ecu = EcuConfig()
    curves = []
    for dist in cfg.grid():
        engine = dist.apply(study_engine(cfg)).deterministic()
        best = mbt(engine)
        lo, hi = CALIBRATION_SPAN_DEG
        res = sweep(engine, best.spark_advance_deg + np.arange(lo, hi + 0.5, 1.0))
        ppp = np.array([r.ppp_deg for r in res])
        falling = np.flatnonzero(-np.diff(ppp) < MIN_PPP_GAIN)
        end = int(falling[0]) + 1 if falling.size else ppp.size
        clamp_sa = min(open_loop_spark(cfg, engine) + ecu.correction_max_deg, ecu.spark_max_deg)
        curves.append({"ppp": ppp[:end], "work": np.array([r.work_j for r in res[:end]]),
                       "work_mbt": best.work_j, "mbt_ppp_deg": best.ppp_deg,
                       "reachable_below": end < ppp.size,
                       "work_clamp": run_cycle(engine, clamp_sa,
                                               step_deg=MBT_STEP_DEG).result.work_j})
    return curves


def loss_at_reference(curve: dict, ppp_ref: float) -> float:
    """Loss in per cent of holding the PPP at ``ppp_ref`` on one curve (the work
    as a cubic spline of the PPP on the falling branch; below the branch's
    minimum, the loss at the correction clamp)."""
    from scipy.interpolate import CubicSpline

    ppp = curve["ppp"]
    if ppp_ref < ppp[-1] and curve["reachable_below"]:
        return 100.0 * (1.0 - curve["work_clamp"] / curve["work_mbt"])
    w = CubicSpline(ppp[::-1], curve["work"][::-1])(ppp_ref)
    return 100.0 * (1.0 - float(w) / curve["work_mbt"])


def calibrate_reference(cfg: StudyConfig, curves: list[dict] | None = None) -> dict:
    """The constant PPP reference that minimises the grid-mean loss against MBT
    on the deterministic engine (Publ. 7 Sec. 6.5: the thesis's 14 deg is
    this trade-off read off Figs. 21 and 30), by a bounded scalar minimisation
    over the PPP range every grid point's sweep covers; with the grid-mean
    loss of the nominal reference (the nominal engine's MBT PPP) beside it."""
    from scipy.optimize import minimize_scalar

    curves = loss_curves(cfg) if curves is None else curves
    # inside every sweep (a branch that ends in a minimum has no lower limit)
    lo = max([float(c["ppp"][-1]) for c in curves if not c["reachable_below"]] or [0.0])
    hi = min(float(c["ppp"][0]) for c in curves)

    def mean_loss(ref: float) -> float:
        return float(np.mean([loss_at_reference(c, ref) for c in curves]))

    opt = minimize_scalar(mean_loss, bounds=(lo, hi), method="bounded",
                          options={"xatol": 0.01})
    nominal = nominal_mbt(cfg, anchor=True).ppp_deg
    return {"ppp_ref_deg": float(opt.x), "expected_loss_pct": float(opt.fun),
            "nominal_ppp_ref_deg": nominal, "nominal_expected_loss_pct": mean_loss(nominal),
            "mbt_ppp_deg": [c["mbt_ppp_deg"] for c in curves],
            "loss_pct": {"calibrated": [loss_at_reference(c, float(opt.x)) for c in curves],
                         "nominal": [loss_at_reference(c, nominal) for c in curves]},
            "method": "deterministic engine per grid point, spark swept -12..+20 deg "
                      "around MBT, work as a cubic spline of PPP on the branch where "
                      f"the PPP falls by >= {MIN_PPP_GAIN} deg per deg of advance "
                      "(below it: the loss at the correction clamp), bounded "
                      "minimisation of the grid-mean loss over the reference"}


def efficiency(cfg: StudyConfig, progress: Callable[[str], None] | None = None) -> dict:
    """The study over ``cfg.grid()``: per-disturbance rows and their means."""
    nominal = nominal_mbt(cfg)
    calibration = None
    if cfg.ppp_ref_deg is None:
        ref = nominal_mbt(cfg, anchor=True).ppp_deg
        reference = ("PPP at MBT of the nominal engine at 1500 rpm, 55 kPa "
                     "(plant.engine.mbt, no disturbance, no cycle-to-cycle variation)")
    elif cfg.ppp_ref_deg == "calibrated":
        calibration = calibrate_reference(cfg)
        ref = calibration["ppp_ref_deg"]
        reference = ("calibrated: least grid-mean loss on the deterministic engine "
                     "(Publ. 7 Sec. 6.5)")
    else:
        ref, reference = float(cfg.ppp_ref_deg), "given (--ppp-ref)"
    rows = []
    grid = cfg.grid()
    for i, dist in enumerate(grid):
        t0 = time.monotonic()
        rows.append(study_row(cfg, dist, ref, i))
        if progress:
            r = rows[-1]
            progress(f"  {i + 1}/{len(grid)} water {dist.water:g} burn x{dist.burn_scale:g} "
                     f"C1 x{dist.c1_scale:g}: closed {r['closed_loop_loss_pct']:.3f} %, "
                     f"open {r['open_loop_loss_pct']:.3f} % ({time.monotonic() - t0:.1f} s)")
    closed = [r["closed_loop_loss_pct"] for r in rows]
    opened = [r["open_loop_loss_pct"] for r in rows]
    return {
        "controller": cfg.controller,
        "gain": cfg.gain,
        "ppp_ref_deg": ref,
        "reference": reference,
        "reference_calibration": calibration,
        "nominal_mbt_sa_deg": nominal.spark_advance_deg,
        "rpm": cfg.rpm,
        "map_kpa": cfg.map_kpa,
        "preset": cfg.preset,
        "cycles": cfg.cycles,
        "warmup": cfg.warmup,
        "seed": cfg.seed,
        "work": "closed-cycle work IVC->EVO per cylinder-cycle (plant work_j)",
        "closed_loop_loss_pct": float(np.mean(closed)),
        "open_loop_loss_pct": float(np.mean(opened)),
        "closed_loop_loss_max_pct": float(np.max(closed)),
        "open_loop_loss_max_pct": float(np.max(opened)),
        "means_by": means_by(rows),
        "rows": rows,
    }


def means_by(rows: list[dict]) -> dict:
    """Mean losses per level of each disturbance factor (the others averaged)."""
    out: dict = {}
    for factor in ("water", "burn_scale", "c1_scale"):
        out[factor] = {}
        for level in sorted({r[factor] for r in rows}):
            sel = [r for r in rows if r[factor] == level]
            out[factor][f"{level:g}"] = {
                key: float(np.mean([r[key] for r in sel]))
                for key in ("closed_loop_loss_pct", "open_loop_loss_pct")}
    return out


def check_config(cfg: StudyConfig) -> None:
    """Raise ``ValueError`` naming the first setting of ``cfg`` the study cannot run."""
    from pc_host.controller import CONTROLLERS, get_controller
    from plant.engine import check_inputs

    if cfg.controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {cfg.controller!r} "
                         f"(known: {', '.join(sorted(CONTROLLERS))})")
    get_controller(cfg.controller, cfg.gain)
    check_inputs(cfg.rpm, cfg.map_kpa, None)
    if cfg.cycles < 20 or cfg.warmup < 0:
        raise ValueError("cycles must be at least 20 and warmup not negative")
    if not all(0.0 <= w <= 1.0 for w in cfg.water):
        raise ValueError("water levels must be within 0..1")
    if not all(0.5 <= b <= 2.0 for b in cfg.burn_scale):
        raise ValueError("burn_scale factors must be within 0.5..2")
    if not all(0.1 <= c <= 5.0 for c in cfg.c1_scale):
        raise ValueError("c1_scale factors must be within 0.1..5")
    ref = cfg.ppp_ref_deg
    if isinstance(ref, str) and ref != "calibrated":
        raise ValueError(f"ppp_ref_deg must be deg ATDC or 'calibrated', not {ref!r}")
    if (isinstance(ref, (int, float)) and not isinstance(ref, bool)
            and not 0.0 <= ref <= 40.0):  # NaN fails too
        raise ValueError("ppp_ref_deg must be within 0..40 deg ATDC")

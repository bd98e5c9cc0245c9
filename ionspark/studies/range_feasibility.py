"""What the physics allows at one operating point of ``ionspark study range``.

Each rule is decided from the deterministic engine (``plant.engine.mbt`` on
the nominal engine without cycle-to-cycle variation), the plant's ion model
and the host's window, never from the closed-loop result, so that a point
that misses its goals without a rule against it shows up as a defect:

* ``ringing``: the host zeroes the ion current up to the end of the ignition
  phase, theta_end = theta_st + 8 deg * n / 1500 rpm (Publ. 2 Sec. 2.2 eq. 1,
  :func:`pc_host.window.ignition_window_end_deg`) plus its one-sample margin.
  At MBT spark and high speed that end moves up the rise of the post-flame
  hump (which follows the pressure, Publ. 1 eq. 1, centred near the PPP). The
  estimator places the PPP at the vertex of a log-parabola through the hump's
  top, the samples above ``vertex_frac`` (75 %) of its peak
  (:mod:`pc_host.kullback`), and takes a lone mode for a post flame only when
  it rises after the window. The parabola needs samples on both sides of the
  peak: when the window ends less than ``PEAK_MARGIN_DEG`` (two DAQ samples)
  before the peak, the rising side is gone and what is left is the falling
  flank, whose location is biased late and which cannot be told from a flame
  front's decay. No estimate of the PPP the loop can hold is left, so every
  goal is out of reach. (The angle where the rise passes ``vertex_frac`` is
  reported beside it: between the two, fewer cycles show enough of the top.)
* ``post_flame``: a weak or missing post-flame hump (Publ. 1 Sec. 5: "no
  visible peak" in some cycles, more at low load) has the probability
  :func:`plant.ion.postflame_weak_probability` of the cycle's peak pressure.
  Such a cycle gives the Kullback estimator no post-flame mode, so the share
  of usable estimates is at most 1 - p_weak; when that ceiling is below the
  ``ok`` goal the goal is out of reach (the other goals are not: the loop
  holds its correction through unusable cycles).
* ``clamp``: the ECU's correction is clamped (``EcuConfig.correction_*``) and
  its spark limited (``spark_*``), whatever the host sends. When the MBT spark
  is outside base map + detune + the correction range, the loop ends at the
  clamp: the PPP error goal is out of reach, and every other figure is that of
  another spark than the point's (later spark, lower peak pressure, more weak
  post flames), so no goal is judged there.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ionspark.studies.range_goals import GOAL_NAMES, OK_SHARE_MIN

#: the rules' letters in the table and the heat map
PEAK_MARGIN_DEG = 2.0  # samples of the rising side the vertex fit needs (1 deg apart)
RULE_LETTER = {"ringing": "R", "post_flame": "P", "clamp": "C"}


class FeasibilityError(ValueError):
    """The physics of a point could not be evaluated (one-line message)."""


@dataclass(frozen=True)
class PointPhysics:
    """The deterministic facts of one operating point at its MBT spark."""

    rpm: float
    map_kpa: float
    mbt_sa_deg: float  # deg BTDC
    mbt_ppp_deg: float  # deg ATDC: the study's reference
    pmax_bar: float
    postflame_weak_probability: float
    window_end_deg: float  # deg ATDC, the host's window (eq. 1 + margin) at MBT spark
    postflame_peak_deg: float  # deg ATDC, the deterministic post-flame hump's maximum
    postflame_top_rise_deg: float  # deg ATDC, where its rise passes vertex_frac of the peak
    base_spark_deg: float  # the ECU's detuned base map at this point, deg BTDC
    spark_reach_deg: tuple[float, float]  # the sparks the loop can command, deg BTDC


def nominal_engine(rpm: float, map_kpa: float, preset: str = "saab"):
    """The plant's engine at (rpm, MAP) without cycle-to-cycle variation."""
    from plant.engine import EngineConfig

    return EngineConfig.from_preset(preset).with_operating_point(rpm, map_kpa).deterministic()


def postflame_rise(engine, spark_advance_deg: float) -> tuple[float, float]:
    """(peak angle, angle where its rising side passes ``vertex_frac`` of the
    peak) of the post-flame hump of the deterministic cycle at
    ``spark_advance_deg``, on the solver's fine grid."""
    from pc_host.kullback import CORR_PARAMS
    from plant.engine import MBT_STEP_DEG, run_cycle
    from plant.ion import deterministic_shape, ion_components_ua

    cycle = run_cycle(engine, spark_advance_deg, step_deg=MBT_STEP_DEG)
    tr = cycle.trace
    parts = ion_components_ua(tr.theta_deg, tr.pressure_pa, tr.temperature_k, tr.gamma,
                              -spark_advance_deg, engine.operating_point.rpm,
                              cycle.result.dtd_deg, deterministic_shape())
    hump = np.asarray(parts.post_flame, float)
    if not np.isfinite(hump).all() or hump.max() <= 0.0:
        raise FeasibilityError(f"no post-flame hump at {engine.operating_point.rpm:g} rpm, "
                               f"{engine.operating_point.map_kpa:g} kPa")
    k = int(np.argmax(hump))
    level = CORR_PARAMS["vertex_frac"] * hump[k]
    below = np.flatnonzero(hump[:k] < level)
    j = int(below[-1]) if below.size else 0
    theta = tr.theta_deg
    # linear interpolation between the last sample below the level and the next
    y0, y1 = hump[j], hump[j + 1]
    rise = theta[j] + (level - y0) / (y1 - y0) * (theta[j + 1] - theta[j]) \
        if y1 > y0 else theta[j]
    return float(theta[k]), float(rise)


def point_physics(rpm: float, map_kpa: float, base_offset_deg: float,
                  preset: str = "saab") -> PointPhysics:
    """MBT, peak pressure, post-flame hump and window of one point (deterministic)."""
    from ecu.base_map import BaseMap
    from ecu.config import EcuConfig
    from pc_host.window import DEFAULT_EXTRA_DEG, ignition_window_end_deg
    from plant.engine import ModelRangeError, mbt
    from plant.ion import postflame_weak_probability

    engine = nominal_engine(rpm, map_kpa, preset)
    try:
        best = mbt(engine)
        peak, rise = postflame_rise(engine, best.spark_advance_deg)
    except ModelRangeError as exc:
        raise FeasibilityError(f"{rpm:g} rpm, {map_kpa:g} kPa: {exc}") from None
    ecu = EcuConfig()
    base = BaseMap.load(ecu.base_map).lookup(rpm, map_kpa) + base_offset_deg
    reach = (max(base + ecu.correction_min_deg, ecu.spark_min_deg),
             min(base + ecu.correction_max_deg, ecu.spark_max_deg))
    return PointPhysics(
        rpm=rpm, map_kpa=map_kpa, mbt_sa_deg=best.spark_advance_deg,
        mbt_ppp_deg=best.ppp_deg, pmax_bar=best.pmax_bar,
        postflame_weak_probability=postflame_weak_probability(best.pmax_bar * 1e5),
        window_end_deg=ignition_window_end_deg(best.spark_advance_deg, rpm) + DEFAULT_EXTRA_DEG,
        postflame_peak_deg=peak, postflame_top_rise_deg=rise,
        base_spark_deg=base, spark_reach_deg=reach)


def feasibility(phys: PointPhysics) -> dict:
    """The rules of this module at one point: ``feasible`` (no rule against any
    goal), ``reasons`` (rule, goals it rules out, why in one sentence) and the
    physics they were decided on."""
    reasons = []
    if phys.window_end_deg > phys.postflame_peak_deg - PEAK_MARGIN_DEG:
        reasons.append({
            "rule": "ringing", "goals": list(GOAL_NAMES),
            "why": (f"the ignition-ringing window ends at {phys.window_end_deg:.1f} deg ATDC "
                    f"(spark {-phys.mbt_sa_deg:.1f} + 8 deg x {phys.rpm:g}/1500 + 1), less than "
                    f"{PEAK_MARGIN_DEG:g} deg before the post-flame peak at "
                    f"{phys.postflame_peak_deg:.1f} deg (MBT PPP {phys.mbt_ppp_deg:.1f}): the "
                    "rising side of the hump, which locates the PPP, is cut")})
    ceiling = 1.0 - phys.postflame_weak_probability
    if ceiling < OK_SHARE_MIN:
        reasons.append({
            "rule": "post_flame", "goals": ["ok_share"],
            "why": (f"peak pressure {phys.pmax_bar:.1f} bar: the post-flame hump is weak or "
                    f"missing in {100 * phys.postflame_weak_probability:.0f} % of cycles, so "
                    f"at most {100 * ceiling:.0f} % of the estimates can be ok")})
    lo, hi = phys.spark_reach_deg
    if not lo <= phys.mbt_sa_deg <= hi:
        reasons.append({
            "rule": "clamp", "goals": list(GOAL_NAMES),
            "why": (f"MBT spark {phys.mbt_sa_deg:.1f} deg BTDC is outside what the ECU's clamps "
                    f"let the loop command here ({lo:.1f} to {hi:.1f} deg): the loop ends at "
                    f"the clamp, away from the point's optimum")})
    facts = asdict(phys)
    facts["spark_reach_deg"] = list(phys.spark_reach_deg)
    facts["ok_share_ceiling"] = ceiling
    return {"feasible": not reasons, "reasons": reasons,
            "physics": {k: v for k, v in facts.items() if k not in ("rpm", "map_kpa")}}


def ruled_out(note: dict) -> set[str]:
    """The goals that the physics rules out at a point (from :func:`feasibility`)."""
    return {g for r in note["reasons"] for g in r["goals"]}

"""One point of ``ionspark study range``: a real closed-loop experiment.

The point runs exactly what ``ionspark run --scenario controller-on`` runs
(``ionspark.lab.threads.run_threads``: plant, ECU, host, test cell and recorder
as nodes on python-can's virtual bus, in lockstep, every frame through the
DBC, E2E and plausibility checks), with the scenario's operating point and
protocol set for the point:

* the ECU starts on its base map detuned by ``base_offset_deg`` (Publ. 2
  Fig. 4: a late map, so that switching the loop on is a measurable step);
* the test cell commands the reference at the point's MBT PPP (the study
  layer computes it from the plant's physics; the host only receives it, as
  a test cell would send it) and switches the loop on at ``loop_on_cycle``;
* the run's recording (cycles.csv) gives the metrics: ``loop_health``
  (:mod:`ionspark.results.analysis`) over the last ``window`` controller-on cycles and
  the settle of the switch-on step from ``step_metrics``, the figures the run
  summary's ``control`` section holds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ionspark.studies.range_feasibility import feasibility, point_physics, ruled_out
from ionspark.studies.range_goals import GOAL_NAMES, meets_goals
from ionspark.studies.settings import DEFAULT_WINDOW

BASE_SCENARIO = "controller-on"  # the protocol this study repeats at every point
#: the metric of each goal, and which way is worse across cylinders
WORST = {"ok_share": min, "false_misfire_share": max, "sa_sd_deg": max}


@dataclass(frozen=True)
class PointTask:
    """Everything a worker needs to run one point (picklable)."""

    rpm: float
    map_kpa: float
    cycles: int
    loop_on_cycle: int
    base_offset_deg: float
    seed: int
    cylinders: int
    out_dir: str
    window_cycles: int = DEFAULT_WINDOW

    def label(self) -> str:
        return f"{self.rpm:g} rpm, {self.map_kpa:g} kPa"


def build_scenario(task: PointTask):
    """The controller-on scenario at the task's point: (scenario, node configs)."""
    from ionspark.lab.config import RESERVED, section_types
    from ionspark.scenario import load_scenario

    overrides = {
        "cycles": task.cycles, "seed": task.seed, "pace": "lockstep",
        "testcell.rpm": task.rpm, "testcell.map_kpa": task.map_kpa,
        "testcell.controller": False,
        "ecu.base_offset_deg": task.base_offset_deg, "plant.cylinders": task.cylinders,
        "timeline": [{"cycle": task.loop_on_cycle, "controller": True}],
    }
    sc = load_scenario(BASE_SCENARIO, section_types(), overrides, reserved=RESERVED)
    cell = sc.testcell
    plant = replace(sc.sections["plant"], cycles=sc.cycles, seed=sc.seed, rpm=cell.rpm,
                    map_kpa=cell.map_kpa, water=cell.water)
    plant.validate()
    return sc, {**sc.sections, "plant": plant}


def with_reference(sc, ppp_ref_deg: float):
    """``sc`` with the test cell commanding ``ppp_ref_deg``, on the DBC signal's
    resolution (what the host receives is what the row reports)."""
    from dbc import load_contract

    lsb = load_contract(None).message("TestCellCommand").get_signal_by_name("PppReference").scale
    cell = replace(sc.testcell, ppp_ref_deg=round(round(ppp_ref_deg / lsb) * lsb, 6))
    cell.validate()
    return replace(sc, testcell=cell)


def run_point_experiment(sc, configs: dict, out_dir: Path) -> dict:
    """The run, as ``ionspark run`` does it on the virtual bus (summary.json written)."""
    from ionspark.lab.summary import write_results
    from ionspark.lab.threads import run_threads

    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "cycles.csv", "can.log"):  # as ionspark run: never an old
        (out_dir / stale).unlink(missing_ok=True)  # result read as this run's
    timeout = max(120.0, 0.05 * sc.cycles * configs["plant"].cylinders)
    summary = run_threads(sc, configs, False, out_dir, False, timeout)
    write_results(summary, out_dir, plots=False)
    return summary


def loop_state(c: dict[str, np.ndarray], cylinder: int, window: int) -> dict:
    """How the ECU ran over the metrics window: its status counts (``fallback``:
    the watchdog's base map; ``clamped``, ``rate_limited``) and their shares."""
    sel = (c["cylinder"] == cylinder) & (c["controller_on"] > 0)
    status = c["ecu_status"][sel][-window:]
    names, counts = np.unique(status.astype(str), return_counts=True)
    n = max(int(status.size), 1)
    return {"ecu_status": {str(k): int(v) for k, v in zip(names, counts, strict=True)},
            "fallback_share": float(sum(v for k, v in zip(names, counts, strict=True)
                                        if "fallback" in k)) / n,
            "clamped_share": float(sum(v for k, v in zip(names, counts, strict=True)
                                       if "clamped" in k)) / n}


def ppp_error_se(c: dict[str, np.ndarray], cylinder: int, window: int) -> float | None:
    """Standard error of the window's mean PPP error (the fired cycles' SD over
    the root of their number): how far from the goal's 0.5 deg the measured mean
    can be by chance alone (successive cycles' errors are nearly independent, the
    loop moves the spark slowly)."""
    from ionspark.results.analysis import reference_target

    rows = np.flatnonzero(c["cylinder"] == cylinder)
    rows = rows[c["controller_on"][rows] > 0][-window:]
    target = reference_target(c["ppp_ref_deg"][rows], c["ppp_ref_used_deg"][rows])
    err = (c["ppp_true_deg"][rows] - target)[c["misfire"][rows] == 0]
    err = err[np.isfinite(err)]
    return float(np.std(err, ddof=1) / np.sqrt(err.size)) if err.size > 2 else None


def settle_cycles(control: dict, cylinder: int, loop_on_cycle: int) -> int | None:
    """Cycles from the switch-on to the PPP held within 1 deg (``step_metrics``)."""
    steps = control.get(f"cylinder_{cylinder}", [])
    step = next((s for s in steps if s["from_cycle"] == loop_on_cycle), None)
    return None if step is None else step["settle_cycles"]


def cylinder_metrics(health: dict, control: dict, c: dict, cylinder: int,
                     loop_on_cycle: int, window: int) -> dict:
    """One cylinder's figures: ``loop_health``'s goal metrics and verdict on the
    loop, the settle of the switch-on step, the error's standard error, the
    goals met and the loop's state over the window."""
    h = health[f"cylinder_{cylinder}"]
    metrics = {k: h.get(k) for k in GOAL_NAMES}
    return {**metrics,
            "ppp_error_se_deg": ppp_error_se(c, cylinder, window),
            "settle_cycles": settle_cycles(control, cylinder, loop_on_cycle),
            "closed_loop_effective": h.get("closed_loop_effective"),
            "reason": h.get("reason"),
            "spark_moved": h.get("spark_moved"),
            "window_cycles": h.get("window_cycles"),
            "meets_goals": meets_goals(metrics),
            # the ECU's status and the host's loop state (closed, holding, pressure
            # fallback...) over the window, as the run recorded them
            "loop_state": {**loop_state(c, cylinder, window),
                           "host_loop_state": h.get("loop_state_counts")}}


def worst(per_cylinder: dict[str, dict]) -> dict:
    """The row's headline figures: per metric the worst cylinder's (the error with
    the largest magnitude, the settle the longest; never settled is worst)."""
    rows = list(per_cylinder.values())
    out: dict = {}
    for key, pick in WORST.items():
        values = [r[key] for r in rows if r[key] is not None and np.isfinite(r[key])]
        out[key] = pick(values) if len(values) == len(rows) else None
    errors = [r["ppp_error_deg"] for r in rows]
    if all(e is not None and np.isfinite(e) for e in errors):
        k = int(np.argmax(np.abs(errors)))
        out["ppp_error_deg"], out["ppp_error_se_deg"] = errors[k], rows[k]["ppp_error_se_deg"]
    else:
        out["ppp_error_deg"] = out["ppp_error_se_deg"] = None
    settles = [r["settle_cycles"] for r in rows]
    out["settle_cycles"] = None if None in settles else max(settles)
    return out


def point_verdict(meets: dict[str, bool], note: dict, complete: bool) -> tuple[str, list[str]]:
    """(``meets``, ``infeasible``, ``defect`` or ``incomplete``, the goals missed that
    the physics does not explain). A miss with no rule against it is a defect."""
    if not complete:
        return "incomplete", [g for g, ok in meets.items() if not ok]
    missed = [g for g, ok in meets.items() if not ok]
    if not missed:
        return "meets", []
    unexplained = [g for g in missed if g not in ruled_out(note)]
    return ("defect" if unexplained else "infeasible"), unexplained


def run_point(task: PointTask) -> dict:
    """One row of the study: the experiment at ``task``'s point and its verdict."""
    from ionspark.results.analysis import loop_health, read_cycles

    t0 = time.monotonic()
    sc, configs = build_scenario(task)
    phys = point_physics(task.rpm, task.map_kpa, task.base_offset_deg, configs["plant"].preset)
    note = feasibility(phys)
    sc = with_reference(sc, phys.mbt_ppp_deg)
    out_dir = Path(task.out_dir)
    summary = run_point_experiment(sc, configs, out_dir)
    c = read_cycles(out_dir / "cycles.csv") if summary["cycles"] else {}
    cylinders = configs["plant"].monitored_cylinders()
    per_cyl = {}
    if c:
        health = loop_health(c, last=task.window_cycles)
        control = summary.get("control", {})
        per_cyl = {f"cylinder_{n}": cylinder_metrics(health, control, c, n, task.loop_on_cycle,
                                                     task.window_cycles)
                   for n in cylinders if f"cylinder_{n}" in health}
    complete = bool(summary["complete"]) and len(per_cyl) == len(cylinders)
    head = worst(per_cyl) if per_cyl else {
        k: None for k in (*GOAL_NAMES, "ppp_error_se_deg", "settle_cycles")}
    meets = meets_goals(head)
    kind, unexplained = point_verdict(meets, note, complete)
    return {
        "rpm": task.rpm, "map_kpa": task.map_kpa,
        **head,
        "ppp_ref_deg": sc.testcell.ppp_ref_deg,
        "mbt_ppp_deg": phys.mbt_ppp_deg,
        "reference": "PPP at MBT of the nominal engine at this rpm and MAP "
                     "(plant.engine.mbt, no cycle-to-cycle variation)",
        "mbt_sa_deg": phys.mbt_sa_deg,
        "meets_goals": meets,
        "meets_all": all(meets.values()),
        "verdict": kind,
        "unexplained_goals": unexplained,
        "feasibility": note,
        "closed_loop_effective": (all(r["closed_loop_effective"] for r in per_cyl.values())
                                  if per_cyl else False),
        "loop_state": {n: {"closed_loop_effective": r["closed_loop_effective"],
                           "reason": r["reason"], **r["loop_state"]}
                       for n, r in per_cyl.items()},
        "cylinders": per_cyl,
        "complete": complete,
        "incomplete": summary.get("incomplete") or summary.get("errors") or {},
        "deadline_misses": summary.get("deadline_misses"),
        "wall_s": time.monotonic() - t0,
    }


def run_point_or_report(task: PointTask) -> dict:
    """:func:`run_point`, or, when the point could not be run (a node failed, the
    run timed out, the physics had no answer), a row that says so: verdict
    ``incomplete`` and the error, every figure None. One broken point does not
    take the other points' results with it, and it is named, never skipped."""
    try:
        return run_point(task)
    except Exception as exc:  # reported in the row and on stderr, not swallowed
        none = dict.fromkeys((*GOAL_NAMES, "ppp_error_se_deg", "settle_cycles"))
        return {"rpm": task.rpm, "map_kpa": task.map_kpa, **none,
                "ppp_ref_deg": None, "reference": None, "mbt_sa_deg": None,
                "meets_goals": dict.fromkeys(GOAL_NAMES, False), "meets_all": False,
                "verdict": "incomplete", "unexplained_goals": list(GOAL_NAMES),
                "feasibility": {"feasible": None, "reasons": [], "physics": {}},
                "closed_loop_effective": False, "loop_state": {}, "cylinders": {},
                "complete": False, "incomplete": {"error": f"{type(exc).__name__}: {exc}"},
                "deadline_misses": None, "wall_s": None}


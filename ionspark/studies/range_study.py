"""``ionspark study range``: the closed loop over the engine's operating range.

Every grid point (speed x manifold pressure) is one closed-loop experiment
(:mod:`ionspark.studies.range_point`: the nodes of ``ionspark run`` in lockstep on the
virtual bus), judged against the goals of :mod:`ionspark.studies.range_goals` and
against what the physics allows there (:mod:`ionspark.studies.range_feasibility`).
The points run on worker processes, forked from this one after it has loaded
the nodes' code and the numba cache (so the workers neither import nor
compile again, nor race each other writing the cache), each worker pinned to
its own CPU (a lockstep run pins its node threads to one CPU; unpinned, every
worker would pick the same one). Rows come back in grid order, whatever the
order the points finish in; each point's draws depend on the seed alone, so
the table does not depend on ``jobs``.
"""

from __future__ import annotations

import multiprocessing
import os
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from ionspark.studies.pool import run_in_order
from ionspark.studies.range_goals import GOAL_TEXT
from ionspark.studies.range_point import PointTask, run_point_or_report
from ionspark.studies.settings import RangeConfig, RangeStudyError


def point_dir(top: Path, rpm: float, map_kpa: float) -> Path:
    return top / f"{rpm:g}rpm-{map_kpa:g}kpa"


def point_tasks(cfg: RangeConfig, top: Path) -> list[PointTask]:
    return [PointTask(rpm=r, map_kpa=m, cycles=cfg.cycles, loop_on_cycle=cfg.loop_on_cycle,
                      base_offset_deg=cfg.base_offset_deg, seed=cfg.seed,
                      cylinders=cfg.cylinders, out_dir=str(point_dir(top, r, m)),
                      window_cycles=cfg.window_cycles)
            for r, m in cfg.points()]


def warm_up(task: PointTask) -> None:
    """Load, in this process, everything a point runs: the nodes (imports, numba
    cache, base map) and the study's physics (MBT, the deterministic ion model)."""
    from ionspark.lab.nodes import warm_up_nodes
    from ionspark.studies.range_feasibility import point_physics
    from ionspark.studies.range_point import build_scenario

    sc, configs = build_scenario(task)
    warm_up_nodes(sc, configs, False)
    point_physics(task.rpm, task.map_kpa, task.base_offset_deg, configs["plant"].preset)
    import ionspark.results.analysis  # noqa: F401 - the metrics' module, read after each run


def _pin_worker(counter, cpus: list[int]) -> None:
    """Pool initializer: this worker on CPU ``cpus[i]``, i its start order."""
    with counter.get_lock():
        i = counter.value
        counter.value += 1
    if cpus:
        os.sched_setaffinity(0, {cpus[i % len(cpus)]})


def _pool(jobs: int) -> ProcessPoolExecutor:
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    counter = ctx.Value("i", 0)
    # highest CPU first, as ionspark.lab.gateway.one_cpu picks (CPU 0 takes most interrupts)
    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_pin_worker,
                               initargs=(counter, cpus[::-1] if len(cpus) > 1 else []))


def progress_line(done: int, total: int, elapsed_s: float, row: dict) -> str:
    eta = elapsed_s / done * (total - done)
    return (f"  range: {done}/{total} points, {elapsed_s:.0f} s elapsed, eta {eta:.0f} s "
            f"({row['rpm']:g} rpm {row['map_kpa']:g} kPa: {row['verdict']})")


def run_points(todo: list[PointTask], jobs: int,
              progress: Callable[[str], None] | None = None) -> list[dict]:
    """Rows of ``todo`` in its order, on ``jobs`` processes (1: in this one)."""
    t0 = time.monotonic()

    def done(_i: int, n: int, row: dict) -> None:
        if progress:
            progress(progress_line(n, len(todo), time.monotonic() - t0, row))

    return run_in_order(run_point_or_report, todo, jobs, done, pool=_pool)


def range_study(cfg: RangeConfig, jobs: int = 1, out: str | Path | None = None,
                progress: Callable[[str], None] | None = None) -> dict:
    """The study: one row per grid point (speed outer, load inner), the points
    that are defects (a goal missed with no physical reason), the protocol."""
    cfg.validate()
    if jobs < 1:
        raise RangeStudyError(f"jobs must be at least 1, got {jobs}")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="ionspark-range-") as scratch:
        top = Path(out).absolute() if out is not None else Path(scratch)
        todo = point_tasks(cfg, top)
        warm_up(todo[0])
        rows = run_points(todo, jobs, progress)
    if out is not None:  # the recordings are kept
        for r, t in zip(rows, todo, strict=True):
            r["out_dir"] = t.out_dir
    return {
        "study": "range",
        "grid": {"rpm": list(cfg.rpm), "map_kpa": list(cfg.map_kpa)},
        "protocol": {
            "scenario": "controller-on (lockstep, python-can virtual bus: the path of "
                        "ionspark run)",
            "cycles": cfg.cycles, "loop_on_cycle": cfg.loop_on_cycle,
            "base_offset_deg": cfg.base_offset_deg, "seed": cfg.seed,
            "cylinders": cfg.cylinders, "window_cycles": cfg.window_cycles,
            "metrics": f"loop_health over the last {cfg.window_cycles} controller-on cycles per "
                       "cylinder (the worst cylinder in the row); settle_cycles from "
                       "step_metrics of the switch-on step",
        },
        "goals": dict(GOAL_TEXT),
        "jobs": jobs,
        "wall_s": time.monotonic() - t0,
        "counts": {v: sum(r["verdict"] == v for r in rows)
                   for v in ("meets", "infeasible", "defect", "incomplete")},
        "defects": [{"rpm": r["rpm"], "map_kpa": r["map_kpa"], "verdict": r["verdict"],
                     "goals": r["unexplained_goals"], "incomplete": r["incomplete"]}
                    for r in rows if r["verdict"] in ("defect", "incomplete")],
        "rows": rows,
    }

"""The optimal-spark-advance study of Publ. 7 Sec. 6-9, run as independent tasks.

Each task is one pure computation of :mod:`plant.optimal_spark` (a Table 4 row,
one line of a Figs. 20-28 grid, one line of Fig. 30, one CCV case of Sec. 8,
one rapid-burn series of Fig. 35, the Fig. 36 gains), so the study spreads
over processes and the result does not depend on how many: tasks are
deterministic and are assembled in task order, never in completion order.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ionspark.studies.pool import run_in_order
from ionspark.studies.settings import (
    DEFAULT_POINTS,
    MAX_CCV_ORDER,
    MAX_POINTS,
    MIN_CCV_ORDER,
    MIN_POINTS,
)
from plant import optimal_spark as osa

CCV_CASES = ("nominal", "largest")


@dataclass(frozen=True)
class Task:
    """One unit of work: ``kind`` and its plain (picklable) arguments."""

    kind: str
    args: tuple

    def describe(self) -> str:
        args = (f"{a:g}" if isinstance(a, float) else str(a) for a in self.args)
        return " ".join((self.kind, *args))


def descriptor_tasks(points: int, ccv_order: int = osa.CCV_QUADRATURE_ORDER) -> list[Task]:
    """Every task of the study, in the order the result is assembled (the
    slowest, the CCV quadratures, first so that the pool ends together)."""
    out = [Task("ccv", (case, ccv_order)) for case in CCV_CASES]
    out += [Task("row", (p.name, points)) for p in osa.PARAMETERS]
    for fig, (_, _, lines) in osa.FIGURE_GRIDS.items():
        out += [Task("grid", (fig, float(v), points)) for v in lines]
    out += [Task("loss", (float(d), points)) for d in osa.LOSS_DTD_LINES_DEG]
    out += [Task("ambiguity", (float(b),)) for b in osa.AMBIGUITY_DTB_DEG]
    out.append(Task("gains", ()))
    return out


# ------------------------------------------------------------------ the tasks
def _row(name: str, points: int) -> dict:
    p = osa.get_parameter(name)
    values = osa.parameter_values(name, points)
    mbts = osa.parameter_series(name, values)
    thesis = dict(zip(osa.DESCRIPTORS, p.thesis_ranges_deg, strict=True))
    return {
        "parameter": name,
        "label": p.label,
        "unit": p.unit,
        "source": p.source,
        "values": [float(v) for v in values],
        **osa.descriptor_ranges(mbts),
        "thesis": {f"{k}_range_deg": v for k, v in thesis.items()},
        "at_mbt": [m.to_dict() for m in mbts],
    }


def _grid(fig: str, line_value: float, points: int) -> dict:
    x_name, line_name, _ = osa.FIGURE_GRIDS[fig]
    base = osa.with_parameter(osa.nominal_config(), line_name, line_value)
    values = osa.parameter_values(x_name, points)
    mbts = osa.parameter_series(x_name, values, base)
    return {"figure": fig, "x": x_name, "line": line_name, "line_value": line_value,
            "values": [float(v) for v in values], "at_mbt": [m.to_dict() for m in mbts]}


def _loss(dtd_deg: float, points: int) -> dict:
    base = osa.with_parameter(osa.nominal_config(), "dtd", dtd_deg)
    dtbs = np.linspace(*osa.LOSS_DTB_RANGE_DEG, points)
    rows = [osa.loss_at_held_ppp(osa.with_parameter(base, "dtb", float(b))) for b in dtbs]
    return {"dtd_deg": dtd_deg, "dtb_deg": [float(b) for b in dtbs],
            "loss_pct": [r["loss_pct"] for r in rows],
            "ppp_mbt_deg": [r["ppp_mbt_deg"] for r in rows],
            "theta_ig_mbt_deg": [r["theta_ig_mbt_deg"] for r in rows],
            "theta_ig_held_deg": [r["theta_ig_held_deg"] for r in rows]}


def _ccv(case: str, order: int) -> dict:
    cfg = osa.nominal_config()
    if case == "nominal":
        at = osa.mbt_point(cfg).theta_ig_deg
        why = "the plant's CCV spread at the nominal MBT ignition angle"
    elif case == "largest":
        at = osa.CCV_LARGEST_AT_IGNITION_DEG
        why = ("the plant's CCV spread at TDC ignition, the latest (largest-CCV) "
               "ignition of the thesis's data, as Sec. 8.1 picks the largest variations")
    else:
        raise ValueError(f"unknown CCV case {case!r} (known: {', '.join(CCV_CASES)})")
    pdf = osa.plant_pdf(cfg, at)
    res = osa.ccv_optimum(cfg, pdf, order)
    # the same with two nodes fewer per angle: how far the quadrature is converged
    low = osa.ccv_optimum(cfg, pdf, max(order - 2, MIN_CCV_ORDER - 1))
    quad = max(abs(res["shift"][k] - low["shift"][k]) for k in res["shift"])
    return {"case": case, "pdf_from": why, "pdf_at_theta_ig_deg": at, **res,
            "quadrature_check_order": low["quadrature_order"],
            "quadrature_check_deg": quad}


def _ambiguity(dtb_deg: float) -> dict:
    return osa.ambiguity_sweep(dtb_deg)


def _gains() -> dict:
    res = osa.gain_curve()
    cfg = osa.gain_config()
    res["at_thesis_mbt"] = osa.gains_at(cfg, res["thesis_mbt_theta_ig_deg"])
    return res


_RUNNERS: dict[str, Callable[..., dict]] = {
    "row": _row, "grid": _grid, "loss": _loss, "ccv": _ccv, "ambiguity": _ambiguity,
    "gains": _gains,
}


def run_task(task: Task) -> dict:
    return _RUNNERS[task.kind](*task.args)


# ------------------------------------------------------------------ running them
def run_descriptor_tasks(todo: list[Task], jobs: int,
              progress: Callable[[str], None] | None = None) -> list[dict]:
    """Results of ``todo`` in its order, on ``jobs`` processes (1: in this one)."""
    t0 = time.monotonic()

    def done(i: int, n_done: int, _result: dict) -> None:
        if progress:
            progress(f"  [{n_done}/{len(todo)}] {todo[i].describe()} "
                     f"({time.monotonic() - t0:.1f} s)")

    return run_in_order(run_task, todo, jobs, done)


# ------------------------------------------------------------------ the result
def _loss_summary(lines: list[dict]) -> dict:
    worst = max(((max(line["loss_pct"]), line) for line in lines), key=lambda t: t[0])
    k = int(np.argmax(worst[1]["loss_pct"]))
    return {
        "ppp_held_deg": osa.PPP_HELD_DEG,
        "dtb_range_deg": list(osa.LOSS_DTB_RANGE_DEG),
        "dtd_lines_deg": list(osa.LOSS_DTD_LINES_DEG),
        "max_loss_pct": worst[0],
        "worst_dtd_deg": worst[1]["dtd_deg"],
        "worst_dtb_deg": worst[1]["dtb_deg"][k],
        "thesis_max_loss_pct": osa.THESIS_PPP_HELD_LOSS_PCT,
        "lines": lines,
    }


def _grid_summary(fig: str, lines: list[dict]) -> dict:
    x_name, line_name, _ = osa.FIGURE_GRIDS[fig]
    every = [osa.MbtPoint(**m) for line in lines for m in line["at_mbt"]]
    return {"x": x_name, "line": line_name, **osa.descriptor_ranges(every),
            "lines": [{k: v for k, v in line.items() if k not in ("figure", "x", "line")}
                      for line in lines]}


def _ccv_summary(cases: list[dict]) -> dict:
    return {"method": ("eq. 11 by tensor Gauss-Hermite quadrature over the bivariate normal "
                       "burn-angle pdf; optimum of E[work] by golden section (eq. 9) against "
                       "the MBT of the mean burn angles (eq. 10)"),
            "thesis_shift_deg": dict(osa.THESIS_CCV_SHIFT_DEG),
            **{c["case"]: c for c in cases}}


def _ambiguity_summary(series: list[dict]) -> dict:
    return {"dtd_deg": osa.AMBIGUITY_DTD_DEG,
            "theta_ig_range_deg": list(osa.AMBIGUITY_IGNITION_DEG),
            "turn_theta_ig_deg": {f"{s['dtb_deg']:g}": s["turn_theta_ig_deg"] for s in series},
            "series": series}


def descriptors_study(points: int = DEFAULT_POINTS, jobs: int = 1,
                      progress: Callable[[str], None] | None = None,
                      ccv_order: int = osa.CCV_QUADRATURE_ORDER) -> dict:
    """The whole study: Table 4 rows, figure grids, Fig. 30 loss, Sec. 8 CCV shift,
    Sec. 9.1 ambiguity, Sec. 9.3 gains. Same result for any ``jobs``."""
    if not isinstance(points, int) or not MIN_POINTS <= points <= MAX_POINTS:
        raise ValueError(f"points must be within {MIN_POINTS}..{MAX_POINTS}, got {points!r}")
    if not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs!r}")
    if not MIN_CCV_ORDER <= ccv_order <= MAX_CCV_ORDER:
        raise ValueError(f"ccv_order must be within {MIN_CCV_ORDER}..{MAX_CCV_ORDER}, "
                         f"got {ccv_order}")
    todo = descriptor_tasks(points, ccv_order)
    results = run_descriptor_tasks(todo, jobs, progress)
    by_kind: dict[str, list[dict]] = {}
    for task, res in zip(todo, results, strict=True):
        by_kind.setdefault(task.kind, []).append(res)
    nominal = osa.mbt_point(osa.nominal_config())
    op = osa.nominal_config().operating_point
    return {
        "study": "optimal spark advance and combustion descriptors at MBT (Publ. 7 Sec. 6-9)",
        "preset": "table3",
        "rpm": op.rpm,
        "map_kpa": op.map_kpa,
        "points": points,
        "nominal_mbt": nominal.to_dict(),
        "range": "max - min of the descriptor at MBT over the parameter's range (Table 4)",
        "rows": by_kind["row"],
        "figures": {fig: _grid_summary(fig, [g for g in by_kind["grid"] if g["figure"] == fig])
                    for fig in osa.FIGURE_GRIDS},
        "loss_at_ppp14": _loss_summary(by_kind["loss"]),
        "ccv_shift": _ccv_summary(by_kind["ccv"]),
        "ambiguity": _ambiguity_summary(by_kind["ambiguity"]),
        "gains": by_kind["gains"][0],
    }

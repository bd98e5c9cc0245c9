"""A run's summary: what every node counted, merged, checked for losses, and written."""

from __future__ import annotations

import json
import os
from pathlib import Path

from ionspark.lab.buses import receive_buffer_size


# ------------------------------------------------------------------ results
def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _drop_reason(who: str, drops: int, rcvbuf: int | None) -> str:
    from dbc.socketcan_rx import SKB_TRUESIZE

    text = f"{who} lost {_plural(drops, 'frame')} in the kernel's receive queue"
    if rcvbuf is None:
        return text
    wanted = receive_buffer_size()
    if rcvbuf < wanted:
        return (f"{text} (receive buffer {rcvbuf} bytes of the {wanted} wanted: run as root "
                f"or sudo sysctl -w net.core.rmem_max={-(-wanted // 2)})")
    frames = -(-rcvbuf // SKB_TRUESIZE)
    return (f"{text} (receive buffer {rcvbuf} bytes, {frames} frames: the node did not read"
            f" for longer than that)")


def losses(summaries: dict, gateway: dict | None = None) -> tuple[int | None, int, dict]:
    """What the run lost: ``(kernel drops, controller overruns, reasons)``.

    Kernel drops are summed over the nodes' (and the gateway's) sockets, None when
    no interface reports them (python-can's virtual bus drops nothing); the
    reasons, one line per node (``{role: text}``), name every drop, every
    controller overrun and every cylinder-cycle missing from cycles.csv or
    missing a frame there. Any reason makes a run incomplete."""
    reasons: dict[str, list[str]] = {}
    reported = [(role, s) for role, s in summaries.items() if s.get("kernel_drops") is not None]
    if gateway is not None and gateway.get("kernel_drops") is not None:
        reported.append(("gateway", gateway))
    drops = sum(s["kernel_drops"] for _, s in reported) if reported else None
    for role, s in reported:
        if s["kernel_drops"]:
            reasons.setdefault(role, []).append(
                _drop_reason(role, s["kernel_drops"], s.get("rcvbuf_bytes")))
    overruns = 0
    for role, s in summaries.items():
        n = s.get("controller_overruns") or 0
        overruns += n
        if n:
            reasons.setdefault(role, []).append(
                f"{role}: the CAN controller reported {_plural(n, 'overrun')} (frames lost "
                f"in the adapter)")
    recorder, plant = summaries.get("recorder"), summaries.get("plant", {})
    if recorder is not None and "rows" in recorder:
        published = plant.get("cylinder_cycles")
        if published is not None and recorder["rows"] < published:
            reasons.setdefault("recorder", []).append(
                f"recorder: cycles.csv has {recorder['rows']} rows for the plant's "
                f"{published} cylinder-cycles")
        if recorder.get("incomplete_rows"):
            reasons.setdefault("recorder", []).append(
                f"recorder: cycles.csv has "
                f"{_plural(recorder['incomplete_rows'], 'incomplete row')} (a frame missing)")
    return drops, overruns, {role: "; ".join(texts) for role, texts in reasons.items()}


def account_recordings(out_dir: Path, folders: list[Path], published: int,
                       cylinders: tuple[int, ...]) -> dict:
    """``DIR/cycles.csv`` with a row for every cylinder-cycle the plant ran, and what
    the recordings lack (summary.json's ``recording``).

    ``folders``: where each recorder wrote, in order (``DIR`` first, then each
    restarted one's ``DIR/recorder.<n>``). A killed recorder's log is salvaged up to
    its last whole line and its table rebuilt from it (:mod:`ionspark.recording`);
    the tables are merged with an empty row for each of the plant's first
    ``published`` cylinder-cycles that no recorder heard (``cylinders``: the
    engine's, in the order they fire)."""
    from ionspark import recording

    segments, tables, rewrite = [], [], len(folders) > 1
    for folder in folders:
        salvaged = recording.salvage_log(folder)
        rows, source = recording.segment_table(folder)
        rewrite = rewrite or source != recording.TABLE
        tables.append(rows)
        cycles = [int(r["cycle"]) for r in rows]
        segments.append({"out": os.path.relpath(folder, out_dir),
                         "log": (folder / recording.LOG).exists(), "log_salvaged": salvaged,
                         "table_from": source or None, "rows": len(rows),
                         "cycles": [min(cycles), max(cycles)] if cycles else None})
    n = len(cylinders)
    expected = [(i // n, cylinders[i % n]) for i in range(published)]
    rows = recording.merge_tables(tables, expected)
    if out_dir.is_dir() and (rewrite or len(rows) != len(tables[0])):
        recording.write_table(out_dir / recording.TABLE, rows)
    return {**recording.shortfall(rows), "segments": segments}


def summarise(sc, summaries: dict, wall_s: float, errors: dict, complete: bool,
              gateway: dict | None = None) -> dict:
    """The run's summary.json from the nodes' summaries. ``complete`` is false when
    the caller says so (a node failed, the plant did not finish) and wherever
    frames or rows were lost (:func:`losses`); ``incomplete`` says why."""
    plant = summaries.get("plant", {})
    ecu = summaries.get("ecu", {})
    host = summaries.get("host", {})
    cycles = plant.get("cylinder_cycles", 0)
    loop_s = plant.get("loop_s")
    drops, overruns, lost = losses(summaries, gateway)
    return {
        "scenario": sc.name,
        "pace": sc.pace,
        "complete": complete and not lost,
        # why results are missing (node failures are in "errors")
        "incomplete": lost,
        # frames the kernel dropped from full receive queues, over all nodes (None:
        # the interface does not say) and the adapters' overruns (error frames)
        "kernel_drops": drops,
        "controller_overruns": overruns,
        "cycles": cycles,
        "engine_cycles": sc.cycles,
        "deadline_misses": ecu.get("deadline_misses"),
        # the plant's waits for the test cell (lockstep) and steps that came too late
        "test_cell": {k: plant.get(k) for k in ("step_holds", "step_timeouts", "late_steps")},
        "host_latency_ms_p50": host.get("host_latency_ms_p50"),
        "host_latency_ms_p99": host.get("host_latency_ms_p99"),
        "wall_s": wall_s,  # the whole run: start-up, the loop, the recorder's drain
        "loop_s": loop_s,  # the plant's first trigger to its last cycle
        # closed-loop throughput: cylinder-cycles over the loop's own time
        "cylinder_cycles_per_s": cycles / loop_s if loop_s else None,
        "wall_cylinder_cycles_per_s": cycles / wall_s if wall_s > 0 else None,
        "faults": {role: s.get("faults", {}) for role, s in summaries.items()},
        "errors": errors,
        "nodes": summaries,
    }


#: The columns of cycles.csv that :func:`control_figures` reads.
CONTROL_COLUMNS = ("cycle", "cylinder", "misfire", "ppp_true_deg", "ppp_ref_deg",
                   "ppp_ref_used_deg", "spark_advance_deg", "controller_on")


def control_figures(cycles_csv: Path | dict) -> dict:
    """Step response and settled-window figures per cylinder (ionspark.results.analysis), from
    cycles.csv or its columns as read."""
    import numpy as np

    from ionspark.results.analysis import read_cycles, step_metrics

    c = (read_cycles(cycles_csv, CONTROL_COLUMNS) if isinstance(cycles_csv, Path)
         else cycles_csv)  # column-wise, only these columns
    if not c:
        return {}
    out = {}
    for cyl in np.unique(c["cylinder"]).astype(int).tolist():
        sel = c["cylinder"] == cyl
        true = np.where(c["misfire"][sel] == 1, np.nan, c["ppp_true_deg"][sel])
        used = c["ppp_ref_used_deg"][sel] if "ppp_ref_used_deg" in c else None
        out[f"cylinder_{cyl}"] = step_metrics(c["cycle"][sel], c["ppp_ref_deg"][sel], true,
                                              c["spark_advance_deg"][sel],
                                              c["controller_on"][sel], ppp_ref_used=used)
    return out


def run_settings(opts, sc, configs: dict, bus: dict) -> dict:
    """What the run was asked to do, as summary.json's ``settings``: enough to tell
    runs apart in a figure's title and to build the same nodes again (``ionspark
    replay``). ``scenario`` is what the run was given (a shipped name or a file)."""
    plant, host, cell = configs["plant"], configs["host"], sc.testcell

    def absolute(path: str | None) -> str | None:  # a replay may run elsewhere
        return str(Path(path).absolute()) if path and Path(path).is_file() else path or None

    return {
        "scenario": absolute(opts.scenario) or sc.name, "pace": sc.pace, "cycles": sc.cycles,
        "seed": sc.seed, "cylinders": plant.cylinders, "firing_order": plant.firing_order,
        "pressure_cylinders": plant.pressure_cylinders,
        "rpm": cell.rpm, "map_kpa": cell.map_kpa, "ppp_ref_deg": cell.ppp_ref_deg,
        "controller_on": cell.controller, "timeline_steps": len(sc.timeline),
        "estimator": host.estimator, "controller": host.controller, "gain": host.gain,
        "trim_calibration": absolute(host.trim_calibration),
        "classic": bool(opts.classic), "interface": bus["interface"],
        "channel": bus.get("channel"),
    }


def figure_title(summary: dict) -> str:
    """The experiment figure's title: the scenario and what sets it apart."""
    st = summary.get("settings")
    if not st:
        return summary["scenario"]
    steps = f", {st['timeline_steps']} steps" if st["timeline_steps"] else ""
    return (f"{summary['scenario']} ({st['pace']}, seed {st['seed']}): controller "
            f"{st['controller']}, C = {st['gain']:g}, estimator {st['estimator']}; "
            f"{st['rpm']:g} rpm, {st['map_kpa']:g} kPa{steps}; {st['cylinders']} cyl.")


def write_results(summary: dict, out_dir: Path, plots: bool) -> None:
    """summary.json, with the control figures of cycles.csv, and the experiment
    figure unless ``plots`` is false or the table has no rows (a run whose
    recorder heard nothing: the summary says why, there is nothing to draw)."""
    c: dict = {}
    if (out_dir / "cycles.csv").exists() and summary["cycles"]:
        from ionspark.results.analysis import HEALTH_COLUMNS, loop_health, read_cycles
        from ionspark.results.loop_report import overall_effective

        c = read_cycles(out_dir / "cycles.csv", CONTROL_COLUMNS + HEALTH_COLUMNS)
        summary["control"] = control_figures(c)
        summary["loop_health"] = loop_health(c)
        # True: every cylinder's loop closed; None: the controller was never on
        summary["closed_loop_effective"] = overall_effective(summary["loop_health"])
    tmp = out_dir / "summary.json.partial"
    from ionspark.jsonable import jsonable

    tmp.write_text(json.dumps(jsonable(summary), indent=2, allow_nan=False) + "\n")
    tmp.replace(out_dir / "summary.json")
    if plots and c:
        from ionspark.results.plots import plot_experiment

        plot_experiment(out_dir / "cycles.csv", out_dir, title=figure_title(summary))


def lacking_data(summary: dict) -> str:
    """What cycles.csv lacks, in a few words (empty: nothing)."""
    rec = summary.get("recording") or {}
    if not rec.get("rows_incomplete"):
        return ""
    parts = []
    if rec["rows_missing"]:
        gaps = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in rec["gaps"][:3])
        more = ", ..." if len(rec["gaps"]) > 3 else ""
        parts.append(f"{rec['rows_missing']} not recorded (cycles {gaps}{more})")
    parts += [f"{n} without {m}" for m, n in rec["rows_lacking"].items()
              if n and n != rec["rows_missing"]]
    return (f"{rec['rows_incomplete']} of {rec['cylinder_cycles']} cylinder-cycles lack data: "
            + ", ".join(parts))


"""A monitor snapshot as text: the columns of its tables, the cells, the strip chart's
rows, and the whole of it as plain text (``ionspark monitor --snapshot``).

Pure functions of a :meth:`ionspark.monitor.state.MonitorState.snapshot`; the textual
app (:mod:`ionspark.monitor.app`) puts the same cells in its widgets.
"""

from __future__ import annotations

import math

#: (heading, row key, format) of the cylinder table; a float's format, or None for text.
CYLINDER_COLUMNS: tuple[tuple[str, str, str | None], ...] = (
    ("cyl", "cylinder", None),
    ("cycle", "cycle", None),
    ("SA °BTDC", "spark_advance_deg", ".2f"),
    ("corr °", "correction_deg", "+.3f"),
    ("PPP ref", "ppp_ref_deg", ".2f"),
    ("ref used", "ppp_ref_used_deg", ".2f"),
    ("PPP est", "ppp_est_deg", ".2f"),
    ("PPP true", "ppp_true_deg", ".2f"),
    ("estimate", "estimate_status", None),
    ("ECU", "ecu_status", None),
    ("loop", "loop_state", None),
)
#: (heading, node key) of the node table.
NODE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("node", "node"), ("status", "status"), ("heartbeat age", "age_s"),
    ("faults", "fault_count"), ("uptime", "uptime_s"),
)
#: The strip chart's series: (row key, marker, label), drawn in this order (the last
#: on top).
CHART_SERIES: tuple[tuple[str, str, str], ...] = (
    ("ppp_ref_deg", "─", "PPP reference"),
    ("ppp_true_deg", "×", "PPP true"),
    ("ppp_est_deg", "•", "PPP estimate"),
)


def cell(value, fmt: str | None = None) -> str:
    """One table cell: ``-`` for a missing value (None, NaN)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if fmt is not None and isinstance(value, int | float):
        return format(value, fmt)
    return str(value).replace("+", " ").replace("_", " ")


def cylinder_cells(row: dict) -> list[str]:
    return [cell(row.get(key), fmt) for _, key, fmt in CYLINDER_COLUMNS]


def node_cells(node: dict) -> list[str]:
    age, up = node.get("age_s"), node.get("uptime_s")
    return [node["node"], node["status"],
            "-" if age is None else f"{age:.1f} s" + (" late" if node.get("late") else ""),
            cell(node.get("fault_count")), "-" if up is None else f"{up:.0f} s"]


def bus_line(snap: dict) -> str:
    """The bus in one line: frames/s, load (of what bit rates), and silence."""
    bus = snap["bus"]
    rates = (f"{bus['bitrate'] / 1e3:g}k" if bus["classic"]
             else f"{bus['bitrate'] / 1e3:g}k/{bus['data_bitrate'] / 1e6:g}M")
    kind = "classic" if bus["classic"] else "FD"
    load = "-" if math.isnan(bus["load"]) else f"{100 * bus['load']:.1f} %"
    line = (f"{cell(bus['frames_per_s'], '.0f')} frames/s, load {load} of {kind} {rates}"
            + (" (assumed)" if bus["assumed_bitrates"] else ""))
    if not math.isnan(bus["expected_load"]):
        line += f", schedule {100 * bus['expected_load']:.1f} %"
    if snap["silent"]:
        line += ("  no frames yet" if snap["silent_s"] is None
                 else f"  no frames for {snap['silent_s']:.0f} s")
    return line


def engine_line(snap: dict) -> str:
    e, c = snap["engine"], snap["controller"]
    parts = []
    if e:
        parts.append(f"cycle {e['cycle']}  {e['rpm']:.0f} rpm  MAP {e['map_kpa']:.1f} kPa"
                     f"  water {e['water_pct']:.0f} %")
    if c:
        parts.append(f"test cell: controller {'on' if c['ClosedLoopEnable'] else 'off'},"
                     f" reference {c['PppReference']:.2f}°, feedback {c['FeedbackSource']}")
    return "   ".join(parts) or "no engine frames yet"


def faults_line(snap: dict) -> str:
    """What the monitor rejected itself (by group; E2E by kind), then what each node's
    heartbeat reports."""
    f = snap["faults"]
    g = f["groups"]
    kinds = [f"{k.replace('_', ' ')} {f['counts'][k]}"
             for k in ("bad_crc", "repeated_counter", "stale_counter") if f["counts"].get(k)]
    line = (f"malformed {g['malformed']}, E2E {g['e2e']}"
            + (f" ({', '.join(kinds)})" if kinds else "")
            + f", unknown id {g['unknown_id']}, implausible {g['implausible']},"
            f" error frames {f['error_frames']}")
    if f.get("kernel_drops"):
        line += f", kernel drops {f['kernel_drops']}"
    if f["nodes"]:
        line += "   reported by the nodes: " + ", ".join(
            f"{k} {v}" for k, v in f["nodes"].items())
    return line


def chart_rows(series: dict[str, list[float]], width: int, height: int,
               markers: dict[str, str] | None = None) -> tuple[list[str], float, float]:
    """The strip chart as ``height`` strings of ``width`` characters: the newest
    ``width`` values of each series (one column per cycle, newest at the right), each
    drawn with its marker (:data:`CHART_SERIES`), later series over earlier ones.
    Returns the rows (top first) and the value range (low, high) they span."""
    markers = markers or {key: m for key, m, _ in CHART_SERIES}
    values = [v for vs in series.values() for v in vs[-width:] if v is not None
              and math.isfinite(v)]
    if not values or width <= 0 or height <= 0:
        return [" " * max(width, 0)] * max(height, 0), math.nan, math.nan
    lo, hi = min(values), max(values)
    if hi - lo < 2.0:  # a flat line sits mid-chart with a 2° span
        mid = (hi + lo) / 2
        lo, hi = mid - 1.0, mid + 1.0
    grid = [[" "] * width for _ in range(height)]
    for key, vs in series.items():
        tail = vs[-width:]
        offset = width - len(tail)
        for i, v in enumerate(tail):
            if v is None or not math.isfinite(v):
                continue
            y = round((hi - v) / (hi - lo) * (height - 1))
            grid[y][offset + i] = markers.get(key, "*")
    return ["".join(r) for r in grid], lo, hi


def snapshot_text(snap: dict) -> str:
    """The whole snapshot as plain text (what ``--snapshot`` prints)."""
    lines = [f"bus: {bus_line(snap)}", f"engine: {engine_line(snap)}", ""]
    lines += _table([h for h, _, _ in CYLINDER_COLUMNS],
                    [cylinder_cells(r) for r in snap["cylinders"]])
    lines.append("")
    heard = [n for n in snap["nodes"] if n["status"] != "unheard"]
    lines += _table([h for h, _ in NODE_COLUMNS], [node_cells(n) for n in heard])
    unheard = [n["node"] for n in snap["nodes"] if n["status"] == "unheard"]
    if unheard:
        lines.append(f"not heard: {', '.join(unheard)}")
    lines += ["", f"faults: {faults_line(snap)}"]
    return "\n".join(lines)


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
    return ["  ".join(x.rjust(w) for x, w in zip(r, widths, strict=True)).rstrip()
            for r in (head, *rows)]

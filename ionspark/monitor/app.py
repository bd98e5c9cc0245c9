"""The textual dashboard of ``ionspark monitor``: it only renders snapshots.

Every ``period`` seconds :class:`MonitorApp` asks its
:class:`~ionspark.monitor.listen.BusListener` for a snapshot and puts it in its
widgets: a bus line, the engine line, the cylinder table, the node table, the fault
line and, with ``plot``, a strip chart (:class:`StripChart`) of one cylinder's PPP
(reference, truth, estimate) over the last cycles with a
:class:`~textual.widgets.Sparkline` of its spark advance. Keys: ``q`` (or Ctrl-C)
quits and shuts the bus down, ``p`` shows or hides the chart, ``c`` charts the next
cylinder.
"""

from __future__ import annotations

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Vertical
from textual.widget import Widget
from textual.widgets import DataTable, Footer, Sparkline, Static

from ionspark.monitor.listen import BusListener
from ionspark.monitor.view import (
    CHART_SERIES,
    CYLINDER_COLUMNS,
    NODE_COLUMNS,
    bus_line,
    chart_rows,
    cylinder_cells,
    engine_line,
    faults_line,
    node_cells,
)

_STATUS_STYLE = {"running": "green", "degraded": "yellow", "stopping": "cyan",
                 "ended": "cyan", "lost": "bold red", "fault": "bold red", "init": "yellow"}
_SERIES_STYLE = {"─": "yellow", "×": "red", "•": "bold cyan"}


def _fill(table: DataTable, rows: list[tuple[str, list]]) -> None:
    """Put ``rows`` (key, cells) in ``table``: the cells that changed are updated in place
    (no new layout, unlike clearing and adding), a new key adds its row."""
    columns = list(table.columns)
    for key, cells in rows:
        if key not in table.rows:
            table.add_row(*cells, key=key)
            continue
        old = table.get_row(key)
        for column, value, was in zip(columns, cells, old, strict=True):
            if str(value) != str(was) or getattr(value, "style", None) != getattr(
                    was, "style", None):
                table.update_cell(key, column, value)


class StripChart(Widget):
    """PPP reference, truth and estimate of one cylinder, one column per cycle."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self._text = Text()

    def render(self) -> Text:
        return self._text

    def show(self, history: list[dict], cylinder: int | None) -> None:
        width = max(self.size.width - 8, 10)
        height = max(self.size.height - 1, 3)
        series = {key: [r.get(key) for r in history] for key, _, _ in CHART_SERIES}
        rows, lo, hi = chart_rows(series, width, height)
        text = Text()
        for i, row in enumerate(rows):
            label = " " * 8
            if hi == hi:  # not NaN: there is data
                label = f"{hi:6.1f}° " if i == 0 else f"{lo:6.1f}° " if i == len(rows) - 1 \
                    else label
            text.append(label, style="dim")
            for run in _runs(row):  # one span per run of one marker
                text.append(run, style=_SERIES_STYLE.get(run[0], ""))
            text.append("\n")
        legend = "   ".join(f"{m} {label}" for _, m, label in CHART_SERIES)
        first = history[0]["cycle"] if history else "-"
        last = history[-1]["cycle"] if history else "-"
        text.append(f"cylinder {cylinder if cylinder is not None else '-'}, cycles {first}"
                    f"..{last}   {legend}", style="dim")
        self._text = text
        self.refresh()  # a repaint: its size does not change


def _runs(row: str) -> list[str]:
    out: list[str] = []
    for ch in row:
        if out and out[-1][0] == ch:
            out[-1] += ch
        else:
            out.append(ch)
    return out


class MonitorApp(App):
    """The live view of ``listener``'s bus, redrawn every ``period`` seconds."""

    TITLE = "ionspark monitor"
    CSS = """
    Screen { layout: vertical; }
    #bus, #engine, #faults { height: auto; padding: 0 1; }
    #bus { background: $boost; }
    DataTable { height: auto; max-height: 12; margin: 0 1; }
    #plot { height: 1fr; min-height: 8; }
    #chart { height: 1fr; }
    #spark { height: 2; margin: 0 1 0 9; }
    #spark-label { height: 1; padding: 0 1; color: $text-muted; }
    """
    BINDINGS = [
        Binding("q", "quit", "Quit"),
        Binding("ctrl+c", "quit", "Quit", show=False, priority=True),
        Binding("p", "toggle_plot", "Plot"),
        Binding("c", "next_cylinder", "Next cylinder"),
    ]

    def __init__(self, listener: BusListener, period: float = 0.25, plot: bool = False,
                 where: str = "") -> None:
        super().__init__()
        self.listener, self.period, self.plot, self.where = listener, period, plot, where
        self.chart_cylinder: int | None = None
        self.last_snapshot: dict | None = None

    def compose(self) -> ComposeResult:
        yield Static(id="bus")
        yield Static(id="engine")
        yield DataTable(id="cylinders", cursor_type="none", zebra_stripes=True)
        yield DataTable(id="nodes", cursor_type="none")
        yield Static(id="faults")
        with Vertical(id="plot"):
            yield StripChart(id="chart")
            yield Static("spark advance, °BTDC", id="spark-label")
            yield Sparkline([], id="spark")
        yield Footer()

    def on_mount(self) -> None:
        self.sub_title = self.where
        self.query_one("#cylinders", DataTable).add_columns(*(h for h, _, _ in CYLINDER_COLUMNS))
        self.query_one("#nodes", DataTable).add_columns(*(h for h, _ in NODE_COLUMNS))
        self.query_one("#plot").display = self.plot
        self.refresh_view()
        self.set_interval(self.period, self.refresh_view)

    def refresh_view(self) -> None:
        snap = self.listener.snapshot(history=self.plot)
        self.last_snapshot = snap
        bus = bus_line(snap)
        if snap.get("bus_error"):
            bus += f"  {snap['bus_error']}"
        self.query_one("#bus", Static).update(f"{self.where}  {bus}".strip())
        self.query_one("#engine", Static).update(engine_line(snap))
        _fill(self.query_one("#cylinders", DataTable),
              [(str(r["cylinder"]), cylinder_cells(r)) for r in snap["cylinders"]])
        rows = []
        for node in snap["nodes"]:
            cells: list = node_cells(node)
            cells[1] = Text(cells[1], style=_STATUS_STYLE.get(node["status"], "dim"))
            rows.append((node["node"], cells))
        _fill(self.query_one("#nodes", DataTable), rows)
        self.query_one("#faults", Static).update(f"faults  {faults_line(snap)}")
        if self.plot:
            self._plot(snap.get("history", {}))

    def _plot(self, history: dict) -> None:
        cylinders = sorted(history)
        if self.chart_cylinder not in cylinders:
            self.chart_cylinder = cylinders[0] if cylinders else None
        rows = history.get(self.chart_cylinder, [])
        self.query_one("#chart", StripChart).show(rows, self.chart_cylinder)
        spark = [r["spark_advance_deg"] for r in rows if r["spark_advance_deg"]
                 == r["spark_advance_deg"]][-max(self.size.width - 10, 10):]  # not NaN
        self.query_one("#spark", Sparkline).data = spark
        self.query_one("#spark-label", Static).update(
            f"spark advance, °BTDC: {min(spark):.2f} .. {max(spark):.2f}" if spark
            else "spark advance, °BTDC")

    def action_toggle_plot(self) -> None:
        self.plot = not self.plot
        self.query_one("#plot").display = self.plot
        self.refresh_view()

    def action_next_cylinder(self) -> None:
        history = (self.last_snapshot or {}).get("history", {})
        cylinders = sorted(history)
        if cylinders:
            i = cylinders.index(self.chart_cylinder) if self.chart_cylinder in cylinders else -1
            self.chart_cylinder = cylinders[(i + 1) % len(cylinders)]
            self.refresh_view()

    async def action_quit(self) -> None:
        self.listener.close()
        self.exit()

    def on_unmount(self) -> None:
        self.listener.close()

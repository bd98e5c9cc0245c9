"""The recorder node: listens to everything, logs it, and rebuilds the cycle table.

* ``can.log``: the raw traffic in candump ``-L`` format (python-can's
  ``CanutilsLogWriter``), replayable with ``canplayer`` and readable with
  ``can.LogReader``.
* ``cycles.csv``: one row per cylinder-cycle, rebuilt only from decoded frames
  (EngineState, EcuSpark, HostCorrection, HostReference, PlantTruth, PlantTruthBurn and the
  test-cell commands), the way a lab logger sees the experiment. A cycle whose
  frames did not all arrive is kept with the missing fields empty and counted
  in ``incomplete_rows``.

Memory does not grow with the run's length: a row stays open only while its
cycle is within ``open_cycles`` of the engine's newest (the latest EngineState);
then it can no longer change and is written, in (cycle, cylinder) order, to
``cycles.csv.partial``. A frame that comes for a row already written (a peer
stalled for ``open_cycles`` engine cycles) is still in can.log, and is counted
in ``late_frames``; so is a test-cell change that would have changed written
rows' reference. Both files are written under a temporary name and renamed when
whole, so a crash never leaves a half table under the real name.

It stops after the plant's last frames (a drain after its ``stopping``
heartbeat), or once the plant's heartbeat has stopped (:mod:`dbc.peers`).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from dbc import extend_cycle
from dbc.runtime import NodeBase
from ionspark.canlog import LogFile, can

COLUMNS = (
    "cycle", "cylinder", "rpm", "map_kpa", "spark_advance_deg", "correction_deg",
    "ppp_ref_deg", "ppp_ref_used_deg", "reference_trim_deg", "ppp_est_deg", "ppp_true_deg",
    "mfb50_true_deg", "torque_nm", "imep_bar",
    "water_on", "controller_on", "estimate_status", "ecu_status", "deadline_miss",
    "misfire", "dtd_deg", "dtb_deg", "loop_state",
)
#: The table's columns decoded from one signal each: (message, signal). They are
#: written to their signal's resolution (0.05 deg: two decimals), no float noise.
COLUMN_SIGNALS = {
    "rpm": ("EngineState", "EngineSpeed"), "map_kpa": ("EngineState", "ManifoldPressure"),
    "spark_advance_deg": ("EcuSpark", "SparkAdvance"), "correction_deg": ("EcuSpark", "Correction"),
    "ppp_ref_deg": ("TestCellCommand", "PppReference"),
    "ppp_ref_used_deg": ("HostReference", "PppReferenceUsed"),
    "reference_trim_deg": ("HostReference", "ReferenceTrim"),
    "ppp_est_deg": ("HostCorrection", "PppEstimate"), "ppp_true_deg": ("PlantTruth", "PppTrue"),
    "torque_nm": ("PlantTruth", "BrakeTorque"), "imep_bar": ("PlantTruth", "Imep"),
    "mfb50_true_deg": ("PlantTruthBurn", "Mfb50"),
    "dtd_deg": ("PlantTruthBurn", "FlameDevelopmentAngle"),
    "dtb_deg": ("PlantTruthBurn", "RapidBurnAngle"),
}
ROW_REQUIRES = ("spark_advance_deg", "ppp_est_deg", "ppp_true_deg")
#: Engine cycles behind the newest EngineState whose rows are still open (may still
#: get frames). In lockstep every frame of a cycle comes before the next cycle's
#: trigger; in real time the host answers within the cycle (a deadline miss
#: otherwise), so 64 cycles (1.3 s at 6000 rpm, 7.7 s at 1000) of delay is a peer
#: that stalled, not a late answer. Memory: ~1 kB per open cylinder-cycle.
OPEN_CYCLES = 64


def ecu_status(s: dict) -> str:
    if s["Fallback"]:
        return "fallback"
    parts = ["closed_loop" if s["ClosedLoop"] else "open_loop"]
    if s["ClampActive"]:
        parts.append("clamped")
    if s["RateLimitActive"]:
        parts.append("rate_limited")
    return "+".join(parts)


class RecorderNode(NodeBase):
    name = "recorder"
    dbc_node = "Recorder"
    drain_on_stop = True  # stopped (SIGTERM), it still logs what was already queued

    def __init__(self, out_dir: str | Path | None, classic: bool = False, channel: str = "can0",
                 heartbeat_period_s: float = 0.1, drain_s: float = 0.2, pace: str = "lockstep",
                 cylinders: tuple[int, ...] | None = None, open_cycles: int = OPEN_CYCLES,
                 logs: tuple[str, ...] = ()):
        """``channel``: the interface name the logs give the frames; ``logs``: file
        names of more logs beside can.log, each in the format of its suffix
        (:data:`ionspark.canlog.LOG_FORMATS`)."""
        # it decodes both bus variants: a log may mix FD and classic frames
        super().__init__(classic, heartbeat_period_s, rx_classic=None, pace=pace,
                         cylinders=cylinders)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.open_cycles = open_cycles
        self.open_rows: dict[int, dict[int, dict]] = {}  # cycle -> cylinder -> row
        # (from_cycle, TestCellCommand signals) of every change still needed by an open
        # row: the last one in force at the written rows, and those after it
        self.commands: list[tuple[int, dict]] = []
        self._latest_command: dict | None = None  # the last change heard
        self.closed_through: int | None = None  # every row of a cycle <= this is written
        self.written_rows = 0
        self._written_incomplete = 0
        self.late_frames = 0
        self.late_by_message: dict[str, int] = {}
        self.frames = 0
        self.drain_s = drain_s
        self._cycle_fields: dict[str, tuple[str, int] | None] = {}
        self._last: dict[int, int] = {}
        self.logs: list[LogFile] = []  # can.log first
        self._csv = self._csv_writer = None
        contract = self.rx.contract
        self._decimals = {col: resolution_decimals(contract.message(m).get_signal_by_name(sig))
                          for col, (m, sig) in COLUMN_SIGNALS.items()}
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self.logs = [LogFile(self.out_dir / name, channel)
                         for name in dict.fromkeys(("can.log", *logs))]
            self._csv_tmp = self.out_dir / "cycles.csv.partial"
            self._csv = open(self._csv_tmp, "w", newline="")  # noqa: SIM115 - closed in write
            self._csv_writer = csv.DictWriter(self._csv, fieldnames=COLUMNS,
                                              extrasaction="ignore")
            self._csv_writer.writeheader()

    def can_filters(self) -> None:
        return None  # it hears everything

    def start(self, now: float):
        return [self.start_heartbeat(now)]

    def on_timer(self, now: float):
        if "Plant" in self.peers_gone(now):
            self.stop("the plant's heartbeat stopped")
            return []
        if self.timers.pop_due(now):  # the drain after the plant stopped is over
            self._stopped = True
            return []
        return self.heartbeat_due(now)

    def on_frame(self, msg: can.Message, now: float):
        self.frames += 1
        for log in self.logs:
            log.write(msg)
        if not msg.is_extended_id and self.rx.contract.buffer_for_id(msg.arbitration_id):
            return []  # buffers are logged, not tabulated: no need to decode them
        rx = self.rx.check(msg)
        if rx is None or not rx.ok:
            return []
        self.heard(rx, now)
        s = rx.signals
        name = rx.name
        if name == "HeartbeatPlant":
            if s["NodeState"] == "stopping" and "drain" not in self.timers:
                self.timers.set("drain", now + self.drain_s)  # let the last answers arrive
            elif s["NodeState"] != "stopping":
                # A plant still running: a "stopping" before it was a stray frame whose CRC
                # matched (the drain is longer than a heartbeat period, so it comes in time).
                self.timers.cancel("drain")
            return []
        if name == "TestCellCommand":
            command = (self.from_cycle(name, int(s["FromCycle"]),
                                       max(self._last.values(), default=0)), s)
            # the cyclic repeats of the present state add nothing (and would pile up:
            # they are dated to the test cell's latest cycle, so only what they command
            # tells them from a change)
            if self._latest_command is None or _differs(self._latest_command, s):
                self.commands.append(command)
                self._latest_command = s
                if self._is_closed(command[0]):  # written rows keep the old reference
                    self._late(name)
            return []
        field = self._cycle_field(name)
        if "Cylinder" not in s or field is None:
            return []
        cyl = int(s["Cylinder"])
        row = self._row(cyl, int(s[field[0]]), field[1])
        if row is None:  # its row is written: the frame is in can.log, and counted
            self._late(name)
            return []
        row.update(row_fields(name, s, row))
        if name == "EngineState":
            self._close_through(row["cycle"] - self.open_cycles)
        return []

    def _cycle_field(self, name: str) -> tuple[str, int] | None:
        """(name, width in bits) of a message's cycle signal (16 bits, or the low
        byte where the E2E fields left no room), None if it has none."""
        if name not in self._cycle_fields:
            sig = self.rx.contract.cycle_signal(self.rx.contract.message(name))
            self._cycle_fields[name] = None if sig is None else (sig.name, sig.length)
        return self._cycle_fields[name]

    def _row(self, cylinder: int, raw: int, bits: int) -> dict | None:
        """The open row of the frame's cycle (None: that row is written)."""
        cycle = extend_cycle(raw, self._last.get(cylinder, raw), bits)
        self._last[cylinder] = max(cycle, self._last.get(cylinder, cycle))
        if self._is_closed(cycle):
            return None
        rows = self.open_rows.get(cycle)
        if rows is None:
            rows = self.open_rows[cycle] = {}
        row = rows.get(cylinder)
        if row is None:
            row = rows[cylinder] = {"cycle": cycle, "cylinder": cylinder}
        return row

    def _is_closed(self, cycle: int) -> bool:
        return self.closed_through is not None and cycle <= self.closed_through

    def _late(self, message: str) -> None:
        self.late_frames += 1
        self.late_by_message[message] = self.late_by_message.get(message, 0) + 1

    def _close_through(self, last: int | None) -> None:
        """Write the rows of every cycle up to ``last`` (None: all), in (cycle,
        cylinder) order; from then on they are closed."""
        if last is not None and self.closed_through is not None and last <= self.closed_through:
            return
        cycles = sorted(c for c in self.open_rows if last is None or c <= last)
        if cycles:
            commands = sorted(self.commands, key=lambda c: c[0])
            for cycle in cycles:
                rows = self.open_rows.pop(cycle)
                ref = commanded_at(cycle, commands)[0]
                for cylinder in sorted(rows):
                    self._write_row(rows[cylinder], ref)
        if last is None:
            return
        self.closed_through = last
        # of the changes in force at or before ``last``, only the latest still matters
        # (ties: the last heard, as the stable sort by FromCycle makes it)
        in_force = None
        for command in self.commands:
            if command[0] <= last and (in_force is None or command[0] >= in_force[0]):
                in_force = command
        self.commands = [c for c in self.commands if c[0] > last or c is in_force]

    def _write_row(self, row: dict, ppp_ref: float) -> None:
        row.setdefault("ppp_ref_deg", ppp_ref)
        self.written_rows += 1
        self._written_incomplete += any(k not in row for k in ROW_REQUIRES)
        if self._csv_writer is not None:
            self._csv_writer.writerow({k: _fmt(row.get(k), self._decimals.get(k, 4))
                                       for k in COLUMNS})

    @property
    def rows(self) -> int:
        """Rows of the table so far: written and still open."""
        return self.written_rows + sum(len(r) for r in self.open_rows.values())

    def incomplete_rows(self) -> int:
        return self._written_incomplete + sum(
            1 for rows in self.open_rows.values() for r in rows.values()
            if any(k not in r for k in ROW_REQUIRES))

    def write(self) -> None:
        """Close the logs and cycles.csv (the rows still open written now), each
        renamed into place when whole."""
        for log in self.logs:
            log.close()
        self.logs = []
        if self._csv is None:
            return
        self._close_through(None)
        self._csv.close()
        self._csv = self._csv_writer = None
        self._csv_tmp.replace(self.out_dir / "cycles.csv")

    def summary(self) -> dict:
        return {"node": self.name, "frames": self.frames, "rows": self.rows,
                "incomplete_rows": self.incomplete_rows(),
                # frames for rows already written (they are in can.log, not the table)
                "late_frames": self.late_frames,
                "late_frames_by_message": dict(self.late_by_message),
                "open_cycles": self.open_cycles, "faults": self.faults.as_dict()}


def _differs(a: dict, b: dict) -> bool:
    """Two TestCellCommands command different things (their E2E counter and CRC,
    which every frame changes, and their FromCycle aside)."""
    return any(a[k] != b[k] for k in a if k not in ("Crc", "AliveCounter", "FromCycle"))


def commanded_at(cycle: int, commands: list[tuple[int, dict]]) -> tuple[float, int]:
    """The PPP reference and controller switch the test cell commanded for ``cycle``
    (NaN, 0: none heard); ``commands``: (FromCycle, TestCellCommand signals), sorted
    by FromCycle (of a tie, the last heard wins)."""
    ref, on = math.nan, 0
    for from_cycle, s in commands:
        if from_cycle <= cycle:
            ref, on = s["PppReference"], int(s["ClosedLoopEnable"])
    return ref, on


def row_fields(name: str, s: dict, row: dict) -> dict:
    """The cycle table's fields that message ``name`` (its decoded signals ``s``)
    fills in a cylinder-cycle's ``row`` (which says whether that cycle misfired: no
    burn angles then). The recorder's table and the live monitor's rows both."""
    if name == "EngineState":
        return {"rpm": s["EngineSpeed"], "map_kpa": s["ManifoldPressure"],
                "water_on": int(s["WaterInjection"] > 0)}
    if name == "EcuSpark":
        return {"spark_advance_deg": s["SparkAdvance"], "correction_deg": s["Correction"],
                "controller_on": int(s["ClosedLoop"]), "ecu_status": ecu_status(s),
                "deadline_miss": int(s["DeadlineMiss"])}
    if name == "HostCorrection":
        ok = s["EstimateStatus"] == "ok"
        return {"ppp_est_deg": s["PppEstimate"] if ok else math.nan,
                "estimate_status": s["EstimateStatus"],
                # the host's loop state (pc_host.loop_state); "none": not reported
                "loop_state": s["LoopState"] if s["LoopState"] != "none" else None}
    if name == "HostReference":
        return {"ppp_ref_used_deg": s["PppReferenceUsed"],
                "reference_trim_deg": s["ReferenceTrim"]}
    if name == "PlantTruth":
        return {"ppp_true_deg": s["PppTrue"], "torque_nm": s["BrakeTorque"],
                "imep_bar": s["Imep"], "misfire": int(bool(s["Misfire"]))}
    if name == "PlantTruthBurn":
        mis = row.get("misfire") == 1
        return {"mfb50_true_deg": math.nan if mis else s["Mfb50"],
                "dtd_deg": math.nan if mis else s["FlameDevelopmentAngle"],
                "dtb_deg": math.nan if mis else s["RapidBurnAngle"]}
    return {}


def resolution_decimals(signal) -> int:
    """Decimals that write every value of a cantools signal exactly: those of its
    scale and offset (0.05 -> 2, 0.025 -> 3, 1 -> 0), at most 9."""
    for d in range(10):
        if all(abs(x * 10**d - round(x * 10**d)) < 1e-6 for x in (signal.scale, signal.offset)):
            return d
    return 9


def _fmt(v, decimals: int = 4):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.{decimals}f}"
    return v

"""The recorder node: listens to everything, logs it, and rebuilds the cycle table.

* ``can.log``: the raw traffic in candump ``-L`` format (python-can's
  ``CanutilsLogWriter``), replayable with ``canplayer`` and readable with
  ``can.LogReader``.
* ``cycles.csv``: one row per cylinder-cycle, rebuilt only from decoded frames
  (EngineState, EcuSpark, HostCorrection, HostReference, PlantTruth, PlantTruthBurn and the
  test-cell commands), the way a lab logger sees the experiment. A cycle whose
  frames did not all arrive is kept with the missing fields empty and counted
  in ``incomplete_rows``; files are written under a temporary name and renamed,
  so a crash never leaves a half table under the real name.

It stops after the plant's last frames (a drain after its ``stopping``
heartbeat), or once the plant's heartbeat has stopped (:mod:`dbc.peers`).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import can

from dbc import extend_cycle
from dbc.runtime import NodeBase

COLUMNS = (
    "cycle", "cylinder", "rpm", "map_kpa", "spark_advance_deg", "correction_deg",
    "ppp_ref_deg", "ppp_ref_used_deg", "reference_trim_deg", "ppp_est_deg", "ppp_true_deg",
    "mfb50_true_deg", "torque_nm", "imep_bar",
    "water_on", "controller_on", "estimate_status", "ecu_status", "deadline_miss",
    "misfire", "dtd_deg", "dtb_deg",
)
REQUIRED = ("spark_advance_deg", "ppp_est_deg", "ppp_true_deg")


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
                 cylinders: tuple[int, ...] | None = None):
        # it decodes both bus variants: a log may mix FD and classic frames
        super().__init__(classic, heartbeat_period_s, rx_classic=None, pace=pace,
                         cylinders=cylinders)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.rows: dict[tuple[int, int], dict] = {}
        self.commands: list[tuple[int, dict]] = []  # (from_cycle, TestCellCommand signals)
        self.frames = 0
        self.drain_s = drain_s
        self._cycle_fields: dict[str, tuple[str, int] | None] = {}
        self._last: dict[int, int] = {}
        self.log = None
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self._log_tmp = self.out_dir / "can.log.partial"
            self.log = can.CanutilsLogWriter(str(self._log_tmp), channel=channel)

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
        if self.log is not None:
            self.log.on_message_received(msg)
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
            if not self.commands or _differs(self.commands[-1][1], s):
                self.commands.append(command)
            return []
        field = self._cycle_field(name)
        if "Cylinder" not in s or field is None:
            return []
        cyl = int(s["Cylinder"])
        row = self._row(cyl, int(s[field[0]]), field[1])
        if name == "EngineState":
            row.update(rpm=s["EngineSpeed"], map_kpa=s["ManifoldPressure"],
                       water_on=int(s["WaterInjection"] > 0))
        elif name == "EcuSpark":
            row.update(spark_advance_deg=s["SparkAdvance"], correction_deg=s["Correction"],
                       controller_on=int(s["ClosedLoop"]), ecu_status=ecu_status(s),
                       deadline_miss=int(s["DeadlineMiss"]))
        elif name == "HostCorrection":
            ok = s["EstimateStatus"] == "ok"
            row.update(ppp_est_deg=s["PppEstimate"] if ok else math.nan,
                       estimate_status=s["EstimateStatus"])
        elif name == "HostReference":
            row.update(ppp_ref_used_deg=s["PppReferenceUsed"],
                       reference_trim_deg=s["ReferenceTrim"])
        elif name == "PlantTruth":
            mis = bool(s["Misfire"])
            row.update(ppp_true_deg=s["PppTrue"], torque_nm=s["BrakeTorque"],
                       imep_bar=s["Imep"], misfire=int(mis))
        elif name == "PlantTruthBurn":
            mis = row.get("misfire") == 1
            row.update(mfb50_true_deg=math.nan if mis else s["Mfb50"],
                       dtd_deg=math.nan if mis else s["FlameDevelopmentAngle"],
                       dtb_deg=math.nan if mis else s["RapidBurnAngle"])
        return []

    def _cycle_field(self, name: str) -> tuple[str, int] | None:
        """(name, width in bits) of a message's cycle signal (16 bits, or the low
        byte where the E2E fields left no room), None if it has none."""
        if name not in self._cycle_fields:
            sig = self.rx.contract.cycle_signal(self.rx.contract.message(name))
            self._cycle_fields[name] = None if sig is None else (sig.name, sig.length)
        return self._cycle_fields[name]

    def _row(self, cylinder: int, raw: int, bits: int) -> dict:
        cycle = extend_cycle(raw, self._last.get(cylinder, raw), bits)
        self._last[cylinder] = max(cycle, self._last.get(cylinder, cycle))
        return self.rows.setdefault((cylinder, cycle), {"cycle": cycle, "cylinder": cylinder})

    @staticmethod
    def _reference(cycle: int, commands: list[tuple[int, dict]]) -> tuple[float, int]:
        """The commanded reference and switch at ``cycle`` (``commands`` by FromCycle)."""
        ref, on = math.nan, 0
        for from_cycle, s in commands:
            if from_cycle <= cycle:
                ref, on = s["PppReference"], int(s["ClosedLoopEnable"])
        return ref, on

    def table(self) -> list[dict]:
        rows = []
        commands = sorted(self.commands, key=lambda c: c[0])
        for key in sorted(self.rows, key=lambda k: (k[1], k[0])):
            row = dict(self.rows[key])
            row.setdefault("ppp_ref_deg", self._reference(row["cycle"], commands)[0])
            rows.append(row)
        return rows

    def incomplete_rows(self) -> int:
        return sum(1 for r in self.rows.values() if any(k not in r for k in REQUIRED))

    def write(self) -> None:
        """Close can.log and write cycles.csv (both renamed into place when whole)."""
        if self.out_dir is None:
            return
        if self.log is not None:
            self.log.stop()
            self.log = None
            self._log_tmp.replace(self.out_dir / "can.log")
        tmp = self.out_dir / "cycles.csv.partial"
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            w.writeheader()
            for row in self.table():
                w.writerow({k: _fmt(row.get(k)) for k in COLUMNS})
        tmp.replace(self.out_dir / "cycles.csv")

    def summary(self) -> dict:
        return {"node": self.name, "frames": self.frames, "rows": len(self.rows),
                "incomplete_rows": self.incomplete_rows(), "faults": self.faults.as_dict()}


def _differs(a: dict, b: dict) -> bool:
    """Two TestCellCommands command different things (their E2E counter and CRC,
    which every frame changes, and their FromCycle aside)."""
    return any(a[k] != b[k] for k in a if k not in ("Crc", "AliveCounter", "FromCycle"))


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.4f}"
    return v

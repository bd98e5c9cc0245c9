"""What ``ionspark monitor`` knows of a bus, kept apart from the terminal.

:class:`MonitorState` is fed every frame the monitor receives
(:meth:`MonitorState.on_frame`) and gives, when asked, a JSON-able snapshot of it
(:meth:`MonitorState.snapshot`): no threads, no terminal, no wall clock of its own
(the caller passes ``now``), so it is tested by feeding it a recorded ``can.log``.

It decodes the way the recorder does (:class:`dbc.e2e.Checker` over every message of
both bus variants; the rows of :data:`ionspark.recorder.COLUMNS`, filled from the same
signals), so a cylinder's row for cycle k holds what ``cycles.csv`` holds for it. A
frame it cannot use is counted by reason (:data:`dbc.faults.REASONS`), never raised.
The sample buffers (nine tenths of the traffic) are counted and their length checked,
not decoded.
"""

from __future__ import annotations

import math
from collections import deque

import can

from dbc import FaultCounters, bus_load, extend_cycle, extend_from_cycle, load_contract
from dbc.busload import frame_seconds
from dbc.e2e import Checker
from dbc.peers import dead_after_s, heartbeat_period_s
from ionspark.recorder import commanded_at, row_fields

#: Cycles of each cylinder kept open for late frames (the recorder keeps 64; a live
#: view only needs the newest few).
OPEN_ROWS = 8
#: Width of one bucket of the rate and load measurement, s.
BUCKET_S = 0.25
#: The bit rates a bus is taken to have when nothing says (the virtual bus and vcan
#: have no bit timing): the DBC's buses, CAN FD 500k/2M or classic 500k.
ASSUMED_BITRATES = {False: (500_000, 2_000_000), True: (500_000, 500_000)}
#: A bus silent this long is shown as such.
SILENT_AFTER_S = 1.0
#: The reasons of :data:`dbc.faults.FRAME_REASONS` grouped as the monitor shows them.
FAULT_GROUPS = {
    "malformed": ("bad_length", "decode_error"),
    "e2e": ("bad_crc", "repeated_counter", "stale_counter"),
    "unknown_id": ("unknown_id",),
    "implausible": ("implausible",),
}


class _Node:
    __slots__ = ("name", "period_s", "dead_after_s", "state", "fault_count", "uptime_s",
                 "heard_at", "heartbeats")

    def __init__(self, name: str, period_s: float, dead_s: float) -> None:
        self.name, self.period_s, self.dead_after_s = name, period_s, dead_s
        self.state: str | None = None
        self.fault_count = 0
        self.uptime_s = 0.0
        self.heard_at: float | None = None
        self.heartbeats = 0


class MonitorState:
    """Everything the monitor shows, from the frames it was fed.

    ``classic``: the bus is classic CAN (its expected load is computed so; a
    classic buffer seen says so too). ``bitrate``/``data_bitrate``: the bus's bit
    rates where known, else :data:`ASSUMED_BITRATES` (and the snapshot says
    ``assumed``). ``pace``: the nodes' dead-peer time
    (:func:`dbc.peers.dead_after_s`: 2 s in real time, 30 s in lockstep) after which a
    silent node is shown lost. ``history``: cycles per cylinder kept for the strip
    chart. ``window_s``: the span frames/s and the load are measured over.
    """

    def __init__(self, *, classic: bool = False, bitrate: float | None = None,
                 data_bitrate: float | None = None, pace: str = "realtime",
                 history: int = 200, window_s: float = 1.0) -> None:
        self.contract = load_contract(None)
        self.faults = FaultCounters()
        self.rx = Checker(None, classic=None, faults=self.faults, confirm_new_streams=False)
        self.classic = classic
        assumed = ASSUMED_BITRATES[classic]
        self.assumed_bitrates = bitrate is None
        self.bitrate = float(bitrate or assumed[0])
        self.data_bitrate = float(data_bitrate or (self.bitrate if classic else assumed[1]))
        self.pace = pace
        self.frames = 0
        self.error_frames = 0
        self.first_at: float | None = None
        self.last_at: float | None = None
        self.by_message: dict[str, int] = {}
        self._frame_cost: dict[tuple[int, bool, bool], float] = {}
        self._buffer_ids: dict[int, tuple[str, int, bool]] = {}  # id -> name, length, classic
        for spec in self.contract.buffers:  # their check frames go through the checker
            m = spec.message
            self._buffer_ids[m.frame_id] = (m.name, m.length, spec.classic)
        self._cycle_fields: dict[str, tuple[str, int] | None] = {}
        self.nodes: dict[str, _Node] = {}
        for m in self.contract.db.messages:
            if m.name.startswith("Heartbeat") and len(m.senders) == 1:
                node = m.senders[0]
                period = heartbeat_period_s(self.contract, node)
                self.nodes[m.name] = _Node(node, period, dead_after_s(period, pace))
        self.rows: dict[int, dict[int, dict]] = {}  # cylinder -> cycle -> row
        self._newest: dict[int, int] = {}  # cylinder -> newest cycle heard
        self.history: dict[int, deque] = {}
        self.history_len = history
        self.commands: deque = deque(maxlen=OPEN_ROWS)  # (from_cycle, TestCellCommand)
        self.engine: dict = {}
        self.window_s = window_s
        self._buckets: deque = deque(maxlen=max(1, math.ceil(window_s / BUCKET_S)))
        self._bucket_end: float | None = None
        self._bucket = [0, 0.0]  # frames, bus seconds of the bucket being filled
        self._expected: dict[tuple, float] = {}

    # ------------------------------------------------------------ frames in
    def on_frame(self, msg: can.Message, now: float) -> None:
        """One received frame, at ``now`` (the caller's clock, s). Never raises for
        what a frame holds: what it cannot use is counted."""
        try:
            self._on_frame(msg, now)
        except Exception:  # noqa: BLE001 - a live view must outlive any frame
            self.faults.count("decode_error", f"0x{msg.arbitration_id:X}")

    def _on_frame(self, msg: can.Message, now: float) -> None:
        self.frames += 1
        if self.first_at is None:
            self.first_at = now
        self.last_at = now
        self._account(msg, now)
        if msg.is_error_frame:
            self.error_frames += 1
            return
        if msg.is_remote_frame:
            return
        if not msg.is_extended_id:
            buffer = self._buffer_ids.get(msg.arbitration_id)
            if buffer is not None:
                name, length, classic = buffer
                self.by_message[name] = self.by_message.get(name, 0) + 1
                if classic:
                    self.classic = True
                if len(msg.data) != length:
                    self.faults.count("bad_length", name)
                return
        rx = self.rx.check(msg)
        if rx is None or not rx.ok:
            return
        name, s = rx.name, rx.signals
        self.by_message[name] = self.by_message.get(name, 0) + 1
        node = self.nodes.get(name)
        if node is not None:
            node.state = str(s["NodeState"])
            node.fault_count = int(s["FaultCount"])
            node.uptime_s = float(s["Uptime"])
            node.heard_at = now
            node.heartbeats += 1
            return
        if name == "TestCellCommand":
            self._command(s)
            return
        field = self._cycle_field(name)
        if field is None or "Cylinder" not in s:
            return
        self._fill(name, s, int(s["Cylinder"]), int(s[field[0]]), field[1])

    def _account(self, msg: can.Message, now: float) -> None:
        """Frames and bus time, in buckets of :data:`BUCKET_S`."""
        self._roll(now)
        key = (len(msg.data), bool(msg.is_fd), bool(msg.bitrate_switch))
        cost = self._frame_cost.get(key)
        if cost is None:
            cost = self._frame_cost[key] = frame_seconds(
                key[0], key[1], key[2], self.bitrate, self.data_bitrate)[2]
        self._bucket[0] += 1
        self._bucket[1] += cost

    def _roll(self, now: float) -> None:
        if self._bucket_end is None:
            self._bucket_end = now + BUCKET_S
            return
        if now < self._bucket_end:
            return
        self._buckets.append(tuple(self._bucket))
        self._bucket = [0, 0.0]
        self._bucket_end += BUCKET_S
        gap = int((now - self._bucket_end) // BUCKET_S) + 1 if now >= self._bucket_end else 0
        for _ in range(min(gap, self._buckets.maxlen)):  # silent buckets
            self._buckets.append((0, 0.0))
        self._bucket_end += gap * BUCKET_S

    def _command(self, s: dict) -> None:
        engine_cycle = max(self._newest.values(), default=0)
        bits = self.contract.message("TestCellCommand").get_signal_by_name("FromCycle").length
        from_cycle = extend_from_cycle(int(s["FromCycle"]), engine_cycle, bits)
        what = {k: s[k] for k in ("ClosedLoopEnable", "FeedbackSource", "PppReference",
                                  "WaterInjection")}
        if not self.commands or self.commands[-1][1] != what:
            self.commands.append((from_cycle, what))

    def _cycle_field(self, name: str) -> tuple[str, int] | None:
        if name not in self._cycle_fields:
            sig = self.contract.cycle_signal(self.contract.message(name))
            self._cycle_fields[name] = None if sig is None else (sig.name, sig.length)
        return self._cycle_fields[name]

    def _fill(self, name: str, s: dict, cyl: int, raw: int, bits: int) -> None:
        newest = self._newest.get(cyl)
        cycle = extend_cycle(raw, raw if newest is None else newest, bits)
        if newest is None or cycle > newest:
            self._newest[cyl] = newest = cycle
            rows = self.rows.setdefault(cyl, {})
            for old in [c for c in rows if c <= cycle - OPEN_ROWS]:
                del rows[old]
        elif cycle <= newest - OPEN_ROWS:
            return  # too late for a live view
        row = self.rows[cyl].setdefault(cycle, {"cycle": cycle, "cylinder": cyl})
        row.update(row_fields(name, s, row))
        if name == "EngineState":
            self.engine = {"cycle": cycle, "cylinder": cyl, "rpm": s["EngineSpeed"],
                           "map_kpa": s["ManifoldPressure"],
                           "water_pct": s["WaterInjection"]}
        elif name == "HostCorrection" and not row.get("_in_history"):
            row["_in_history"] = True  # the host answered: the cycle is done
            hist = self.history.get(cyl)
            if hist is None:
                hist = self.history[cyl] = deque(maxlen=self.history_len)
            hist.append(row)

    # ------------------------------------------------------------ snapshot out
    def reference(self, cycle: int, commands: list | None = None) -> float:
        """The PPP reference the test cell commanded for ``cycle`` (NaN: none heard);
        ``commands``: :attr:`commands` sorted by their FromCycle, if the caller has them."""
        return commanded_at(cycle, commands or sorted(self.commands, key=lambda c: c[0]))[0]

    def _shown(self, row: dict) -> dict:
        out = {k: v for k, v in row.items() if not k.startswith("_")}
        out["ppp_ref_deg"] = self.reference(row["cycle"])
        return out

    def cylinder_row(self, cyl: int) -> dict:
        """The newest cycle of ``cyl`` the host answered (else its newest), as a
        ``cycles.csv`` row."""
        rows = self.rows[cyl]
        done = [c for c, r in rows.items() if "estimate_status" in r]
        return self._shown(rows[max(done) if done else max(rows)])

    def snapshot(self, now: float, history: bool = False) -> dict:
        """What there is to show at ``now``: JSON-able (NaN where a value is missing)."""
        self._roll(now)
        silent = None if self.last_at is None else now - self.last_at
        span = len(self._buckets) * BUCKET_S
        frames = sum(b[0] for b in self._buckets)
        busy = sum(b[1] for b in self._buckets)
        snap = {
            "t_s": 0.0 if self.first_at is None else now - self.first_at,
            "frames": self.frames,
            "silent_s": silent,
            "silent": silent is None or silent >= SILENT_AFTER_S,
            "bus": self._bus(frames / span if span else math.nan,
                             busy / span if span else math.nan),
            "engine": dict(self.engine),
            "controller": dict(self.commands[-1][1]) if self.commands else {},
            "cylinders": [self.cylinder_row(c) for c in sorted(self.rows)],
            "nodes": [self._node(n, now) for n in self.nodes.values()],
            "faults": self._faults(),
            "messages": dict(sorted(self.by_message.items())),
        }
        if history:
            commands = sorted(self.commands, key=lambda c: c[0])
            nan = math.nan
            snap["history"] = {
                cyl: [{"cycle": r["cycle"], "ppp_est_deg": r.get("ppp_est_deg", nan),
                       "ppp_ref_deg": self.reference(r["cycle"], commands),
                       "ppp_ref_used_deg": r.get("ppp_ref_used_deg", nan),
                       "ppp_true_deg": r.get("ppp_true_deg", nan),
                       "spark_advance_deg": r.get("spark_advance_deg", nan)} for r in hist]
                for cyl, hist in sorted(self.history.items())}
        return snap

    def _bus(self, frames_per_s: float, load: float) -> dict:
        out = {"frames_per_s": frames_per_s, "load": load, "classic": self.classic,
               "bitrate": self.bitrate,
               "data_bitrate": None if self.classic else self.data_bitrate,
               "assumed_bitrates": self.assumed_bitrates, "expected_load": math.nan}
        rpm, cylinders = self.engine.get("rpm"), len(self.rows)
        if rpm and cylinders:
            key = (round(rpm, -1), cylinders, self.classic)
            if key not in self._expected:
                if len(self._expected) > 64:
                    self._expected.clear()
                self._expected[key] = bus_load(key[0], cylinders, self.classic, self.bitrate,
                                               self.data_bitrate)["load"]
            out["expected_load"] = self._expected[key]
        return out

    @staticmethod
    def _node(n: _Node, now: float) -> dict:
        if n.heard_at is None:
            return {"node": n.name, "status": "unheard", "state": None, "age_s": None,
                    "fault_count": None, "uptime_s": None}
        age = now - n.heard_at
        status = n.state
        if age >= n.dead_after_s:
            status = "ended" if n.state == "stopping" else "lost"
        return {"node": n.name, "status": status, "state": n.state, "age_s": age,
                "late": age >= 3 * n.period_s, "fault_count": n.fault_count,
                "uptime_s": n.uptime_s, "dead_after_s": n.dead_after_s}

    def _faults(self) -> dict:
        counts = dict(self.faults)
        return {"total": self.faults.total, "error_frames": self.error_frames,
                "groups": {g: sum(counts[r] for r in reasons)
                           for g, reasons in FAULT_GROUPS.items()},
                "counts": {k: v for k, v in counts.items() if v},
                "by_message": self.faults.by_message(),
                "nodes": {n.name: n.fault_count for n in self.nodes.values()
                          if n.heard_at is not None}}

"""The replayed node's frames against the recorded ones: bit for bit, and per cycle.

Frames are paired by message, cylinder and (extended) cycle; a pair is identical
when ID, flags (extended, FD, bit-rate switch, remote) and every data byte
(E2E counter and CRC included) are. The per-cycle table puts the recorded and the
replayed values of the node's per-combustion answer side by side (the host's
``HostCorrection``: correction, PPP estimate, status; the ECU's ``EcuSpark``: spark
advance, correction, status), with their difference (replayed - recorded) and,
for reference, the true PPP of the log's ``PlantTruth`` frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can

from dbc import extend_cycle, load_contract
from ionspark.recorder import ecu_status


@dataclass(frozen=True)
class AnswerSpec:
    """The node's per-combustion answer: its message, the compared values (column
    stem, signal) and how its status reads."""

    message: str
    values: tuple[tuple[str, str], ...]
    compared: tuple[str, ...]  # every message whose frames are compared bit for bit

    def status(self, signals: dict) -> str:
        if self.message == "EcuSpark":
            return ecu_status(signals)
        return str(signals["EstimateStatus"])

    def value(self, column: str, signals: dict) -> float:
        signal = dict(self.values)[column]
        v = float(signals[signal])
        if signal == "PppEstimate" and str(signals["EstimateStatus"]) != "ok":
            return math.nan  # the host sends 0 when it has no estimate
        return v


ANSWERS = {
    "host": AnswerSpec("HostCorrection", (("correction_deg", "Correction"),
                                          ("ppp_est_deg", "PppEstimate")),
                       ("HostCorrection", "HostReference")),
    "ecu": AnswerSpec("EcuSpark", (("spark_advance_deg", "SparkAdvance"),
                                   ("correction_deg", "Correction")), ("EcuSpark",)),
}


def table_columns(role: str) -> tuple[str, ...]:
    """The per-cycle table's columns for a node ``role``."""
    cols = ["cycle", "cylinder"]
    for column, _ in ANSWERS[role].values:
        cols += [f"recorded_{column}", f"replayed_{column}", f"{column.removesuffix('_deg')}"
                 f"_diff_deg"]
    return (*cols, "recorded_status", "replayed_status", "ppp_true_deg", "identical")


class _Decoder:
    """Decodes a stream of frames, extending each message's cycle field against the
    newest cycle of its cylinder (the low byte of the truth frames included)."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.contract = load_contract(None)
        wanted = {*names, "EngineState", "PlantTruth"}
        self._by_id = {m.frame_id: m for m in self.contract.db.messages if m.name in wanted}
        self._cycle = {m.name: self.contract.cycle_signal(m) for m in self.contract.db.messages}
        self._last: dict[int, int] = {}
        self.undecodable = 0

    def decode(self, msg: can.Message):
        """(name, cylinder, full cycle, signals), or None for a frame that is not a
        scalar DBC message with a cylinder and a cycle (buffers, heartbeats, ...)."""
        m = self._by_id.get(msg.arbitration_id)
        if m is None or msg.is_extended_id or msg.is_error_frame or self._cycle[m.name] is None:
            return None
        try:
            s = m.decode(bytes(msg.data), decode_choices=True, scaling=True)
            cylinder, raw = int(s["Cylinder"]), int(s[self._cycle[m.name].name])
        except Exception:  # noqa: BLE001 - a truncated or garbled frame
            self.undecodable += 1
            return None
        bits = self._cycle[m.name].length
        cycle = extend_cycle(raw, self._last.get(cylinder, raw), bits)
        self._last[cylinder] = max(cycle, self._last.get(cylinder, cycle))
        return m.name, cylinder, cycle, s


def _same(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id == b.arbitration_id and a.is_extended_id == b.is_extended_id
            and bool(a.is_fd) == bool(b.is_fd) and bool(a.bitrate_switch) == bool(b.bitrate_switch)
            and a.is_remote_frame == b.is_remote_frame and bytes(a.data) == bytes(b.data))


def _keyed(frames: list[can.Message], names: tuple[str, ...]) -> tuple[dict, dict]:
    """{(name, cylinder, cycle): [frame, ...]} of the messages ``names``, and
    {(cylinder, cycle): signals} of the truth frames (the frames in their order)."""
    dec = _Decoder(names)
    keyed: dict = {}
    truth: dict = {}
    for msg in frames:
        d = dec.decode(msg)
        if d is None:
            continue
        name, cylinder, cycle, s = d
        if name in names:
            keyed.setdefault((name, cylinder, cycle), []).append((msg, s))
        elif name == "PlantTruth":
            truth[(cylinder, cycle)] = s
    return keyed, truth


def compare(role: str, log_frames: list[can.Message], replayed: list[can.Message]):
    """``(frames, rows)``: per message of ``role``'s answers, counts of recorded,
    replayed, identical and differing frames (and the first difference); and the
    per-cycle table (dicts of :func:`table_columns`), in (cycle, cylinder) order."""
    spec = ANSWERS[role]
    rec, truth = _keyed(log_frames, spec.compared)
    rep, _ = _keyed(replayed, spec.compared)
    frames: dict[str, dict] = {}
    for name in spec.compared:
        keys_rec = {k for k in rec if k[0] == name}
        keys_rep = {k for k in rep if k[0] == name}
        n_rec = sum(len(rec[k]) for k in keys_rec)
        n_rep = sum(len(rep[k]) for k in keys_rep)
        identical, first = 0, None
        for k in sorted(keys_rec & keys_rep, key=lambda k: (k[2], k[1])):
            for (a, _), (b, _) in zip(rec[k], rep[k], strict=False):
                if _same(a, b):
                    identical += 1
                elif first is None:
                    first = {"cylinder": k[1], "cycle": k[2], "recorded": a.data.hex(),
                             "replayed": b.data.hex()}
        frames[name] = {"recorded": n_rec, "replayed": n_rep, "identical": identical,
                        "only_recorded": len(keys_rec - keys_rep),
                        "only_replayed": len(keys_rep - keys_rec), "first_difference": first}
    rows = []
    keys = sorted({k[1:] for k in rec if k[0] == spec.message}
                  | {k[1:] for k in rep if k[0] == spec.message}, key=lambda k: (k[1], k[0]))
    for cylinder, cycle in keys:
        a = rec.get((spec.message, cylinder, cycle))
        b = rep.get((spec.message, cylinder, cycle))
        row = {"cycle": cycle, "cylinder": cylinder}
        for column, _ in spec.values:
            va = spec.value(column, a[-1][1]) if a else math.nan
            vb = spec.value(column, b[-1][1]) if b else math.nan
            row[f"recorded_{column}"], row[f"replayed_{column}"] = va, vb
            row[f"{column.removesuffix('_deg')}_diff_deg"] = vb - va
        row["recorded_status"] = spec.status(a[-1][1]) if a else ""
        row["replayed_status"] = spec.status(b[-1][1]) if b else ""
        t = truth.get((cylinder, cycle))
        row["ppp_true_deg"] = (math.nan if t is None or int(t["Misfire"])
                               else float(t["PppTrue"]))
        row["identical"] = int(bool(a and b and _same(a[-1][0], b[-1][0])))
        rows.append(row)
    return frames, rows


def _moments(values: list[float]) -> dict:
    d = [x for x in values if math.isfinite(x)]
    return {"cycles": len(d), "mean_deg": sum(d) / len(d) if d else None,
            "rms_deg": math.sqrt(sum(x * x for x in d) / len(d)) if d else None}


def differences(role: str, rows: list[dict]) -> dict:
    """Per compared value: cycles with both, max |diff|, mean and RMS diff (None
    where no cycle has both); the host's PPP estimates against the true PPP
    (recorded and replayed: cycles, mean, RMS); the cycles whose status changed."""
    out: dict = {}
    for column, _ in ANSWERS[role].values:
        key = f"{column.removesuffix('_deg')}_diff_deg"
        d = [r[key] for r in rows if math.isfinite(r[key])]
        out[column] = {"cycles": len(d),
                       "max_abs_diff": max((abs(x) for x in d), default=None),
                       "mean_diff": sum(d) / len(d) if d else None,
                       "rms_diff": math.sqrt(sum(x * x for x in d) / len(d)) if d else None}
    if role == "host":  # each estimate against the truth of the log's PlantTruth frames
        out["ppp_est_minus_true"] = {
            side: _moments([r[f"{side}_ppp_est_deg"] - r["ppp_true_deg"] for r in rows])
            for side in ("recorded", "replayed")}
    out["status_changed"] = sum(1 for r in rows if r["recorded_status"] and r["replayed_status"]
                                and r["recorded_status"] != r["replayed_status"])
    return out

"""Random traffic for a live bus: what a noisy bench bus, a stray node or an attacker sends.

:class:`FrameFuzzer` makes seeded, reproducible frames of four kinds, in equal
shares unless told otherwise:

* ``payload``: a DBC ID with its own length and random bytes (on E2E messages a
  CRC that matches 1 time in 256, then a random counter and random values);
* ``length``: a DBC ID with a length the DBC does not give it;
* ``standard``: a random 11-bit ID the DBC does not define, random length;
* ``extended``: a random 29-bit ID, random length.

Lengths are what the frame can carry: 0-8 bytes on a classic bus, the CAN FD
lengths (0-8, 12, 16, 20, 24, 32, 48, 64) on an FD bus, where frames are FD
with a random bit-rate switch. :func:`run_fuzzer` sends them on a python-can
bus at a given rate until stopped; :class:`FuzzLog` counts what went out, per
kind and per DBC message, so a test can hold the receivers' fault counters
against it.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import can
import numpy as np

from .contract import load_database

KINDS = ("payload", "length", "standard", "extended")
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


@dataclass
class FuzzLog:
    """What the fuzzer sent: counts per kind and per (DBC message, kind)."""

    sent: int = 0
    send_errors: int = 0
    by_kind: Counter = field(default_factory=Counter)
    by_message: Counter = field(default_factory=Counter)  # (name, kind) for DBC IDs

    def as_dict(self) -> dict:
        return {"sent": self.sent, "send_errors": self.send_errors,
                "by_kind": dict(self.by_kind),
                "by_message": {f"{n}/{k}": v for (n, k), v in sorted(self.by_message.items())}}


class FrameFuzzer:
    """Seeded random frames for one bus variant (``classic``: 8-byte frames only)."""

    def __init__(self, seed: int = 0, classic: bool = False,
                 weights: dict[str, float] | None = None,
                 messages: tuple[str, ...] | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.classic = classic
        db = load_database(None)  # every message of the file: both variants' IDs
        self.messages = [m for m in db.messages if messages is None or m.name in messages]
        if not self.messages:
            raise ValueError("no DBC message to fuzz")
        self._ids = {(m.frame_id, m.is_extended_frame) for m in db.messages}
        w = np.array([(weights or {}).get(k, 1.0) for k in KINDS], dtype=float)
        if (w < 0).any() or w.sum() <= 0:
            raise ValueError("fuzz weights must be non-negative and not all zero")
        self._p = w / w.sum()
        self.lengths = tuple(range(9)) if classic else FD_LENGTHS

    def frame(self) -> tuple[can.Message, str, str | None]:
        """One random frame, its kind and the DBC message whose ID it uses (or None)."""
        rng = self.rng
        kind = KINDS[int(rng.choice(len(KINDS), p=self._p))]
        name = None
        if kind in ("payload", "length"):
            m = self.messages[int(rng.integers(len(self.messages)))]
            name, frame_id, extended = m.name, m.frame_id, m.is_extended_frame
            if kind == "payload":
                length = m.length
            else:
                length = int(rng.choice([n for n in self.lengths if n != m.length]))
        else:
            extended = kind == "extended"
            while True:
                frame_id = int(rng.integers(1 << 29 if extended else 1 << 11))
                if (frame_id, extended) not in self._ids:
                    break
            length = int(rng.choice(self.lengths))
        fd = not self.classic and (length > 8 or bool(rng.integers(2)))
        msg = can.Message(arbitration_id=frame_id, is_extended_id=extended, is_fd=fd,
                          bitrate_switch=fd and bool(rng.integers(2)),
                          data=rng.integers(0, 256, length, dtype=np.uint8).tobytes())
        return msg, kind, name


def run_fuzzer(bus: can.BusABC, fuzzer: FrameFuzzer, rate_per_s: float,
               stop: threading.Event, log: FuzzLog | None = None,
               max_frames: int | None = None) -> FuzzLog:
    """Send ``fuzzer``'s frames on ``bus`` at ``rate_per_s`` (paced on the monotonic
    clock, bursts to catch up) until ``stop`` is set or ``max_frames`` went out."""
    if rate_per_s <= 0:
        raise ValueError("the fuzz rate must be positive")
    log = log if log is not None else FuzzLog()
    t0 = time.monotonic()
    while not stop.is_set() and (max_frames is None or log.sent < max_frames):
        due = t0 + log.sent / rate_per_s
        wait = due - time.monotonic()
        if wait > 0 and stop.wait(wait):
            break
        msg, kind, name = fuzzer.frame()
        try:
            bus.send(msg, timeout=0.1)
        except can.CanError:
            log.send_errors += 1
            continue
        log.sent += 1
        log.by_kind[kind] += 1
        if name is not None:
            log.by_message[(name, kind)] += 1
    return log



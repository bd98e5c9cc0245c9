"""What a running experiment shows: the progress line and the ``--status`` JSON lines."""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from pathlib import Path


# ------------------------------------------------------------------ one process
class Progress:
    """Progress on stderr: one line rewritten twice a second on a terminal; on a
    pipe or a log file a new line every ``log_period_s`` (no \\r soup in CI logs).
    With ``usable`` (the host's usable estimates and all its estimates while the ECU
    applied corrections), the share so far: a long run whose loop does not close
    shows it while it runs, not only at the end."""

    def __init__(self, total: int, enabled: bool, log_period_s: float = 10.0):
        self.total, self.enabled = total, enabled and total > 0
        self.tty = sys.stderr.isatty()
        self.period = 0.5 if self.tty else log_period_s
        self.t0 = time.monotonic()
        self._last = 0.0 if self.tty else self.t0
        self._shown = -1
        self._usable: tuple[int, int] | None = None
        self._first: tuple[float, int] | None = None  # (time, count) the cycles began

    def update(self, done: int, force: bool = False,
               usable: tuple[int, int] | None = None) -> None:
        now = time.monotonic()
        usable = self._usable = usable if usable is not None else self._usable
        if not self.enabled or (not force and now - self._last < self.period):
            return
        if not self.tty and done == self._shown:
            return
        self._last, self._shown = now, done
        if done and self._first is None:
            self._first = (now, done)
        # the rate since the first cycle: the start-up (the first run on a machine
        # compiles the kernels for a minute) is not the loop's speed
        rate = 0.0
        if self._first is not None and now > self._first[0]:
            rate = (done - self._first[1]) / (now - self._first[0])
        if done >= self.total:  # all in before a second reading: the whole run's rate
            rate = rate or done / max(now - self.t0, 1e-9)
            eta = "done"
        else:
            eta = (f"eta {(self.total - done) / rate:5.1f} s" if rate > 0
                   else "first cycle" if done else "starting")
        line = f"  {done}/{self.total} cylinder-cycles  {rate:7.0f}/s  {eta} "
        if usable is not None and usable[1]:
            line += f" loop on: {100 * usable[0] / usable[1]:3.0f} % usable "
        sys.stderr.write(f"\r{line}" if self.tty else f"{line.rstrip()}\n")
        sys.stderr.flush()

    def close(self, done: int) -> None:
        if self.enabled:
            self.update(done, force=True)
            if self.tty:
                sys.stderr.write("\n")


def _rss_mb() -> float | None:
    """This process's resident set size now (Linux), in MB."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


class RunStatus:
    """``ionspark run --status FILE``: every ``period_s`` a JSON line with how the
    run is doing, read from the nodes' counters by the launcher's own thread
    (the nodes are not touched, nor slowed): elapsed time, cylinder-cycles,
    the process's RSS, deadline misses, missed spark latches and plant
    overruns (totals so far), the host's latency over the interval since the
    last line (from its histogram: p50/p99/max, within one bin), the
    recorder's open cycles, rows written and late frames, the frames
    waiting in each node's receive queue, and the host's estimates while the
    ECU applied corrections over the interval and the share of them usable
    (a long run whose loop stops closing shows it within one period). A last
    line with ``"end": true`` after the loop stopped. For soaks and long
    hardware-in-the-loop runs."""

    def __init__(self, path: Path, period_s: float, nodes: dict, buses: dict):
        self.path = path
        self.file = open(path, "w", buffering=1)  # noqa: SIM115 - closed in close()
        self.period_s, self.nodes, self.buses = period_s, nodes, buses
        self.start(time.monotonic())
        self._latency = nodes["host"].latency_ms.snapshot()
        self._loop = (0, 0)  # the host's (usable, all) estimates with the loop on, so far

    def start(self, t0: float) -> None:
        self.t0, self.next = t0, t0 + self.period_s

    def poll(self, now: float, end: bool = False) -> None:
        if self.file is None or (not end and now < self.next):
            return
        try:
            self._write(now, end)
        except OSError as exc:  # a full disk ends the status lines, not the run
            print(f"ionspark run: --status {self.path}: {exc}; no more status lines",
                  file=sys.stderr)
            self.close()

    def _write(self, now: float, end: bool) -> None:
        self.next = now + self.period_s
        plant, ecu, host, rec = (self.nodes[r] for r in ("plant", "ecu", "host", "recorder"))
        counts, bounds = host.latency_ms.since(self._latency)
        self._latency = [a + b for a, b in zip(self._latency, counts, strict=True)]
        loop = (host.applied_ok, host.applied_estimates)
        usable, estimates = (a - b for a, b in zip(loop, self._loop, strict=True))
        self._loop = loop

        def ms(x: float) -> float | None:
            return x if math.isfinite(x) else None

        line = {
            "t_s": round(now - self.t0, 3), "cylinder_cycles": plant.published,
            "rss_mb": _rss_mb(), "deadline_misses": ecu.deadline_misses,
            "spark_missing": plant.spark_missing, "plant_overruns": plant.overruns,
            "host_latency_ms": {"n": sum(counts),
                                **{k: ms(host.latency_ms.percentile(q, counts, bounds))
                                   for k, q in (("p50", 50), ("p99", 99), ("max", 100))}},
            "recorder_open_cycles": len(rec.open_rows), "recorder_rows": rec.written_rows,
            "late_frames": rec.late_frames,
            "rx_backlog": {r: b.queue.qsize() for r, b in self.buses.items()},
            "loop_on_estimates": estimates,
            "loop_on_usable_share": usable / estimates if estimates else None,
        }
        if end:
            line["end"] = True
        self.file.write(json.dumps(line) + "\n")

    def close(self) -> None:
        if self.file is not None:
            with contextlib.suppress(OSError):
                self.file.close()
            self.file = None


def progress_from_file(out_dir: Path) -> int:
    try:
        return int((out_dir / "plant.progress").read_text() or 0)
    except (OSError, ValueError):
        return 0


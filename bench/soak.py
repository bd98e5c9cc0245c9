"""Soak: memory does not grow with run length, and a long real-time run stays healthy.

    python bench/soak.py                       # both parts: ~4 min lockstep + 10 min real time
    python bench/soak.py --seconds 60          # a shorter real-time part
    python bench/soak.py --skip-realtime       # lockstep only (or --skip-lockstep)

1. **Lockstep, long against short.** ``ionspark run --scenario controller-on`` for
   ``--baseline-cycles`` (10,000) and ``--cycles`` (100,000) engine cycles, each in a
   fresh process (peak RSS from ``os.wait4``: that child's own ``ru_maxrss``, the
   post-run analysis included). Figure: the long run's peak RSS as a ratio to the
   short one's, measured in the same invocation (goal <= 1.2), and what each extra
   cylinder-cycle cost; every row present (``cycles.csv`` has cycles x cylinders
   rows, no incomplete row, no late frame).
2. **Real time.** ``--pace realtime`` at ``--rpm`` (3000) with ``--cylinders`` (4)
   for ``--seconds`` (600). The run writes a status line every ``--period`` s
   (``ionspark run --status FILE``: the launcher's own thread reads the nodes'
   counters, the loop is not touched); each becomes a row of the table as it
   arrives: RSS, host latency p50/p99/max of the interval, deadline misses,
   missed spark latches and plant overruns of the interval, the recorder's open
   cycles and the longest receive queue of a node. Baseline: the first interval
   (RSS and p99 as ratios to it). Soak verdict: memory flat (the last RSS within
   5 % of the first interval's), every row present, and no drift (the median p99
   of the last third of the intervals within 1.5x of the first third's); beside
   it, whether the deadline misses stayed under ``--max-miss-rate`` (on a shared
   machine they follow the other load: see the plant overruns).

Benchmarks print figures, they are not timed tests. The last line is a JSON
object with the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "controller-on"
RSS_GOAL = 1.2  # long / short peak RSS, lockstep
RSS_FLAT = 1.05  # real time: last RSS / first interval's
P99_DRIFT = 1.5  # real time: host p99, last third of the run / first third


def run(out: Path, argv: list[str], period: float, show) -> dict:
    """``ionspark run`` in a fresh process; status lines passed to ``show`` as they come.
    Returns its summary, status lines and peak RSS (MB)."""
    status = out / "status.jsonl"
    cmd = [sys.executable, "-m", "ionspark", "run", "--scenario", SCENARIO, *argv,
           "--out", str(out), "--quiet", "--no-plots", "--status", str(status),
           "--status-period", str(period)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    lines: list[dict] = []
    offset = 0
    while True:
        pid, code, usage = os.wait4(proc.pid, os.WNOHANG)
        offset = _tail(status, offset, lines, show)
        if pid:
            break
        time.sleep(0.5)
    proc.returncode = os.waitstatus_to_exitcode(code)
    err = proc.stderr.read().decode(errors="replace").strip()
    if proc.returncode != 0:
        raise SystemExit(f"soak: {' '.join(cmd)} exited with {proc.returncode}: {err[-500:]}")
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "cycles.csv") as f:
        rows = sum(1 for _ in f) - 1
    return {"summary": summary, "status": lines, "rows": rows,
            "peak_rss_mb": usage.ru_maxrss / 1024, "wall_s": time.monotonic() - t0}


def _tail(path: Path, offset: int, lines: list[dict], show) -> int:
    try:
        with open(path) as f:
            f.seek(offset)
            while (line := f.readline()).endswith("\n"):
                offset = f.tell()
                lines.append(json.loads(line))
                show(lines[-1])
    except FileNotFoundError:
        pass
    return offset


def rows_complete(r: dict, expected: int) -> bool:
    rec = r["summary"]["nodes"]["recorder"]
    return r["rows"] == expected and rec["incomplete_rows"] == 0 and rec["late_frames"] == 0


# ------------------------------------------------------------------ lockstep
def lockstep(args, tmp: Path) -> dict:
    print(f"lockstep {SCENARIO}, {args.lockstep_cylinders} cylinder(s): "
          f"{args.baseline_cycles} then {args.cycles} cycles, each in a fresh process")
    runs = {}
    for n in (args.baseline_cycles, args.cycles):
        total = n * args.lockstep_cylinders

        def show(s, n=n, total=total):
            print(f"  {n:>7} cycles: {s['cylinder_cycles']:>8}/{total} cylinder-cycles  "
                  f"{s['t_s']:6.0f} s  RSS {s['rss_mb']:6.1f} MB", flush=True)

        runs[n] = r = run(tmp / f"lockstep_{n}", ["--cycles", str(n), "--cylinders",
                                                  str(args.lockstep_cylinders)],
                          args.period, show)
        r["complete"] = rows_complete(r, total)
        loop = [s["rss_mb"] for s in r["status"]]  # the end line: as the loop stopped
        r["loop_rss_first_mb"] = loop[0] if loop else math.nan
        r["loop_rss_last_mb"] = loop[-1] if loop else math.nan
    short, long = runs[args.baseline_cycles], runs[args.cycles]
    ratio = long["peak_rss_mb"] / short["peak_rss_mb"]
    extra = (args.cycles - args.baseline_cycles) * args.lockstep_cylinders
    per_cycle = (long["peak_rss_mb"] - short["peak_rss_mb"]) * 2**20 / extra
    print(f"\n  {'cycles':>8} {'wall s':>7} {'cyl-cyc/s':>9} {'peak RSS MB':>11} "
          f"{'ratio':>6} {'loop RSS first-last MB':>22}  rows")
    for n, r in runs.items():
        s = r["summary"]
        print(f"  {n:>8} {r['wall_s']:7.1f} {s['cylinder_cycles_per_s']:9.0f} "
              f"{r['peak_rss_mb']:11.1f} {r['peak_rss_mb'] / short['peak_rss_mb']:6.2f} "
              f"{r['loop_rss_first_mb']:10.1f} - {r['loop_rss_last_mb']:<9.1f}  "
              f"{r['rows']} ({'all' if r['complete'] else 'MISSING/INCOMPLETE'})")
    ok = ratio <= RSS_GOAL and short["complete"] and long["complete"]
    print(f"  peak RSS {args.cycles} / {args.baseline_cycles} cycles = {ratio:.3f} "
          f"(goal <= {RSS_GOAL}); {per_cycle:+.0f} B per extra cylinder-cycle -> "
          f"{'PASS' if ok else 'FAIL'}\n")
    return {"baseline_cycles": args.baseline_cycles, "cycles": args.cycles,
            "cylinders": args.lockstep_cylinders,
            "baseline_peak_rss_mb": short["peak_rss_mb"], "peak_rss_mb": long["peak_rss_mb"],
            "peak_rss_ratio": ratio, "bytes_per_extra_cylinder_cycle": per_cycle,
            "loop_rss_mb": [long["loop_rss_first_mb"], long["loop_rss_last_mb"]],
            "rows_complete": short["complete"] and long["complete"], "pass": ok}


# ------------------------------------------------------------------ real time
COLUMNS = ("t s", "cyl-cycles", "RSS MB", "xRSS0", "p50 ms", "p99 ms", "max ms", "xp99_0",
           "misses", "no spark", "overruns", "open cyc", "backlog")


def realtime(args, tmp: Path) -> dict:
    cycles = max(1, round(args.seconds * args.rpm / 120.0))
    total = cycles * args.cylinders
    print(f"real time {SCENARIO}: {args.cylinders} cylinders x {args.rpm:g} rpm for "
          f"{args.seconds:g} s ({total} cylinder-cycles), a row every {args.period:g} s")
    print("  " + " ".join(f"{c:>10}" for c in COLUMNS), flush=True)
    first: dict = {}
    last: dict = {"deadline_misses": 0, "spark_missing": 0, "plant_overruns": 0}

    def show(s):
        if not first and not s.get("end") and s["host_latency_ms"]["p99"] is not None:
            first.update(s)
        rss0 = first.get("rss_mb", s["rss_mb"])
        p99_0 = first.get("host_latency_ms", {}).get("p99") or math.nan
        lat = s["host_latency_ms"]
        cells = ["end" if s.get("end") else f"{s['t_s']:.0f}", s["cylinder_cycles"],
                 f"{s['rss_mb']:.1f}", f"{s['rss_mb'] / rss0:.3f}", _f(lat["p50"]),
                 _f(lat["p99"]), _f(lat["max"]), _f((lat["p99"] or math.nan) / p99_0),
                 *(s[k] - last[k] for k in ("deadline_misses", "spark_missing",
                                            "plant_overruns")),
                 s["recorder_open_cycles"], max(s["rx_backlog"].values())]
        last.update({k: s[k] for k in ("deadline_misses", "spark_missing", "plant_overruns")})
        print("  " + " ".join(f"{c:>10}" for c in cells), flush=True)

    r = run(tmp / "realtime", ["--pace", "realtime", "--rpm", str(args.rpm), "--cylinders",
                               str(args.cylinders), "--cycles", str(cycles)], args.period, show)
    s = r["summary"]
    samples = [x for x in r["status"] if not x.get("end")]
    rss0 = samples[0]["rss_mb"] if samples else math.nan
    rss_end = samples[-1]["rss_mb"] if samples else math.nan
    p99s = [x["host_latency_ms"]["p99"] for x in samples if x["host_latency_ms"]["p99"]]
    third = max(1, len(p99s) // 3)
    drift = (sorted(p99s[-third:])[third // 2] / sorted(p99s[:third])[third // 2]
             if p99s else math.nan)
    misses = s["deadline_misses"] or 0
    miss_rate = misses / max(s["cycles"], 1)
    complete = rows_complete(r, total)
    flat = rss_end <= RSS_FLAT * rss0
    ok_misses = miss_rate <= args.max_miss_rate
    plant = s["nodes"]["plant"]
    print(f"\n  memory: RSS {rss0:.1f} MB at {samples[0]['t_s'] if samples else 0:.0f} s, "
          f"{rss_end:.1f} MB at the end ({rss_end / rss0:.3f}x; peak {r['peak_rss_mb']:.1f} MB "
          f"with the post-run analysis) -> {'flat, PASS' if flat else 'GROWS, FAIL'}")
    print(f"  table: {r['rows']} rows of {total} -> "
          f"{'every row, PASS' if complete else 'MISSING/INCOMPLETE, FAIL'}")
    print(f"  deadlines: {misses} missed of {s['cycles']} ({100 * miss_rate:.3f} %; "
          f"goal <= {100 * args.max_miss_rate:g} %), spark latch misses "
          f"{plant['spark_missing']}, plant overruns {plant['realtime_overruns']} -> "
          f"{'PASS' if ok_misses else 'FAIL'}")
    print(f"  host latency over the run: p50 {_f(s['host_latency_ms_p50'])} ms, p99 "
          f"{_f(s['host_latency_ms_p99'])} ms, max "
          f"{_f(s['nodes']['host']['host_latency_ms_max'])} ms; p99 drift (last third / "
          f"first third of the intervals, medians) {_f(drift)}x")
    stable = drift <= P99_DRIFT
    ok = flat and complete and stable
    print(f"  soak verdict (memory flat, every row, p99 drift <= {P99_DRIFT:g}x): "
          f"{'PASS' if ok else 'FAIL'}; real-time deadlines: "
          f"{'PASS' if ok_misses else 'FAIL'}"
          + ("" if ok_misses else f" ({plant['realtime_overruns']} plant overruns: the "
                                  "loop did not get the CPU it needed)") + "\n")
    return {"seconds": args.seconds, "rpm": args.rpm, "cylinders": args.cylinders,
            "cylinder_cycles": s["cycles"], "rss_first_mb": rss0, "rss_end_mb": rss_end,
            "rss_ratio": rss_end / rss0, "peak_rss_mb": r["peak_rss_mb"],
            "deadline_misses": misses, "deadline_miss_rate": miss_rate,
            "spark_latch_misses": plant["spark_missing"],
            "plant_overruns": plant["realtime_overruns"],
            "host_latency_ms_p50": s["host_latency_ms_p50"],
            "host_latency_ms_p99": s["host_latency_ms_p99"],
            "host_latency_ms_max": s["nodes"]["host"]["host_latency_ms_max"],
            "p99_drift_ratio": drift, "rows_complete": complete, "pass": ok,
            "deadlines_pass": ok_misses,
            "intervals": [{k: x[k] for k in ("t_s", "cylinder_cycles", "rss_mb",
                                             "host_latency_ms", "deadline_misses")}
                          for x in samples]}


def _f(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=100_000, help="lockstep: the long run")
    ap.add_argument("--baseline-cycles", type=int, default=10_000,
                    help="lockstep: the short run (the baseline)")
    ap.add_argument("--lockstep-cylinders", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=600.0, help="real time: run length")
    ap.add_argument("--rpm", type=float, default=3000.0)
    ap.add_argument("--cylinders", type=int, default=4, help="real time: cylinders")
    ap.add_argument("--period", type=float, default=10.0, help="status interval, s")
    ap.add_argument("--max-miss-rate", type=float, default=0.001,
                    help="real time: deadline misses per cylinder-cycle allowed (0.1 %%)")
    ap.add_argument("--skip-lockstep", action="store_true")
    ap.add_argument("--skip-realtime", action="store_true")
    args = ap.parse_args()
    figures = {}
    with tempfile.TemporaryDirectory(prefix="soak_") as tmp:
        if not args.skip_lockstep:
            figures["lockstep"] = lockstep(args, Path(tmp))
        if not args.skip_realtime:
            figures["realtime"] = realtime(args, Path(tmp))
    print(json.dumps(figures, allow_nan=True))


if __name__ == "__main__":
    main()

"""Real-time closed loop: 4 cylinders at 6000 rpm for 60 s on the virtual bus.

Runs `ionspark run --pace realtime` (all nodes as threads, the plant's crank
angle on the monotonic clock) and reports deadline misses, missed spark
latches, plant overruns and the host's latency. Baseline, measured in the same
run: the lockstep throughput of the same loop, i.e. how much faster than the
engine the emulator could go; the ratio is the real-time headroom.

    python bench/realtime_loop.py [--seconds 60] [--rpm 6000] [--cylinders 4]

Last line: a JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import ionspark.cli


def run(out: Path, *argv: str) -> dict:
    assert ionspark.cli.main(["run", "--scenario", "reference-steps", *argv, "--out", str(out),
                          "--quiet", "--no-plots"]) == 0
    return json.loads((out / "summary.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rpm", type=float, default=6000.0)
    ap.add_argument("--cylinders", type=int, default=4)
    args = ap.parse_args()
    cycles = max(1, int(args.seconds * args.rpm / 120.0))
    with tempfile.TemporaryDirectory() as tmp:
        lock = run(Path(tmp) / "lockstep", "--cylinders", str(args.cylinders), "--cycles",
                   str(min(cycles, 500)))
        rt = run(Path(tmp) / "realtime", "--pace", "realtime", "--rpm", str(args.rpm),
                 "--cylinders", str(args.cylinders), "--cycles", str(cycles))
    plant = rt["nodes"]["plant"]
    demand = args.cylinders * args.rpm / 120.0
    figures = {
        "seconds_of_crank_time": cycles * 120.0 / args.rpm,
        "wall_s": rt["wall_s"],
        "cylinder_cycles": rt["cycles"],
        "deadline_misses": rt["deadline_misses"],
        "spark_latch_misses": plant["spark_missing"],
        "plant_overruns": plant["realtime_overruns"],
        "plant_overrun_ms_total": plant["realtime_overrun_ms_total"],
        "host_latency_ms_p50": rt["host_latency_ms_p50"],
        "host_latency_ms_p99": rt["host_latency_ms_p99"],
        "realtime_cylinder_cycles_per_s": demand,
        "baseline_lockstep_cylinder_cycles_per_s": lock["cylinder_cycles_per_s"],
        "headroom_ratio": lock["cylinder_cycles_per_s"] / demand,
    }
    for key, value in figures.items():
        print(f"{key:>42}  {value:.3f}" if isinstance(value, float) else f"{key:>42}  {value}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

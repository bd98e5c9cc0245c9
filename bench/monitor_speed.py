"""What ``ionspark monitor`` costs: can it keep up, and does it disturb a real-time run?

1. The state alone: µs per frame of ``MonitorState.on_frame`` over the frames of a
   recorded lockstep run (4 cylinders, every message of the loop, buffers included),
   best of 5, and the frames/s that makes on one core, against the busiest schedule
   the DBC has on CAN FD 500k/2M (4 cylinders at 6000 rpm, ``dbc.bus_load``).
2. A snapshot (with the strip chart's history) and one redraw of the textual app
   (headless, 4 cylinders, the plot on): ms each, done ``1/--period`` times a second.
3. The monitor as its own process beside a real-time run on ``udp_multicast``
   (4 cylinders at ``--rpm``): its CPU time over the run (``os.wait4``), less the same
   process's CPU time on a silent bus (start-up), per second of traffic and per frame
   it received. ``--no-live`` skips it (it needs msgpack, the ``udp`` extra).

Usage: python bench/monitor_speed.py [--rpm 3000] [--seconds 10] [--no-live]
The last line printed is JSON with the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

import can

from dbc import bus_load
from ionspark.monitor.listen import BusListener
from ionspark.monitor.state import MonitorState

GROUP = "239.74.163.9"  # a multicast group of this benchmark's own


def record(out: Path, cylinders: int = 4, cycles: int = 100) -> list[can.Message]:
    subprocess.run([sys.executable, "-m", "ionspark", "run", "--scenario", "controller-on",
                    "--cycles", str(cycles), "--cylinders", str(cylinders), "--no-plots",
                    "--quiet", "--out", str(out)], check=True)
    return list(can.LogReader(str(out / "can.log")))


def state_cost(frames: list[can.Message]) -> float:
    """Best of 5 passes over ``frames`` into a fresh state, µs per frame."""
    def once():
        state = MonitorState(history=200)
        for m in frames:
            state.on_frame(m, m.timestamp)

    return min(timeit.repeat(once, number=1, repeat=5)) / len(frames) * 1e6


def snapshot_and_redraw_ms(frames: list[can.Message]) -> tuple[float, float]:
    from ionspark.monitor.app import MonitorApp

    state = MonitorState(history=200)
    for m in frames:
        state.on_frame(m, m.timestamp)
    t = frames[-1].timestamp
    snap_ms = min(timeit.repeat(lambda: state.snapshot(t, history=True), number=20,
                                repeat=5)) / 20 * 1e3

    class Frozen(BusListener):  # the recorded state, no bus
        def snapshot(self, history=False):
            return state.snapshot(t, history=history) | {"bus_error": None}

    bus = can.Bus(interface="virtual", channel="monitor-bench")
    app = MonitorApp(Frozen(bus, state), period=10.0, plot=True)
    redraw = []

    async def main():
        async with app.run_test(size=(160, 50)) as pilot:
            await pilot.pause(0.2)
            for _ in range(20):
                t0 = time.perf_counter()
                app.refresh_view()
                await pilot.pause(0)  # let it lay out and paint
                redraw.append(time.perf_counter() - t0)
            await pilot.press("q")

    asyncio.run(main())
    return snap_ms, sorted(redraw)[len(redraw) // 2] * 1e3


def _monitor_cpu(seconds: float, run_argv: list[str] | None) -> tuple[float, dict]:
    """CPU seconds of one ``ionspark monitor --snapshot`` process, and its snapshot."""
    mon = subprocess.Popen([sys.executable, "-m", "ionspark", "monitor", "--interface",
                            "udp_multicast", "--channel", GROUP, "--snapshot", str(seconds),
                            "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    mon.stderr.readline()  # listening
    run = subprocess.Popen(run_argv) if run_argv else None
    if run is not None:
        run.wait()
        mon.send_signal(signal.SIGINT)  # the snapshot now, at the run's end
    out = mon.stdout.read()
    _, _, usage = os.wait4(mon.pid, 0)
    return usage.ru_utime + usage.ru_stime, json.loads(out)


def _dashboard_cpu(run_argv: list[str] | None, seconds: float = 2.0) -> float:
    """CPU seconds of the dashboard (``--plot``, redrawn 4 times a second) in a pseudo
    terminal, from its start to ``q`` after the run (or ``seconds`` without one)."""
    import pty
    import select

    pid, fd = pty.fork()
    if pid == 0:  # the child: the dashboard on the pty
        os.execvp(sys.executable, [sys.executable, "-m", "ionspark", "monitor", "--plot",
                                   "--interface", "udp_multicast", "--channel", GROUP])

    def drain(until: float) -> None:  # read its screen, or it blocks writing
        while time.monotonic() < until:
            if select.select([fd], [], [], 0.05)[0]:
                try:
                    os.read(fd, 1 << 16)
                except OSError:
                    return

    drain(time.monotonic() + 4.0)  # its start
    if run_argv:
        run = subprocess.Popen(run_argv)
        while run.poll() is None:
            drain(time.monotonic() + 0.2)
    else:
        drain(time.monotonic() + seconds)
    os.write(fd, b"q")
    drain(time.monotonic() + 1.0)
    _, _, usage = os.wait4(pid, 0)
    os.close(fd)
    return usage.ru_utime + usage.ru_stime


def live(rpm: float, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        cycles = int(rpm / 120 * seconds)
        argv = [sys.executable, "-m", "ionspark", "run", "--scenario", "controller-on",
                "--pace", "realtime", "--cylinders", "4", "--rpm", str(rpm), "--cycles",
                str(cycles), "--interface", "udp_multicast", "--channel", GROUP,
                "--no-plots", "--quiet", "--out", d]

        def misses() -> list:
            summary = json.loads((Path(d) / "summary.json").read_text())
            return [summary["complete"], summary["deadline_misses"]]

        subprocess.run(argv, check=True)
        alone = misses()
        idle_cpu, _ = _monitor_cpu(2.0, None)
        cpu, snap = _monitor_cpu(seconds + 60, argv)
        beside = misses()
        idle_dash = _dashboard_cpu(None, seconds)
        dash = _dashboard_cpu(argv)
        with_dash = misses()
    heard_s = snap["t_s"]  # from its first frame to the snapshot (the run's end)
    busy = cpu - idle_cpu
    return {"rpm": rpm, "seconds": round(heard_s, 2), "frames": snap["frames"],
            "frames_per_s": snap["frames"] / heard_s, "monitor_cpu_s": round(cpu, 3),
            "startup_cpu_s": round(idle_cpu, 3),
            "cpu_share_of_one_core": round(busy / heard_s, 4),
            "us_per_frame": round(busy / max(snap["frames"], 1) * 1e6, 1),
            "dashboard_cpu_share_of_one_core": round((dash - idle_dash) / heard_s, 4),
            "run_alone": alone, "run_beside_snapshot": beside,
            "run_beside_dashboard": with_dash}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rpm", type=float, default=3000.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--no-live", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        frames = record(Path(d))
    us = state_cost(frames)
    busiest = bus_load(6000.0, 4)["frames_per_s"]
    snap_ms, redraw_ms = snapshot_and_redraw_ms(frames)
    out = {"frames": len(frames), "state_us_per_frame": round(us, 2),
           "state_frames_per_s": round(1e6 / us), "busiest_fd_schedule_frames_per_s":
           round(busiest), "headroom": round(1e6 / us / busiest, 1),
           "snapshot_ms": round(snap_ms, 3), "redraw_ms": round(redraw_ms, 2)}
    print(f"state: {us:.2f} µs/frame = {1e6 / us:,.0f} frames/s on one core; the busiest "
          f"FD schedule (4 cyl, 6000 rpm) is {busiest:,.0f} frames/s: "
          f"{out['headroom']}x headroom")
    print(f"snapshot with history: {snap_ms:.3f} ms; app redraw (4 cyl, plot): "
          f"{redraw_ms:.2f} ms")
    if not args.no_live:
        out["live"] = r = live(args.rpm, args.seconds)
        print(f"beside a real-time run (4 cyl, {args.rpm:g} rpm, udp_multicast): "
              f"{r['frames_per_s']:.0f} frames/s; --snapshot: "
              f"{100 * r['cpu_share_of_one_core']:.1f} % of one core ({r['us_per_frame']} "
              f"µs/frame, start-up excluded); the dashboard with --plot: "
              f"{100 * r['dashboard_cpu_share_of_one_core']:.1f} %")
        for k in ("run_alone", "run_beside_snapshot", "run_beside_dashboard"):
            print(f"  {k.replace('_', ' ')}: complete {r[k][0]}, deadline misses {r[k][1]}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()

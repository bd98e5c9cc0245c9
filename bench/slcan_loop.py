"""The host node on python-can's ``slcan`` interface through the emulated adapter
(``ionspark slcan-pty``), against the same loop with every node on ``udp_multicast``.

Every node is its own process (``--spawn exec``); the adapter is bridged to the
udp_multicast bus of the other four. Everything runs in a network namespace with only
loopback (the script re-executes itself under ``unshare -n`` as root, as the tests do:
tests/netns.py), so no datagram leaves the machine.

Measured, each a median over ``--rounds`` (the machine is shared):

* lockstep cylinder-cycles/s of the loop (``loop_s``): the baseline (host on
  udp_multicast, FD and classic), the host on slcan (classic; FD with the CANable 2.0
  extension python-can 4.6 speaks), and on slcan over a line of ``--slow-baud``;
* real time, one cylinder at each of ``--rpms`` and four at 1500 rpm, the host on
  slcan (classic): deadline misses and host latency, i.e. whether it keeps up;
* the slcan receive path alone: frames/s and µs per byte that python-can's
  ``slcanBus`` (byte-wise ``serial.read(1)``) and ionspark's ``dbc.slcan_rx.SlcanRxBus``
  (what ``--interface slcan`` opens) parse from the pty, against reading the same bytes
  in 4 kB chunks.

    sudo python bench/slcan_loop.py [--rounds 2] [--cycles 200] [--rpms 1500,3000,6000]

Last line: a JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from guest_scenario import guest_scenario  # noqa: E402
from netns import isolated_argv, netns_problem  # noqa: E402

NO_SLEEP = '{"sleep_after_open": 0}'  # python-can's slcan waits 2 s after opening


def isolated() -> bool:
    """Is this process in a namespace whose only interface is loopback?"""
    r = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True)
    return r.returncode == 0 and len(r.stdout.splitlines()) == 1


def run_loop(tmp: Path, name: str, scenario: str, *, host_slcan: bool, classic: bool,
             baud: int | None = None, cylinders: int = 1) -> dict:
    """One ``ionspark run`` (the host on slcan through the adapter, or everything on
    udp_multicast): its summary, plus the adapter's counts."""
    d = tmp / name
    d.mkdir(parents=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CAN_CONFIG": NO_SLEEP}
    py = [sys.executable, "-m", "ionspark"]
    fd = [] if not classic else ["--classic"]
    adapter = None
    extra = ["--cylinders", str(cylinders)]
    if host_slcan:
        link = d / "tty"
        adapter = subprocess.Popen(
            [*py, "slcan-pty", "--interface", "udp_multicast", *fd, "--link", str(link),
             "--json", *(["--baud", str(baud)] if baud else [])],
            stdout=open(d / "adapter.json", "w"), stderr=open(d / "adapter.err", "w"),  # noqa: SIM115
            env=env)
        deadline = time.monotonic() + 60
        while not link.exists():
            if time.monotonic() > deadline or adapter.poll() is not None:
                raise RuntimeError((d / "adapter.err").read_text())
            time.sleep(0.05)
        extra += ["--node-bus", f"host=slcan:{link}"]
    r = subprocess.run([*py, "run", "--scenario", scenario, "--interface", "udp_multicast",
                        *fd, *extra, "--spawn", "exec", "--quiet", "--no-plots", "--out",
                        str(d / "out"), "--timeout", "600"], env=env, capture_output=True,
                       text=True)
    counts = None
    if adapter is not None:
        adapter.terminate()
        adapter.wait(30)
        counts = json.loads((d / "adapter.json").read_text())
    path = d / "out" / "summary.json"
    if not path.exists():
        raise RuntimeError(f"{name}: exit {r.returncode}: {r.stderr[-1500:]}")
    s = json.loads(path.read_text())
    s["adapter"] = counts
    s["exit"] = r.returncode
    return s


def parse_rate(n_frames: int = 20_000) -> dict:
    """python-can's slcan receiving ``n_frames`` 8-byte frames from the emulated adapter
    as fast as it can, against a chunked reader of the same lines."""
    import can
    from can.interfaces.slcan import slcanBus

    import ionspark.lab.buses  # noqa: F401
    from dbc.slcan_rx import SlcanRxBus
    from ionspark.lab.slcan_pty import SlcanPty

    out = {}
    for reader in ("python-can", "ionspark", "chunked"):
        side = can.Bus(interface="virtual", channel=f"parse-{reader}")
        peer = can.Bus(interface="virtual", channel=f"parse-{reader}")
        adapter = SlcanPty(side, buffer_frames=n_frames + 10).start()
        line = b"t10080011223344556677\r"
        if reader != "chunked":
            bus = (slcanBus if reader == "python-can" else SlcanRxBus)(adapter.path,
                                                                      sleep_after_open=0)
            while not adapter.is_open:
                time.sleep(0.01)
        else:
            import tty

            fd = os.open(adapter.path, os.O_RDWR | os.O_NOCTTY)
            tty.setraw(fd)
            os.write(fd, b"O\r")
            while not adapter.is_open:
                time.sleep(0.01)
            os.read(fd, 16)  # its answer
        msg = can.Message(arbitration_id=0x100, is_extended_id=False,
                          data=bytes.fromhex("0011223344556677"))
        for _ in range(n_frames):
            peer.send(msg)
        t0 = time.perf_counter()
        got = 0
        if reader != "chunked":
            while got < n_frames and bus.recv(1.0) is not None:
                got += 1
            bus.shutdown()
        else:
            buf = b""
            while got < n_frames:
                buf += os.read(fd, 4096)
                *lines, buf = buf.split(b"\r")
                got += sum(1 for x in lines if x[:1] == b"t")
            os.close(fd)
        dt = time.perf_counter() - t0
        adapter.close()
        side.shutdown()
        peer.shutdown()
        out[reader] = {"frames": got, "frames_per_s": got / dt,
                       "us_per_byte": dt / (got * len(line)) * 1e6}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--cycles", type=int, default=200, help="lockstep cycles per run")
    ap.add_argument("--rpms", default="1500,3000,6000",
                    help="real-time speeds, one cylinder, host on slcan")
    ap.add_argument("--seconds", type=float, default=8.0, help="crank time per real-time run")
    ap.add_argument("--slow-baud", type=int, default=115_200)
    args = ap.parse_args()
    if not isolated():
        problem = netns_problem()
        if problem:
            sys.exit(f"bench/slcan_loop.py: no loopback-only network namespace: {problem}")
        os.execvp("unshare", isolated_argv([sys.executable, *sys.argv]))
    rpms = [float(x) for x in args.rpms.split(",") if x]
    results: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        lock = guest_scenario(tmp / "lock.toml", args.cycles, 4, buffer_timeout_s=10.0)
        slow = guest_scenario(tmp / "slow.toml", max(20, args.cycles // 4), 4,
                              buffer_timeout_s=20.0)
        rt = {}
        for rpm, cyl in [(r, 1) for r in rpms] + [(1500.0, 4)]:
            cycles = max(20, int(args.seconds * rpm / 120.0))
            path = tmp / f"rt-{rpm:g}-{cyl}.toml"
            guest_scenario(path, max(20, cycles // cyl), 4, pace="realtime", rpm=rpm)
            rt[(rpm, cyl)] = str(path)
        plan = [("udp FD lockstep", lock, False, False, None, 1),
                ("udp classic lockstep", lock, False, True, None, 1),
                ("slcan classic lockstep", lock, True, True, None, 1),
                ("slcan FD lockstep", lock, True, False, None, 1),
                (f"slcan classic lockstep {args.slow_baud} baud", slow, True, True,
                 args.slow_baud, 1)]
        plan += [(f"slcan classic realtime {cyl}x{rpm:g}", p, True, True, None, cyl)
                 for (rpm, cyl), p in rt.items()]
        top = max(rpms)
        plan += [(f"udp classic realtime 1x{top:g}", rt[(top, 1)], False, True, None, 1)]
        for k in range(args.rounds):
            for i, (name, sc, on_slcan, classic, baud, cyl) in enumerate(plan):
                s = run_loop(tmp, f"r{k}-{i}", sc, host_slcan=on_slcan, classic=classic,
                             baud=baud, cylinders=cyl)
                results.setdefault(name, []).append(s)
                print(f"round {k + 1}: {name}: complete {s['complete']}, "
                      f"{s['cylinder_cycles_per_s']:.1f} cylinder-cycles/s, deadline misses "
                      f"{s['deadline_misses']}", file=sys.stderr, flush=True)
    figures: dict = {}
    for name, runs in results.items():
        def med(key: str, runs: list[dict] = runs) -> float:
            return statistics.median(r[key] for r in runs if r.get(key) is not None)

        f = {"complete": all(r["complete"] for r in runs),
             "cylinder_cycles_per_s": med("cylinder_cycles_per_s"),
             "range": [min(r["cylinder_cycles_per_s"] for r in runs),
                       max(r["cylinder_cycles_per_s"] for r in runs)],
             "deadline_misses": [r["deadline_misses"] for r in runs],
             "host_latency_ms_p50": med("host_latency_ms_p50"),
             "host_latency_ms_p99": med("host_latency_ms_p99"),
             "ppp_error_deg": [r["loop_health"].get("cylinder_1", {}).get("ppp_error_deg")
                               for r in runs]}
        if runs[0]["adapter"]:
            f["adapter_overrun_drops"] = [r["adapter"]["overrun_drops"] for r in runs]
            f["frames_to_host_per_cycle"] = runs[0]["adapter"]["to_host"] / runs[0]["cycles"]
        figures[name] = f
    for name in list(figures):
        base = "udp FD lockstep" if "FD" in name else "udp classic lockstep"
        if "lockstep" in name and name != base:
            figures[name]["ratio_to_" + base.replace(" ", "_")] = (
                figures[name]["cylinder_cycles_per_s"] / figures[base]["cylinder_cycles_per_s"])
    figures["slcan receive"] = parse_rate()
    pr = figures["slcan receive"]
    for reader in ("python-can", "ionspark"):
        pr[f"ratio_{reader}_to_chunked"] = (pr[reader]["frames_per_s"]
                                            / pr["chunked"]["frames_per_s"])
    for name, f in figures.items():
        print(f"{name:>42}  {json.dumps(f, default=float)}")
    print(json.dumps(figures, default=float))


if __name__ == "__main__":
    main()

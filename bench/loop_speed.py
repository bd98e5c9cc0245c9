"""Closed-loop speed: lockstep cylinder-cycles/s of the whole loop on python-can's virtual bus.

Usage: python bench/loop_speed.py [--rounds 5] [--cycles 1500] [--quick] [--stages]

Each round runs, in this process and in turn:

* ``lockstep_1cyl`` / ``lockstep_4cyl``: ``ionspark run --scenario reference-steps``
  (plant, ECU, host, test cell and recorder as threads on one virtual bus,
  lockstep pacing) with 1 and 4 monitored cylinders, through the library
  (``ionspark.cli.main``); the figure is ``cylinder_cycles_per_s`` of its
  summary.json: cylinder-cycles over the loop's own time, the plant's first
  crank trigger to its last answered cycle. The rate over the whole run
  (``wall_cylinder_cycles_per_s``: the nodes' start-up and the recorder's
  0.2 s drain included) is printed beside it. The 4-cylinder run has a quarter
  of the engine cycles, so both run about as many cylinder-cycles.
* ``plant_alone``: the plant's work for one cylinder-cycle on one thread, no bus
  and no other node: ``run_cycle`` (CCV on), ``measure_cycle`` and the frames it
  publishes (two buffers, PlantTruth, PlantTruthBurn), at the scenario's
  operating point. The loop cannot beat it; the ratio says how much of the
  loop's time is the plant.
* ``virtual_bus``: raw frame throughput of the bus class the launcher uses,
  one sender thread and one receiver thread, 64-byte FD frames.

``--stages`` adds where a cylinder-cycle's CPU time goes: every node driven
directly on one thread, no bus (frames handed from node to node in order),
``time.process_time`` per node and per stage (plant simulation, DAQ chain,
buffer and control-frame encoding, frame decoding and checking in all nodes).

The workloads rotate every round and the medians are reported (the machine is
shared and noisy). Goal: >= 500 lockstep cylinder-cycles/s. The last line
printed is a JSON object with the figures, all measured in this run.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

import ionspark.cli  # noqa: E402
import ionspark.lab.config  # noqa: E402
import ionspark.lab.nodes  # noqa: E402
import ionspark.lab.options  # noqa: E402

SCENARIO = "reference-steps"
GOAL = 500.0
RPM, MAP_KPA, SPARK_ADVANCE = 1500.0, 55.0, 18.5  # the scenario's point, a closed-loop spark


def lockstep(cylinders: int, engine_cycles: int) -> dict:
    """One in-process lockstep run; its summary.json figures."""
    with tempfile.TemporaryDirectory(prefix="loop_speed_") as out:
        argv = ["run", "--scenario", SCENARIO, "--cycles", str(engine_cycles),
                "--cylinders", str(cylinders), "--out", out, "--quiet", "--no-plots"]
        with contextlib.redirect_stdout(io.StringIO()):
            code = ionspark.cli.main(argv)
        if code != 0:
            raise SystemExit(f"loop_speed: ionspark {' '.join(argv)} exited with {code}")
        summary = json.loads((Path(out) / "summary.json").read_text())
    frames = sum(n.get("frames_sent", 0) for n in summary["nodes"].values())
    return {"rate": summary["cylinder_cycles_per_s"], "cycles": summary["cycles"],
            "wall_rate": summary["wall_cylinder_cycles_per_s"], "wall_s": summary["wall_s"],
            "frames_per_cycle": frames / max(summary["cycles"], 1)}


def plant_alone(seconds: float) -> dict:
    """Cylinder-cycles/s of run_cycle + measure_cycle + the plant's frames, one thread."""
    from dbc import Encoder, segment_buffer
    from plant.engine import EngineConfig, run_cycle
    from plant.measurement import measure_cycle

    config = EngineConfig.from_preset("saab").with_operating_point(RPM, MAP_KPA)
    rng = np.random.default_rng(1)
    enc = Encoder(False)

    def one(k: int) -> None:
        cycle = run_cycle(config, SPARK_ADVANCE, rng)
        ch = measure_cycle(cycle, rng)
        r = cycle.result
        segment_buffer("ion", 1, k, ch.ion_counts, False)
        segment_buffer("pressure", 1, k, ch.pressure_counts, False)
        enc.encode("PlantTruth", {"Cylinder": 1, "Cycle": k, "Misfire": int(r.misfire),
                                  "PppTrue": r.ppp_deg, "Imep": r.imep_bar,
                                  "BrakeTorque": r.torque_nm})
        enc.encode("PlantTruthBurn", {"Cylinder": 1, "Cycle": k, "Mfb50": r.mfb50_deg,
                                      "FlameDevelopmentAngle": r.dtd_deg,
                                      "RapidBurnAngle": r.dtb_deg})

    for k in range(20):  # warm-up: caches, numba dispatch
        one(k)
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        for _ in range(50):
            one(n % 256)
            n += 1
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"rate": n / wall, "us_per_cycle_cpu": cpu / n * 1e6}


def virtual_bus(n_frames: int) -> dict:
    """Frames/s from one thread to another over the launcher's virtual bus class."""
    import can

    from dbc.runtime import SharedFrameVirtualBus

    channel = f"loop_speed_{time.monotonic_ns()}"
    tx = SharedFrameVirtualBus(channel=channel, receive_own_messages=False)
    rx = SharedFrameVirtualBus(channel=channel, receive_own_messages=False)
    msg = can.Message(arbitration_id=0x300, data=bytes(64), is_fd=True, is_extended_id=False)
    got = [0]

    def receive() -> None:
        while got[0] < n_frames and rx.recv(timeout=2.0) is not None:
            got[0] += 1

    try:
        t = threading.Thread(target=receive)
        t0 = time.perf_counter()
        t.start()
        for _ in range(n_frames):
            tx.send(msg)
        t.join()
        wall = time.perf_counter() - t0
    finally:
        tx.shutdown()
        rx.shutdown()
    return {"rate": got[0] / wall}


def stage_costs(engine_cycles: int) -> dict:
    """CPU us per cylinder-cycle of each node and stage, the nodes driven on one
    thread without a bus (see the module docstring)."""
    import collections
    import functools

    import plant.node as plant_node

    args = ionspark.cli.build_parser().parse_args(
        ["run", "--scenario", SCENARIO, "--cycles", str(engine_cycles), "--cylinders", "1"])
    sc, configs = ionspark.lab.config.load_run(args)
    roles = ionspark.lab.options.ROLES
    peers = tuple(ionspark.lab.nodes.PEER_NAMES[r] for r in roles if r != "plant")
    nodes = {r: ionspark.lab.nodes.make_node(r, sc, configs, False, None, "vcan0", peers)
             for r in roles}
    clock, now = time.process_time, time.monotonic
    stage: collections.Counter = collections.Counter()

    def timed(name, fn):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            t = clock()
            try:
                return fn(*a, **k)
            finally:
                stage[name] += clock() - t
        return wrapper

    patched = {"run_cycle": "plant simulation (run_cycle)",
               "measure_cycle": "DAQ chain (measure_cycle)",
               "segment_buffer": "buffer encoding (segment_buffer)"}
    saved = {name: getattr(plant_node, name) for name in patched}
    try:
        for name, label in patched.items():
            setattr(plant_node, name, timed(label, saved[name]))
        for n in nodes.values():
            n.enc.encode = timed("control-frame encoding (all nodes)", n.enc.encode)
            n.rx.check = timed("frame decoding and E2E check (all nodes)", n.rx.check)
        accept = {}
        for r, n in nodes.items():
            f = n.can_filters() if hasattr(n, "can_filters") else None
            accept[r] = None if f is None else {d["can_id"] for d in f}
        cpu: collections.Counter = collections.Counter()
        queue: collections.deque = collections.deque()

        def call(role, fn, *a):
            t = clock()
            out = list(fn(*a) or [])
            cpu[role] += clock() - t
            queue.extend((role, m) for m in out)

        for r, n in nodes.items():
            call(r, n.start, now())
        plant = nodes["plant"]
        while not plant.finished:
            if not queue:
                for r, n in nodes.items():
                    due = n.next_timer()
                    if due is not None and due <= now():
                        call(r, n.on_timer, now())
                continue
            src, msg = queue.popleft()
            for r, n in nodes.items():
                if r != src and (accept[r] is None or msg.arbitration_id in accept[r]):
                    call(r, n.on_frame, msg, now())
    finally:
        for name, fn in saved.items():
            setattr(plant_node, name, fn)
    cycles = max(plant.published, 1)
    return {"nodes": {r: v / cycles * 1e6 for r, v in cpu.items()},
            "stages": {k: v / cycles * 1e6 for k, v in stage.items()}}


def print_stages(engine_cycles: int) -> dict | None:
    try:
        costs = stage_costs(engine_cycles)
    except Exception as exc:  # noqa: BLE001 - an extra of the benchmark, never fatal
        print(f"(stages skipped: {exc!r})")
        return None
    total = sum(costs["nodes"].values())
    print(f"CPU per cylinder-cycle, nodes driven on one thread without a bus "
          f"({engine_cycles} cycles): {total:.0f} us")
    for name, us in sorted(costs["nodes"].items(), key=lambda kv: -kv[1]):
        print(f"  node {name:12s} {us:7.0f} us")
    for name, us in costs["stages"].items():
        print(f"  stage {name:42s} {us:7.0f} us")
    return costs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--cycles", type=int, default=1500,
                    help="engine cycles of the 1-cylinder run (the 4-cylinder run has a quarter)")
    ap.add_argument("--quick", action="store_true", help="1 round, 400 cycles (a smoke test)")
    ap.add_argument("--stages", action="store_true",
                    help="also the CPU cost per node and stage, nodes driven without a bus")
    args = ap.parse_args(argv)
    rounds, cycles = (1, 400) if args.quick else (max(args.rounds, 1), max(args.cycles, 40))

    workloads = {
        "lockstep_1cyl": lambda: lockstep(1, cycles),
        "lockstep_4cyl": lambda: lockstep(4, max(cycles // 4, 10)),
        "plant_alone": lambda: plant_alone(1.0),
        "virtual_bus": lambda: virtual_bus(20000),
    }
    lockstep(1, 20)  # warm-up: imports, numba caches, the DBC
    results: dict[str, list[dict]] = {name: [] for name in workloads}
    names = list(workloads)
    t_start = time.perf_counter()
    for r in range(rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            results[name].append(workloads[name]())

    def med(name: str, key: str = "rate") -> float:
        return statistics.median(x[key] for x in results[name])

    l1, l4 = med("lockstep_1cyl"), med("lockstep_4cyl")
    plant, bus = med("plant_alone"), med("virtual_bus")
    print(f"{'workload':16s} {'median':>10s}  unit                    runs")
    units = {"virtual_bus": "frames/s"}
    for name in names:
        unit = units.get(name, "cylinder-cycles/s")
        runs = " ".join(f"{x['rate']:.0f}" for x in results[name])
        print(f"{name:16s} {med(name):10.0f}  {unit:22s}  {runs}")
    w1, w4 = med("lockstep_1cyl", "wall_rate"), med("lockstep_4cyl", "wall_rate")
    print(f"{'':16s} whole run (start-up and drain included): 1 cyl {w1:.0f}, 4 cyl {w4:.0f} "
          "cylinder-cycles/s")
    f1 = med("lockstep_1cyl", "frames_per_cycle")
    print(f"lockstep runs: {results['lockstep_1cyl'][0]['cycles']} and "
          f"{results['lockstep_4cyl'][0]['cycles']} cylinder-cycles, {f1:.1f} frames per "
          f"cylinder-cycle (all nodes); plant alone "
          f"{med('plant_alone', 'us_per_cycle_cpu'):.0f} us CPU per cylinder-cycle; "
          f"{rounds} round(s) in {time.perf_counter() - t_start:.0f} s")
    costs = print_stages(cycles) if args.stages else None
    verdict = "meets" if min(l1, l4) >= GOAL else "misses"
    print(f"goal >= {GOAL:.0f} lockstep cylinder-cycles/s: {verdict} it "
          f"(1 cyl {l1:.0f}, 4 cyl {l4:.0f})")
    print(json.dumps({
        "lockstep_cylinder_cycles_per_s_1cyl": round(l1, 1),
        "lockstep_cylinder_cycles_per_s_4cyl": round(l4, 1),
        "whole_run_cylinder_cycles_per_s_1cyl": round(w1, 1),
        "whole_run_cylinder_cycles_per_s_4cyl": round(w4, 1),
        "baseline_plant_alone_cylinder_cycles_per_s": round(plant, 1),
        "baseline_virtual_bus_frames_per_s": round(bus, 1),
        "ratio_lockstep_1cyl_to_plant_alone": round(l1 / plant, 3),
        "ratio_lockstep_4cyl_to_plant_alone": round(l4 / plant, 3),
        "ratio_lockstep_1cyl_frames_to_virtual_bus": round(l1 * f1 / bus, 3),
        "frames_per_cylinder_cycle": round(f1, 2),
        "rounds": rounds,
        "goal_cylinder_cycles_per_s": GOAL,
        **({} if costs is None else {
            "cpu_us_per_cylinder_cycle_nodes": {k: round(v, 1) for k, v in costs["nodes"].items()},
            "cpu_us_per_cylinder_cycle_stages": {k: round(v, 1)
                                                 for k, v in costs["stages"].items()}}),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Eight cylinders on a real SocketCAN vcan0: five node processes, lockstep.

Short (the guest of .ci/uml-vcan runs Python ~35x slower) and bounded: run it with
`.ci/uml-vcan taskset -c 0 python3 -m pytest -m vcan tests/test_cylinders_vcan.py`.
"""

import csv
import json

import can
import pytest
from guest_scenario import guest_scenario

import ionspark.lab.buses  # noqa: F401 - first: it imports python-can (see test_loop_vcan)
from dbc import load_database
from plant.params import FIRING_ORDERS

pytestmark = pytest.mark.vcan

CYCLES = 8
def test_eight_cylinders_on_vcan_close_the_loop_on_every_cylinder(vcan_channel, tmp_path):
    import ionspark.cli

    path = guest_scenario(tmp_path / "eight.toml", CYCLES, 1)
    out = tmp_path / "out"
    rc = ionspark.cli.main(["run", "--scenario", str(path), "--cylinders", "8", "--interface",
                        "socketcan", "--channel", vcan_channel, "--out", str(out), "--quiet",
                        "--no-plots", "--timeout", "600"])
    summary = json.loads((out / "summary.json").read_text())
    brief = json.dumps({k: summary.get(k) for k in ("errors", "incomplete", "kernel_drops",
                                                    "recording")})
    assert rc == 0 and summary["complete"], brief
    assert summary["cycles"] == 8 * CYCLES and summary["kernel_drops"] == 0, brief
    # the crank triggers on the bus go round the engine in its firing order
    state = load_database(None).get_message_by_name("EngineState")
    fired = [int(state.decode(m.data)["Cylinder"]) for m in can.LogReader(str(out / "can.log"))
             if m.arbitration_id == state.frame_id and not m.is_extended_id]
    assert fired == list(FIRING_ORDERS[8]) * CYCLES
    with open(out / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for cyl in range(1, 9):
        mine = [r for r in rows if int(r["cylinder"]) == cyl]
        assert [int(r["cycle"]) for r in mine] == list(range(CYCLES)), cyl
        assert all(r["estimate_status"] for r in mine), cyl  # the host answered each
        # the PPP is late: the loop advanced the spark of every cylinder
        assert max(float(r["correction_deg"]) for r in mine) > 0.5, cyl
    print(f"8 cylinders on {vcan_channel}: {summary['cycles']} cylinder-cycles in "
          f"{summary['wall_s']:.1f} s, host latency p50/p99 {summary['host_latency_ms_p50']:.1f}"
          f"/{summary['host_latency_ms_p99']:.1f} ms")


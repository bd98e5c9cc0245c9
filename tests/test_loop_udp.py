"""The closed loop as five OS processes on python-can's ``udp_multicast`` interface: the
multi-process loop without kernel CAN (macOS, Windows, a container without NET_ADMIN).

Each run is ``ionspark run --interface udp_multicast --spawn exec`` in a network
namespace that has only loopback (:mod:`netns`): the datagrams never leave this
machine. Where the namespace cannot be made, the tests skip and say why.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
from guest_scenario import guest_scenario
from netns import run_isolated

import ionspark.lab.buses

ROOT = Path(__file__).resolve().parents[1]
ROLES = ("recorder", "testcell", "host", "ecu", "plant")
GROUP = "239.74.163.2"  # python-can's IPv4 group, ionspark's default for udp_multicast
RUN_TIMEOUT_S = 120.0


def ionspark_run(out: Path, *argv: str) -> tuple[int, dict | None, str]:
    """``ionspark run ARGV --out OUT`` in a loopback-only namespace: exit status,
    summary.json, stderr."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    r = run_isolated([sys.executable, "-m", "ionspark", "run", *argv, "--out", str(out),
                      "--quiet", "--no-plots", "--timeout", str(RUN_TIMEOUT_S)],
                     timeout=RUN_TIMEOUT_S + 60, env=env, cwd=ROOT)
    path = out / "summary.json"
    return r.returncode, json.loads(path.read_text()) if path.exists() else None, r.stderr


def assert_loop_closed(rc: int, summary: dict | None, err: str, cycles: int,
                       max_error_deg: float) -> None:
    assert summary is not None, f"exit {rc}, no summary.json: {err}"
    why = json.dumps({k: summary.get(k) for k in ("errors", "incomplete", "recording",
                                                 "loop_health", "wall_s")})
    assert rc == 0 and summary["complete"], why
    assert summary["errors"] == {} and summary["cycles"] == cycles, why
    assert sorted(summary["nodes"]) == sorted(ROLES), why
    assert summary["nodes"]["host"]["estimates"] == cycles, why
    assert all(n["send_errors"] == 0 for n in summary["nodes"].values()), why
    # every node's socket had the receive buffer asked for (root: granted), and the
    # kernel dropped no datagram from it (SO_MEMINFO, dbc/udp_rx.py)
    wanted = ionspark.lab.buses.receive_buffer_size()
    assert summary["kernel_drops"] == 0, why
    assert all(n["kernel_drops"] == 0 and n["rcvbuf_bytes"] == wanted
               for n in summary["nodes"].values()), json.dumps(
        {r: (n["kernel_drops"], n["rcvbuf_bytes"]) for r, n in summary["nodes"].items()})
    rec = summary["recording"]
    assert rec["complete"] and rec["rows_missing"] == 0 and rec["rows_incomplete"] == 0, why
    health = summary["loop_health"]["cylinder_1"]
    assert health["closed_loop_effective"] and health["spark_moved"], why
    assert abs(health["ppp_error_deg"]) < max_error_deg, why
    faults = sum(f["total"] for f in summary["faults"].values())
    assert faults == 0, why  # nobody mistook another node's (or its own) datagram


def test_lockstep_loop_as_processes_over_udp_multicast(tmp_path):
    """200 lockstep cycles, the loop switched on at cycle 4: complete, every cycle
    recorded, the true PPP within 1 deg of the reference over the last 100."""
    cycles = 200
    sc = guest_scenario(tmp_path / "udp.toml", cycles, 4, buffer_timeout_s=10.0)
    out = tmp_path / "out"
    rc, summary, err = ionspark_run(out, "--scenario", sc, "--interface", "udp_multicast",
                                    "--spawn", "exec")
    assert_loop_closed(rc, summary, err, cycles, max_error_deg=1.0)
    assert summary["bus"] == {"interface": "udp_multicast", "channel": GROUP, "fd": True,
                              "spawn": "exec"}
    for role in ROLES:
        assert json.loads((out / f"{role}.json").read_text())["node"] == role
    print(f"udp_multicast lockstep: {cycles} cycles, wall {summary['wall_s']:.1f} s, loop "
          f"{summary['loop_s']:.2f} s ({summary['cylinder_cycles_per_s']:.0f}/s), PPP error "
          f"{summary['loop_health']['cylinder_1']['ppp_error_deg']:+.2f} deg")


def test_realtime_loop_as_processes_over_udp_multicast(tmp_path):
    """Real time, one cylinder at 3000 rpm (25 cycles/s) for 120 cycles, classic CAN
    frames: every cycle recorded and the loop closed. A loaded machine may make the odd
    correction late (counted), never a cycle lost."""
    cycles = 120
    sc = guest_scenario(tmp_path / "udp-rt.toml", cycles, 4, pace="realtime", rpm=3000.0)
    rc, summary, err = ionspark_run(tmp_path / "out", "--scenario", sc, "--interface",
                                    "udp_multicast", "--channel", "239.74.163.9", "--classic",
                                    "--spawn", "exec")
    assert_loop_closed(rc, summary, err, cycles, max_error_deg=4.0)
    assert summary["bus"]["fd"] is False and summary["bus"]["channel"] == "239.74.163.9"
    assert summary["deadline_misses"] <= cycles // 10, summary["deadline_misses"]
    print(f"udp_multicast real time: {cycles} cycles at 3000 rpm, deadline misses "
          f"{summary['deadline_misses']}, host latency p50/p99 "
          f"{summary['host_latency_ms_p50']:.2f}/{summary['host_latency_ms_p99']:.2f} ms")


def test_a_group_nobody_routes_is_one_line_and_exit_2(tmp_path):
    """Without a multicast route (a namespace whose loopback has none: an interface
    there that cannot join the group) the launcher says so in one line before any node
    starts. The namespace still has only loopback: nothing can leave it."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    code = ("ip route del 224.0.0.0/4 dev lo && exec \"$0\" -m ionspark run --interface "
            f"udp_multicast --quiet --no-plots --cycles 2 --out {tmp_path / 'out'}")
    r = run_isolated(["sh", "-c", code, sys.executable], timeout=RUN_TIMEOUT_S, env=env,
                     cwd=ROOT)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") <= 2, r.stderr  # the run's banner is not printed (--quiet)
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("ionspark run: error: cannot open CAN interface 'udp_multicast' "
                           f"channel '{GROUP}'"), r.stderr
    assert "ip route add 224.0.0.0/4 dev lo" in line, line
    assert not (tmp_path / "out" / "plant.json").exists()


def test_msgpack_missing_says_which_extra_to_install(monkeypatch):
    """python-can's udp_multicast needs msgpack; its own error says only that. No socket
    is opened (python-can checks msgpack first), so this runs anywhere."""
    import ionspark.lab.buses as buses
    from ionspark.lab.errors import LaunchError
    from ionspark.lab.options import RunOptions

    udp = pytest.importorskip("can.interfaces.udp_multicast.utils")
    monkeypatch.setattr(udp, "msgpack", None)

    def no_socket(*_args, **_kwargs):
        raise AssertionError("a multicast socket outside a loopback-only namespace")

    monkeypatch.setattr("can.interfaces.udp_multicast.bus.GeneralPurposeUdpMulticastBus",
                        no_socket)
    with pytest.raises(LaunchError) as exc:
        buses.open_bus(RunOptions(interface="udp_multicast"))
    assert str(exc.value) == (f"cannot open CAN interface 'udp_multicast' channel '{GROUP}': "
                              "msgpack not installed (msgpack is missing: pip install "
                              "'ionspark[udp]')")


def test_datagrams_stay_on_this_host_unless_configured(monkeypatch):
    """udp_multicast's TTL is 0 by default (delivered here, sent on no network); python-
    can's configuration (CAN_CONFIG, ~/.canrc) that names a hop limit is obeyed."""
    from ionspark.lab.buses import bus_config
    from ionspark.lab.options import RunOptions

    monkeypatch.delenv("CAN_CONFIG", raising=False)
    monkeypatch.setattr("can.util.load_file_config", lambda *a, **k: {})
    cfg = bus_config(RunOptions(interface="udp_multicast"))
    assert cfg == {"interface": "udp_multicast", "channel": GROUP, "fd": True, "hop_limit": 0}
    monkeypatch.setenv("CAN_CONFIG", '{"hop_limit": 1}')
    assert "hop_limit" not in bus_config(RunOptions(interface="udp_multicast"))

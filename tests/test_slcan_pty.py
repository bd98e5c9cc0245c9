"""The emulated slcan adapter (ionspark.lab.slcan_pty) and a node on python-can's
``slcan`` interface through it.

The protocol tests talk to the pty as python-can's slcan interface does (and byte
by byte as a terminal would), with the adapter's CAN side on python-can's in-process
virtual bus: no network. The loop test runs the host on ``--interface slcan`` through
the adapter, the other nodes on ``udp_multicast``, in a loopback-only network
namespace (:mod:`netns`).
"""

from __future__ import annotations

import json
import os
import select
import sys
import time
import uuid
from pathlib import Path

import pytest
from guest_scenario import guest_scenario
from netns import run_isolated

import ionspark.lab.buses  # noqa: F401 - first: python-can without asammdf
from ionspark.lab.slcan_pty import SlcanPty, decode_frame, encode_frame

can = pytest.importorskip("can")
pytest.importorskip("serial", reason="pyserial is missing: pip install -e '.[serial]'")

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def wire():
    """(the adapter, a peer on its bus): a virtual bus of this test alone."""
    channel = f"slcan-{uuid.uuid4().hex[:8]}"
    side, peer = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    adapter = SlcanPty(side).start()
    try:
        yield adapter, peer
    finally:
        adapter.close()
        assert adapter.error is None, adapter.error
        side.shutdown()
        peer.shutdown()


class Terminal:
    """The pty opened as a terminal program would: commands in, answers out."""

    def __init__(self, path: str):
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        import tty

        tty.setraw(self.fd)

    def ask(self, command: str, answers: int = 1, timeout: float = 2.0) -> list[bytes]:
        os.write(self.fd, command.encode() + b"\r")
        return self.read(answers, timeout)

    def read(self, n: int, timeout: float = 2.0) -> list[bytes]:
        out, buf = [], b""
        deadline = time.monotonic() + timeout
        while len(out) < n and time.monotonic() < deadline:
            if select.select([self.fd], [], [], 0.05)[0]:
                buf += os.read(self.fd, 4096)
            while len(out) < n and (i := min((j for j in (buf.find(b"\r"), buf.find(b"\a"))
                                              if j >= 0), default=-1)) >= 0:
                out.append(buf[:i + 1])
                buf = buf[i + 1:]
        return out

    def close(self) -> None:
        os.close(self.fd)


def test_commands_as_a_terminal_sends_them(wire):
    adapter, peer = wire
    term = Terminal(adapter.path)
    try:
        assert term.ask("V") == [b"V1013\r"]
        assert term.ask("N") == [b"NIS01\r"]
        assert term.ask("S6") == [b"\r"] and adapter.bitrate == 500_000
        assert term.ask("S9") == [b"\a"]  # no such rate
        assert term.ask("Y2") == [b"\r"] and adapter.data_bitrate == 2_000_000
        assert term.ask("t1232AABB") == [b"\a"]  # closed: nothing is sent
        assert term.ask("O") == [b"\r"] and adapter.is_open
        assert term.ask("S4") == [b"\a"]  # no bit rate change while open
        assert term.ask("O") == [b"\a"]
        assert term.ask("t1232AABB") == [b"z\r"]
        assert term.ask("T01ABCDEF3010203") == [b"Z\r"]
        assert term.ask("r7FF4") == [b"z\r"]
        assert term.ask(f"b0FFF{'11' * 64}") == [b"z\r"]  # FD, bit-rate switch, DLC 15
        assert term.ask("t1233AABB") == [b"\a"]  # DLC 3, two bytes
        assert term.ask("t8000") == [b"\a"]  # not an 11-bit ID
        assert term.ask("X") == [b"\a"]
        got = [peer.recv(1.0) for _ in range(4)]
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.is_remote_frame, m.is_fd,
                 m.bitrate_switch) for m in got] == [
            (0x123, False, b"\xaa\xbb", False, False, False),
            (0x1ABCDEF, True, b"\x01\x02\x03", False, False, False),
            (0x7FF, False, b"", True, False, False),
            (0x0FF, False, b"\x11" * 64, False, True, True)]
        assert got[2].dlc == 4
        peer.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x01\x02"))
        assert term.read(1) == [b"t04220102\r"]
        assert term.ask("F") == [b"F00\r"]
        assert term.ask("C") == [b"\r"] and not adapter.is_open
        peer.send(can.Message(arbitration_id=0x43, is_extended_id=False, data=b"\x01"))
        assert term.ask("Z1") == [b"\r"]  # the frame sent while closed never comes
        assert term.ask("L") == [b"\r"] and adapter.listen_only
        assert term.ask("t1230") == [b"\a"]  # listen-only sends nothing
        peer.send(can.Message(arbitration_id=0x44, is_extended_id=False, data=b""))
        (line,) = term.read(1)
        assert line.startswith(b"t0440") and len(line) == len(b"t0440") + 4 + 1  # + ms stamp
    finally:
        term.close()
    stats = adapter.stats()
    assert stats["to_bus"] == 4 and stats["to_host"] == 2
    assert stats["bad_commands"] == 8


def test_python_can_slcan_both_ways(wire):
    """python-can's slcan interface opens the pty, sets the bit rate and sends and
    receives classic and (CANable 2.0 firmware) FD frames through it."""
    adapter, peer = wire
    host = can.Bus(interface="slcan", channel=adapter.path, bitrate=500_000,
                   sleep_after_open=0)
    try:
        deadline = time.monotonic() + 5.0
        while not adapter.is_open and time.monotonic() < deadline:
            time.sleep(0.01)
        assert adapter.is_open and adapter.bitrate == 500_000
        frames = [can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=bytes([i] * 8))
                  for i in range(20)]
        frames += [can.Message(arbitration_id=0x18DAF110, data=b"ext"),
                   can.Message(arbitration_id=0x200, is_extended_id=False, is_fd=True,
                               bitrate_switch=True, data=bytes(range(48)))]
        for m in frames:
            peer.send(m)
        got = [host.recv(2.0) for _ in frames]
        assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in got] == [
            (m.arbitration_id, bytes(m.data), m.is_fd) for m in frames]
        host.send(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=b"\x02\x10"))
        m = peer.recv(2.0)
        assert m is not None and m.arbitration_id == 0x7E0 and bytes(m.data) == b"\x02\x10"
    finally:
        host.shutdown()
    deadline = time.monotonic() + 2.0
    while adapter.is_open and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not adapter.is_open  # python-can's shutdown closes the channel ("C")


def test_a_classic_adapter_drops_fd_frames_and_refuses_to_send_them():
    channel = f"slcan-{uuid.uuid4().hex[:8]}"
    side, peer = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    adapter = SlcanPty(side, fd=False).start()
    term = Terminal(adapter.path)
    try:
        assert term.ask("Y2") == [b"\a"] and term.ask("O") == [b"\r"]
        assert term.ask(f"d1238{'00' * 8}") == [b"\a"]
        peer.send(can.Message(arbitration_id=0x1, is_extended_id=False, is_fd=True, data=b"x"))
        peer.send(can.Message(arbitration_id=0x2, is_extended_id=False, data=b"y"))
        assert term.read(1) == [b"t00217" + b"9\r"]
        assert adapter.stats()["fd_drops"] == 1
    finally:
        term.close()
        adapter.close()
        side.shutdown()
        peer.shutdown()


def test_a_slow_line_limits_throughput_and_a_full_queue_drops_and_flags():
    """At 115,200 baud the line carries 11,520 bytes/s: 8-byte frames (22 bytes as
    text) arrive at ~520/s, and a burst beyond the adapter's 16-frame queue is dropped,
    counted and flagged (``F`` bit 3, data overrun)."""
    channel = f"slcan-{uuid.uuid4().hex[:8]}"
    side, peer = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    adapter = SlcanPty(side, baud=115_200, buffer_frames=16).start()
    term = Terminal(adapter.path)
    try:
        assert term.ask("O") == [b"\r"]
        t0 = time.monotonic()
        for _ in range(40):
            peer.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8)))
        time.sleep(0.02)  # the burst is in: what the queue could not take is dropped
        dropped = adapter.stats()["overrun_drops"]
        lines = term.read(40 - dropped, timeout=5.0)
        took = time.monotonic() - t0
        assert dropped >= 40 - 16 - 2 and len(lines) + dropped == 40, (len(lines), dropped)
        assert term.read(1, timeout=0.2) == []
        # 22 bytes a frame at 11,520 bytes/s: 1.9 ms each
        assert took >= 0.9 * len(lines) * 22 / 11_520, took
        assert term.ask("F") == [b"F08\r"] and term.ask("F") == [b"F00\r"]
    finally:
        term.close()
        adapter.close()
        side.shutdown()
        peer.shutdown()


def test_frame_text_round_trips():
    for m in (can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x00\xff"),
              can.Message(arbitration_id=0x1FFFFFFF, data=bytes(8)),
              can.Message(arbitration_id=0x10, is_extended_id=False, is_remote_frame=True, dlc=3),
              can.Message(arbitration_id=0x10, is_extended_id=False, is_fd=True,
                          data=bytes(range(12))),
              can.Message(arbitration_id=0x10, is_fd=True, bitrate_switch=True, data=b"abc")):
        line = encode_frame(m).decode()
        back = decode_frame(line[:-1], fd=True)
        assert back is not None, line
        size = can.util.dlc2len(can.util.len2dlc(len(m.data)))  # FD pads to its DLC
        assert (back.arbitration_id, back.is_extended_id, back.is_remote_frame, back.is_fd,
                back.bitrate_switch, back.dlc if m.is_remote_frame else len(back.data)) == (
            m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_fd, m.bitrate_switch,
            m.dlc if m.is_remote_frame else (size if m.is_fd else len(m.data))), line
    assert decode_frame("t12", fd=True) is None and decode_frame("d1230", fd=False) is None
    assert decode_frame("T2000000000", fd=True) is None  # 30 bits


def test_host_on_slcan_closes_the_loop(tmp_path):
    """The host node on python-can's slcan interface (``ionspark run --node-bus
    host=slcan:PTY --classic``: ``ionspark host --interface slcan --channel PTY --classic``),
    through the emulated adapter (``ionspark slcan-pty``) bridged to udp_multicast, where
    the plant, ECU, test cell and recorder run, each its own process."""
    cycles = 100
    sc = guest_scenario(tmp_path / "slcan.toml", cycles, 4, buffer_timeout_s=10.0)
    out, tty_link = tmp_path / "out", tmp_path / "ttySLCAN0"
    script = f"""
"$0" -m ionspark slcan-pty --interface udp_multicast --classic --link {tty_link} --json \
    > {tmp_path}/adapter.json 2> {tmp_path}/adapter.err &
adapter=$!
for i in $(seq 300); do [ -e {tty_link} ] && break; sleep 0.1; done
"$0" -m ionspark run --scenario {sc} --interface udp_multicast --classic --spawn exec \
    --node-bus host=slcan:{tty_link} --quiet --no-plots --out {out} --timeout 120
rc=$?
kill -TERM $adapter; wait $adapter
exit $rc
"""
    # python-can's slcan sleeps 2 s after opening the port (sleep_after_open), for an
    # adapter that resets on open; the emulated one is ready at once
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CAN_CONFIG": '{"sleep_after_open": 0}'}
    r = run_isolated(["sh", "-c", script, sys.executable], timeout=240, env=env, cwd=ROOT)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() \
        else None
    said = f"exit {r.returncode}: {r.stderr[-2000:]}; adapter: " + (
        (tmp_path / "adapter.err").read_text() if (tmp_path / "adapter.err").exists() else "")
    assert summary is not None, said
    why = json.dumps({k: summary.get(k) for k in ("errors", "incomplete", "recording",
                                                 "loop_health", "wall_s")})
    assert r.returncode == 0 and summary["complete"] and summary["cycles"] == cycles, why
    assert summary["bus"]["nodes"] == {"host": {"interface": "slcan", "channel": str(tty_link)}}
    assert summary["bus"]["fd"] is False
    assert summary["nodes"]["host"]["estimates"] == cycles, why
    assert sum(f["total"] for f in summary["faults"].values()) == 0, why
    health = summary["loop_health"]["cylinder_1"]
    # the window is all 96 controller-on cycles, from the late map's 30 deg to 16 deg
    assert health["closed_loop_effective"] and abs(health["ppp_error_deg"]) < 3.0, why
    adapter = json.loads((tmp_path / "adapter.json").read_text())
    assert adapter["overrun_drops"] == 0 and adapter["bad_commands"] == 0, adapter
    # classic: 72 frames a cylinder-cycle, less the host's own 2, reach it through the line
    assert adapter["to_bus"] >= 2 * cycles and adapter["to_host"] >= 70 * cycles, adapter
    assert adapter["echoes_dropped"] == adapter["to_bus"], adapter  # udp hands them back
    print(f"host on slcan: {cycles} lockstep cycles, loop {summary['loop_s']:.2f} s "
          f"({summary['cylinder_cycles_per_s']:.0f} cylinder-cycles/s), {adapter['to_host']} "
          f"frames to the host ({adapter['bytes_to_host']} bytes)")


def test_fd_bit_rates_reach_the_adapter(wire, monkeypatch):
    """``--bitrate 500000 --data-bitrate 2000000`` on slcan: python-can sends the data
    rate (``Y2``) only from a ``can.BitTimingFd``, which ionspark makes (80 % sample
    points); classic, the nominal rate alone (``S6``)."""
    from ionspark.lab.buses import FD_SAMPLE_POINTS, bus_config, open_bus
    from ionspark.lab.options import RunOptions

    adapter, _ = wire
    monkeypatch.setenv("CAN_CONFIG", '{"sleep_after_open": 0}')
    opts = RunOptions(interface="slcan", channel=adapter.path, bitrate=500_000,
                      data_bitrate=2_000_000)
    timing = bus_config(opts)["timing"]
    assert (timing.nom_bitrate, timing.data_bitrate) == (500_000, 2_000_000)
    assert (timing.nom_sample_point, timing.data_sample_point) == FD_SAMPLE_POINTS
    bus = open_bus(opts)
    try:
        deadline = time.monotonic() + 5.0
        while not adapter.is_open and time.monotonic() < deadline:
            time.sleep(0.01)
        assert (adapter.bitrate, adapter.data_bitrate) == (500_000, 2_000_000)
    finally:
        bus.shutdown()
    assert "timing" not in bus_config(RunOptions(interface="slcan", channel=adapter.path,
                                                 bitrate=500_000, classic=True))


def test_pcan_fd_gets_a_bit_timing_its_driver_can_initialise():
    """PCAN-Basic's CAN FD mode needs a clock and segments: python-can's PcanBus ignores
    ``data_bitrate``. From --bitrate/--data-bitrate ionspark makes a timing at PCAN's
    80 MHz clock; one given in python-can's configuration is left alone."""
    from ionspark.lab.buses import bus_config
    from ionspark.lab.options import RunOptions

    cfg = bus_config(RunOptions(interface="pcan", channel="PCAN_USBBUS1", bitrate=500_000,
                                data_bitrate=2_000_000))
    t = cfg["timing"]
    assert isinstance(t, can.BitTimingFd) and t.f_clock == 80_000_000
    assert (t.nom_bitrate, t.data_bitrate, t.nom_sample_point, t.data_sample_point) == (
        500_000, 2_000_000, 80.0, 80.0)
    assert "timing" not in bus_config(RunOptions(interface="kvaser", channel="0",
                                                 bitrate=500_000, data_bitrate=2_000_000))


def test_bit_timing_in_python_cans_configuration_wins(monkeypatch):
    from ionspark.lab.buses import bus_config
    from ionspark.lab.options import RunOptions

    monkeypatch.setenv("CAN_CONFIG", json.dumps({
        "f_clock": 80_000_000, "nom_brp": 1, "nom_tseg1": 119, "nom_tseg2": 40,
        "nom_sjw": 40, "data_brp": 1, "data_tseg1": 29, "data_tseg2": 10, "data_sjw": 10}))
    cfg = bus_config(RunOptions(interface="pcan", bitrate=500_000, data_bitrate=2_000_000))
    assert "timing" not in cfg  # can.Bus makes python-can's own from the configuration


def test_node_bus_gives_one_node_its_own_interface(tmp_path, capsys):
    import ionspark.cli
    from ionspark.lab.options import RunOptions, parse_node_bus
    from ionspark.lab.spawn import node_argv

    parser = ionspark.cli.build_parser()
    opts = RunOptions.from_namespace(parser.parse_args([
        "run", "--interface", "udp_multicast", "--classic", "--node-bus",
        "host=slcan:/dev/ttyACM0@115200", "--node-bus", "record=socketcan"]))

    def bus_of(role):
        argv = node_argv(role, opts, tmp_path)
        channel = argv[argv.index("--channel") + 1] if "--channel" in argv else None
        return argv[argv.index("--interface") + 1], channel, "--classic" in argv

    assert bus_of("host") == ("slcan", "/dev/ttyACM0@115200", True)
    assert bus_of("recorder") == ("socketcan", None, True)
    assert bus_of("ecu") == bus_of("plant") == ("udp_multicast", None, True)
    for bad, said in (("host", "NODE=INTERFACE"), ("pilot=pcan", "not a node"),
                      ("host=virtual", "real interface"), ("ecu=pcan:", None)):
        if said is None:
            assert parse_node_bus(bad) == {"ecu": ("pcan", None)}
            continue
        with pytest.raises(ValueError, match=said):
            parse_node_bus(bad)
    with pytest.raises(ValueError, match="twice"):
        parse_node_bus(["host=pcan", "host=kvaser"])
    # on the virtual bus the nodes are threads: no node can have a bus of its own
    assert ionspark.cli.main(["run", "--node-bus", "host=slcan:/dev/ttyACM0", "--quiet",
                              "--no-plots", "--cycles", "2", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "runs as its own process" in err, err


def test_ionsparks_slcan_reader_reads_in_chunks_and_keeps_every_line_in_order(monkeypatch):
    """``--interface slcan`` opens dbc.slcan_rx.SlcanRxBus: python-can's slcan bus whose
    reader takes all the port has at once; every frame arrives, in order, with answers
    (CR, ``z``, BEL) between them skipped as python-can skips them."""
    from dbc.slcan_rx import SlcanRxBus
    from ionspark.lab.buses import open_bus
    from ionspark.lab.options import RunOptions

    channel = f"slcan-{uuid.uuid4().hex[:8]}"
    side, peer = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    adapter = SlcanPty(side, buffer_frames=5000).start()  # the burst below fits its queue
    monkeypatch.setenv("CAN_CONFIG", '{"sleep_after_open": 0}')
    bus = open_bus(RunOptions(interface="slcan", channel=adapter.path, bitrate=500_000))
    try:
        assert isinstance(bus, SlcanRxBus)
        deadline = time.monotonic() + 5.0
        while not adapter.is_open and time.monotonic() < deadline:
            time.sleep(0.01)
        sent = [can.Message(arbitration_id=i % 0x800, is_extended_id=False,
                            data=i.to_bytes(4, "big")) for i in range(2000)]
        sent.insert(1000, can.Message(arbitration_id=0x1F, is_extended_id=False, is_fd=True,
                                      data=bytes(range(64))))
        for i, m in enumerate(sent):
            peer.send(m)
            if i % 500 == 0:
                bus.send(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=b"x"))
        got = []
        while len(got) < len(sent) and (m := bus.recv(2.0)) is not None:
            got.append(m)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (m.arbitration_id, bytes(m.data)) for m in sent]
        assert adapter.stats()["to_bus"] == 5 and adapter.stats()["overrun_drops"] == 0
    finally:
        bus.shutdown()
        adapter.close()
        side.shutdown()
        peer.shutdown()


def test_pyserial_missing_says_which_extra_to_install(monkeypatch):
    from ionspark.lab.buses import open_bus
    from ionspark.lab.errors import LaunchError
    from ionspark.lab.options import RunOptions

    monkeypatch.setattr("can.interfaces.slcan.serial", None)
    with pytest.raises(LaunchError) as exc:
        open_bus(RunOptions(interface="slcan", channel="/dev/ttyACM0", classic=True))
    assert str(exc.value) == ("cannot open CAN interface 'slcan' channel '/dev/ttyACM0': The "
                              "serial module is not installed (pyserial is missing: pip install "
                              "'ionspark[serial]')")

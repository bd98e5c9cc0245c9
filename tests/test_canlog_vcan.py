"""can-utils' canplayer replays a run's can.log onto vcan0 as it is, no mapping.

The log names the run's channel (vcan0), not the in-process bus's random name, so
``canplayer -I can.log`` sends every frame onto vcan0; candump hears them all,
FD frames included, in order. Needs SocketCAN vcan0 (``.ci/uml-vcan``).
"""

from __future__ import annotations

import shutil
import subprocess
import time

import pytest

import ionspark.lab.buses  # noqa: F401 - first: python-can without asammdf (see canlog)
from ionspark.canlog import read_log
from ionspark.cli import main

pytestmark = pytest.mark.vcan


def test_canplayer_replays_can_log_onto_vcan0_without_a_mapping(vcan_channel, tmp_path):
    if shutil.which("canplayer") is None or shutil.which("candump") is None:
        pytest.skip("can-utils (canplayer, candump) are not installed: apt install can-utils")
    assert main(["run", "--scenario", "controller-on", "--cycles", "6", "--quiet",
                 "--no-plots", "--out", str(tmp_path)]) == 0
    recorded = list(read_log(tmp_path / "can.log"))
    assert {line.split()[1] for line in (tmp_path / "can.log").read_text().splitlines()} == {
        vcan_channel}
    heard_path = tmp_path / "heard.log"
    with open(heard_path, "w") as heard:
        dump = subprocess.Popen(["candump", "-L", vcan_channel], stdout=heard)
        try:
            time.sleep(1.0)  # candump says nothing when it listens: give it time to bind
            # -t -g 1: a frame a millisecond (not the log's timing): no overrun in a guest
            subprocess.run(["canplayer", "-t", "-g", "1", "-I", str(tmp_path / "can.log")],
                           check=True, timeout=120)
            deadline = time.monotonic() + 30
            while (len(heard_path.read_text().splitlines()) < len(recorded)
                   and time.monotonic() < deadline):
                time.sleep(0.2)
        finally:
            dump.terminate()
            dump.wait(10)
    replayed = list(read_log(heard_path))
    assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in replayed] == [
        (m.arbitration_id, bytes(m.data), m.is_fd) for m in recorded]
    assert any(m.is_fd and len(m.data) == 64 for m in replayed)

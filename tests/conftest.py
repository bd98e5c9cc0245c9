"""Shared pytest fixtures."""

import pytest

VCAN = "vcan0"
_NO_VCAN_HINT = (
    "run the test under .ci/uml-vcan (e.g. `.ci/uml-vcan python3 -m pytest -m vcan`), or "
    "create it: sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && "
    "sudo ip link set vcan0 mtu 72 up"
)


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """Name of a SocketCAN vcan interface that python-can can open in CAN FD mode.

    Skips the test when there is none: most hosts (and this project's CI host) lack vcan.
    """
    import can

    try:
        bus = can.Bus(interface="socketcan", channel=VCAN, fd=True)
    except (OSError, can.CanError) as exc:
        pytest.skip(f"SocketCAN {VCAN} is not available ({exc}); {_NO_VCAN_HINT}")
    bus.shutdown()
    return VCAN


# How long a bare interpreter takes to start in a normal one-CPU UML guest is 0.6-0.9 s
# (0.05 s natively). Where it takes over this, the guest runs Python more than twice as
# slow as the real-time tests were measured at (CI once saw 2.7 s: every vcan test
# 2.5-3x slower), and their timing figures (how many cycles a fallback or a recovery
# takes at 1000 rpm, a test-cell step landing in its cycle) would measure the machine.
REAL_TIME_GUEST_START_MAX_S = 1.8


@pytest.fixture(scope="session")
def interpreter_start_s() -> float:
    """Seconds a bare interpreter takes to start and import json and csv here: the
    median of three starts (one start alone once read a slow guest as a quick one)."""
    import statistics
    import subprocess
    import sys
    import time

    def once() -> float:
        t0 = time.monotonic()
        subprocess.run([sys.executable, "-c", "import json, csv"], check=True, timeout=120)
        return time.monotonic() - t0

    return statistics.median(once() for _ in range(3))


@pytest.fixture
def real_time_guest(vcan_channel, interpreter_start_s) -> str:
    """``vcan_channel`` for a test that judges real-time timing; skipped, saying
    why, on a machine too slow for those figures to mean anything."""
    if interpreter_start_s > REAL_TIME_GUEST_START_MAX_S:
        pytest.skip(f"real-time timing not judged: a bare interpreter takes "
                    f"{interpreter_start_s:.1f} s to start here (over "
                    f"{REAL_TIME_GUEST_START_MAX_S:g} s: the guest runs more than twice as "
                    "slow as these tests were measured at)")
    return vcan_channel

"""Draw ``ionspark monitor --plot`` as a user sees it: docs/figures/monitor.svg.

``python3 docs/make_monitor_screenshot.py`` from a clone. A real-time run of the
``controller-on`` scenario (4 cylinders at 3000 rpm, the loop switched on at cycle 70,
about 10 s) on python-can's virtual bus, in this process; its ``can.log`` is fed to a
:class:`ionspark.monitor.state.MonitorState` up to the frames of cycle ``--at``, and
the dashboard, headless, saves its screen as SVG (textual's ``save_screenshot``).
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
from pathlib import Path

import can

from ionspark.api import run_experiment
from ionspark.monitor.app import MonitorApp
from ionspark.monitor.listen import BusListener
from ionspark.monitor.state import MonitorState

ROOT = Path(__file__).resolve().parents[1]


class _Recorded(BusListener):
    """A listener whose snapshots are of a state filled beforehand (no bus read)."""

    def __init__(self, state: MonitorState, now: float) -> None:
        super().__init__(can.Bus(interface="virtual", channel="monitor-screenshot"), state,
                         clock=lambda: now)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--at", type=int, default=230, help="the engine cycle to show")
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures" / "monitor.svg"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        result = run_experiment("controller-on", pace="realtime", cylinders=4, rpm=3000.0,
                                cycles=args.at + 20, plots=False, out=d)
        frames = list(can.LogReader(str(result.log_path)))
    state = MonitorState(history=120)
    now = frames[0].timestamp
    for msg in frames:
        if (state.engine.get("cycle") or 0) >= args.at:
            break
        state.on_frame(msg, msg.timestamp)
        now = msg.timestamp
    app = MonitorApp(_Recorded(state, now + 0.05), plot=True,
                     where="virtual (a recorded real-time run)")

    async def shoot() -> None:
        async with app.run_test(size=(120, 46)) as pilot:
            await pilot.pause(0.5)
            app.save_screenshot(args.out)
            await pilot.press("q")

    asyncio.run(shoot())
    print(args.out)


if __name__ == "__main__":
    main()

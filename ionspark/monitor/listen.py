"""The bus read in a thread of its own: the monitor's screen never waits for a frame.

:class:`BusListener` receives from a python-can bus in a daemon thread and feeds
each frame to a :class:`~ionspark.monitor.state.MonitorState` behind a lock;
:meth:`BusListener.snapshot` takes the lock only to copy the state out. A bus that
fails while read (an interface taken down, an adapter unplugged) ends the thread
and the snapshot says why (``bus_error``); :meth:`BusListener.close` stops the
thread and shuts the bus down, once, whoever calls it first.
"""

from __future__ import annotations

import threading
import time

import can

from ionspark.monitor.state import MonitorState

#: The longest the reader blocks in one ``recv``: how soon it sees a stop.
RECV_TIMEOUT_S = 0.1
#: Frames handled under one taking of the lock when they are already waiting.
BATCH = 256


class BusListener:
    """Reads ``bus`` into ``state`` until :meth:`close`. ``clock``: the time
    stamped on each frame and snapshot (monotonic seconds)."""

    def __init__(self, bus: can.BusABC, state: MonitorState, clock=time.monotonic) -> None:
        self.bus, self.state, self.clock = bus, state, clock
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.error: str | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._read, name="monitor-rx", daemon=True)

    def start(self) -> BusListener:
        self._thread.start()
        return self

    def _read(self) -> None:
        bus, state, clock, lock = self.bus, self.state, self.clock, self.lock
        try:
            while not self.stop.is_set():
                msg = bus.recv(timeout=RECV_TIMEOUT_S)
                if msg is None:
                    continue
                with lock:
                    state.on_frame(msg, clock())
                    for _ in range(BATCH):  # what is already queued, without blocking
                        msg = bus.recv(timeout=0.0)
                        if msg is None:
                            break
                        state.on_frame(msg, clock())
        except (can.CanError, OSError, ValueError) as exc:
            if not self.stop.is_set():
                self.error = f"the bus failed: {exc}"

    def snapshot(self, history: bool = False) -> dict:
        """The state now (:meth:`MonitorState.snapshot`), plus ``bus_error`` and the
        kernel's drops where the bus counts them (:mod:`dbc.socketcan_rx`)."""
        with self.lock:
            snap = self.state.snapshot(self.clock(), history=history)
        snap["bus_error"] = self.error
        drops = getattr(self.bus, "kernel_drops", None)
        if drops is not None:
            snap["faults"]["kernel_drops"] = drops
        return snap

    def close(self) -> None:
        """Stop reading and shut the bus down (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2 * RECV_TIMEOUT_S + 1.0)
        self.bus.shutdown()

    @property
    def closed(self) -> bool:
        return self._closed

"""Node threads on one real bus: the gateway between the in-process virtual bus and the
adapter, and the pinning of lockstep threads to one CPU."""

from __future__ import annotations

import collections
import contextlib
import os
import threading
import time

from ionspark.lab.buses import can


class EchoFilter:
    """Tells our own frames coming back from an interface that hands a sender its own
    frames (udp_multicast, adapters that echo TX) from new ones: each frame sent in the
    last second is remembered by ID and data and matched once. Not ``is_rx``:
    SocketCAN clears it on every frame sent from this host."""

    def __init__(self, memory_s: float = 1.0):
        self.memory_s = memory_s
        self.dropped = 0
        self._sent: dict[tuple, collections.deque] = {}
        self._sent_at: collections.deque = collections.deque()
        self._lock = threading.Lock()

    @staticmethod
    def _key(msg: can.Message) -> tuple:
        return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)

    def remember(self, msg: can.Message) -> None:
        """``msg`` is being sent (call it before: the echo may be back before
        ``send`` returns)."""
        now, key = time.monotonic(), self._key(msg)
        with self._lock:
            self._sent.setdefault(key, collections.deque()).append(now)
            self._sent_at.append((now, key))
            while self._sent_at and now - self._sent_at[0][0] > self.memory_s:
                t, old = self._sent_at.popleft()
                times = self._sent.get(old)
                if times and times[0] <= t:
                    times.popleft()  # never echoed: forget it
                if not times:
                    self._sent.pop(old, None)

    def is_echo(self, msg: can.Message) -> bool:
        """Is ``msg`` (from the interface) one of ours coming back? (Counted in
        :attr:`dropped`.)"""
        key = self._key(msg)
        with self._lock:
            times = self._sent.get(key)
            if not times:
                return False
            times.popleft()
        self.dropped += 1
        return True


class Gateway:
    """Joins the node threads' in-process virtual bus to one real bus: every frame a
    node sends goes out on the interface, every frame from it (other devices, a
    tester's injections) reaches every node. One connection for five nodes, for
    adapters that one process at a time can open (slcan, gs_usb, PCAN-USB...)."""

    def __init__(self, real: can.BusABC, channel: str, stop: threading.Event):
        from dbc.runtime import SharedFrameVirtualBus

        self.real, self.stop = real, stop
        self.virtual = SharedFrameVirtualBus(channel=channel, receive_own_messages=False)
        self.to_bus = self.from_bus = self.send_errors = 0
        self.echo = EchoFilter()
        self._closing = threading.Event()
        self.error: BaseException | None = None
        self.threads = [threading.Thread(target=self._pump, args=(up,), daemon=True,
                                         name=f"gateway-{'up' if up else 'down'}")
                        for up in (True, False)]

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def _pump(self, up: bool) -> None:
        src, dst = (self.virtual, self.real) if up else (self.real, self.virtual)
        try:
            while True:
                msg = src.recv(timeout=0.05)
                if self._closing.is_set() and (msg is None or not up):
                    return  # up: all the nodes sent is out; down: nobody listens
                if msg is None or (not up and (msg.is_error_frame or self.echo.is_echo(msg))):
                    continue
                if up:
                    self.echo.remember(msg)  # before: the echo may be back before send() returns
                try:
                    dst.send(msg, timeout=0.1)
                except can.CanError:
                    self.send_errors += 1  # a full TX queue or bus-off: counted, not fatal
                    continue
                if up:
                    self.to_bus += 1
                else:
                    self.from_bus += 1
        except BaseException as exc:  # noqa: BLE001 - reported in the run's errors
            self.error = exc
            self.stop.set()

    def close(self) -> dict:
        """After the nodes stopped: send what they sent last, then let go of the bus."""
        self._closing.set()
        for t in self.threads:
            t.join(5.0)
        self.virtual.shutdown()
        return {"to_bus": self.to_bus, "from_bus": self.from_bus,
                "echoes_dropped": self.echo.dropped, "send_errors": self.send_errors,
                # what the interface lost before the gateway read it (None: not told)
                "kernel_drops": getattr(self.real, "kernel_drops", None),
                "rcvbuf_bytes": getattr(self.real, "rcvbuf_bytes", None)}


@contextlib.contextmanager
def one_cpu(enabled: bool = True):
    """Threads started inside run on one CPU (Linux; elsewhere, or with one CPU, a no-op).

    The node threads share one GIL, so two cores never run them at once; what
    the second core adds is the threads migrating between cores, which moves
    every shared object's cache lines (reference counts) back and forth. Pinned,
    the same lockstep loop runs ~1.4x faster on a 2-core PC.
    Only lockstep is pinned: in real time the scheduler must stay free to move
    the loop off a core another process has taken."""
    get = getattr(os, "sched_getaffinity", None)
    allowed = get(0) if enabled and get is not None else set()
    if len(allowed) < 2:
        yield None
        return
    cpu = max(allowed)  # CPU 0 takes most interrupts
    os.sched_setaffinity(0, {cpu})  # this thread; the node threads inherit it
    try:
        yield cpu
    finally:
        os.sched_setaffinity(0, allowed)


"""The loop every node runs: frames in, frames out, timers, on any python-can bus.

A node is a small state machine (see :class:`Node`): it is told about each
received frame and each expired timer and answers with the frames to send.
It never touches the bus or the clock itself; :class:`NodeRunner` does, with
the bus and the clock it is given. That is what lets one node run on python-can's
``virtual`` bus in a thread, on SocketCAN ``vcan0`` in its own process, or on a
real adapter, paced by the wall clock or in lockstep.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterable
from typing import Protocol

import can
from can.interfaces.virtual import VirtualBus, channels_lock

from dbc.buffers import extend_from_cycle
from dbc.e2e import Checker, Encoder
from dbc.faults import FaultCounters
from dbc.peers import PeerWatch
from dbc.plausibility import CycleWindow

Clock = Callable[[], float]

# SocketCAN error frames (linux/can/error.h): the error class is in the CAN ID,
# the controller's problem in data[1].
CAN_ERR_CRTL = 0x004
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
#: How long a stopped node that drains its receive queue (``drain_on_stop``) may read.
DRAIN_S = 2.0


def is_controller_overrun(msg: can.Message) -> bool:
    """An error frame in which the CAN controller says its receive or transmit
    buffer overflowed: frames were lost in the adapter, before any socket.
    SocketCAN drivers of real controllers send these; python-can's other
    interfaces report overruns their own way, if at all (not counted)."""
    return (msg.is_error_frame and bool(msg.arbitration_id & CAN_ERR_CRTL)
            and len(msg.data) > 1
            and bool(msg.data[1] & (CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW)))


class Node(Protocol):
    name: str

    def start(self, now: float) -> Iterable[can.Message]: ...

    def on_frame(self, msg: can.Message, now: float) -> Iterable[can.Message]: ...

    def on_timer(self, now: float) -> Iterable[can.Message]: ...

    def next_timer(self) -> float | None:
        """Clock time at which :meth:`on_timer` wants to be called, or None."""
        ...

    @property
    def finished(self) -> bool: ...

    def summary(self) -> dict: ...


#: Frames a node handles while one of its timers is due before it runs the timer
#: anyway: a flood (a babbling node, random traffic on a bench bus) must not starve
#: its heartbeat and its deadlines.
FRAMES_BEFORE_TIMER = 32


class NodeRunner:
    """Drives one node on one bus until it finishes or ``stop`` is set.

    Its summary adds what the bus lost: ``kernel_drops`` and ``rcvbuf_bytes``
    where the bus is a :class:`dbc.socketcan_rx.SocketcanRxBus` (frames the
    kernel dropped from this node's full receive queue, and the queue's size;
    None on other buses: python-can's virtual bus has unbounded queues and drops
    nothing), and ``controller_overruns`` (:func:`is_controller_overrun`).
    A node whose ``drain_on_stop`` is true (the recorder: it only listens) is
    given, after it stopped, the frames already waiting in its queue.
    """

    def __init__(self, node: Node, bus: can.BusABC, clock: Clock = time.monotonic,
                 stop: threading.Event | None = None, idle_s: float = 0.05):
        self.node = node
        self.bus = bus
        self.clock = clock
        self.stop = stop or threading.Event()
        self.idle_s = idle_s
        self.send_errors = 0
        self.frames_sent = 0
        self.frames_received = 0
        self.controller_overruns = 0
        self.error: BaseException | None = None
        filters = getattr(node, "can_filters", None)
        if filters is not None:
            bus.set_filters(filters())

    def _send(self, frames: Iterable[can.Message]) -> None:
        for m in frames:
            try:
                self.bus.send(m)
                self.frames_sent += 1
            except can.CanError:
                # A full TX queue or a bus-off must not kill the node: count it.
                self.send_errors += 1

    def run(self) -> None:
        node, clock = self.node, self.clock
        try:
            self._send(node.start(clock()))
            overdue = 0  # frames handled while a timer was due
            while not node.finished and not self.stop.is_set():
                due = node.next_timer()
                now = clock()
                if due is not None and due <= now:
                    # Frames already waiting arrived before this node got to run:
                    # they go first, or a stalled process would turn a spark
                    # command that came in time into a missed latch. But not for
                    # ever: under a flood of frames the timers (a heartbeat, whose
                    # silence the peers take for this node's death) still run.
                    msg = None if overdue >= FRAMES_BEFORE_TIMER else self.bus.recv(timeout=0.0)
                    if msg is None:
                        overdue = 0
                        self._send(node.on_timer(now))
                        continue
                    overdue += 1
                else:
                    timeout = self.idle_s if due is None else min(self.idle_s, due - now)
                    msg = self.bus.recv(timeout=max(timeout, 0.0))
                if msg is not None:
                    self._received(msg)
                    self._send(node.on_frame(msg, clock()))
            if getattr(node, "drain_on_stop", False):
                self._drain()
        except BaseException as exc:  # reported by the launcher, never swallowed
            self.error = exc
            raise

    def _received(self, msg: can.Message) -> None:
        self.frames_received += 1
        if msg.is_error_frame and is_controller_overrun(msg):
            self.controller_overruns += 1

    def _drain(self) -> None:
        """The frames already queued when the node stopped (a stop at SIGTERM comes
        while others' last frames wait unread), for at most :data:`DRAIN_S`;
        what the node answers is not sent."""
        deadline = self.clock() + DRAIN_S
        while self.clock() < deadline:
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                return
            self._received(msg)
            self.node.on_frame(msg, self.clock())

    def summary(self) -> dict:
        out = dict(self.node.summary())
        drops = getattr(self.bus, "kernel_drops", None)
        out.update(frames_sent=self.frames_sent, frames_received=self.frames_received,
                   send_errors=self.send_errors, kernel_drops=drops,
                   rcvbuf_bytes=getattr(self.bus, "rcvbuf_bytes", None),
                   controller_overruns=self.controller_overruns)
        peers = getattr(self.node, "peers", None)
        if peers is not None:  # who it heard, and who went silent (dbc.peers)
            out["peers"] = peers.summary()
        reason = getattr(self.node, "stop_reason", None)
        if reason is not None:
            out["stop_reason"] = reason
        return out


def start_thread(runner: NodeRunner) -> threading.Thread:
    def target():
        try:
            runner.run()
        except BaseException:  # noqa: BLE001 - kept in runner.error for the launcher
            runner.stop.set()

    t = threading.Thread(target=target, name=runner.node.name, daemon=True)
    t.start()
    return t


def acceptance_filters(checker, extra_ids=()) -> list[dict]:
    """python-can ``can_filters`` that pass exactly the frames a node decodes:
    the messages its :class:`dbc.e2e.Checker` subscribes to, plus ``extra_ids``
    (buffer messages). On SocketCAN these become kernel filters."""
    db = checker.contract.db
    ids = {db.get_message_by_name(n).frame_id for n in checker.subscribed()} | set(extra_ids)
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(ids)]


class Timers:
    """A node's pending timers: (time, key) pairs, earliest first; a key is unique."""

    def __init__(self) -> None:
        self._due: dict[object, float] = {}

    def set(self, key: object, when: float) -> None:
        self._due[key] = when

    def cancel(self, key: object) -> None:
        self._due.pop(key, None)

    def __contains__(self, key: object) -> bool:
        return key in self._due

    def next_time(self) -> float | None:
        return min(self._due.values()) if self._due else None

    def pop_due(self, now: float) -> list[object]:
        """Keys whose time has come, earliest first, removed from the set."""
        due = sorted((t, i, k) for i, (k, t) in enumerate(self._due.items()) if t <= now)
        for _, _, k in due:
            del self._due[k]
        return [k for _, _, k in due]


class Heartbeat:
    """A node's periodic ``Heartbeat<Node>`` frame (state, counter, uptime, faults)."""

    def __init__(self, node: str, encoder, period_s: float, start: float) -> None:
        self.message = encoder.contract.heartbeat(node).name
        self.encoder = encoder
        self.period_s = period_s
        self.start = start
        self.next_due = start

    def frame(self, now: float, state: str, fault_count: int) -> can.Message:
        self.next_due = now + self.period_s
        msg = self.encoder.encode(self.message, {  # the encoder fills counter and CRC
            "NodeState": state,
            "Uptime": min(now - self.start, 4294967.0),
            "FaultCount": min(fault_count, 65535),
        })
        return msg


class NodeBase:
    """What every node has at its edge: fault counters, the E2E checker and the
    encoder of its DBC node, its timers, its heartbeat and a stop flag.

    A subclass sets ``name`` (its launcher role) and ``dbc_node`` (its name in
    the DBC, which decides what its checker accepts), calls ``super().__init__``
    and implements ``on_frame``/``on_timer``/``summary``. ``cylinders`` are the
    run's (None: any): the checker rejects frames about others, and frames whose
    cycle is far from the engine's present one (:mod:`dbc.plausibility`).

    Its peers' heartbeats are watched (:class:`dbc.peers.PeerWatch`, against the
    ``pace`` of the run): the node passes every frame it accepted to :meth:`heard`
    and asks :meth:`peers_gone` in ``on_timer``, then decides what a silent peer
    means for it.
    """

    name = ""
    dbc_node = ""
    #: True for a node that only listens: after it stopped, the runner gives it
    #: the frames still waiting in its receive queue (:meth:`NodeRunner._drain`).
    drain_on_stop = False

    def __init__(self, classic: bool | None = False, heartbeat_period_s: float = 0.1,
                 rx_classic: bool | None | str = "same", pace: str = "lockstep",
                 cylinders: Iterable[int] | None = None) -> None:
        self.classic = classic
        self.faults = FaultCounters()
        # what the node knows of the engine: the run's cylinders and its present cycle
        self.window = CycleWindow(cylinders)
        self.rx = Checker(self.dbc_node, classic=classic if rx_classic == "same" else rx_classic,
                          faults=self.faults, window=self.window)
        self.enc = Encoder(classic)
        self.timers = Timers()
        self.heartbeat_period_s = heartbeat_period_s
        self.heartbeat: Heartbeat | None = None
        self.peers = PeerWatch(self.rx.contract, self.dbc_node, pace)
        self.stop_reason: str | None = None
        self._stopped = False

    @property
    def finished(self) -> bool:
        return self._stopped

    def stop(self, reason: str | None = None) -> None:
        self._stopped = True
        self.stop_reason = reason

    def heard(self, rx, now: float) -> bool:
        """An accepted frame (a :class:`dbc.e2e.Rx`), for the peer watch: True if it
        was a peer's heartbeat."""
        return self.peers.heard(rx.name, rx.signals, now)

    def peers_gone(self, now: float) -> list[str]:
        """The peers (DBC node names) silent for the pace's dead-peer time since the
        last call, each reported once (see :mod:`dbc.peers`)."""
        return self.peers.check(now)

    def next_timer(self) -> float | None:
        times = [t for t in (self.timers.next_time(),
                             self.heartbeat.next_due if self.heartbeat else None)
                 if t is not None]
        return min(times) if times else None

    def from_cycle(self, message: str, raw: int, engine_cycle: int) -> int:
        """A test-cell frame's FromCycle (``raw``, modulo its field) as a full cycle
        number, given the latest engine cycle this node has seen."""
        bits = self.rx.contract.message(message).get_signal_by_name("FromCycle").length
        return extend_from_cycle(raw, engine_cycle, bits)

    def start_heartbeat(self, now: float, state: str = "running") -> can.Message:
        self.heartbeat = Heartbeat(self.dbc_node, self.enc, self.heartbeat_period_s, now)
        return self.heartbeat.frame(now, state, 0)

    def heartbeat_due(self, now: float, state: str = "running") -> list[can.Message]:
        if self.heartbeat is None or now < self.heartbeat.next_due:
            return []
        return [self.heartbeat.frame(now, state, self.faults.total)]

    def can_filters(self) -> list[dict] | None:
        return acceptance_filters(self.rx)


class SharedFrameVirtualBus(VirtualBus):
    """python-can's in-process ``virtual`` bus, minus a deep copy per receiver,
    with each receiver's ``can_filters`` applied before its queue.

    ``VirtualBus.send`` deep-copies every frame once for each other bus on the
    channel (about 35 us each); with five nodes that alone capped a lockstep
    run near 500 cylinder-cycles/s. Here the frame is copied once per send
    (so the sender may reuse its object) and that copy is shared by every
    receiver, which is safe because nodes treat received frames as read-only.
    Everything else (channels, queues, filters, ``recv``) is python-can's.
    The receive queues are unbounded: unlike a SocketCAN socket, this bus never
    drops a frame, however long a node does not read (no ``kernel_drops``).
    """

    _by_queue: dict[int, SharedFrameVirtualBus] = {}

    def __init__(self, *args, **kwargs) -> None:
        self._exact_ids: frozenset[tuple[int, bool]] | None = None
        super().__init__(*args, **kwargs)
        if not kwargs.get("rx_queue_size"):
            # An unbounded receive queue as queue.SimpleQueue (C, no Condition
            # objects): put and get cost a fraction of queue.Queue's, and the
            # loop moves ~13 frames per cylinder-cycle to several receivers.
            fast: queue.SimpleQueue = queue.SimpleQueue()
            with channels_lock:
                self.channel[self.channel.index(self.queue)] = fast
                self.queue = fast
        SharedFrameVirtualBus._by_queue[id(self.queue)] = self

    def _apply_filters(self, filters) -> None:
        """Exact-ID filters (what :func:`acceptance_filters` makes) become one set
        lookup per frame instead of python-can's walk over the filter list."""
        exact = set()
        for f in filters or ():
            full = 0x1FFFFFFF if f.get("extended") else 0x7FF
            if "extended" not in f or f["can_mask"] != full:
                self._exact_ids = None
                return
            exact.add((f["can_id"], bool(f["extended"])))
        self._exact_ids = frozenset(exact) if filters else None

    def _accepts(self, frame: can.Message) -> bool:
        if self._filters is None:
            return True
        if self._exact_ids is not None:
            return (frame.arbitration_id, frame.is_extended_id) in self._exact_ids
        return self._matches_filters(frame)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # Filtered when it was queued (see send): python-can need not check again.
        return self.recv(timeout), True

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame, or None after ``timeout`` s (None: wait for ever). Every
        queued frame passed this bus's filters when it was sent, so this is one
        queue read, without python-can's filter loop and receive logging."""
        self._check_if_open()
        try:
            return self.queue.get(True, timeout if timeout is None else max(timeout, 0.0))
        except queue.Empty:
            return None

    def shutdown(self) -> None:
        SharedFrameVirtualBus._by_queue.pop(id(self.queue), None)
        super().shutdown()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        frame = can.Message(
            timestamp=msg.timestamp if self.preserve_timestamps else time.time(),
            arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
            channel=self.channel_id, dlc=msg.dlc, data=bytes(msg.data), is_fd=msg.is_fd,
            is_rx=True, bitrate_switch=msg.bitrate_switch,
            error_state_indicator=msg.error_state_indicator, check=False)
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            # Acceptance filtering at the sender, as a CAN controller does in
            # hardware: a node is not woken for frames it has filtered out.
            receiver = SharedFrameVirtualBus._by_queue.get(id(bus_queue))
            if receiver is not None and not receiver._accepts(frame):
                continue
            try:
                bus_queue.put(frame, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

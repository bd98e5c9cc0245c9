"""Driving one node with a log's frames: off-line on the log's clock, or onto a bus.

The node hears what it heard on the run's bus: the frames its acceptance filters
pass (:meth:`dbc.runtime.NodeBase.can_filters`), never its own (the recorded frames
it sent are the ones its answers are compared with, not played).

* **off-line** (:func:`replay_offline`): as fast as it goes; the node's clock is the
  log's timestamps, so its timers (heartbeat, buffer timeout, the ECU's lockstep
  wait, the peer watch) expire where they expired in the recording.
* **onto a bus** (:func:`replay_on_bus`): the log's frames are sent with their
  recorded timing (python-can's ``can.MessageSync``, as ``can.player`` does) by one
  connection, and the node answers live on a second one, driven by
  :class:`dbc.runtime.NodeRunner` on the wall clock. Adapters that one process may
  open only once cannot do this (use SocketCAN or python-can's ``virtual``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import can

#: Timer calls at one instant after which a node whose timer does not move is
#: given up on (a node bug, not something a log can cause).
MAX_TIMER_CALLS = 1000


@dataclass
class Drive:
    """What a replay sent the node and what it answered.

    ``sent``: the node's frames, timestamped (log time off-line, wall time on a
    bus); ``fed``: frames given to it; ``own``: recorded frames it sent, not
    played; ``filtered``: frames its filters drop; ``not_sent``: frames a bus
    cannot carry (error frames) or refused."""

    mode: str
    sent: list[can.Message] = field(default_factory=list)
    fed: int = 0
    own: int = 0
    filtered: int = 0
    not_sent: int = 0
    wall_s: float = 0.0
    node_summary: dict = field(default_factory=dict)


def own_ids(node) -> frozenset[int]:
    """Frame ids of the DBC messages ``node`` sends (both bus variants)."""
    from dbc import load_contract

    who = node.dbc_node.lower()
    return frozenset(m.frame_id for m in load_contract(None).db.messages
                     if who in {s.lower() for s in m.senders})


def hears(node) -> Callable[[can.Message], bool]:
    """Whether a frame passes ``node``'s acceptance filters (python-can's rule)."""
    filters = node.can_filters()
    if not filters:
        return lambda msg: True
    exact = {(f["can_id"], bool(f.get("extended"))) for f in filters}

    def passes(msg: can.Message) -> bool:
        if (msg.arbitration_id, bool(msg.is_extended_id)) in exact:
            return True
        return any((msg.arbitration_id & f["can_mask"]) == (f["can_id"] & f["can_mask"])
                   and ("extended" not in f or f["extended"] == bool(msg.is_extended_id))
                   for f in filters)

    return passes


def _stamped(frames: Iterable[can.Message], now: float, into: list) -> None:
    for msg in frames:
        msg.timestamp = now
        into.append(msg)


def replay_offline(node, frames: list[can.Message]) -> Drive:
    """``frames`` into ``node`` as fast as it goes, on the log's clock."""
    out = Drive("offline")
    mine, passes = own_ids(node), hears(node)
    t0 = time.perf_counter()
    now = frames[0].timestamp if frames else 0.0
    _stamped(node.start(now), now, out.sent)
    for msg in frames:
        if msg.arbitration_id in mine and not msg.is_extended_id:
            out.own += 1
            continue
        now = max(now, msg.timestamp)  # two senders' stamps may cross by a few us
        _run_timers(node, now, out.sent)
        if node.finished:
            break
        if not passes(msg):
            out.filtered += 1
            continue
        out.fed += 1
        _stamped(node.on_frame(msg, now), now, out.sent)
    out.wall_s = time.perf_counter() - t0
    out.node_summary = node.summary()
    return out


def _run_timers(node, now: float, into: list) -> None:
    for _ in range(MAX_TIMER_CALLS):
        due = node.next_timer()
        if due is None or due > now or node.finished:
            return
        _stamped(node.on_timer(due), due, into)
    raise RuntimeError(f"the {node.name}'s timer does not move on at t={now}")


class _Tap:
    """A bus that keeps what the node sends (stamped with the wall clock)."""

    def __init__(self, bus: can.BusABC, into: list) -> None:
        self._bus = bus
        self._into = into

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        msg.timestamp = time.time()
        self._into.append(msg)

    def __getattr__(self, name: str):
        return getattr(self._bus, name)


def _playable(msg: can.Message) -> can.Message:
    """A copy of a recorded frame to send: no channel of the recording's, no rx flag."""
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       is_remote_frame=msg.is_remote_frame, dlc=msg.dlc,
                       data=bytes(msg.data), is_fd=msg.is_fd,
                       bitrate_switch=msg.bitrate_switch,
                       error_state_indicator=msg.error_state_indicator, check=False)


def replay_on_bus(node, frames: list[can.Message], open_bus: Callable[[], can.BusABC],
                  drain_s: float = 0.5, start_timeout_s: float = 60.0) -> Drive:
    """``frames`` onto a bus with their recorded timing, ``node`` answering live.

    ``open_bus`` opens one connection to the bus (called twice: the player's and
    the node's). The node is started first and the log is played once it has
    sent its first frame; it is stopped once ``drain_s`` passed after the last
    frame played without an answer from it (its heartbeat aside)."""
    from dbc.runtime import NodeRunner, start_thread

    out = Drive("bus")
    mine = own_ids(node)
    player = open_bus()
    try:
        node_bus = open_bus()
    except BaseException:
        player.shutdown()
        raise
    stop = threading.Event()
    runner = NodeRunner(node, _Tap(node_bus, out.sent), time.monotonic, stop)
    t0 = time.perf_counter()
    thread = start_thread(runner)
    try:
        deadline = time.monotonic() + start_timeout_s
        while runner.frames_sent == 0 and thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.005)  # the node announces itself (its warm-up done) first
        play = [m for m in frames if not (m.arbitration_id in mine and not m.is_extended_id)]
        out.own = len(frames) - len(play)
        for msg in can.MessageSync(play):
            if msg.is_error_frame or not thread.is_alive():
                out.not_sent += 1
                continue
            try:
                player.send(_playable(msg))
                out.fed += 1
            except can.CanError:
                out.not_sent += 1
        # its heartbeat goes on for ever: the drain ends when its answers stop
        beat = node.rx.contract.heartbeat(node.dbc_node).frame_id

        def answers() -> int:
            return sum(1 for m in out.sent if m.arbitration_id != beat)

        last, quiet_since = answers(), time.monotonic()
        while thread.is_alive() and time.monotonic() - quiet_since < drain_s:
            time.sleep(0.02)
            if answers() != last:
                last, quiet_since = answers(), time.monotonic()
    finally:
        stop.set()
        thread.join(5.0)
        player.shutdown()
        node_bus.shutdown()
    out.wall_s = time.perf_counter() - t0
    if runner.error is not None:
        raise runner.error
    out.node_summary = runner.summary()
    return out

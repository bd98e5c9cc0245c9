"""Who is still on the bus: every peer's heartbeat, watched.

Every node sends ``Heartbeat<Node>`` at the DBC's cycle time (``GenMsgCycleTime``,
100 ms) and hears everyone else's. :class:`PeerWatch` notes each one. A peer heard
once and then silent for :func:`dead_after_s` is reported once to the node, which
decides what that means for it (the ECU and the host stop when the plant is gone;
the plant only counts a lost ECU, whose sparks it then misses): *ended* if its last
heartbeat said ``stopping``, else *lost*. A lost peer heard again (a restarted
node) has *returned*, and is watched again. A peer never heard is not watched: a
node that starts before its peers waits for them as before.

Silence is counted only while the watching node itself runs (at most
:data:`STALL_PERIODS` per gap between its own calls): a process the OS did not run
for a while (a loaded machine, an emulated guest) does not read its own stall as
everyone else's death.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Heartbeat periods of silence after which a peer is gone. Real time: 2 s at 10 Hz
#: (a node of a loaded PC or of an emulated guest was seen held off the CPU for just
#: over 1 s, its peers running). Lockstep: 30 s. Nothing there has a deadline, so
#: taking a peer for dead early only ends the run, and on a loaded one-CPU guest a
#: healthy plant was seen silent for over 5 s (the ECU and the host then ended and the
#: plant misfired to its timeout); a dead plant costs 30 s more at the end.
DEAD_PERIODS = {"realtime": 20, "lockstep": 300}
#: The most silence one gap between two calls of the watching node can add, in periods.
STALL_PERIODS = 2
MAX_EVENTS = 10  # losses and returns kept per peer for the summary


def heartbeat_period_s(contract, node: str) -> float:
    """A node's heartbeat period from the DBC (``GenMsgCycleTime`` of its heartbeat)."""
    return float(contract.attribute(contract.heartbeat(node), "GenMsgCycleTime")) / 1e3


def dead_after_s(period_s: float, pace: str) -> float:
    """Silence after which a peer heard before counts as gone, at ``pace``."""
    if pace not in DEAD_PERIODS:
        raise ValueError(f"unknown pace {pace!r} ({', '.join(DEAD_PERIODS)})")
    return DEAD_PERIODS[pace] * period_s


@dataclass
class _Peer:
    node: str
    dead_after_s: float
    heard_at: float | None = None  # the watcher's running time when last heard
    stopping: bool = False  # its last heartbeat said "stopping"
    gone: bool = False
    lost: int = 0
    ended: int = 0
    returned: int = 0
    longest_gap_s: float = 0.0  # between two heartbeats heard (a silence it came back from)
    events: list | None = None  # [time since the watch began, "lost"/"ended"/"returned"]


class PeerWatch:
    """The heartbeats of every node but ``me`` (DBC node names), against ``pace``."""

    def __init__(self, contract, me: str, pace: str) -> None:
        self._by_message: dict[str, _Peer] = {}
        for m in contract.db.messages:
            if m.name.startswith("Heartbeat") and len(m.senders) == 1:
                node = m.senders[0]
                if node.lower() != me.lower():
                    period = heartbeat_period_s(contract, node)
                    self._by_message[m.name] = _Peer(node, dead_after_s(period, pace))
        self._stall_s = STALL_PERIODS * max(
            (heartbeat_period_s(contract, p.node) for p in self._by_message.values()),
            default=0.1)
        self._running_s = 0.0  # time this node has run, stalls capped
        self._last_call: float | None = None
        self._first_call: float | None = None

    def _tick(self, now: float) -> float:
        if self._last_call is not None:
            self._running_s += min(max(now - self._last_call, 0.0), self._stall_s)
        else:
            self._first_call = now
        self._last_call = now
        return self._running_s

    def _event(self, peer: _Peer, what: str, now: float) -> None:
        if peer.events is None:
            peer.events = []
        if len(peer.events) < MAX_EVENTS:
            peer.events.append([round(now - self._first_call, 3), what])

    def heard(self, name: str | None, signals: dict | None, now: float) -> bool:
        """Note an accepted frame (``name``: its message); True if it was a peer's
        heartbeat. Call it for every frame the node accepts."""
        running = self._tick(now)
        peer = self._by_message.get(name) if name else None
        if peer is None:
            return False
        if peer.gone:
            peer.gone = False
            peer.returned += 1
            self._event(peer, "returned", now)
        elif peer.heard_at is not None:
            peer.longest_gap_s = max(peer.longest_gap_s, running - peer.heard_at)
        peer.heard_at = running
        peer.stopping = signals is not None and str(signals.get("NodeState")) == "stopping"
        return True

    def check(self, now: float) -> list[str]:
        """Peers gone since the last call (DBC node names), each reported once."""
        running = self._tick(now)
        out = []
        for peer in self._by_message.values():
            if peer.heard_at is None or peer.gone:
                continue
            if running - peer.heard_at >= peer.dead_after_s:
                peer.gone = True
                what = "ended" if peer.stopping else "lost"
                if peer.stopping:
                    peer.ended += 1
                else:
                    peer.lost += 1
                self._event(peer, what, now)
                out.append(peer.node)
        return out

    def gone(self, node: str) -> bool:
        return any(p.gone for p in self._by_message.values() if p.node == node)

    def summary(self) -> dict:
        """Per peer ever heard: how often it was lost, ended and came back, whether it is
        gone now, the longest gap between two of its heartbeats (s, the watcher's
        running time), and when each loss and return happened (s since the watch's
        first frame or timer)."""
        return {p.node: {"lost": p.lost, "ended": p.ended, "returned": p.returned,
                         "gone": p.gone, "longest_gap_s": round(p.longest_gap_s, 3),
                         "events": p.events or []}
                for p in self._by_message.values() if p.heard_at is not None}

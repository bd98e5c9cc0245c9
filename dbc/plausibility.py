"""Plausibility at the edge of a node: is this frame about an engine we are running?

E2E (CRC and alive counter, :mod:`dbc.e2e`) tells a frame that was corrupted or
forged at random from one its sender meant. It cannot tell a well-formed frame
about the wrong engine: a cylinder the run does not have, or a cycle far from
the one the engine is at (a replay, a stray node on a shared bench bus, a
random payload whose CRC happened to match, 1 in 256). :class:`CycleWindow`
is what a node knows about the engine to reject those:

* the **cylinders** of the run (None: any the DBC can carry);
* the engine's **present cycle** per cylinder, learnt from the accepted
  ``EngineState`` frames (the plant, which makes them, tells it directly);
* a **window** around it: a frame about cylinder *c* may carry a cycle from
  ``behind`` cycles before the present one to ``ahead`` after it; an
  ``EngineState`` may only move the engine forward, by at most
  ``engine_ahead`` cycles (a few lost frames), never back.

Until the first ``EngineState`` the present cycle is taken as 0, where every
run starts. A node that joins a running engine (a restarted host or recorder)
finds its ``EngineState`` frames implausible at first; two that follow each
other (the second one to ``engine_ahead`` cycles after the first) are the
engine, and the window moves to them. That also heals a node that believed a
stray frame: one forged ``EngineState`` cannot hold the window, a consistent
stream of them would need two CRC matches in a row. Cycle fields are read
modulo their width (16 bits, or the low byte in classic buffers and the truth
frames) and extended to the cycle nearest the present one.
"""

from __future__ import annotations

from collections.abc import Iterable

from .buffers import extend_cycle

#: Cycles a frame may lag the engine's present cycle of its cylinder: a host
#: answer or a truth frame comes within a cycle or two; a late one on a loaded
#: machine somewhat later.
BEHIND = 8
#: Cycles a frame may lead it: the other cylinders run a cycle apart, and a node that
#: lost a few EngineState frames (a full receive queue) lags the engine.
AHEAD = 4
#: How far one ``EngineState`` may move the engine on (frames lost below the node).
ENGINE_AHEAD = 16


class CycleWindow:
    """The cylinders of the run and the engine's present cycle, per cylinder."""

    def __init__(self, cylinders: Iterable[int] | None = None, behind: int = BEHIND,
                 ahead: int = AHEAD, engine_ahead: int = ENGINE_AHEAD) -> None:
        self.cylinders = None if cylinders is None else frozenset(int(c) for c in cylinders)
        if self.cylinders is not None and not self.cylinders:
            raise ValueError("a run has at least one cylinder")
        self.behind, self.ahead, self.engine_ahead = behind, ahead, engine_ahead
        self._present: dict[int, int] = {}
        self._newest: int | None = None
        # cylinder -> cycle of its latest implausible EngineState (a stream to move to)
        self._candidate: dict[int, int] = {}
        self._moving: tuple[int, int] | None = None  # (cylinder, cycle) cycle_ok moved to

    def cylinder_ok(self, cylinder: object) -> bool:
        return self.cylinders is None or cylinder in self.cylinders

    def frame_ok(self, cylinder: int, raw: int, bits: int) -> bool:
        """A frame (not an ``EngineState``) about one of the run's cylinders, at a cycle
        inside the window."""
        return self.cylinder_ok(cylinder) and self.cycle_ok(cylinder, raw, bits)

    def present(self, cylinder: int) -> int | None:
        """The engine's present cycle of ``cylinder`` (its latest ``EngineState``),
        else the newest of any cylinder, else None (no ``EngineState`` yet)."""
        return self._present.get(cylinder, self._newest)

    def _reference(self, cylinder: int) -> int:
        ref = self.present(cylinder)
        return 0 if ref is None else ref  # before the first EngineState: a run starts at 0

    def cycle_ok(self, cylinder: int, raw: int, bits: int, engine: bool = False) -> bool:
        """Whether a frame of ``cylinder`` carrying cycle ``raw`` is inside the window
        (``engine``: the frame is an ``EngineState``, which may only move forward, or
        to a stream of its own that follows on; :meth:`note_engine` then moves there)."""
        ref = self._reference(cylinder)
        cycle = extend_cycle(raw, ref, bits)
        if not engine:
            return ref - self.behind <= cycle <= ref + self.ahead
        seen = cylinder in self._present
        if (ref <= cycle if seen else ref - self.behind <= cycle) and (
                cycle <= ref + self.engine_ahead):
            return True
        # Not where this node thought the engine was: the engine, if it goes on from here.
        last = self._candidate.get(cylinder)
        self._candidate[cylinder] = extend_cycle(raw, last if last is not None else ref, bits)
        if last is not None and last < self._candidate[cylinder] <= last + self.engine_ahead:
            self._moving = (cylinder, self._candidate[cylinder])
            return True
        return False

    def note_engine(self, cylinder: int, raw: int, bits: int) -> int:
        """Record an accepted ``EngineState`` (or, in the plant, a triggered cycle);
        returns the full cycle number."""
        moving, self._moving = self._moving, None
        self._candidate.pop(cylinder, None)
        if moving is not None and moving[0] == cylinder and moving[1] % (1 << bits) == raw:
            self._present[cylinder] = moving[1]  # the engine is elsewhere: go there
            self._newest = max(self._present.values())
            return moving[1]
        cycle = extend_cycle(raw, self._reference(cylinder), bits)
        self.note_cycle(cylinder, cycle)
        return cycle

    def note_cycle(self, cylinder: int, cycle: int) -> None:
        """Record the engine's present cycle of ``cylinder`` as a full number."""
        self._present[cylinder] = max(cycle, self._present.get(cylinder, cycle))
        self._newest = cycle if self._newest is None else max(self._newest, cycle)

"""The host's loop state per cylinder: is the spark-advance loop closed, and on what.

The PI-like law (Publ. 5 eq. 4) holds its correction on every cycle without a
usable estimate. One such cycle is the law working as meant; a run of them is
an open loop in disguise: the ECU applies its base map plus a correction that
no longer follows the engine. The state makes that visible (HostCorrection's
``LoopState``, cycles.csv's ``loop_state``, the host's summary):

* ``open``: the ECU is not applying corrections (controller off, or its
  watchdog fell back to the map);
* ``closed``: fed back by the ion current, with a usable estimate within the
  last ``after`` cycles;
* ``holding``: ``after`` unusable ion estimates in a row: the correction is
  held, the ECU runs its map plus that held correction;
* ``pressure``: the lab's pressure-feedback mode, selected by the test cell
  (Publ. 2 Sec. 3);
* ``pressure_fallback``: with ``fallback = "pressure"``, a cylinder that went
  ``after`` cycles without a usable ion estimate feeds its cylinder pressure
  back instead, so a test cell with pressure sensors keeps a closed loop where
  ion sensing cannot work. The ion estimator keeps running; after ``after``
  usable ion estimates in a row the cylinder returns to the ion current. Only
  a cylinder whose pressure buffers come falls back (``pressure_available``:
  a test cell may have a pressure sensor on one cylinder only); the others hold.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

FALLBACKS = ("hold", "pressure")


@dataclass
class _Cylinder:
    unusable_run: int = 0  # ion estimates in a row without a usable one
    usable_run: int = 0  # usable ion estimates in a row
    on_pressure: bool = False  # fell back to pressure feedback


class LoopStates:
    """Per cylinder: the run of (un)usable ion estimates and the state it gives."""

    def __init__(self, fallback: str = "hold", after: int = 10) -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {', '.join(FALLBACKS)}, not {fallback!r}")
        if after < 1:
            raise ValueError(f"fallback_after_cycles must be >= 1, not {after}")
        self.fallback, self.after = fallback, after
        self._cylinders: dict[int, _Cylinder] = {}
        self.counts: dict[int, Counter] = {}

    def on_pressure(self, cylinder: int) -> bool:
        """This cylinder has fallen back to pressure feedback (feed its pressure back)."""
        cyl = self._cylinders.get(cylinder)
        return cyl is not None and cyl.on_pressure

    def update(self, cylinder: int, ion_usable: bool, applied: bool,
               pressure_selected: bool = False, pressure_available: bool = True) -> str:
        """The state of this cycle, after its ion estimate (``ion_usable``), with the
        ECU applying corrections (``applied``) or not, the test cell's
        pressure-feedback mode selected or not, and the cylinder's pressure
        buffers coming or not. Counted per cylinder."""
        cyl = self._cylinders.setdefault(cylinder, _Cylinder())
        fed_pressure = cyl.on_pressure  # what this cycle's correction came from
        if ion_usable:
            cyl.unusable_run, cyl.usable_run = 0, cyl.usable_run + 1
        else:
            cyl.unusable_run, cyl.usable_run = cyl.unusable_run + 1, 0
        if not applied:
            state = "open"
        elif pressure_selected:
            state = "pressure"
        elif fed_pressure:
            state = "pressure_fallback"
        elif cyl.unusable_run >= self.after:
            state = "holding"
        else:
            state = "closed"
        if self.fallback == "pressure":  # from the next cycle on
            if not pressure_available or cyl.usable_run >= self.after:
                cyl.on_pressure = False
            elif cyl.unusable_run >= self.after:
                cyl.on_pressure = True
        self.counts.setdefault(cylinder, Counter())[state] += 1
        return state

    def summary(self) -> dict:
        """Cycles in each state, per cylinder, and the fallback policy."""
        return {"fallback": self.fallback, "after_cycles": self.after,
                "cycles": {f"cylinder_{c}": dict(sorted(n.items()))
                           for c, n in sorted(self.counts.items())}}

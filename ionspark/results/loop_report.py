"""What a run's loop health (:func:`ionspark.results.analysis.loop_health`) says, for
summary.json and in one line.

A run that could not do its job says so even when nothing crashed
: when the controller was on but fewer than
half of a cylinder's last estimates were usable, its loop did not close (the
PI-like law of Publ. 5 eq. 4 held its correction and the ECU ran its map plus
that held correction); and when the host fell back to pressure feedback on
its own (``[host] fallback = "pressure"``), the loop closed, but not on the
ion current. Both are announced by :func:`warnings`.
"""

from __future__ import annotations

from collections import Counter

#: What each loop state means, in the words of the warning line.
STATE_WORDS = {
    "holding": "holding the map correction",
    "pressure_fallback": "fell back to pressure feedback",
}
CAUSE_MIN_SHARE = 0.1  # an unusable status named as a cause: at least this share of them


def overall_effective(health: dict[str, dict]) -> bool | None:
    """True when the loop closed on every cylinder, None when the controller was
    never on (nothing to judge), False otherwise (a cylinder whose controller
    never came on while others' did counts as not closed)."""
    if not any(h["controller_on_cycles"] for h in health.values()):
        return None
    return all(h["closed_loop_effective"] for h in health.values())


def _cylinders(keys: list[str]) -> str:
    numbers = [k.removeprefix("cylinder_") for k in keys]
    return ("cylinder " if len(numbers) == 1 else "cylinders ") + ", ".join(numbers)


def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _dominant_state(hs: list[dict]) -> str | None:
    states: Counter = Counter()
    for h in hs:
        states.update(h.get("loop_state_counts") or {})
    return states.most_common(1)[0][0] if states else None


def not_closed(health: dict[str, dict]) -> str | None:
    """The loop did not close on some cylinders: which, their usable shares, the
    main causes and the state the host was in (None: it closed wherever on)."""
    bad = {k: h for k, h in health.items()
           if h["controller_on_cycles"] and not h["closed_loop_effective"]}
    if not bad:
        return None
    hs = list(bad.values())
    shares = _and([f"{100 * h['ok_share']:.0f} %" for h in hs])
    windows = sorted({h["window_cycles"] for h in hs})
    causes: Counter = Counter()
    for h in hs:
        causes.update({s: n for s, n in h["status_counts"].items() if s != "ok"})
    total = sum(causes.values())
    named = [s for s, n in causes.most_common() if n >= CAUSE_MIN_SHARE * total]
    text = (f"the loop did not close on {_cylinders(list(bad))}: {shares} of the last "
            f"{_and([str(w) for w in windows])} estimates usable"
            + (f" ({', '.join(named)})" if named else ""))
    state = _dominant_state(hs)
    return text + (f"; {STATE_WORDS[state]}" if state in STATE_WORDS else "")


def fell_back(health: dict[str, dict]) -> str | None:
    """The host fed the pressure back on its own on some cylinders (None: nowhere)."""
    keys = [k for k, h in health.items() if (h.get("loop_state_counts") or {})
            .get("pressure_fallback")]
    if not keys:
        return None
    hs = [health[k] for k in keys]
    shares = _and([f"{100 * h['loop_state_counts']['pressure_fallback'] / h['window_cycles']:.0f} %"
                   for h in hs])
    windows = sorted({h["window_cycles"] for h in hs})
    return (f"ion estimates unusable on {_cylinders(keys)}: fell back to pressure feedback "
            f"in {shares} of the last {_and([str(w) for w in windows])} cycles")


def warnings(health: dict[str, dict]) -> list[str]:
    """The one-line warnings a run's loop health calls for (none: all is well)."""
    return [w for w in (not_closed(health), fell_back(health)) if w]

"""The ion-sense circuit's DC offset and its slow drift.

The ion current is measured as the voltage over a shunt in the spark plug's
bias circuit (Publ. 1 Sec. 2). Besides the ions it carries a small standing
current: the bias supply's own offset, the measuring amplifier's input
offset, and leakage over the plug's insulator, which grows as deposits build
up and changes with the insulator's temperature. It is a DC level, the same
for every sample of a cycle, that wanders over seconds to minutes; real
circuits show a few per cent of the post-flame peak.

Model: offset(t) = ``dc_offset_ua`` + x(t), with x an Ornstein-Uhlenbeck
process of standard deviation ``drift_sd_ua`` and time constant
``drift_tau_s`` (a random walk that stays bounded), discretised exactly from
one cycle to the next: x <- x a + drift_sd sqrt(1 - a^2) z, a = exp(-dt/tau).
Each cylinder's circuit drifts on its own. The draws come from a generator
of their own, so switching the drift on or off leaves every other draw of
the plant (burn angles, ion shape, noise) as it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class IonSenseParams:
    """DC offset (uA), drift standard deviation (uA) and drift time constant (s).

    Defaults: 0.27 uA, 3 % of the post-flame peak at the reference condition
    (plant.ion.IonModelParams.pf_amp_ref_ua, 9 uA), and a drift of 2 % of it
    over 30 s: the size the issue's independent data showed, and what a
    warm insulator's leakage does."""

    dc_offset_ua: float = 0.27
    drift_sd_ua: float = 0.18
    drift_tau_s: float = 30.0

    def validate(self, names: dict[str, str] | None = None) -> None:
        """One-line ValueError for a setting outside what the circuit can do;
        ``names`` shows the fields under the caller's names (config keys)."""
        shown = {f: (names or {}).get(f, f) for f in ("dc_offset_ua", "drift_sd_ua",
                                                        "drift_tau_s")}
        for field, name in shown.items():
            value = getattr(self, field)
            if not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value}")
        if abs(self.dc_offset_ua) > 10.0:
            raise ValueError(f"{shown['dc_offset_ua']} {self.dc_offset_ua:g} uA is outside "
                             "+-10 uA (the DAQ's range starts at -5 uA)")
        if not 0.0 <= self.drift_sd_ua <= 5.0:
            raise ValueError(f"{shown['drift_sd_ua']} {self.drift_sd_ua:g} uA is outside 0-5 uA")
        if self.drift_tau_s <= 0.0:
            raise ValueError(f"{shown['drift_tau_s']} must be positive")


class IonOffsetDrift:
    """One circuit's offset, advanced cycle by cycle (see the module docstring)."""

    def __init__(self, params: IonSenseParams, rng: np.random.Generator) -> None:
        params.validate()
        self.params = params
        self.rng = rng
        # the drift starts in its stationary distribution: no warm-up transient
        self.drift_ua = params.drift_sd_ua * float(rng.standard_normal())

    def advance(self, dt_s: float) -> float:
        """The offset (uA) ``dt_s`` seconds after the previous cycle's."""
        p = self.params
        if p.drift_sd_ua > 0.0:
            a = math.exp(-max(dt_s, 0.0) / p.drift_tau_s)
            self.drift_ua = (self.drift_ua * a
                             + p.drift_sd_ua * math.sqrt(1.0 - a * a)
                             * float(self.rng.standard_normal()))
        return p.dc_offset_ua + self.drift_ua


def cylinder_drifts(params: IonSenseParams, seed: int, cylinders: int) -> list[IonOffsetDrift]:
    """The plant node's circuits, one per cylinder in firing order, each on a
    generator of its own spawned from ``seed`` (apart from the plant's other
    draws, which spawn from ``seed`` alone)."""
    seeds = np.random.SeedSequence([seed, 1]).spawn(cylinders)
    return [IonOffsetDrift(params, np.random.default_rng(s)) for s in seeds]

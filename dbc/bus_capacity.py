"""Whether a bus of known bit rates can carry a real-time run, and what would.

In real time the plant publishes every combustion's frames at the engine's pace
(:mod:`dbc.busload`): a schedule above 100 % of the bus cannot be sent, however
fast the nodes are; frames queue in the adapters until the spark commands miss
their latch. A test cell sizes the bus before the run, so the launcher asks
:func:`verdict` first and refuses such a run in one line that says what would
carry it:

* **fewer cylinders**, or the same number up to a lower speed;
* **the validation pressure of fewer cylinders**: the pressure buffer is
  validation only and as large as the ion buffer. The thesis's engine had a
  pressure sensor in cylinder one only ("All four cylinders can be monitored
  regarding the ionization current signal, but only cylinder one has a
  pressure sensor mounted", Publ. 2 Sec. 2.4); on eight cylinders, one pressure
  buffer instead of eight takes 7/16 of the buffers off the bus;
* **a faster bus**: the eight-byte control and truth frames are classic frames
  at the nominal rate (six per combustion, 70 % of a 500 kbit/s bus at eight
  cylinders and 6500 rpm), so past a point only a faster arbitration rate
  helps, not a faster data phase.

Loads are worst-case stuffed (:func:`dbc.busload.bus_load`), the bound a bus
is designed to.
"""

from __future__ import annotations

import json
import math
import subprocess

from .busload import bus_load

#: Nominal and data-phase bit rates a bench adapter is commonly set to (bit/s).
NOMINAL_RATES = (125_000, 250_000, 500_000, 1_000_000)
DATA_RATES = (1_000_000, 2_000_000, 4_000_000, 5_000_000, 8_000_000)


def bus_label(classic: bool, bitrate: float, data_bitrate: float | None) -> str:
    nominal = f"{bitrate / 1e6:g}M" if bitrate >= 1e6 else f"{bitrate / 1e3:g}k"
    return f"classic {nominal}" if classic else f"FD {nominal}/{(data_bitrate or 0) / 1e6:g}M"


def _load(rpm: float, cylinders: int, pressure: int, classic: bool, bitrate: float,
          data_bitrate: float) -> float:
    return bus_load(rpm, cylinders, classic, bitrate, data_bitrate,
                    pressure_cylinders=min(pressure, cylinders))["load"]


def _faster_bus(rpm: float, cylinders: int, pressure: int, classic: bool,
                bitrate: float, data_bitrate: float) -> str | None:
    """The first common bus, at least as fast as this one in both phases, that
    carries the schedule: a faster classic bus first (the adapter stays), then CAN FD
    by nominal and data rate."""
    faster = [(True, br, br) for br in NOMINAL_RATES if classic and br > bitrate]
    faster += [(False, br, dbr) for br in NOMINAL_RATES for dbr in DATA_RATES
               if br >= bitrate and dbr >= max(br, data_bitrate)
               and (classic or (br, dbr) != (bitrate, data_bitrate))]
    for cl, br, dbr in faster:
        load = _load(rpm, cylinders, pressure, cl, br, dbr)
        if load <= 1.0:
            return f"{bus_label(cl, br, dbr)} ({100 * load:.0f} %)"
    return None


def verdict(rpm: float, cylinders: int, pressure_cylinders: int, classic: bool,
            bitrate: float, data_bitrate: float | None) -> str | None:
    """None if the bus carries ``cylinders`` at ``rpm`` (``pressure_cylinders`` of
    them publishing the pressure buffer), else one line saying it does not and what
    would: fewer cylinders, a lower speed, fewer pressure buffers, a faster bus."""
    dbr = bitrate if classic or data_bitrate is None else data_bitrate
    r = bus_load(rpm, cylinders, classic, bitrate, dbr, pressure_cylinders=pressure_cylinders)
    if r["load"] <= 1.0:
        return None
    label = bus_label(classic, bitrate, dbr)
    fits = [n for n in range(1, cylinders)
            if _load(rpm, n, pressure_cylinders, classic, bitrate, dbr) <= 1.0]
    carries = [f"{max(fits)} cylinder{'s' if max(fits) > 1 else ''} at that speed"] if fits else []
    carries.append(f"{cylinders} up to {r['rpm_at_full_load']:,.0f} rpm")
    one = _load(rpm, cylinders, 1, classic, bitrate, dbr) if pressure_cylinders > 1 else math.inf
    if one <= 1.0:
        carries.append(f"{cylinders} with the validation pressure of one cylinder only "
                       f"(--pressure-cylinders 1, {100 * one:.0f} %)")
    faster = [bus] if (bus := _faster_bus(rpm, cylinders, pressure_cylinders, classic,
                                          bitrate, dbr)) else []
    if one > 1.0 and pressure_cylinders > 1 and (
            bus := _faster_bus(rpm, cylinders, 1, classic, bitrate, dbr)):
        faster.append(f"{bus} with --pressure-cylinders 1")
    text = (f"{label} cannot carry {cylinders} cylinders at {rpm:.0f} rpm in real time (bus "
            f"load {100 * r['load']:.0f} %, worst-case stuffing); it carries "
            f"{', '.join(carries)}")
    if faster:
        text += f"; a bus for {cylinders} at {rpm:.0f} rpm: {', or '.join(faster)}"
    return text


def socketcan_bitrates(channel: str) -> tuple[int, int | None] | None:
    """(nominal, data-phase) bit rates of a SocketCAN CAN interface as the kernel
    has them (``ip -details -json link show``); None for a virtual one (vcan: no
    bit timing) or where they cannot be read."""
    try:
        out = subprocess.run(["ip", "-details", "-json", "link", "show", "dev", channel],
                             capture_output=True, text=True, timeout=5, check=True).stdout
        info = json.loads(out)[0].get("linkinfo", {})
    except (OSError, subprocess.SubprocessError, ValueError, IndexError, AttributeError):
        return None
    if info.get("info_kind") != "can":
        return None
    data = info.get("info_data", {})
    nominal = data.get("bittiming", {}).get("bitrate")
    if not nominal:
        return None
    return int(nominal), data.get("data_bittiming", {}).get("bitrate")

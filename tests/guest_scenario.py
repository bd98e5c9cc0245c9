"""The controller-on experiment of Publ. 2 Fig. 4 as the vcan tests run it.

A late spark map (PPP near 30 deg), the loop switched on with the reference at
16 deg, shortened for the emulated guest of .ci/uml-vcan. Lockstep's dead-peer
delays are longer than the 5 s defaults: on a loaded machine the guest can
stall a healthy node for seconds, and a lost frame still shows, as a counted
timeout after the delay. One builder for every vcan test file.
"""

from __future__ import annotations

from pathlib import Path


def guest_scenario(path: Path, cycles: int, switch: int, *, pace: str = "lockstep",
                   rpm: float = 1500.0, seed: int = 2, buffer_timeout_s: float = 30.0,
                   ref_step_cycle: int | None = None, description: str = "") -> str:
    """Write the scenario to ``path`` and return its name as a string:
    ``cycles`` engine cycles, the loop on from cycle ``switch``, the reference
    stepped to 18 deg at ``ref_step_cycle`` if given."""
    step = ("" if ref_step_cycle is None else
            f"\n[[timeline]]\ncycle = {ref_step_cycle}\nppp_ref_deg = 18.0\n")
    path.write_text(f"""\
description = "{description or f'vcan test: controller-on, switched on at cycle {switch}'}"
cycles = {cycles}
pace = "{pace}"
seed = {seed}

[testcell]
rpm = {rpm}
map_kpa = 55.0
ppp_ref_deg = 16.0
controller = false

[plant]
peer_timeout_s = 60.0
spark_timeout_s = 30.0
answer_timeout_s = 30.0

[ecu]
base_offset_deg = -12.0
lockstep_timeout_s = 30.0

[host]
buffer_timeout_s = {buffer_timeout_s}

[[timeline]]
cycle = {switch}
controller = true
{step}""")
    return str(path)

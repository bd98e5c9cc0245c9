"""A run's scenario with its overrides, as the validated configs of every node."""

from __future__ import annotations

from dataclasses import replace

from ionspark.lab.errors import LaunchError
from ionspark.lab.options import DEFAULT_SCENARIO, RunOptions

#: Node keys that a scenario sets elsewhere (one place for each fact); the test cell's
#: first command would replace the [host] and [ecu] ones before they did anything.
RESERVED = {"plant": {"cycles": "the top-level 'cycles'", "seed": "the top-level 'seed'",
                      "rpm": "[testcell] rpm", "map_kpa": "[testcell] map_kpa",
                      "water": "[testcell] water"},
            "host": {"ppp_ref_deg": "[testcell] ppp_ref_deg",
                     "feedback": "[testcell] feedback"},
            "ecu": {"closed_loop": "[testcell] controller"}}


# ------------------------------------------------------------------ scenario
def section_types() -> dict:
    from ecu.config import EcuConfig
    from pc_host.node import HostConfig
    from plant.node import PlantNodeConfig

    return {"plant": PlantNodeConfig, "ecu": EcuConfig, "host": HostConfig}


def load_run(args: RunOptions):
    """The scenario with the command line's overrides, as validated node configs."""
    from ionspark.scenario import ScenarioError, load_scenario, states_after_steps

    name = args.scenario or DEFAULT_SCENARIO
    overrides = {"cycles": args.cycles, "seed": args.seed, "pace": args.pace,
                 "testcell.rpm": args.rpm, "host.controller": args.controller,
                 "host.gain": args.gain, "plant.cylinders": args.cylinders,
                 "plant.firing_order": args.firing_order,
                 "plant.pressure_cylinders": args.pressure_cylinders,
                 "host.trim_calibration": getattr(args, "trim_calibration", None)}
    try:
        sc = load_scenario(name, section_types(), overrides, reserved=RESERVED)
    except ScenarioError as exc:  # an unknown name already lists the shipped ones
        raise LaunchError(str(exc)) from None
    cell = sc.testcell
    plant = replace(sc.sections["plant"], cycles=sc.cycles, seed=sc.seed, rpm=cell.rpm,
                    map_kpa=cell.map_kpa, water=cell.water)
    try:
        plant.validate()
    except ValueError as exc:
        raise LaunchError(f"{sc.where}: {exc}") from None
    for i, state in states_after_steps(cell, sc.timeline):  # the model covers every step
        try:
            replace(plant, rpm=state.rpm, map_kpa=state.map_kpa, water=state.water).validate()
        except ValueError as exc:
            raise LaunchError(f"{sc.where}: timeline step at cycle "
                             f"{sc.timeline[i].cycle}: {exc}") from None
    states = [cell] + [state for _, state in states_after_steps(cell, sc.timeline)]
    if plant.pressure_sensed() != plant.monitored_cylinders() and (
            sc.sections["host"].feedback == "pressure"
            or any(state.feedback == "pressure" for state in states)):
        raise LaunchError(f"{sc.where}: pressure feedback needs the pressure of every "
                         f"cylinder, not pressure_cylinders = {plant.pressure_cylinders!r}")
    return sc, {**sc.sections, "plant": plant}


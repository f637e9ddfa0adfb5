"""The controllers by name: the one table the autopilot, the offline runner,
campaigns and benchmarks build a law from."""

from __future__ import annotations

from autopilot.controller import Controller
from autopilot.nftsmc import Nftsmc
from autopilot.smc import Smc

CONTROLLERS = {"nftsmc": Nftsmc, "smc": Smc}


def make_controller(kind: str, scenario_controller, vessel, actuators: str = "ideal") -> Controller:
    """Build the controller named ``kind`` (a key of CONTROLLERS) from config."""
    try:
        cls = CONTROLLERS[kind]
    except KeyError:
        raise ValueError(f"controller: {kind!r} is not one of {', '.join(CONTROLLERS)}") from None
    return cls.from_config(scenario_controller, vessel, actuators)

"""Simulation adapter: the only package that talks to SUMO."""

from marl_ems.sim.adapter import (
    BackendInUseError,
    Collision,
    Crossing,
    SimulationError,
    Snapshot,
    SumoSimulation,
    VehicleState,
)

__all__ = [
    "BackendInUseError",
    "Collision",
    "Crossing",
    "SimulationError",
    "Snapshot",
    "SumoSimulation",
    "VehicleState",
]

"""The simulation adapter's errors."""

from __future__ import annotations


class SimulationError(RuntimeError):
    """SUMO failed to start or failed mid-episode; the message carries SUMO's own words."""


class BackendInUseError(SimulationError):
    """A second libsumo simulation was opened in a process that already runs one."""

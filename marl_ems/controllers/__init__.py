"""Controllers behind one interface: ``reset(context)`` per episode, ``act(observations)``."""

from marl_ems.controllers.base import Actions, Controller, EpisodeContext, IdleController

__all__ = ["Actions", "Controller", "EpisodeContext", "IdleController", "make_controller"]


def make_controller(name: str) -> Controller:
    """A controller by name: ``idle``, ``shockwave`` or ``rl:PATH`` (a policy bundle)."""
    if name == "idle":
        return IdleController()
    raise ValueError(f"unknown controller '{name}'; known: idle")

"""Controllers behind one interface: ``reset(context)`` per episode, ``act(observations)``."""

from marl_ems.controllers.base import Actions, Controller, EpisodeContext, IdleController
from marl_ems.controllers.platoon_split import PlatoonSplitController
from marl_ems.controllers.shockwave import ShockwaveController
from marl_ems.controllers.signals import (
    SIGNAL_CONTROLLERS,
    JointController,
    make_signal_controller,
)

__all__ = [
    "Actions",
    "Controller",
    "EpisodeContext",
    "IdleController",
    "JointController",
    "PlatoonSplitController",
    "SIGNAL_CONTROLLERS",
    "ShockwaveController",
    "make_controller",
    "make_signal_controller",
]

SIMULATED = (
    "idle",
    "shockwave",
    "platoon_split",
)  # plus rl:PATH; "oracle" is analytic (marl_ems.oracle)


def make_controller(name: str, policies: dict[str, tuple] | None = None) -> Controller:
    """A controller by name: ``idle``, ``shockwave`` or ``rl:PATH`` (a policy bundle;
    ``policies`` may hold it already read by ``load_bundle``, keyed by name)."""
    if name == "idle":
        return IdleController()
    if name == "shockwave":
        return ShockwaveController()
    if name == "platoon_split":
        return PlatoonSplitController()
    if name.startswith("rl:"):
        from marl_ems.policy import LearnedController  # torch only when a policy is used

        return LearnedController(name[3:], (policies or {}).get(name))
    raise ValueError(
        f"unknown controller '{name}'; known: idle, shockwave, platoon_split, oracle, rl:PATH"
    )

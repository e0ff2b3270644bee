"""Controllers behind one interface: ``reset(context)`` per episode, ``act(observations)``."""

from typing import Any

from marl_ems.controllers.base import Actions, Controller, EpisodeContext, IdleController
from marl_ems.controllers.hold import HoldController, hold_name, parse_hold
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
    "HoldController",
    "IdleController",
    "JointController",
    "PlatoonSplitController",
    "SIGNAL_CONTROLLERS",
    "ShockwaveController",
    "load_controller_class",
    "make_controller",
    "make_signal_controller",
    "hold_name",
    "parse_hold",
]

SIMULATED = (
    "idle",
    "shockwave",
    "platoon_split",
)  # plus hold:T, rl:PATH, py:...; "oracle" is analytic (marl_ems.oracle)


def load_controller_class(spec: str) -> type[Controller]:
    """The class a ``py:MODULE:CLASS`` or ``py:FILE.py:CLASS`` controller names (a Controller
    subclass whose constructor takes no argument); ValueError naming what is wrong. A file is
    loaded by its path, so that every worker process finds it wherever it runs."""
    from marl_ems.plugins import load_object

    cls = load_object(spec, "controller")
    where, _, cls_name = spec.removeprefix("py:").rpartition(":")
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ValueError(f"controller '{spec}': {where} has no Controller subclass {cls_name}")
    return cls


def make_controller(name: str, policies: dict[str, tuple] | None = None) -> Controller:
    """A controller by name: ``idle``, ``shockwave``, ``platoon_split``, ``hold:T`` (brake for
    the EMS vehicle at most T s, ``marl_ems.controllers.hold``), ``rl:PATH`` (a policy
    bundle; ``policies`` may hold it already read by ``load_bundle``, keyed by name) or
    ``py:MODULE:CLASS`` / ``py:FILE.py:CLASS`` (your own Controller subclass)."""
    if name.startswith("py:"):
        cls = load_controller_class(name)
        try:
            return cls()
        except Exception as e:  # noqa: BLE001 - the user's class: any error of it is theirs
            raise ValueError(f"controller '{name}': {cls.__name__}() failed: "
                             f"{type(e).__name__}: {e}") from None  # fmt: skip
    if name == "idle":
        return IdleController()
    if name == "shockwave":
        return ShockwaveController()
    if name == "platoon_split":
        return PlatoonSplitController()
    if name.startswith("hold:"):
        return HoldController(parse_hold(name))
    if name.startswith("rl:"):
        from marl_ems.policy import LearnedController  # torch only when a policy is used

        return LearnedController(name[3:], (policies or {}).get(name))
    raise ValueError(
        f"unknown controller '{name}'; known: idle, shockwave, platoon_split, hold:T, oracle, "
        "rl:PATH, "
        "py:MODULE:CLASS"
    )


# The built-in kinds' scripted controllers (marl_ems.agents' registry sits below this package):
# kind -> (names a frozen kind may name, the function that makes one by name).
SCRIPTED: dict[str, tuple[tuple[str, ...], Any]] = {
    "cav": (SIMULATED, make_controller),
    "tls": (tuple(SIGNAL_CONTROLLERS), make_signal_controller),
}


def scripted(kind: str) -> tuple[tuple[str, ...], Any]:
    """(names, make) of a kind's scripted controllers: the built-in kinds' from SCRIPTED, a
    kind of one's own from its KindSpec."""
    if kind in SCRIPTED:
        return SCRIPTED[kind]
    from marl_ems.agents import spec

    s = spec(kind)
    return s.controllers(), s.make_controller

"""Agent kinds of ``ems_corridor_v0``, behind one protocol and one registry.

An agent kind is a group of agents that share one policy: the CAVs (``cav_*``,
``marl_ems.agents.cav``) and the signal agents (``tls_*``, ``marl_ems.agents.signal``) are
built in; a scenario adds its own with ``agents.kinds: [py:MODULE:CLASS]`` (or
``py:FILE.py:CLASS``), a class with the ``AgentKind`` methods and a ``SPEC``.

Two halves:

* ``KindSpec``, the registry's entry, known in every process: the kind's name and agent-name
  prefix, the controllers that can drive it held fixed (``frozen``), and how a bundle of its
  policy describes the action. The env, the frozen kinds, bundles and both trainers read the
  registry (``KINDS``, ``kind_of``, ``spec``), never a list of kind names of their own.
* ``AgentKind``, a kind's agents inside one env: spaces, and per episode ``reset``, then each
  step ``apply`` (before SUMO's step), ``after_step``, ``outputs`` (observations and rewards),
  ``infos``; ``summary`` and ``final_infos`` at the episode's end. A kind reads the step's
  snapshot and the episode's facts (``Episode``) and acts on SUMO only through ``Control``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np


class ActionError(ValueError):
    """An action the env cannot apply (not finite, wrong shape, not a number, unknown agent)."""


@dataclass(frozen=True)
class KindSpec:
    """A registered agent kind."""

    name: str  # "cav", "tls", ...: the key of frozen:, policy folders, rllib policies
    prefix: str  # every agent of the kind is named prefix + index
    # a kind of one's own: the names of the scripted controllers that can drive it held fixed
    # (frozen) and how to make one by name (the built-in kinds' are marl_ems.controllers'
    # SCRIPTED, which sits above this module)
    controllers: Callable[[], tuple[str, ...]] = lambda: ()
    make_controller: Callable[[str], Any] | None = None
    # policy.json's action text of a bundle of this kind, from the scenario config
    action_text: Callable[[Any], str | None] = lambda cfg: None
    # whether a bundle of this kind records its own observation (features and bounds); the
    # CAVs' is the scenario's CAV observation (rebuilt from its config when loaded)
    own_observation: bool = True


KINDS: dict[str, KindSpec] = {}


def register(spec: KindSpec) -> KindSpec:
    """Add a kind to the registry (again: replaced only by the same name and prefix)."""
    for other in KINDS.values():
        if other.name != spec.name and (
            other.prefix.startswith(spec.prefix) or spec.prefix.startswith(other.prefix)
        ):
            raise ValueError(
                f"agent kind '{spec.name}' (prefix '{spec.prefix}'): its prefix overlaps kind "
                f"'{other.name}' ('{other.prefix}')"
            )
    old = KINDS.get(spec.name)
    if old is not None and old.prefix != spec.prefix:
        raise ValueError(f"agent kind '{spec.name}' is registered with prefix '{old.prefix}'")
    KINDS[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    """Drop a kind that is not built in (tests that register one)."""
    if name in ("cav", "tls"):
        raise ValueError(f"agent kind '{name}' is built in")
    KINDS.pop(name, None)


def spec(kind: str) -> KindSpec:
    try:
        return KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown agent kind '{kind}'; kinds: {sorted(KINDS)}") from None


def kind_of(agent: str) -> str:
    """The kind of an agent name, by its prefix."""
    for s in KINDS.values():
        if agent.startswith(s.prefix):
            return s.name
    raise ValueError(f"agent '{agent}' belongs to no registered kind ({sorted(KINDS)})")


def kind_folder(folder: Path, kind: str) -> Path:
    """Where a kind's bundle goes: ``folder`` for the CAVs', ``folder_<kind>`` for another's
    (both backends)."""
    return folder if kind == "cav" else folder.with_name(f"{folder.name}_{kind}")


# --- the env side ------------------------------------------------------------------------


@dataclass
class Control:
    """What kinds may do to SUMO in a step: accelerations of the vehicles they command
    (SUMO id -> m/s^2, None: SUMO's model), given to the SUMO step, and phase changes."""

    set_phase: Callable[[int, int], None]
    accel: dict[str, float | None] = field(default_factory=dict)


@dataclass
class Episode:
    """The facts of the episode a kind reads (the env updates them; kinds treat them as
    read-only unless a field says otherwise)."""

    cfg: Any
    geometry: Any  # the built network's geometry (marl_ems.network)
    rng: np.random.Generator  # the env's generator (draws repeat from the reset seed)
    plan: Any  # the StartPlan of the episode
    info: dict[str, Any]  # d, sumo_seed: in every agent's infos
    # the latest snapshot: during ``apply`` the one the agents acted on, after SUMO's step the
    # new one
    snapshot: Any = None
    tls_start: Any = ()  # each signal's (phase, s into it) at t0
    # vehicles (EMS, CAVs) not yet past the last intersection; a kind may append the vehicles
    # it adds (a CAV taken from the inflow), the env removes those that pass
    pending: list[str] = field(default_factory=list)
    pending_before: list[str] | None = None  # ``pending`` at the step's start
    passed: dict[str, float] = field(default_factory=dict)  # vehicle -> time it passed
    collisions: int = 0  # so far
    steps: int = 0
    tracked_complete: bool = True  # every tracked vehicle was there from t0 (the adapter's)
    promote: Callable[[str], None] | None = None  # track a vehicle as a CAV (adapter's promote)
    switch_times: Callable[[float], tuple[float, ...]] | None = None  # SPaT under signal agents


class AgentKind(Protocol):
    """One kind's agents inside one env (built per env from its config)."""

    name: str
    agents: list[str]
    observation_space: Any  # gymnasium.spaces.Space, the same for every agent of the kind
    action_space: Any
    observation_features: tuple[str, ...]

    def reset(self, episode: Episode) -> dict[str, np.ndarray]:
        """A new episode: the first observations."""
        ...

    def apply(self, actions: dict[str, Any], episode: Episode, control: Control) -> None:
        """Before SUMO's step: this kind's actions (from ``actions``, keyed by agent) into
        ``control``."""
        ...

    def after_step(self, episode: Episode) -> None:
        """After SUMO's step (``episode.snapshot`` is the new one), before the outputs."""
        ...

    def outputs(self, episode: Episode, rewards: dict[str, float]) -> dict[str, np.ndarray]:
        """Each agent's observation; its reward into ``rewards`` (0 where not set)."""
        ...

    def infos(self, episode: Episode) -> dict[str, dict[str, Any]]:
        """Each agent's infos (never changed once handed out)."""
        ...

    def summary(self) -> dict[str, float]:
        """The kind's keys of the episode summary."""
        ...

    def final_infos(self) -> dict[str, dict[str, Any]]:
        """What each agent's last infos add at the episode's end."""
        ...


def load_kind_class(name: str) -> type:
    """The class of ``py:MODULE:CLASS`` or ``py:FILE.py:CLASS``; its ``SPEC`` is registered."""
    from marl_ems.plugins import load_object

    cls = load_object(name, "agent kind")
    if not isinstance(cls, type):
        raise ValueError(f"agent kind '{name}': names no class")
    kind_spec = getattr(cls, "SPEC", None)
    if not isinstance(kind_spec, KindSpec):
        raise ValueError(f"agent kind '{name}': {cls!r} has no SPEC (a marl_ems.agents.KindSpec)")
    register(kind_spec)
    return cls


def load_scenario_kinds(cfg: Any) -> list[type]:
    """The classes of a scenario's own kinds (``agents.kinds``), registered: a process that
    reads a kind's spec before building the env (a trainer's parent) calls this first."""
    return [load_kind_class(name) for name in cfg.agents.kinds]


# policy.json's action text of a CAV policy trained with agents.action hold_go
HOLD_GO_ACTION = ("argmax of a categorical over Discrete(2) (agents.action hold_go: 1 hold, "
                  "brake at agents.max_accel; 0 go, SUMO's IDM)")  # fmt: skip


def _cav_action_text(cfg: Any) -> str | None:
    return HOLD_GO_ACTION if cfg.agents.action == "hold_go" else None


register(KindSpec("cav", "cav_", action_text=_cav_action_text, own_observation=False))
# policy.json's action text of a signal policy
SIGNAL_ACTION = "argmax of a categorical over Discrete(2) (signals: 0 keep, 1 advance)"
register(KindSpec("tls", "tls_", action_text=lambda cfg: SIGNAL_ACTION))

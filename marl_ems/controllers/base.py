"""The one controller interface: scripted baselines and learned policies alike.

A controller never touches the simulator: it sees what a model-based controller may know once
per episode (``EpisodeContext``) and the agents' observations every step.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from marl_ems.agents.signal import SignalLayout
from marl_ems.config import ScenarioConfig

Actions = dict[str, np.ndarray | None]  # None: the CAV drives by SUMO's IDM this step


@dataclass(frozen=True)
class EpisodeContext:
    """What is known at t0: the scenario (geometry, signal plan), the actual x_a and d."""

    cfg: ScenarioConfig
    agents: tuple[str, ...]
    x_a: tuple[float, ...]  # m, per agent (cav_0 first); nan: no CAV in that slot at t0
    d: float  # m
    stop_line_gap: float  # z, m between stop lines 1 and 2 (0 in 1x1)
    cav_lanes: tuple[int, ...] = ()  # lane per agent at t0 (1: the EMS vehicle's adjacent lane)
    # Signal agents (signals.agents): their names and layouts (phases, served approaches,
    # where each approach leads); empty without them. ``agents`` above are the CAV slots only.
    tls_agents: tuple[str, ...] = ()
    signals: tuple[SignalLayout, ...] = ()


class Controller(ABC):
    name: str = "controller"

    def reset(self, context: EpisodeContext) -> None:  # noqa: B027 - optional hook
        """Called once at the start of each episode."""

    @abstractmethod
    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        """Actions in the env's action format (Box(-1, 1, (1,))) or None per agent."""


class IdleController(Controller):
    """The unassisted baseline: every CAV drives like a human (SUMO's IDM, no commands)."""

    name = "idle"

    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        return dict.fromkeys(observations)

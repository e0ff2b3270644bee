"""A trivial third agent kind, registered by a scenario's ``agents.kinds`` (tests/test_kinds.py):
one agent ``clk_0`` that sees the time since t0 as a fraction of the horizon, whose action
(0 or 1) changes nothing in SUMO, and whose reward is 1 for an action 1, else 0."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from marl_ems.agents import ActionError, Control, Episode, KindSpec
from marl_ems.controllers.base import Controller


class AlwaysOne(Controller):
    """The kind's one scripted controller (``ones``): every clk agent plays 1."""

    def act(self, observations: dict[str, Any]) -> dict[str, Any]:
        return dict.fromkeys(observations, 1)


class ClockAgents:
    SPEC = KindSpec("clk", "clk_", controllers=lambda: ("ones",),
                    make_controller=lambda name: AlwaysOne(),
                    action_text=lambda cfg: "argmax of a categorical over Discrete(2) "
                    "(nothing happens)")  # fmt: skip
    name = "clk"

    def __init__(self, cfg: Any) -> None:
        self.agents = ["clk_0"]
        self.observation_space = gymnasium.spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = gymnasium.spaces.Discrete(2)
        self.observation_features = ("t_frac",)
        self._horizon_s = cfg.sim.horizon * cfg.sim.step_length
        self.ones = 0

    def _obs(self, episode: Episode) -> dict[str, np.ndarray]:
        t = min(episode.snapshot.time / self._horizon_s, 1.0)
        return {"clk_0": np.array([t], dtype=np.float32)}

    def reset(self, episode: Episode) -> dict[str, np.ndarray]:
        self.ones, self._last = 0, 0
        return self._obs(episode)

    def apply(self, actions: dict[str, Any], episode: Episode, control: Control) -> None:
        act = actions.get("clk_0")
        if act is None:
            self._last = 0
            return
        value = int(np.asarray(act).reshape(-1)[0])
        if value not in (0, 1):
            raise ActionError(f"action for clk_0: {act!r} is not 0 or 1")
        self._last = value
        self.ones += value

    def after_step(self, episode: Episode) -> None:
        pass

    def outputs(self, episode: Episode, rewards: dict[str, float]) -> dict[str, np.ndarray]:
        rewards["clk_0"] = float(self._last)
        return self._obs(episode)

    def infos(self, episode: Episode) -> dict[str, dict[str, Any]]:
        return {"clk_0": {"active": True, "ones": self.ones, **episode.info}}

    def summary(self) -> dict[str, float]:
        return {"clk_ones": float(self.ones)}

    def final_infos(self) -> dict[str, dict[str, Any]]:
        return {"clk_0": {"ones_total": self.ones}}

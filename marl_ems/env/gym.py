"""A single-agent Gymnasium view of ``ems_corridor_v0`` with one CAV (like sumo-rl's
``single_agent=True``).

``marl_ems.ems_corridor_v0.gym_env(scenario, **overrides)`` returns a ``gymnasium.Env`` whose
observation and action spaces are ``cav_0``'s, whose reward is ``cav_0``'s and whose episode
ends when the PettingZoo env's does, so single-agent libraries (stable-baselines3, CleanRL,
gymnasium's wrappers) use it directly::

    from stable_baselines3 import PPO
    from marl_ems.ems_corridor_v0 import gym_env

    env = gym_env("paper_1x1")
    PPO("MlpPolicy", env).learn(2048)

The view adds nothing to the MDP (its specification is the module docstring of
``marl_ems.ems_corridor_v0``):

- **observation**: ``cav_0``'s ``Box`` (10 features, more with ``agents.spat``,
  ``agents.elapsed`` or ``agents.slot_indicator``); zeros once the CAV has left the network.
- **action**: ``Box(-1, 1, (1,), float32)``, the CAV's acceleration as a fraction of
  ``agents.max_accel``; ``None`` lets SUMO's IDM drive it that step.
- **reward**: ``cav_0``'s (``reward.kind``: ``paper``, ``fork`` or ``travel_time``), a float.
- **terminated**: the EMS vehicle and the CAV have passed the last intersection
  (``sim.end_on_clear``); **truncated**: ``sim.horizon`` steps (600 of 0.5 s) ran out.
- **info**: ``cav_0``'s info (``active``, ``x_a``, ``d``, ``sumo_id``, ``sumo_seed``,
  ``ems_passed``, ``collisions``; ``episode_summary`` at the end), a fresh dict each step, so
  wrappers may add keys to it.
- **reset**: ``reset(seed=s, options={"x_a": .., "d": ..})`` as the PettingZoo env's: the same
  seed gives the same episode there and here (cav_0's observations are identical).

Only a scenario with exactly one CAV slot and no signal agents has this view (the shipped
``paper_1x1`` and ``paper_1x2``); for several CAVs or signal agents use
``parallel_env`` (PettingZoo) instead. libsumo runs one simulation per process: for several
envs at once pass ``backend="traci"`` or run them in subprocesses (SB3's ``SubprocVecEnv``).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from marl_ems.config import ScenarioConfig

AGENT = "cav_0"


class EmsCorridorGymEnv(gymnasium.Env):
    """``cav_0`` of ``ems_corridor_v0`` as a ``gymnasium.Env`` (see the module docstring).

    ``env.parallel`` is the PettingZoo env underneath (its ``snapshot``, ``cfg``,
    ``episode_summary()``, ...)."""

    metadata = {"render_modes": ["human"], "name": "ems_corridor_v0_single"}

    def __init__(
        self,
        scenario: str | ScenarioConfig = "paper_1x2",
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        from marl_ems.env.corridor import EmsCorridorEnv

        self.parallel = EmsCorridorEnv(scenario, render_mode=render_mode, **kwargs)
        cfg = self.parallel.cfg
        if cfg.agents.num_cavs != 1 or self.parallel.tls_agents:
            kinds = []
            if cfg.agents.num_cavs != 1:
                kinds.append(f"agents.num_cavs {cfg.agents.num_cavs}")
            if self.parallel.tls_agents:
                kinds.append(f"{len(self.parallel.tls_agents)} signal agents (signals.agents)")
            self.parallel.close()
            raise ValueError(
                f"gym_env is the single-CAV view: scenario '{cfg.name}' has "
                f"{' and '.join(kinds)}; use ems_corridor_v0.parallel_env for several agents, "
                "or override agents.num_cavs=1 / signals.agents=false"
            )
        self.render_mode = render_mode
        self.observation_space = self.parallel.observation_space(AGENT)
        self.action_space = self.parallel.action_space(AGENT)

    @property
    def cfg(self) -> ScenarioConfig:
        """The resolved scenario."""
        return self.parallel.cfg

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: ``seed`` seeds the env's RNG (start state, SUMO seed) as in the
        PettingZoo env; ``options`` may hold ``x_a``, ``d`` and ``sumo_seed``."""
        super().reset(seed=seed)
        obs, infos = self.parallel.reset(seed=seed, options=options)
        return obs[AGENT], dict(infos[AGENT])

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One 0.5 s step with ``action`` for the CAV (``None``: SUMO's IDM drives it)."""
        obs, rewards, terms, truncs, infos = self.parallel.step({AGENT: action})
        return (obs[AGENT], float(rewards[AGENT]), bool(terms[AGENT]), bool(truncs[AGENT]),
                dict(infos[AGENT]))  # fmt: skip

    def render(self) -> None:
        """With ``render_mode="human"`` the sumo-gui window shows the simulation as it steps."""
        return None

    def close(self) -> None:
        """Stop SUMO (a later ``reset()`` starts it again); safe to call twice."""
        self.parallel.close()


def gym_env(scenario: str | ScenarioConfig = "paper_1x2", **kwargs: Any) -> EmsCorridorGymEnv:
    """The single-CAV case as a ``gymnasium.Env`` (cav_0's spaces, reward, terminated,
    truncated and info), for single-agent libraries such as stable-baselines3.

    Args:
        scenario: a scenario name (``paper_1x1``, ``paper_1x2``) or YAML path, with one CAV
            slot and no signal agents.
        **kwargs: as for ``parallel_env``: ``backend``, ``cache_dir``, ``render_mode``,
            ``sumo_args``, and overrides by dotted or unique bare key (``horizon=200``,
            ``**{"reward.kind": "travel_time"}``).

    Raises:
        ValueError: the scenario has several CAV slots or signal agents.

    Example:
        >>> from marl_ems.ems_corridor_v0 import gym_env
        >>> env = gym_env("paper_1x1")                      # doctest: +SKIP
        >>> obs, info = env.reset(seed=0, options={"x_a": 40.0, "d": 61.0})  # doctest: +SKIP
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())  # doctest: +SKIP
    """
    return EmsCorridorGymEnv(scenario, **kwargs)


__all__ = ["EmsCorridorGymEnv", "gym_env"]

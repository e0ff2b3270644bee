"""Agent kinds held fixed during training: a kind's agents driven by a controller inside the env.

``TrainConfig.frozen`` maps a kind (``cav``, ``tls``, or a registered kind of marl_ems.agents) to
a controller name: a scripted one
(``idle``, ``shockwave`` for CAVs; ``fixed``, ``preempt``, ``max_pressure`` for signals) or a
bundle ``rl:PATH``. The learner then sees only the other kinds' agents; the frozen ones act by
their controller every step, exactly as in ``marl-ems evaluate``. This is how one kind learns
against a fixed partner (a CAV policy under signal preemption, a signal policy with idle CAVs),
in both training backends.
"""

from __future__ import annotations

from typing import Any

from marl_ems.agents import KINDS, load_scenario_kinds
from marl_ems.agents import spec as kind_spec
from marl_ems.config import ConfigError
from marl_ems.resources import resolve_policy


def check_frozen(frozen: dict[str, str], source: str = "frozen") -> dict[str, str]:
    """The mapping, checked: known kinds (marl_ems.agents.KINDS), controller names of that
    kind (bundles must exist)."""
    from marl_ems.controllers import scripted

    for kind, name in frozen.items():
        if kind not in KINDS:
            raise ConfigError(f"{source}: unknown agent kind '{kind}'; kinds: {sorted(KINDS)}")
        if not isinstance(name, str):
            raise ConfigError(f"{source}.{kind}: {name!r} is not a controller name")
        if name.startswith("rl:"):
            if not resolve_policy(name[3:]).exists():
                raise ConfigError(f"{source}.{kind}: no policy bundle at {name[3:]}")
        elif name.startswith("py:"):
            from marl_ems.controllers import make_controller

            try:
                make_controller(name)
            except ValueError as e:
                raise ConfigError(f"{source}.{kind}: {e}") from None
        elif name not in (known := scripted(kind)[0]):
            raise ConfigError(f"{source}.{kind}: unknown controller '{name}'; for {kind}: "
                              f"{', '.join(known)}, rl:PATH, py:MODULE:CLASS")  # fmt: skip
    return dict(frozen)


def make_frozen_controller(kind: str, name: str):
    """The controller that drives a frozen kind's agents: the kind's scripted one by name, else
    a bundle (rl:PATH) or one's own (py:...)."""
    from marl_ems.controllers import scripted

    make = scripted(kind)[1]
    if make is not None and not name.startswith(("rl:", "py:")):
        return make(name)
    from marl_ems.controllers import make_controller

    return make_controller(name)


class FrozenKinds:
    """An EmsCorridorEnv whose frozen kinds' agents act by their controllers: ``possible_agents``,
    observations, rewards and infos are the learning agents' only. What a trainer reads of the
    env beyond the PettingZoo calls (``simulation``, ``cfg``, ``close``) passes through."""

    def __init__(self, env: Any, frozen: dict[str, str]):
        self.env = env
        self.frozen = check_frozen(frozen)
        self._controllers = {k: make_frozen_controller(k, n) for k, n in self.frozen.items()}
        prefixes = tuple(kind_spec(k).prefix for k in self.frozen)
        self._fixed = [a for a in env.possible_agents if a.startswith(prefixes)]
        fixed = set(self._fixed)
        self.possible_agents = [a for a in env.possible_agents if a not in fixed]
        self._learning = frozenset(self.possible_agents)
        if not self.possible_agents:
            raise ConfigError(f"frozen: {sorted(self.frozen)} leaves no agent to train")
        self._by_kind = {k: [a for a in self._fixed if a.startswith(kind_spec(k).prefix)]
                         for k in self.frozen}  # fmt: skip
        self._obs: dict[str, Any] = {}

    def __getattr__(self, name: str) -> Any:  # cfg, simulation, files, episode_snapshots, ...
        return getattr(self.env, name)

    @property
    def agents(self) -> list[str]:
        return [a for a in self.env.agents if a in self._learning]

    def observation_space(self, agent: str):
        return self.env.observation_space(agent)

    def action_space(self, agent: str):
        return self.env.action_space(agent)

    def _split(self, d: dict[str, Any]) -> dict[str, Any]:
        return {a: d[a] for a in self.possible_agents if a in d}

    def reset(self, seed: int | None = None, options: dict | None = None):
        from marl_ems.rollout import episode_context

        obs, infos = self.env.reset(seed=seed, options=options)
        context = episode_context(self.env)
        for c in self._controllers.values():
            c.reset(context)
        self._obs = obs
        return self._split(obs), self._split(infos)

    def step(self, actions: dict[str, Any]):
        full = dict(actions)
        for kind, ctl in self._controllers.items():
            full.update(ctl.act({a: self._obs[a] for a in self._by_kind[kind] if a in self._obs}))
        obs, rew, term, trunc, infos = self.env.step(full)
        self._obs = obs
        return (self._split(obs), self._split(rew), self._split(term), self._split(trunc),
                self._split(infos))  # fmt: skip

    def close(self) -> None:
        self.env.close()


def make_training_env(env_kwargs: dict[str, Any]):
    """The env a trainer's worker steps: EmsCorridorEnv(**env_kwargs) without the key
    ``frozen``, wrapped in FrozenKinds when that key names any kind."""
    from marl_ems.env.corridor import EmsCorridorEnv

    kwargs = dict(env_kwargs)
    frozen = kwargs.pop("frozen", None) or {}
    env = EmsCorridorEnv(**kwargs)
    return FrozenKinds(env, frozen) if frozen else env


def bundle_layout(scfg: Any, kind: str) -> tuple[tuple[list[str], Any, Any] | None, str | None]:
    """(observation override, action text) of a kind's bundle (export_bundle's arguments):
    none for the CAVs (the scenario's CAV observation); another kind's own observation
    (features and bounds, from the env's spaces) and its registered action text."""
    load_scenario_kinds(scfg)
    s = kind_spec(kind)
    if not s.own_observation:
        return None, s.action_text(scfg)
    from marl_ems.env.corridor import EmsCorridorEnv

    env = EmsCorridorEnv(scfg)  # built, not started: spaces only
    agent = next(a for a in env.possible_agents if a.startswith(s.prefix))
    space, act = env.observation_space(agent), env.action_space(agent)
    features = list(env.kind_observation_features[kind])
    action = s.action_text(scfg) or (
        f"argmax of a categorical over Discrete({act.n})" if hasattr(act, "n")
        else "mean of a diagonal Gaussian"
    )  # fmt: skip
    return (features, space.low, space.high), action

"""A warm start for PPO: a policy bundle that imitates a scripted controller (behaviour
cloning), for ``init_policy`` of a training config.

Started from SB3's initialisation (keep the speed) or from braking everywhere
(``ppo.init_action_mean: -1``), PPO on paper_1x1 falls into one of two basins: drive as a
human, or hold for the EMS vehicle and then jump to driving as a human everywhere at once
(train/policies/paper_1x1_travel_time.notes.md). A start that already brakes only while the
EMS vehicle is behind the CAV (``hold:T``) leaves PPO the trade the audit measures: where to
hold, and for how long. The clone's actor is fitted to the controller's actions (braking
-1; no command, SUMO's car-following, +1: full acceleration, which SUMO caps by its safe
speed); its value network and log-std keep SB3's initialisation.

Steps: ``collect`` (the controller's observations and actions over the training config's
settings), ``fit`` (the actor's mean by least squares in torch), ``export`` (a bundle).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.config import ScenarioConfig, load_scenario

DRIVE = 1.0  # the action that stands for "no command" in the clone's targets


def collect(cfg: ScenarioConfig, controller: str, settings: list[tuple[float, float]],
            seed: int = 0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """cav_0's observations and the controller's actions (None as DRIVE) in one episode of
    each setting, over the config's horizon."""
    from marl_ems.controllers import make_controller
    from marl_ems.env.corridor import EmsCorridorEnv
    from marl_ems.rollout import episode_context

    ctrl = make_controller(controller)
    env = EmsCorridorEnv(cfg, end_on_clear=False, horizon=cfg.sim.horizon, fast_reset=False)
    xs, ys = [], []
    try:
        for i, (x_a, d) in enumerate(settings):
            obs, _ = env.reset(seed=seed * 100_003 + i, options={"x_a": x_a, "d": d})
            ctrl.reset(episode_context(env))
            while env.agents:
                act = ctrl.act(obs)
                a = act.get("cav_0")
                xs.append(np.asarray(obs["cav_0"], dtype=np.float32))
                ys.append(DRIVE if a is None else float(np.asarray(a).reshape(-1)[0]))
                obs, *_ = env.step(act)
    finally:
        env.close()
    return np.stack(xs), np.asarray(ys, dtype=np.float32)[:, None]


def fit(tcfg, obs_space, act_space, x: np.ndarray, y: np.ndarray, epochs: int = 400,
        seed: int = 0) -> tuple[Any, float]:  # fmt: skip
    """An SB3 MlpPolicy of the training config's layout whose action mean fits ``y``
    (mean squared error, full batches, Adam); (policy, final loss)."""
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy

    torch.manual_seed(seed)
    p = tcfg.ppo
    policy = ActorCriticPolicy(
        obs_space, act_space, lr_schedule=lambda _: p.learning_rate,
        net_arch={"pi": list(p.net_arch), "vf": list(p.net_arch)},
        activation_fn=torch.nn.Tanh, log_std_init=p.log_std_init,
    )  # fmt: skip
    params = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    opt = torch.optim.Adam(params, lr=3e-3)
    xt, yt = torch.as_tensor(x), torch.as_tensor(y)
    loss = torch.tensor(0.0)
    for _ in range(epochs):
        latent = policy.mlp_extractor.forward_actor(xt)
        loss = torch.mean((policy.action_net(latent) - yt) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy, float(loss.detach())


def clone(config: str | os.PathLike, controller: str, out: str | os.PathLike,
          overrides: dict[str, Any] | None = None, seed: int = 0) -> Path:  # fmt: skip
    """The bundle at ``out`` that imitates ``controller`` on the training config's settings
    (every queue-slot pair of its start ranges), for its ``init_policy``."""
    import gymnasium

    from marl_ems.audit import audit_settings
    from marl_ems.network import build_hash
    from marl_ems.observations import observation_bounds
    from marl_ems.policy import export_bundle
    from marl_ems.results import config_hash
    from marl_ems.trainers.config import load_train_config
    from marl_ems.versions import command_line, provenance

    tcfg = load_train_config(config, overrides)
    cfg = load_scenario(tcfg.scenario, tcfg.scenario_overrides or None)
    settings = audit_settings(cfg, "train")
    x, y = collect(cfg, controller, settings, seed)
    low, high = observation_bounds(cfg)
    obs_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
    act_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    policy, loss = fit(tcfg, obs_space, act_space, x, y, seed=seed)
    meta = {
        "kind": "cav",
        "scenario": {"name": cfg.name, "config_hash": config_hash(cfg),
                     "build_hash": build_hash(cfg)},
        "training": {"command": command_line(), "cloned_from": controller,
                     "config": str(config), "samples": len(x), "settings": len(settings),
                     "fit_mse": loss, "seed": seed, "note": "behaviour clone for init_policy: "
                     "not a trained policy"},
        **provenance(),
    }  # fmt: skip
    return export_bundle(policy.state_dict(), out, meta, cfg=cfg)

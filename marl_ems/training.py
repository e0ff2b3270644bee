"""Shared-policy PPO (stable-baselines3) per agent kind, with rollout workers.

One policy serves every agent of a kind (every CAV slot; with signal agents, every signal) of
every simulation. Rollouts come from ``RolloutWorkers`` (one SUMO per process, each running a
numpy copy of the current policies, one message per rollout); the update is
stable-baselines3's PPO ``train()`` unchanged, once per learning kind (``frozen`` holds a kind
fixed under a controller). A signal's samples between its decision steps carry no decision and
get no advantage. A run folder holds:

* ``run.json``: resolved training and scenario config, seeds, versions, git commit, command,
  status, resumes;
* ``progress.csv``: one row per rollout (steps, wall time, steps/s, episode reward, EMS and CAV
  travel times, throughput, collisions); ``tb/``: the same for TensorBoard;
* ``evals.csv``: periodic evaluation on the scenario's held-out settings next to the shockwave
  controller; ``best/``: the best policy so far by that evaluation;
* ``checkpoints/``: the last two checkpoints (atomic); ``policy/``: the final bundle (the
  CAVs'; another kind's beside it as ``policy_<kind>/``, e.g. ``policy_tls/``, as ``best_tls/``).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import random
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from marl_ems.config import _rng, dataclass_from_yaml, load_scenario
from marl_ems.interrupts import deferred_interrupts
from marl_ems.policy import file_sha256
from marl_ems.results import atomic_write_text, read_rows, umask_mode
from marl_ems.summary import mean_ci
from marl_ems.versions import command_line, provenance

CHECKPOINT_FORMAT = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used (truncated, corrupt, or from another run)."""


@dataclass(frozen=True)
class PPOConfig:
    n_steps: int = field(default=512, metadata=_rng(8, 100000))  # per CAV row per rollout
    batch_size: int = field(default=512, metadata=_rng(8, 1000000))
    n_epochs: int = field(default=5, metadata=_rng(1, 100))
    learning_rate: float = field(default=1e-3, metadata=_rng(0.0, 1.0, lo_open=True))  # paper
    gamma: float = field(default=0.999, metadata=_rng(0.0, 1.0))  # paper
    gae_lambda: float = field(default=0.95, metadata=_rng(0.0, 1.0))
    clip_range: float = field(default=0.2, metadata=_rng(0.0, 1.0, lo_open=True))
    ent_coef: float = field(default=0.0, metadata=_rng(0.0, 1.0))
    # SB3's KL limit: an update stops its epochs once the approximate KL to the rollout's
    # policy exceeds 1.5 x this (0: no limit). Flow's RLlib PPO used an adaptive KL penalty
    # with target 0.02 instead, which SB3 does not have.
    target_kl: float = field(default=0.0, metadata=_rng(0.0, 10.0))
    vf_coef: float = field(default=0.5, metadata=_rng(0.0, 10.0))
    max_grad_norm: float = field(default=0.5, metadata=_rng(0.0, 100.0, lo_open=True))
    log_std_init: float = field(default=0.0, metadata=_rng(-5.0, 2.0))
    # The CAV policy's initial action mean (the bias of SB3's action layer, whose weights start
    # near 0): 0, SB3's, starts near "keep the speed"; -1 starts every CAV braking, in the
    # hold basin, from where PPO shortens the holds (a labelled variant, not the paper's).
    init_action_mean: float = field(default=0.0, metadata=_rng(-1.0, 1.0))
    # agents.action hold_go (a Discrete(2) CAV action): the initial logit of hold over go (the
    # action layer's bias; 0: even odds, 2: hold 88 % of the steps), the start in the hold
    # basin that init_action_mean -1 gives a continuous CAV.
    init_hold_logit: float = field(default=0.0, metadata=_rng(-10.0, 10.0))
    net_arch: tuple[int, ...] = (32, 32, 32)  # paper: MLP 3 x 32
    normalize_reward: bool = True  # scale rewards by a running std of the discounted return
    # Several CAVs: samples of a slot without a vehicle in it (not yet taken, or its CAV has
    # left) carry zero observations and no decision. With mask_inactive their advantages are
    # set to 0 (normalized over the active samples only), so they add nothing to the policy
    # gradient; they still train the value function, whose V(zero observation) is the
    # bootstrap where a CAV leaves. Off: every sample counts (how the shipped 1x1/1x2 ran).
    mask_inactive: bool = False
    # Overlap SB3's update with the next collection: while the update turns rollout k into
    # the next policy, the workers already collect rollout k + 1 with the policy being
    # updated, so every rollout after the first is one update old when it is trained on
    # (PPO's ratio and clipping are then taken against the policy that acted). Keeps both
    # cores busy during the update, but changes the algorithm and learned worse on paper_1x2
    # (docs/lab-notes/speed.md), so off by default (the shipped policies ran without it).
    overlap_update: bool = False
    # The PPO update (SB3 backend): "fast", marl_ems.ppo_update (SB3's PPO.train arithmetic,
    # minibatch order and records, bit for bit the same weights, without SB3's per-minibatch
    # overhead), or "sb3", SB3's own PPO.train (the reference the tests compare it with).
    update: Literal["fast", "sb3"] = "fast"


@dataclass(frozen=True)
class RllibConfig:
    """What only ``marl-ems train --backend rllib`` reads (RLlib PPO, new API stack). The PPO
    settings come from ``ppo:`` (translated key by key: marl_ems.rllib_train.ppo_settings)."""

    # Ray actors, one SUMO each, that sample; 0: sampling in the driver process
    num_env_runners: int = field(default=1, metadata=_rng(0, 256))
    # sub-envs per env runner: libsumo runs one simulation per process, so more than 1 needs
    # env_backend traci (slower per step, marl-ems bench)
    envs_per_env_runner: int = field(default=1, metadata=_rng(1, 64))
    env_backend: Literal["libsumo", "traci"] = "libsumo"
    # agent-name prefix -> policy: every agent whose name starts with the prefix is served by
    # that policy (one shared policy per agent kind)
    policy_mapping: dict[str, str] = field(default_factory=lambda: {"cav_": "cav", "tls_": "tls"})
    # RLlib clips the value loss at this (0: no clipping, as stable-baselines3's default)
    vf_clip_param: float = field(default=0.0, metadata=_rng(0.0, 10**9))
    # RLlib's KL penalty (adaptive coefficient towards kl_target); off as in SB3's PPO
    use_kl_loss: bool = False
    kl_coeff: float = field(default=0.2, metadata=_rng(0.0, 100.0))
    kl_target: float = field(default=0.01, metadata=_rng(0.0, 10.0, lo_open=True))


@dataclass(frozen=True)
class TrainConfig:
    scenario: str = "paper_1x2"
    # Scenario overrides for training, e.g. start.x_a / start.d ranges sampled per episode.
    scenario_overrides: dict[str, Any] = field(default_factory=dict)
    # agent steps of every learning kind (CAV rows; with signal agents, theirs too)
    total_steps: int = field(default=200_000, metadata=_rng(1, 10**10))
    workers: int = field(default=2, metadata=_rng(1, 256))  # processes, one SUMO each
    seed: int = field(default=0, metadata=_rng(0, 2**31 - 1))
    torch_threads: int = field(default=1, metadata=_rng(1, 64))
    checkpoint_every: int = field(default=50_000, metadata=_rng(1, 10**10))
    # also a checkpoint after this many seconds of training (0: by steps only), so a run
    # killed before its first step-checkpoint loses at most this much
    checkpoint_every_s: float = field(default=300.0, metadata=_rng(0.0, 10**7))
    # a rollout worker silent this long after a rollout's start is killed with all workers
    # (the run fails, naming it); 0: wait for ever
    rollout_timeout_s: float = field(default=300.0, metadata=_rng(0.0, 10**7))
    keep_checkpoints: int = field(default=2, metadata=_rng(1, 100))
    eval_every: int = field(default=50_000, metadata=_rng(0, 10**10))  # 0: no periodic eval
    eval_seeds: int = field(default=2, metadata=_rng(1, 100))
    # the settings of the held-out evaluations that pick best/ (an evaluate --grid: held_out,
    # default, 'x_a,d;...', items may be held_out or default: 'held_out;1,61')
    eval_grid: str = "held_out"
    eval_workers: int = field(default=2, metadata=_rng(1, 64))
    ppo: PPOConfig = field(default_factory=PPOConfig)
    # A policy bundle whose weights start the training (same architecture), e.g. a single-CAV
    # policy to start a several-CAV run from; "" starts from scratch. Not used on --resume.
    init_policy: str = ""
    # Held-out selection (best/, evals.csv's beats_shockwave, marl-ems tune): the EMS vehicle's
    # mean travel time may exceed the shockwave controller's by this fraction before it counts.
    selection_ems_tolerance: float = field(default=0.02, metadata=_rng(0.0, 1.0))
    # paper: EMS kept (within the tolerance of shockwave), then CAV travel time; penetration
    # (several CAVs): EMS travel time, humans' travel time no worse than under shockwave
    # signals (signal agents learning): EMS travel time, cross-street delay no worse than
    # under deployed preemption (references: shockwave CAVs with the plan and with preempt)
    selection: Literal["paper", "penetration", "signals"] = "paper"
    # selection "paper" as the claim reads it, lexicographic: any evaluation whose EMS time is
    # within selection_ems_tolerance of shockwave's (no collision) ranks above every one that is
    # not, and among them the least CAV time wins. Off: EMS time beyond the tolerance costs
    # 10 s of CAV time per s (eval_score), which can rank an idle-like policy first.
    selection_strict: bool = False
    rllib: RllibConfig = field(default_factory=RllibConfig)
    # Agent kinds held fixed, each driven by a controller (marl_ems.frozen), e.g.
    # {tls: preempt} trains the CAVs under signal preemption; the other kinds learn.
    frozen: dict[str, str] = field(default_factory=dict)


def load_train_config(
    path: str | os.PathLike | None, overrides: dict[str, Any] | None = None
) -> TrainConfig:
    """The training YAML at ``path`` (None: the defaults) with dotted overrides; a key under
    ``scenario_overrides.`` (``scenario_overrides.reward.nu1``) adds a scenario override."""
    overrides = dict(overrides or {})
    scenario_keys = {
        k.replace("__", ".").split(".", 1)[1]: overrides.pop(k)
        for k in list(overrides)
        if k.replace("__", ".").startswith("scenario_overrides.")
    }
    if scenario_keys:
        return _with_scenario_overrides(load_train_config(path, overrides), scenario_keys)
    if path is None:
        from marl_ems.config import dataclass_from_dict, merge_dotted

        cfg = dataclass_from_dict(
            TrainConfig, merge_dotted({}, overrides), "<defaults and overrides>"
        )
    else:
        cfg = dataclass_from_yaml(TrainConfig, path, overrides)
    # The scenario and its overrides must load: fail now, not in a worker.
    load_scenario(cfg.scenario, cfg.scenario_overrides or None)
    from marl_ems.frozen import check_frozen

    check_frozen(cfg.frozen)
    from marl_ems.config import ConfigError
    from marl_ems.episodes import parse_grid

    try:
        parse_grid(load_scenario(cfg.scenario, cfg.scenario_overrides or None), cfg.eval_grid)
    except (ValueError, ConfigError) as e:
        raise ConfigError(f"eval_grid: {e}") from None
    return cfg


def check_sb3_kinds(tcfg: TrainConfig, scfg) -> None:
    """Some kind must learn: frozen.tls on a scenario without signal agents means nothing."""
    from marl_ems.config import ConfigError

    if "tls" in tcfg.frozen and not scfg.signals.agents:
        raise ConfigError(f"frozen.tls: scenario '{scfg.name}' has no signal agents "
                          "(signals.agents: false)")  # fmt: skip


def _with_scenario_overrides(tcfg: TrainConfig, scenario_keys: dict[str, Any]) -> TrainConfig:
    from dataclasses import replace

    tcfg = replace(tcfg, scenario_overrides={**tcfg.scenario_overrides, **scenario_keys})
    load_scenario(tcfg.scenario, tcfg.scenario_overrides or None)
    return tcfg


def default_train_config_path(scenario: str) -> Path | None:
    from marl_ems.resources import train_dir

    p = train_dir() / "configs" / f"{scenario}.yaml"
    return p if p.exists() else None


# --- PPO with rollout workers ----------------------------------------------------------------


class RunningReturnNorm:
    """VecNormalize's reward scaling: divide rewards by the running std of the discounted
    return (per env row), clip to +-10. Pure numpy, saved in checkpoints."""

    def __init__(self, n_envs: int, gamma: float, clip: float = 10.0, eps: float = 1e-8):
        from stable_baselines3.common.running_mean_std import RunningMeanStd

        self.rms = RunningMeanStd(shape=())
        self.ret = np.zeros(n_envs)
        self.gamma, self.clip, self.eps = gamma, clip, eps

    def __call__(self, rewards: np.ndarray, starts: np.ndarray) -> np.ndarray:
        # The same numbers as updating RunningMeanStd with each step's returns in turn (a
        # chain of exact batch merges), but the running sums of a whole rollout at once rather
        # than a RunningMeanStd update (several numpy calls) per step.
        steps, n = rewards.shape
        rets = np.empty((steps, n))
        g = self.gamma
        # One env row at a time over Python floats: the same float64 arithmetic as numpy's
        # per-step array ops, bit for bit, without a numpy call per step.
        for e in range(n):
            ret = float(self.ret[e])
            col = []
            for r, s in zip(rewards[:, e].tolist(), starts[:, e].tolist(), strict=True):
                ret = (0.0 if s > 0 else ret) * g + r  # a new episode restarts the return
                col.append(ret)
            rets[:, e] = col
        self.ret = rets[-1].copy()
        c0, m0, v0 = float(self.rms.count), float(self.rms.mean), float(self.rms.var)
        count = c0 + n * np.arange(1, steps + 1, dtype=np.float64)
        # Sums of x and of squared deviations from m0 (shifted: no cancellation when m0 is large)
        d = rets - m0
        s1 = np.cumsum(d.sum(axis=1))
        s2 = c0 * v0 + np.cumsum((d * d).sum(axis=1))
        mean_d = s1 / count
        var = s2 / count - mean_d * mean_d
        self.rms.mean = m0 + float(mean_d[-1])
        self.rms.var = float(var[-1])
        self.rms.count = float(count[-1])
        scale = np.sqrt(var + self.eps)[:, None]
        return np.clip(rewards / scale, -self.clip, self.clip).astype(rewards.dtype, copy=False)

    def scale(self) -> float:
        return float(np.sqrt(self.rms.var + self.eps))

    def state(self) -> dict[str, Any]:
        return {"mean": float(self.rms.mean), "var": float(self.rms.var),
                "count": float(self.rms.count), "ret": self.ret.tolist()}  # fmt: skip

    def load(self, s: dict[str, Any]) -> None:
        self.rms.mean, self.rms.var, self.rms.count = s["mean"], s["var"], s["count"]
        self.ret = np.array(s["ret"], dtype=np.float64)


def masks_inactive(tcfg: TrainConfig, kind: str) -> bool:
    """Whether a kind's samples without a decision get no advantage: a CAV slot's by
    ``ppo.mask_inactive``; a signal's always (its action is read at decision steps only)."""
    return tcfg.ppo.mask_inactive if kind == "cav" else True


def make_model(tcfg: TrainConfig, workers, kind: str = "cav"):
    """SB3's PPO for one agent kind over ``workers`` (its spaces and rows)."""
    import torch
    from stable_baselines3 import PPO

    p = tcfg.ppo
    rows = workers.num_envs
    n_steps = p.n_steps
    batch = min(p.batch_size, n_steps * rows)
    model = PPO(
        "MlpPolicy",
        workers,
        n_steps=n_steps,
        batch_size=batch,
        n_epochs=p.n_epochs,
        learning_rate=p.learning_rate,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        normalize_advantage=not masks_inactive(tcfg, kind),  # masked: normalized in collect()
        clip_range=p.clip_range,
        ent_coef=p.ent_coef,
        target_kl=p.target_kl or None,
        vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        policy_kwargs={
            "net_arch": {"pi": list(p.net_arch), "vf": list(p.net_arch)},
            "activation_fn": torch.nn.Tanh,
            "log_std_init": p.log_std_init,
            # SB3's own Adam eps; foreach: one kernel per op for all tensors instead of a Python
            # loop over them (on the CPU torch defaults to the loop). Same arithmetic, same
            # weights bit for bit, less Python per minibatch.
            "optimizer_kwargs": {"eps": 1e-5, "foreach": True},
        },
        device="cpu",
        verbose=0,
        seed=None,  # PPO(seed=...) would seed the env through a path SuperSuit lacks: seeded below
    )
    discrete = hasattr(model.action_space, "n")
    if kind == "cav" and discrete and p.init_action_mean:
        raise ValueError("ppo.init_action_mean sets a continuous CAV action's mean; with "
                         "agents.action hold_go use ppo.init_hold_logit")  # fmt: skip
    if kind == "cav" and not discrete and p.init_hold_logit:
        raise ValueError("ppo.init_hold_logit is for agents.action hold_go; a continuous CAV "
                         "action starts from ppo.init_action_mean")  # fmt: skip
    if kind == "cav" and p.init_action_mean:
        with torch.no_grad():
            model.policy.action_net.bias.fill_(p.init_action_mean)
    if kind == "cav" and p.init_hold_logit:
        with torch.no_grad():
            model.policy.action_net.bias[1] += p.init_hold_logit
    return model


def gae_advantages(
    rewards: np.ndarray,
    values: np.ndarray,
    starts: np.ndarray,
    last_values: np.ndarray,
    last_starts: np.ndarray,
    gamma: float,
    lam: float,
) -> np.ndarray:
    """GAE(lambda) advantages of a (steps, envs) float32 rollout: stable-baselines3's
    ``RolloutBuffer.compute_returns_and_advantage`` bit for bit (float32 arithmetic in its
    order of operations), one env column at a time over numpy float32 scalars instead of
    numpy calls on whole rows per step (the trainer runs it while the workers wait).
    ``starts[t]``: step t began an episode; ``last_*``: the value and start flag after the
    last step."""
    steps, n = rewards.shape
    adv = np.empty_like(rewards)
    gl = gamma * lam
    for e in range(n):
        # list() of a float32 column gives numpy float32 scalars: float32 arithmetic below
        r, v, st = list(rewards[:, e]), list(values[:, e]), list(starts[:, e])
        col: list[Any] = [None] * steps
        next_v = last_values[e]
        next_live = 1.0 - np.float32(last_starts[e])
        last: Any = 0
        for t in range(steps - 1, -1, -1):
            v_t = v[t]
            # delta_t + gamma * lambda * (1 - done) * A_{t+1}, grouped exactly as SB3 does
            last = r[t] + gamma * next_v * next_live - v_t + gl * next_live * last
            col[t] = last
            next_v, next_live = v_t, 1.0 - st[t]
        adv[:, e] = col
    return adv


def policy_params(model) -> dict[str, np.ndarray]:
    """The policy's weights as numpy arrays (copies), as rollout workers take them."""
    return {k: v.detach().cpu().numpy().copy() for k, v in model.policy.state_dict().items()}


def collect(
    model,
    workers,
    norm: RunningReturnNorm | None,
    mask_inactive: bool = False,
    others: dict[str, tuple[Any, RunningReturnNorm | None]] | None = None,
) -> tuple[list[dict[str, Any]], float, dict[str, float]]:
    """Fill the models' rollout buffers from the workers and compute advantages (with
    ``mask_inactive``, normalized here over the active samples, empty slots' set to 0):
    ``model`` is the workers' first kind's (``workers.primary``), ``others`` kind -> (model,
    reward normalization) the other kinds' (signals: their samples without a decision are
    masked). Takes the rollout the workers are collecting (``ppo.overlap_update``: started,
    with the policy of then, during the previous update), else sends them the current
    policies first. Returns the finished episodes (with ``r_<kind>``, each other kind's
    episode reward), the seconds it took, and where the workers' time went (means over
    workers, s: the whole rollout, SUMO's own steps, episode resets)."""
    others = others or {}
    t = time.perf_counter()
    if not workers.in_flight:
        workers.start(all_params(workers, model, others), model.n_steps)
    rolls = workers.finish_kinds()
    mine = [r[workers.primary] for r in rolls]
    _fill_buffer(model, mine, norm, mask_inactive)
    episodes = [e for r in mine for e in r.episodes]
    for kind, (m, nrm) in others.items():
        theirs = [r[kind] for r in rolls]
        _fill_buffer(m, theirs, nrm, True)
        # a worker's episodes end together for every kind, in the same order
        for e, o in zip(episodes, [e for r in theirs for e in r.episodes], strict=True):
            e[f"r_{kind}"] = o["r"]
    timing = {
        k: float(np.mean([getattr(r, k) for r in mine])) for k in ("worker_s", "sumo_s", "reset_s")
    }
    return episodes, time.perf_counter() - t, timing


def all_params(workers, model, others: dict[str, tuple[Any, Any]]) -> dict[str, Any]:
    """What the workers run: the one kind's weights alone, else kind -> weights."""
    if not others:
        return policy_params(model)
    return {workers.primary: policy_params(model),
            **{k: policy_params(m) for k, (m, _) in others.items()}}  # fmt: skip


def _fill_buffer(model, rolls: list[Any], norm: RunningReturnNorm | None,
                 mask_inactive: bool) -> None:  # fmt: skip
    """One kind's rollouts (one per worker) into its model's buffer, with GAE advantages."""
    import torch
    from stable_baselines3.common.utils import obs_as_tensor

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(r, name) for r in rolls], axis=1)

    buf = model.rollout_buffer
    buf.reset()
    starts = cat("episode_starts")
    rewards = cat("rewards")
    if norm is not None:
        rewards = norm(rewards, starts)
    # Truncated episodes bootstrap from V(terminal obs) (already in the normalized scale).
    rewards = rewards + model.gamma * cat("terminal_values")
    buf.observations[:] = cat("obs")
    buf.actions[:] = cat("actions")
    buf.rewards[:] = rewards
    buf.episode_starts[:] = starts
    buf.values[:] = cat("values")
    buf.log_probs[:] = cat("log_probs")
    buf.pos, buf.full = buf.buffer_size, True
    last_obs = np.concatenate([r.last_obs for r in rolls])
    last_start = np.concatenate([r.last_episode_start for r in rolls])
    with torch.no_grad():
        last_values = model.policy.predict_values(obs_as_tensor(last_obs, model.device))
    buf.advantages[:] = gae_advantages(
        buf.rewards, buf.values, buf.episode_starts, last_values.numpy().ravel(), last_start,
        model.gamma, model.gae_lambda,
    )  # fmt: skip
    buf.returns = buf.advantages + buf.values  # TD(lambda) targets, as SB3 sets them
    if mask_inactive:  # the model was built with normalize_advantage=False for this
        active = cat("active")
        adv = buf.advantages
        on = adv[active]
        if on.size > 1:
            adv[active] = (on - on.mean()) / (on.std() + 1e-8)
        adv[~active] = 0.0
    model.num_timesteps += model.n_steps * model.n_envs


# --- checkpoints -------------------------------------------------------------------------


def _rng_states() -> dict[str, Any]:
    import torch

    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": [kind, [int(k) for k in keys], int(pos), int(has_gauss), float(cached)],
        "python": random.getstate(),
    }


def _set_rng_states(s: dict[str, Any]) -> None:
    import torch

    torch.set_rng_state(s["torch"])
    kind, keys, pos, has_gauss, cached = s["numpy"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    py = s["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def _learner_state(model, norm) -> dict[str, Any]:
    return {
        "num_timesteps": int(model.num_timesteps),
        "policy": model.policy.state_dict(),
        "optimizer": model.policy.optimizer.state_dict(),
        "reward_norm": norm.state() if norm is not None else None,
    }


def save_checkpoint(run: Path, model, norm, extra: dict[str, Any], keep: int,
                    others: dict[str, tuple[Any, Any]] | None = None) -> Path:  # fmt: skip
    """``checkpoints/ckpt_<steps>.pt`` and its ``.sha256`` beside it, each written atomically
    (the checksum last, so a checkpoint without one was cut short). ``others``: the other
    kinds' (model, reward normalization), under ``kinds``."""
    import torch

    folder = run / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    others = others or {}
    steps = run_steps(model, others)
    state = {
        "format": CHECKPOINT_FORMAT,
        **_learner_state(model, norm),
        "rng": _rng_states(),
        **extra,
    }
    if others:
        state["steps"] = steps
        state["kinds"] = {k: _learner_state(m, n) for k, (m, n) in others.items()}
    path = folder / f"ckpt_{steps:012d}.pt"
    fd, tmp = tempfile.mkstemp(prefix=".ckpt.", dir=folder)
    os.close(fd)
    try:
        torch.save(state, tmp)
        os.chmod(tmp, umask_mode())
        digest = file_sha256(Path(tmp))
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    atomic_write_text(_sum_path(path), f"{digest}  {path.name}\n")
    for old in sorted(folder.glob("ckpt_*.pt"))[:-keep]:
        old.unlink()
        _sum_path(old).unlink(missing_ok=True)
    return path


def run_steps(model, others: dict[str, tuple[Any, Any]] | None = None) -> int:
    """A run's steps: agent steps of every learning kind (CAV rows, signal rows)."""
    return int(model.num_timesteps) + sum(int(m.num_timesteps) for m, _ in (others or {}).values())


def _sum_path(ckpt: Path) -> Path:
    return ckpt.with_name(ckpt.name + ".sha256")


def latest_checkpoint(run: Path) -> Path:
    found = sorted((run / "checkpoints").glob("ckpt_*.pt"))
    if not found:
        raise CheckpointError(f"{run} has no checkpoint to resume from (checkpoints/ckpt_*.pt)")
    return found[-1]


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint whose checksum matches, that loads without unpickling code, and whose
    tensors (weights, optimizer moments) are all finite; else CheckpointError naming it."""
    import torch

    hint = "; delete it (and its .sha256) to resume from the one before"
    sums = _sum_path(path)
    if not sums.exists():
        raise CheckpointError(f"checkpoint {path} has no checksum file {sums.name}: it may have "
                              f"been cut short while being written{hint}")  # fmt: skip
    want = sums.read_text().split()[0] if sums.read_text().split() else ""
    if file_sha256(path) != want:
        raise CheckpointError(f"checkpoint {path} does not match its checksum ({sums.name}): "
                              f"truncated or corrupt{hint}")  # fmt: skip
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - anything torch raises on a bad file
        raise CheckpointError(
            f"checkpoint {path} is truncated or corrupt ({type(e).__name__}: {e}){hint}"
        ) from None
    missing = {"format", "num_timesteps", "policy", "optimizer", "rng"} - set(state)
    if not isinstance(state, dict) or missing or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a marl-ems checkpoint (missing {missing})")
    bad = non_finite_tensors({"policy": state["policy"], "optimizer": state["optimizer"],
                              "reward_norm": state.get("reward_norm"),
                              "kinds": state.get("kinds", {})})  # fmt: skip
    if bad:
        raise CheckpointError(f"checkpoint {path} holds non-finite values in {', '.join(bad[:4])}"
                              f"{' ...' if len(bad) > 4 else ''}{hint}")  # fmt: skip
    return state


# --- logging -----------------------------------------------------------------------------


class CsvLog:
    """Append-free CSV: the whole table is rewritten atomically at each row."""

    def __init__(self, path: Path, rows: list[dict[str, Any]] | None = None):
        self.path, self.rows = path, list(rows or [])

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        cols: list[str] = []
        for r in self.rows:
            cols += [k for k in r if k not in cols]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
        w.writeheader()
        w.writerows(self.rows)
        atomic_write_text(self.path, buf.getvalue())


def _nanmean(vals: list[float]) -> float:
    return mean_ci(vals)[0]


# --- evaluation during training ----------------------------------------------------------


def _held_out_means(
    csv_path: Path, controller: str, signal_controller: str = ""
) -> dict[str, float]:
    rows = [r for r in read_rows(csv_path) if r["controller"] == controller
            and (not signal_controller or r.get("signal_controller") == signal_controller)]  # fmt: skip
    # Censored times (window end for a vehicle that never passed): stuck CAVs count.
    return {
        "T_ev": _nanmean([r["T_ev_c"] for r in rows]),
        "T_cav": _nanmean([r["T_cav_c"] for r in rows]),
        "q": _nanmean([r.get("q", math.nan) for r in rows]),
        # mean travel time of the humans that entered and left within the window
        "human_tt": _nanmean([r.get("human_tt", math.nan) for r in rows]),
        "collisions": float(sum(r.get("collisions", 0) for r in rows)),
        "ems_failed": float(sum(1 for r in rows if not r["ems_passed"])),
        # scenarios with signal agents: the cross street's stopped delay (veh s per episode)
        "cross_delay": _nanmean([r.get("cross_delay", math.nan) for r in rows]),
    }


def beats_shockwave(
    rl: dict[str, float], sw: dict[str, float], ems_tolerance: float = 0.02
) -> bool:
    """Lower mean CAV travel time at (within ``ems_tolerance``) equal mean EMS travel time, no
    collisions."""
    return (
        rl["T_cav"] < sw["T_cav"]
        and rl["T_ev"] <= sw["T_ev"] * (1 + ems_tolerance)
        and rl["collisions"] == 0
        and rl["ems_failed"] == 0
    )


def eval_score(rl: dict[str, float], sw: dict[str, float], ems_tolerance: float = 0.02) -> float:
    """Lower is better: CAV travel time, with EMS travel time beyond ``ems_tolerance`` over
    shockwave weighted heavily (the EMS vehicle comes first: the paper's criterion)."""
    excess = max(0.0, rl["T_ev"] - sw["T_ev"] * (1 + ems_tolerance))
    return rl["T_cav"] + 10.0 * excess + 100.0 * (rl["collisions"] + rl["ems_failed"])


STRICT_MISS = 1000.0  # added to the score of an evaluation outside the EMS tolerance


def strict_score(rl: dict[str, float], sw: dict[str, float], ems_tolerance: float) -> float:
    """Lower is better, lexicographic: CAV travel time if the EMS travel time is within
    ``ems_tolerance`` of shockwave's and nothing collided or failed, else STRICT_MISS plus the
    EMS excess (s) and the CAV time, so that every evaluation within ranks first."""
    excess = max(0.0, rl["T_ev"] - sw["T_ev"] * (1 + ems_tolerance))
    bad = rl["collisions"] + rl["ems_failed"]
    if excess <= 0 and bad == 0:
        return rl["T_cav"]
    return STRICT_MISS + 10.0 * excess + rl["T_cav"] + 100.0 * bad


def selection_score(
    tcfg: TrainConfig, rl: dict[str, float], refs: dict[str, dict[str, float]]
) -> float:
    """The held-out score that picks best/ (lower is better). ``paper``: eval_score against the
    shockwave controller. ``penetration`` (several CAVs): EMS travel time, with mean human travel
    time beyond the shockwave controller's weighted heavily (CAVs may help the EMS vehicle only
    at no more cost to the other traffic than the shockwave controller's)."""
    if tcfg.selection == "paper" and tcfg.selection_strict:
        return strict_score(rl, refs["shockwave"], tcfg.selection_ems_tolerance)
    if tcfg.selection == "paper":
        return eval_score(rl, refs["shockwave"], tcfg.selection_ems_tolerance)
    if tcfg.selection == "signals":
        # EMS travel time, with cross-street delay beyond deployed preemption's counted at
        # 0.1 s per veh s (a choice: preemption spends ~30 veh s of it for ~40 s of EMS time)
        excess = max(0.0, rl["cross_delay"] - refs["preempt"]["cross_delay"])
        return rl["T_ev"] + 0.1 * excess + 100.0 * (rl["collisions"] + rl["ems_failed"])
    excess = max(0.0, rl["human_tt"] - refs["shockwave"]["human_tt"])
    return rl["T_ev"] + 10.0 * excess + 100.0 * (rl["collisions"] + rl["ems_failed"])


def selection_beats(
    tcfg: TrainConfig, rl: dict[str, float], refs: dict[str, dict[str, float]]
) -> bool:
    """``paper``: beats_shockwave. ``penetration``: EMS travel time below idle's, mean human
    travel time no higher than under the shockwave controller, no collisions."""
    if tcfg.selection == "paper":
        return beats_shockwave(rl, refs["shockwave"], tcfg.selection_ems_tolerance)
    if tcfg.selection == "signals":  # beats deployed preemption on both counts
        return (
            rl["T_ev"] < refs["preempt"]["T_ev"]
            and rl["cross_delay"] <= refs["preempt"]["cross_delay"]
            and rl["collisions"] == 0
            and rl["ems_failed"] == 0
        )
    return (
        rl["T_ev"] < refs["idle"]["T_ev"]
        and rl["human_tt"] <= refs["shockwave"]["human_tt"]
        and rl["collisions"] == 0
        and rl["ems_failed"] == 0
    )


# --- the run -----------------------------------------------------------------------------


def _bundle_meta(tcfg: TrainConfig, scfg, steps: int, wall: float, run: Path) -> dict[str, Any]:
    from marl_ems.network import build_hash
    from marl_ems.results import config_hash

    return {
        "scenario": {
            "name": scfg.name,
            "config_hash": config_hash(scfg),
            "build_hash": build_hash(scfg),
        },
        "training": {
            "total_steps": steps,
            "wall_s": round(wall, 1),
            "seed": tcfg.seed,
            "workers": tcfg.workers,
            # the run folder relative to the bundle (which lies in it: policy/, best/): no
            # machine's path; the command (--out) names it as a user would
            "run": "..",
            "train_config": asdict(tcfg),
        },
        **provenance(),
    }


@contextlib.contextmanager
def _unchecked_distributions():
    """torch.distributions without argument validation for the block: SB3 builds a Normal per
    minibatch and validating its (finite, positive) parameters costs time in every one; the
    arithmetic, and so the weights, are the same bit for bit."""
    from torch.distributions import Distribution

    saved = Distribution._validate_args
    Distribution.set_default_validate_args(False)
    try:
        yield
    finally:
        Distribution.set_default_validate_args(saved)


@dataclass
class _Run:
    """A training run while it runs: what its steps (set-up, collect and update, evaluate,
    checkpoint, finish) share."""

    path: Path
    tcfg: TrainConfig
    scfg: Any
    meta: dict[str, Any]
    workers: Any
    model: Any
    norm: RunningReturnNorm | None
    progress_log: CsvLog
    eval_log: CsvLog
    bar: Any
    wall_before: float = 0.0
    t0: float = 0.0
    best_score: float = math.inf
    first_beat: float | None = None
    next_ckpt: float = math.inf
    next_eval: float = math.inf
    next_ckpt_wall: float = math.inf
    refs: dict[str, dict[str, float]] = field(default_factory=dict)  # held-out references
    # where the run is: a failure during "update" leaves half-updated weights (no checkpoint)
    phase: str = "set-up"
    # the kind ``model`` trains (the workers' first: cav when it learns), and every other
    # learning kind's (model, reward normalization): one PPO update per kind
    kind: str = "cav"
    others: dict[str, tuple[Any, RunningReturnNorm | None]] = field(default_factory=dict)

    def wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.t0

    def steps(self) -> int:
        return run_steps(self.model, self.others)

    def learners(self) -> dict[str, tuple[Any, RunningReturnNorm | None]]:
        """kind -> (model, reward normalization), the workers' first kind first."""
        return {self.kind: (self.model, self.norm), **self.others}

    def extra(self) -> dict[str, Any]:
        return {"wall_s": self.wall(), "best_score": self.best_score,
                "first_beat_wall_s": self.first_beat}  # fmt: skip


class TrainingFailed(RuntimeError):
    """The run stopped on an error; run.json says ``failed`` with the reason."""


# What --resume restores exactly, and what it cannot (recorded in run.json).
RESUME_NOTE = (
    "restored exactly: policy and optimizer state, step count, reward normalization, the "
    "trainer's torch/numpy/python RNGs, logs, best score; not restored: the rollout workers' "
    "environments (episodes in progress and SUMO's state) - resumed workers start fresh "
    "episodes with new seeds (seed + 7919 x resumes), so a resumed run differs from an "
    "uninterrupted one after the resume point"
)


def _run_meta(tcfg: TrainConfig | None, run: Path, resume: bool):
    """The run's metadata (new, or the resumed run's with a ``resumes`` entry), its training
    config and the checkpoint state to restore (None for a new run)."""
    run_json = run / "run.json"
    if resume:
        if not run_json.exists():
            raise CheckpointError(f"{run} is not a training run (no run.json) to resume")
        meta = json.loads(run_json.read_text())
        tcfg = load_train_config_from_dict(meta["train_config"])
        ckpt = latest_checkpoint(run)
        state = load_checkpoint(ckpt)
        meta.setdefault("resumes", []).append(
            {"from_checkpoint": ckpt.name, "at_steps": state.get("steps", state["num_timesteps"]),
             "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": command_line()}
        )  # fmt: skip
        meta["resumed"] = True
        return tcfg, meta, state
    if run_json.exists():
        raise ValueError(f"{run} already holds a run: pass --resume {run} or choose another --out")
    return tcfg, {"train_config": asdict(tcfg), "resumed": False, "command": command_line()}, None


def _write_meta(r: _Run) -> None:
    atomic_write_text(
        r.path / "run.json", json.dumps(r.meta, indent=1, sort_keys=True, default=str) + "\n"
    )


def set_up(tcfg: TrainConfig | None, run: Path, resume: bool, progress: bool) -> _Run:
    """Run folder and run.json, seeds, rollout workers, the SB3 model (from scratch, from
    ``init_policy`` or from the checkpoint), logs and the progress bar."""
    import torch

    tcfg, meta, state = _run_meta(tcfg, run, resume)
    scfg = load_scenario(tcfg.scenario, tcfg.scenario_overrides or None)
    check_sb3_kinds(tcfg, scfg)  # before the run folder is made
    meta.update(scenario_config=scfg.to_dict(), **provenance(), status="running")
    meta.pop("failure", None)
    meta["seeds"] = {
        "torch_numpy_python": tcfg.seed,
        "worker_env_seeds": "seed * 1000 + worker (each env draws its SUMO --seed per episode)",
        "worker_noise_seeds": "[seed, worker]",
    }
    meta["resume_exact"] = False
    meta["resume_note"] = RESUME_NOTE
    run.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        run / "run.json", json.dumps(meta, indent=1, sort_keys=True, default=str) + "\n"
    )

    torch.set_num_threads(tcfg.torch_threads)
    random.seed(tcfg.seed)
    np.random.seed(tcfg.seed)
    torch.manual_seed(tcfg.seed)
    # Workers of a resumed run get fresh seeds (their env state cannot be restored).
    worker_seed = tcfg.seed + 7919 * len(meta.get("resumes", []))
    from marl_ems.rollout_workers import RolloutWorkers

    workers = RolloutWorkers({"scenario": scfg, "frozen": tcfg.frozen}, tcfg.workers, worker_seed,
                             rollout_timeout_s=tcfg.rollout_timeout_s or None)  # fmt: skip
    try:
        # one SB3 PPO per learning kind, each over its own rows of every worker
        learners = {k: _make_learner(tcfg, workers if k == workers.primary else workers.view(k),
                                     k, run, primary=k == workers.primary)
                    for k in workers.kinds}  # fmt: skip
        model, norm = learners.pop(workers.primary)
        if state is None and tcfg.init_policy:
            if workers.primary != "cav":
                raise ValueError("init_policy is a CAV policy; this run trains no CAVs")
            _load_init_policy(model, tcfg, scfg)
        progress_rows: list[dict[str, Any]] = []
        eval_rows: list[dict[str, Any]] = []
        if state is not None:
            _restore(model, norm, state)
            for kind, (m, nrm) in learners.items():
                _restore(m, nrm, state["kinds"][kind])
            _set_rng_states(state["rng"])  # last: as the checkpoint left them
            done = run_steps(model, learners)
            for name, rows in (("progress.csv", progress_rows), ("evals.csv", eval_rows)):
                if (run / name).exists():
                    with open(run / name, newline="") as fh:
                        rows.extend(r for r in csv.DictReader(fh) if int(r["steps"]) <= done)
        for m in [model, *(m for m, _ in learners.values())]:
            m._setup_learn(tcfg.total_steps, None, reset_num_timesteps=False, progress_bar=False)
            m._total_timesteps = tcfg.total_steps
    except BaseException:
        workers.close()
        raise
    from tqdm import tqdm

    bar = tqdm(total=tcfg.total_steps, initial=run_steps(model, learners), unit="step",
               disable=not progress, desc=f"train {scfg.name}", smoothing=0.1)  # fmt: skip
    r = _Run(run, tcfg, scfg, meta, workers, model, norm, CsvLog(run / "progress.csv", progress_rows),
             CsvLog(run / "evals.csv", eval_rows), bar, kind=workers.primary,
             others=learners)  # fmt: skip
    if state is not None:
        r.wall_before = float(state.get("wall_s", 0.0))
        r.best_score = float(state.get("best_score", math.inf))
        r.first_beat = state.get("first_beat_wall_s")
    r.t0 = time.perf_counter()
    n = r.steps()
    r.next_ckpt = (n // tcfg.checkpoint_every + 1) * tcfg.checkpoint_every
    r.next_eval = (n // tcfg.eval_every + 1) * tcfg.eval_every if tcfg.eval_every else math.inf
    r.next_ckpt_wall = r.wall() + (tcfg.checkpoint_every_s or math.inf)
    return r


def _make_learner(tcfg: TrainConfig, env, kind: str, run: Path, primary: bool):
    """A kind's (SB3 PPO, reward normalization); its TensorBoard scalars under tb/ (the
    workers' first kind) or tb/<kind>."""
    from stable_baselines3.common.logger import configure

    model = make_model(tcfg, env, kind)
    tb = run / "tb" if primary else run / "tb" / kind
    model.set_logger(configure(str(tb), ["tensorboard"] if _has_tensorboard() else []))
    norm = RunningReturnNorm(env.num_envs, tcfg.ppo.gamma) if tcfg.ppo.normalize_reward else None
    return model, norm


def _load_init_policy(model, tcfg: TrainConfig, scfg) -> None:
    import torch

    from marl_ems.policy import check_bundle_fits, load_bundle

    params, bundle_meta = load_bundle(tcfg.init_policy)
    check_bundle_fits(bundle_meta, scfg, tcfg.init_policy)
    try:
        model.policy.load_state_dict({k: torch.as_tensor(v) for k, v in params.items()})
    except RuntimeError as e:
        raise ValueError(
            f"init_policy {tcfg.init_policy}: its weights do not fit this policy "
            f"(net_arch {list(tcfg.ppo.net_arch)}): {e}"
        ) from None


def _restore(model, norm: RunningReturnNorm | None, state: dict[str, Any]) -> None:
    model.policy.load_state_dict(state["policy"])
    model.policy.optimizer.load_state_dict(state["optimizer"])
    model.num_timesteps = state["num_timesteps"]
    if norm is not None and state.get("reward_norm"):
        norm.load(state["reward_norm"])


# a Ctrl-C or SIGTERM during an update is delivered when it has finished (marl_ems.interrupts)
_sigint_deferred = deferred_interrupts


def ppo_train(model, update: str = "fast") -> None:
    """One PPO update of ``model`` on its filled rollout buffer (``ppo.update``)."""
    if update == "sb3":
        model.train()
    else:
        from marl_ems.ppo_update import train as fast_train

        fast_train(model)


def collect_and_update(r: _Run) -> None:
    """One PPO iteration: a rollout from the workers, SB3's update (one per learning kind), a
    progress row."""
    model, tcfg = r.model, r.tcfg
    steps_before = r.steps()
    r.phase = "collect"
    episodes, t_collect, timing = collect(model, r.workers, r.norm, masks_inactive(tcfg, r.kind),
                                          r.others)  # fmt: skip
    if tcfg.ppo.overlap_update and r.steps() < tcfg.total_steps:
        # the next rollout runs on the policies this update starts from, during the update
        r.workers.start(all_params(r.workers, model, r.others), model.n_steps)
    r.phase = "update"
    t_train = time.perf_counter()
    for kind, (m, _) in r.learners().items():
        m._update_current_progress_remaining(r.steps(), tcfg.total_steps)
        with _unchecked_distributions(), _sigint_deferred():
            ppo_train(m, tcfg.ppo.update)
        bad = non_finite_tensors(m.policy.state_dict())
        if bad:
            which = "the policy's" if not r.others else f"the {kind} policy's"
            raise TrainingFailed(
                f"{which} weights became non-finite in the update at {r.steps()} steps "
                f"({', '.join(bad[:3])}); nothing of this update is saved"
            )
    t_train = time.perf_counter() - t_train
    r.phase = "logging"
    n_new = r.steps() - steps_before
    row = {
        "steps": r.steps(),
        "wall_s": round(r.wall(), 2),
        "steps_per_s": round(n_new / (t_collect + t_train), 1),
        "collect_s": round(t_collect, 3),
        "update_s": round(t_train, 3),
        # a worker's rollout (mean over workers) and, of it, SUMO's steps and resets
        "worker_s": round(timing["worker_s"], 4),
        "worker_sumo_s": round(timing["sumo_s"], 4),
        "worker_reset_s": round(timing["reset_s"], 4),
        "episodes": len(episodes),
        "ep_reward": _nanmean([e["r"] for e in episodes]),
        **{f"ep_reward_{k}": _nanmean([e[f"r_{k}"] for e in episodes]) for k in r.others},
        "ep_length": _nanmean([e["l"] for e in episodes]),
        "T_ev": _nanmean([e["T_ev"] for e in episodes]),
        "T_cav": _nanmean([e["T_cav"] for e in episodes]),
        "q": _nanmean([e["q"] for e in episodes]),
        "collisions": int(sum(e["collisions"] for e in episodes)),
        "reward_scale": r.norm.scale() if r.norm is not None else 1.0,
    }
    r.progress_log.add(row)
    for k in ("ep_reward", "T_ev", "T_cav", "q", "collisions", "steps_per_s",
              *(f"ep_reward_{k}" for k in r.others)):  # fmt: skip
        if not (isinstance(row[k], float) and math.isnan(row[k])):
            model.logger.record(f"marl_ems/{k}", row[k])
    for m, _ in r.learners().values():
        m.logger.dump(r.steps())
    r.bar.update(n_new)
    r.bar.set_postfix(steps_s=f"{row['steps_per_s']:.0f}", T_cav=f"{row['T_cav']:.1f}",
                      T_ev=f"{row['T_ev']:.1f}")  # fmt: skip


def evaluate_held_out(r: _Run, on_eval: Callable[[dict[str, Any]], None] | None) -> None:
    """The held-out settings against the shockwave controller; a better score exports best/."""
    r.phase = "evaluate"
    r.next_eval += r.tcfg.eval_every
    rl = _evaluate_now(r)

    def export_best(facts: dict[str, Any]) -> None:
        export_policies(r, r.path / "best", facts)

    score_evaluation(r, r.steps(), rl, export_best, on_eval)


def score_evaluation(
    r: Any,
    steps: int,
    rl: dict[str, float],
    export_best: Callable[[dict[str, Any]], None],
    on_eval: Callable[[dict[str, Any]], None] | None,
) -> None:
    """What a held-out evaluation's means ``rl`` do to a run of either backend (``r``: its
    tcfg, refs, meta, eval_log, best_score, first_beat and wall()): the selection's verdict
    and score, best/ exported (``export_best(facts)``) when the score improves, a row of
    evals.csv, and ``on_eval`` told."""
    beat = selection_beats(r.tcfg, rl, r.refs)
    if beat and r.first_beat is None:
        r.first_beat = r.wall()
    score = selection_score(r.tcfg, rl, r.refs)
    if score < r.best_score:
        r.best_score = score
        export_best({"command": r.meta["command"], "first_beats_shockwave_wall_s": r.first_beat,
                     "selected_by": f"held-out score {score:.2f} at {steps} steps"})  # fmt: skip
    eval_row = {
        "steps": steps, "wall_s": round(r.wall(), 1),
        **{f"rl_{k}": v for k, v in rl.items()},
        **{f"{c}_{k}": v for c, means in r.refs.items() for k, v in means.items()},
        "beats_shockwave": beat, "score": score,
    }  # fmt: skip
    r.eval_log.add(eval_row)
    if on_eval is not None:
        on_eval({**eval_row, "best_score": r.best_score})


def checkpoint(r: _Run) -> None:
    """A checkpoint every ``checkpoint_every`` steps and every ``checkpoint_every_s`` seconds."""
    r.phase = "checkpoint"
    while r.next_ckpt <= r.steps():  # a wall-time checkpoint keeps the step grid
        r.next_ckpt += r.tcfg.checkpoint_every
    r.next_ckpt_wall = r.wall() + (r.tcfg.checkpoint_every_s or math.inf)
    save_checkpoint(r.path, r.model, r.norm, r.extra(), r.tcfg.keep_checkpoints, r.others)


def finish(r: _Run, status: str, reason: str = "") -> Path | None:
    """Close the run: a last checkpoint (unless the weights may be half-updated), policy/ only
    for a complete run, run.json's status (with the reason of a failure), then the workers
    stopped. run.json is written before the workers are closed: a Ray Tune trial's process may
    be torn down soon after the trial is told to stop."""
    r.bar.close()
    bundle = None
    try:
        # a failure inside the update may leave half-updated weights; a Ctrl-C cannot (it is
        # deferred to the update's end, _sigint_deferred)
        consistent = not (status == "failed" and r.phase == "update")
        have = (r.path / "checkpoints" / f"ckpt_{r.steps():012d}.pt").exists()
        if consistent and not have:
            save_checkpoint(r.path, r.model, r.norm, r.extra(), r.tcfg.keep_checkpoints,
                            r.others)  # fmt: skip
        if status == "complete":
            bundle = export_policies(r, r.path / "policy",
                                     {"command": r.meta["command"], "first_beats_shockwave_wall_s": r.first_beat})  # fmt: skip
    finally:
        r.meta.update(status=status, steps=r.steps(), wall_s=round(r.wall(), 1),
                      first_beats_shockwave_wall_s=r.first_beat)  # fmt: skip
        if reason:
            r.meta["failure"] = {
                "reason": reason,
                "phase": r.phase,
                "at_steps": r.steps(),
            }
        _write_meta(r)
        r.workers.close()
    return bundle


def train(
    tcfg: TrainConfig | None,
    out: str | os.PathLike,
    resume: bool = False,
    progress: bool = True,
    on_eval: Callable[[dict[str, Any]], None] | None = None,
) -> Path:
    """Train (or resume) into run folder ``out``; returns the final bundle's folder.
    ``on_eval`` receives every held-out evaluation's row (as written to evals.csv, with
    ``best_score``), e.g. to report it to Ray Tune.

    Ctrl-C saves a checkpoint (status ``interrupted``, KeyboardInterrupt re-raised); an error
    (a worker died, non-finite weights, ...) ends the run ``failed`` with the reason in run.json
    and raises TrainingFailed; neither exports ``policy/``. ``--resume`` continues both. A
    complete run is not resumed: its policy folder is returned unchanged."""
    run = Path(out)
    if resume and (run / "run.json").exists():
        meta = json.loads((run / "run.json").read_text())
        if meta.get("status") == "complete" and any(run.glob("policy*/SHA256SUMS")):
            raise RunComplete(run)
    try:
        r = set_up(tcfg, run, resume, progress)
    except KeyboardInterrupt:
        mark_interrupted_in_set_up(run)
        raise
    sb3 = Backend(lambda r: r.steps(), collect_and_update, evaluate_held_out,
                  checkpoint, finish)  # fmt: skip
    return drive(r, sb3, on_eval)


def set_total_steps(run: str | os.PathLike, total_steps: int) -> None:
    """``train --resume RUN --total-steps N``: the run's budget becomes N steps before it is
    resumed (a complete run too: it goes on from its last checkpoint, and its bundles are
    exported again at N), as SB3's ``reset_num_timesteps=False`` continues a model. run.json
    records it (``train_config.total_steps``, and the change in ``total_steps_changes``). N
    must exceed the steps the run has trained (its last checkpoint's); the PPO settings are
    not changed (their rates are constants, not schedules over the budget)."""
    run = Path(run)
    path = run / "run.json"
    if not path.exists():
        raise CheckpointError(f"{run} is not a training run (no run.json) to resume")
    meta = json.loads(path.read_text())
    old = int(meta["train_config"]["total_steps"])
    done = int(meta.get("steps") or 0)
    for ckpt in (run / "checkpoints").glob("ckpt_*.pt"):  # SB3's: the steps in the name
        with contextlib.suppress(ValueError):
            done = max(done, int(ckpt.stem.split("_")[1]))
    if total_steps == old:
        return  # a resume as asked, the budget unchanged
    if total_steps <= done:
        raise ValueError(f"{run} has trained {done:,} steps (of {old:,}): --total-steps "
                         f"{total_steps} does not extend it; give more than {done}")  # fmt: skip
    meta["train_config"]["total_steps"] = total_steps
    meta.setdefault("total_steps_changes", []).append(
        {"from": old, "to": total_steps, "at_steps": done, "status_before": meta.get("status"),
         "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": command_line()}
    )  # fmt: skip
    if meta.get("status") == "complete":
        meta["status"] = "extended"  # resumed, no longer complete at its new budget
    atomic_write_text(path, json.dumps(meta, indent=1, sort_keys=True, default=str) + "\n")


def mark_interrupted_in_set_up(run: Path) -> None:
    """Ctrl-C (or SIGTERM) before the first iteration: a run.json set-up wrote says so
    instead of ``running`` (``--resume`` starts a new run over, a resumed one from its
    checkpoint)."""
    path = run / "run.json"
    with contextlib.suppress(OSError, ValueError):
        meta = json.loads(path.read_text())
        if meta.get("status") != "running":
            return
        meta.update(status="interrupted", steps=meta.get("steps", 0))
        meta["failure"] = {"reason": "interrupted during set-up", "phase": "set-up"}
        atomic_write_text(path, json.dumps(meta, indent=1, sort_keys=True, default=str) + "\n")


@dataclass(frozen=True)
class Backend:
    """A training backend's steps, as drive() runs them."""

    steps: Callable[[Any], int]  # the run's step count so far
    iterate: Callable[[Any], None]  # one rollout (or RLlib iteration) and its update
    evaluate: Callable[[Any, Callable[[dict[str, Any]], None] | None], None]
    checkpoint: Callable[[Any], None]
    finish: Callable[..., Path | None]  # (run, status, reason="") -> the bundle of a complete run
    run_error: Callable[[BaseException], bool] = lambda e: False  # a failure, not a bug


def drive(r: Any, b: Backend, on_eval: Callable[[dict[str, Any]], None] | None) -> Path:
    """A run of either backend from its set-up to its end: references, then iterate, evaluate
    and checkpoint on their schedules until total_steps; every way out ends in ``finish`` with
    its status (interrupted, stopped by Ray Tune, failed with the reason, complete)."""
    run = r.path
    try:
        r.phase = "evaluate"
        if r.tcfg.eval_every:
            r.refs = _references(r.scfg, r.tcfg, run)
        while b.steps(r) < r.tcfg.total_steps:
            b.iterate(r)
            n = b.steps(r)
            if n >= r.next_eval or (r.tcfg.eval_every and n >= r.tcfg.total_steps):
                b.evaluate(r, on_eval)
            if n >= r.next_ckpt or r.wall() >= r.next_ckpt_wall:
                b.checkpoint(r)
    except KeyboardInterrupt:
        b.finish(r, "interrupted")
        raise
    except SystemExit:
        # Ray Tune ends a trial (ASHA's stop, or its step budget reached) by sys.exit(0) in
        # tune.report: the run stopped as asked; complete if it got to total_steps
        done = b.steps(r) >= r.tcfg.total_steps and r.phase == "evaluate"
        b.finish(r, "complete" if done else "stopped")
        raise
    except BaseException as e:
        reason = f"{type(e).__name__}: {e}"
        b.finish(r, "failed", reason)
        if not _is_user_error(e) and not b.run_error(e):
            raise  # a bug keeps its traceback (run.json says failed all the same)
        raise TrainingFailed(
            f"training {run} failed at {b.steps(r)} steps ({r.phase}): {reason}; "
            f"run.json says so; continue with marl-ems train --resume {run}"
        ) from e
    bundle = b.finish(r, "complete")
    assert bundle is not None
    return bundle


def _is_user_error(e: BaseException) -> bool:
    """An error with a cause a user can act on (a worker that died, bad input, a file): the
    project's own exception classes, ValueError and OSError; anything else is a bug."""
    return isinstance(e, ValueError | OSError) or any(
        c.__module__.split(".")[0] == "marl_ems" for c in type(e).__mro__
    )


class RunComplete(Exception):
    """``--resume`` of a run that is already complete: nothing to do, nothing changed."""

    def __init__(self, run: Path):
        super().__init__(f"{run} is complete (run.json status 'complete'); nothing to resume")
        self.run = run


def non_finite_tensors(tensors: dict[str, Any]) -> list[str]:
    """Names of the tensors (torch or numpy; nested dicts, e.g. an optimizer state) and the
    floats (a reward normalization's running mean, variance, count, returns) holding a NaN or
    an infinity."""
    import torch

    bad: list[str] = []

    def walk(obj: Any, name: str) -> None:
        if isinstance(obj, torch.Tensor):
            if obj.is_floating_point() and not bool(torch.isfinite(obj).all()):
                bad.append(name)
        elif isinstance(obj, np.ndarray):
            if obj.dtype.kind == "f" and not np.isfinite(obj).all():
                bad.append(name)
        elif isinstance(obj, float):
            if not np.isfinite(obj):
                bad.append(name)
        elif isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, f"{name}.{k}" if name else str(k))
        elif isinstance(obj, list | tuple):
            for i, v in enumerate(obj):
                walk(v, f"{name}[{i}]")

    walk(tensors, "")
    return bad


def load_train_config_from_dict(d: dict[str, Any]) -> TrainConfig:
    from marl_ems.config import dataclass_from_dict

    return dataclass_from_dict(TrainConfig, d, "run.json train_config")


def _has_tensorboard() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


def kind_folder(folder: Path, kind: str) -> Path:
    """Where a kind's bundle goes: ``folder`` for the CAVs', ``folder_<kind>`` for another's
    (both backends)."""
    return folder if kind == "cav" else folder.with_name(f"{folder.name}_{kind}")


def export_policies(r: _Run, folder: Path, facts: dict[str, Any] | None = None) -> Path:
    """Each learning kind's policy as a bundle (kind_folder); returns the CAVs' (else the
    first one's)."""
    from marl_ems.frozen import bundle_layout
    from marl_ems.policy import export_bundle

    meta = _bundle_meta(r.tcfg, r.scfg, r.steps(), r.wall(), r.path)
    meta["training"].update(facts or {})
    out: list[Path] = []
    for kind, (m, _) in r.learners().items():
        observation, action = bundle_layout(r.scfg, kind)
        kind_meta = meta if not r.others and kind == "cav" else {**meta, "kind": kind,
                                                                  "policy_id": kind}  # fmt: skip
        out.append(export_bundle(m.policy.state_dict(), kind_folder(folder, kind), kind_meta,
                                 r.scfg, observation=observation, action=action))  # fmt: skip
    return out[0]


def _references(scfg, tcfg: TrainConfig, run: Path) -> dict[str, dict[str, float]]:
    """The held-out means the selection compares with: shockwave (and idle for ``penetration``),
    with their own continuous action where the CAVs train with agents.action hold_go (the same
    settings, seeds and traffic)."""
    from marl_ems.evaluate import evaluate

    if scfg.agents.action != "accel":
        scfg = replace(scfg, agents=replace(scfg.agents, action="accel"))
    if scfg.signals.agents:
        # the CAV reference under the plan (key shockwave) and under preemption (preempt);
        # a frozen signal kind: under its controller
        plan = tcfg.frozen.get("tls", "fixed")
        signals = [plan] if tcfg.selection != "signals" else sorted({plan, "fixed", "preempt"})
        path = evaluate(scfg, ["shockwave"], grid=tcfg.eval_grid, seeds=tcfg.eval_seeds,
                        workers=tcfg.eval_workers, out=run / "evals" / "references",
                        progress=False, signal_controllers=signals)  # fmt: skip
        refs = {sc: _held_out_means(path, "shockwave", sc) for sc in signals}
        return {"shockwave": refs[plan], **{k: v for k, v in refs.items() if k != plan}}
    names = ["shockwave"] if tcfg.selection == "paper" else ["shockwave", "idle"]
    folder = "shockwave" if tcfg.selection == "paper" else "references"
    path = evaluate(scfg, names, grid=tcfg.eval_grid, seeds=tcfg.eval_seeds,
                    workers=tcfg.eval_workers, out=run / "evals" / folder, progress=False)  # fmt: skip
    return {c: _held_out_means(path, c) for c in names}


def held_out_pair(tcfg: TrainConfig, scfg, bundles: dict[str, str]) -> tuple[str, list[str] | None]:
    """(controller, signal controllers) of a held-out evaluation: each kind's bundle being
    trained (``bundles``: kind -> rl:PATH), else its frozen controller, else idle CAVs and the
    signals' plan."""
    cav = bundles.get("cav") or tcfg.frozen.get("cav", "idle")
    if not scfg.signals.agents:
        return cav, None
    return cav, [bundles.get("tls") or tcfg.frozen.get("tls", "fixed")]


def _evaluate_now(r: _Run) -> dict[str, float]:
    from marl_ems.evaluate import evaluate

    folder = r.path / "evals" / "current_policy"
    export_policies(r, folder)
    bundles = {k: f"rl:{kind_folder(folder, k)}" for k in r.learners()}
    name, signals = held_out_pair(r.tcfg, r.scfg, bundles)
    out = r.path / "evals" / f"step_{r.steps():012d}"
    path = evaluate(r.scfg, [name], grid=r.tcfg.eval_grid, seeds=r.tcfg.eval_seeds,
                    workers=r.tcfg.eval_workers, out=out, progress=False,
                    signal_controllers=signals)  # fmt: skip
    return _held_out_means(path, name)

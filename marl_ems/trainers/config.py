"""The training config: ``TrainConfig`` with its PPO section (both backends) and its RLlib
section (``--backend rllib`` only), loaded from YAML (``train/configs/*.yaml``) or from a
run's run.json, unknown keys and bad values refused with the key and the file named.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from marl_ems.config import _meta, dataclass_from_yaml, load_scenario


@dataclass(frozen=True)
class PPOConfig:
    """PPO settings (both backends; the RLlib one translates them key by key)."""

    n_steps: int = field(default=512, metadata=_meta("steps", 8, 100000))  # per CAV row per rollout
    batch_size: int = field(
        default=512, metadata=_meta("samples", 8, 1000000, meaning="PPO minibatch size")
    )
    n_epochs: int = field(
        default=5, metadata=_meta("", 1, 100, meaning="PPO epochs over each rollout")
    )
    learning_rate: float = field(
        default=1e-3, metadata=_meta("", 0.0, 1.0, lo_open=True, meaning="Adam learning rate")
    )  # paper
    gamma: float = field(
        default=0.999, metadata=_meta("", 0.0, 1.0, meaning="discount factor")
    )  # paper
    gae_lambda: float = field(default=0.95, metadata=_meta("", 0.0, 1.0, meaning="GAE lambda"))
    clip_range: float = field(
        default=0.2,
        metadata=_meta(
            "", 0.0, 1.0, lo_open=True, meaning="PPO clipping range of the probability ratio"
        ),
    )
    ent_coef: float = field(
        default=0.0, metadata=_meta("", 0.0, 1.0, meaning="entropy bonus coefficient")
    )
    # SB3's KL limit: an update stops its epochs once the approximate KL to the rollout's
    # policy exceeds 1.5 x this (0: no limit). Flow's RLlib PPO used an adaptive KL penalty
    # with target 0.02 instead, which SB3 does not have.
    target_kl: float = field(default=0.0, metadata=_meta("", 0.0, 10.0))
    vf_coef: float = field(
        default=0.5, metadata=_meta("", 0.0, 10.0, meaning="value-loss coefficient")
    )
    max_grad_norm: float = field(
        default=0.5, metadata=_meta("", 0.0, 100.0, lo_open=True, meaning="gradient-norm clipping")
    )
    log_std_init: float = field(
        default=0.0,
        metadata=_meta(
            "", -5.0, 2.0, meaning="initial log standard deviation of the Gaussian policy"
        ),
    )
    # The CAV policy's initial action mean (the bias of SB3's action layer, whose weights start
    # near 0): 0, SB3's, starts near "keep the speed"; -1 starts every CAV braking, in the
    # hold basin, from where PPO shortens the holds (a labelled variant, not the paper's).
    init_action_mean: float = field(default=0.0, metadata=_meta("", -1.0, 1.0))
    # agents.action hold_go (a Discrete(2) CAV action): the initial logit of hold over go (the
    # action layer's bias; 0: even odds, 2: hold 88 % of the steps), the start in the hold
    # basin that init_action_mean -1 gives a continuous CAV.
    init_hold_logit: float = field(default=0.0, metadata=_meta("", -10.0, 10.0))
    net_arch: tuple[int, ...] = field(
        default=(32, 32, 32),
        metadata=_meta("", meaning="hidden layer sizes of the policy and value MLPs"),
    )  # paper: MLP 3 x 32
    normalize_reward: bool = field(
        default=True, metadata=_meta("")
    )  # scale rewards by a running std of the discounted return
    # Several CAVs: samples of a slot without a vehicle in it (not yet taken, or its CAV has
    # left) carry zero observations and no decision. With mask_inactive their advantages are
    # set to 0 (normalized over the active samples only), so they add nothing to the policy
    # gradient; they still train the value function, whose V(zero observation) is the
    # bootstrap where a CAV leaves. Off: every sample counts (how the shipped 1x1/1x2 ran).
    mask_inactive: bool = field(default=False, metadata=_meta(""))
    # Overlap SB3's update with the next collection: while the update turns rollout k into
    # the next policy, the workers already collect rollout k + 1 with the policy being
    # updated, so every rollout after the first is one update old when it is trained on
    # (PPO's ratio and clipping are then taken against the policy that acted). Keeps both
    # cores busy during the update, but changes the algorithm and learned worse on paper_1x2
    # (docs/lab-notes/speed.md), so off by default (the shipped policies ran without it).
    overlap_update: bool = field(default=False, metadata=_meta(""))
    # The PPO update (SB3 backend): "fast", marl_ems.trainers.ppo_update (SB3's PPO.train arithmetic,
    # minibatch order and records, bit for bit the same weights, without SB3's per-minibatch
    # overhead), or "sb3", SB3's own PPO.train (the reference the tests compare it with).
    update: Literal["fast", "sb3"] = field(default="fast", metadata=_meta(""))


@dataclass(frozen=True)
class RllibConfig:
    """What only ``marl-ems train --backend rllib`` reads (RLlib PPO, new API stack). The PPO
    settings come from ``ppo:`` (translated key by key: marl_ems.trainers.rllib.ppo_settings)."""

    # Ray actors, one SUMO each, that sample; 0: sampling in the driver process
    num_env_runners: int = field(default=1, metadata=_meta("", 0, 256))
    # sub-envs per env runner: libsumo runs one simulation per process, so more than 1 needs
    # env_backend traci (slower per step, marl-ems bench)
    envs_per_env_runner: int = field(default=1, metadata=_meta("", 1, 64))
    env_backend: Literal["libsumo", "traci"] = field(
        default="libsumo",
        metadata=_meta(
            "", meaning="the env runners' SUMO binding (traci allows several envs a process)"
        ),
    )
    # agent-name prefix -> policy: every agent whose name starts with the prefix is served by
    # that policy (one shared policy per agent kind)
    policy_mapping: dict[str, str] = field(
        default_factory=lambda: {"cav_": "cav", "tls_": "tls"}, metadata=_meta("")
    )
    # RLlib clips the value loss at this (0: no clipping, as stable-baselines3's default)
    vf_clip_param: float = field(default=0.0, metadata=_meta("", 0.0, 10**9))
    # RLlib's KL penalty (adaptive coefficient towards kl_target); off as in SB3's PPO
    use_kl_loss: bool = field(default=False, metadata=_meta(""))
    kl_coeff: float = field(
        default=0.2,
        metadata=_meta(
            "", 0.0, 100.0, meaning="the KL penalty's initial coefficient (with use_kl_loss)"
        ),
    )
    kl_target: float = field(
        default=0.01,
        metadata=_meta(
            "",
            0.0,
            10.0,
            lo_open=True,
            meaning="the KL the adaptive coefficient aims at (with use_kl_loss)",
        ),
    )


@dataclass(frozen=True)
class TrainConfig:
    scenario: str = field(
        default="paper_1x2",
        metadata=_meta("", meaning="the scenario (name or YAML path) trained on"),
    )
    # Scenario overrides for training, e.g. start.x_a / start.d ranges sampled per episode.
    scenario_overrides: dict[str, Any] = field(default_factory=dict, metadata=_meta(""))
    # agent steps of every learning kind (CAV rows; with signal agents, theirs too)
    total_steps: int = field(default=200_000, metadata=_meta("steps", 1, 10**10))
    workers: int = field(
        default=2, metadata=_meta("", 1, 256, meaning="rollout workers")
    )  # processes, one SUMO each
    seed: int = field(
        default=0,
        metadata=_meta("", 0, 2**31 - 1, meaning="one seed for torch, numpy and the worker envs"),
    )
    torch_threads: int = field(
        default=1, metadata=_meta("", 1, 64, meaning="torch threads of the update")
    )
    checkpoint_every: int = field(
        default=50_000,
        metadata=_meta("steps", 1, 10**10, meaning="a checkpoint every this many steps"),
    )
    # also a checkpoint after this many seconds of training (0: by steps only), so a run
    # killed before its first step-checkpoint loses at most this much
    checkpoint_every_s: float = field(default=300.0, metadata=_meta("s", 0.0, 10**7))
    # a rollout worker silent this long after a rollout's start is killed with all workers
    # (the run fails, naming it); 0: wait for ever
    rollout_timeout_s: float = field(default=300.0, metadata=_meta("s", 0.0, 10**7))
    keep_checkpoints: int = field(
        default=2, metadata=_meta("", 1, 100, meaning="how many checkpoints are kept")
    )
    eval_every: int = field(
        default=50_000,
        metadata=_meta("steps", 0, 10**10, meaning="held-out evaluation every this many steps"),
    )  # 0: no periodic eval
    eval_seeds: int = field(
        default=2, metadata=_meta("", 1, 100, meaning="seeds of each held-out evaluation")
    )
    # the settings of the held-out evaluations that pick best/ (an evaluate --grid: held_out,
    # default, 'x_a,d;...', items may be held_out or default: 'held_out;1,61')
    eval_grid: str = field(default="held_out", metadata=_meta(""))
    eval_workers: int = field(
        default=2, metadata=_meta("", 1, 64, meaning="processes of each held-out evaluation")
    )
    ppo: PPOConfig = field(default_factory=PPOConfig)
    # A policy bundle whose weights start the training (same architecture), e.g. a single-CAV
    # policy to start a several-CAV run from; "" starts from scratch. Not used on --resume.
    init_policy: str = field(default="", metadata=_meta(""))
    # Held-out selection (best/, evals.csv's beats_shockwave, marl-ems tune): the EMS vehicle's
    # mean travel time may exceed the shockwave controller's by this fraction before it counts.
    selection_ems_tolerance: float = field(default=0.02, metadata=_meta("", 0.0, 1.0))
    # paper: EMS kept (within the tolerance of shockwave), then CAV travel time; penetration
    # (several CAVs): EMS travel time, humans' travel time no worse than under shockwave
    # signals (signal agents learning): EMS travel time, cross-street delay no worse than
    # under deployed preemption (references: shockwave CAVs with the plan and with preempt)
    selection: Literal["paper", "penetration", "signals"] = field(
        default="paper", metadata=_meta("")
    )
    # selection "paper" as the claim reads it, lexicographic: any evaluation whose EMS time is
    # within selection_ems_tolerance of shockwave's (no collision) ranks above every one that is
    # not, and among them the least CAV time wins. Off: EMS time beyond the tolerance costs
    # 10 s of CAV time per s (eval_score), which can rank an idle-like policy first.
    selection_strict: bool = field(default=False, metadata=_meta(""))
    rllib: RllibConfig = field(default_factory=RllibConfig)
    # Agent kinds held fixed, each driven by a controller (marl_ems.trainers.frozen), e.g.
    # {tls: preempt} trains the CAVs under signal preemption; the other kinds learn.
    frozen: dict[str, str] = field(default_factory=dict, metadata=_meta(""))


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
    if path is None:
        from marl_ems.config import dataclass_from_dict, merge_dotted

        cfg = dataclass_from_dict(
            TrainConfig, merge_dotted({}, overrides), "<defaults and overrides>"
        )
    else:
        cfg = dataclass_from_yaml(TrainConfig, path, overrides)
    if scenario_keys:
        cfg = replace(cfg, scenario_overrides={**cfg.scenario_overrides, **scenario_keys})
    return _checked(cfg)


def _checked(cfg: TrainConfig) -> TrainConfig:
    """The config, once its scenario (with its overrides) loads, its own agent kinds are
    registered, ``frozen`` names known kinds and controllers and ``eval_grid`` fits: fail
    now, not in a worker."""
    from marl_ems.agents import load_scenario_kinds
    from marl_ems.config import ConfigError
    from marl_ems.episodes import parse_grid
    from marl_ems.trainers.frozen import check_frozen

    scfg = load_scenario(cfg.scenario, cfg.scenario_overrides or None)
    load_scenario_kinds(scfg)
    check_frozen(cfg.frozen)
    hold_go = scfg.agents.action == "hold_go"
    if hold_go and cfg.ppo.init_action_mean:
        raise ConfigError("ppo.init_action_mean sets a continuous CAV action's mean; with "
                          "agents.action hold_go use ppo.init_hold_logit")  # fmt: skip
    if not hold_go and cfg.ppo.init_hold_logit:
        raise ConfigError("ppo.init_hold_logit is for agents.action hold_go; a continuous CAV "
                          "action starts from ppo.init_action_mean")  # fmt: skip
    try:
        parse_grid(scfg, cfg.eval_grid)
    except (ValueError, ConfigError) as e:
        raise ConfigError(f"eval_grid: {e}") from None
    return cfg


def default_train_config_path(scenario: str) -> Path | None:
    from marl_ems.resources import train_dir

    p = train_dir() / "configs" / f"{scenario}.yaml"
    return p if p.exists() else None


def load_train_config_from_dict(d: dict[str, Any]) -> TrainConfig:
    from marl_ems.config import dataclass_from_dict

    return dataclass_from_dict(TrainConfig, d, "run.json train_config")

"""``marl-ems train --backend rllib``: RLlib PPO (new API stack) with one policy per agent kind.

The same training YAML as the SB3 path (``ppo:`` translated key by key, ``rllib:`` for what only
RLlib has), the same run folder (run.json, progress.csv, evals.csv, best/, policy/) and the same
bundles: the RLModule has stable-baselines3's MlpPolicy layout (separate tanh MLPs for policy
and value, a linear head each, a state-independent log-std), so its weights export under SB3's
names and ``rl:RUN/policy`` evaluates exactly like an SB3-trained policy.

* Agents map to policies by name prefix (``rllib.policy_mapping``: every ``cav_*`` -> ``cav``,
  every ``tls_*`` -> ``tls``); ``policy/`` is the ``cav`` policy's bundle, ``policy_<id>/`` any
  other's.
* Env runners are Ray actors with one SUMO each (libsumo runs one simulation per process: more
  than one sub-env per runner is refused unless ``rllib.env_backend: traci``). The env runner
  with index i resets its first episode with seed ``seed + i`` (RLlib's rule); later episodes
  draw their SUMO seeds from the env's own seeded RNG, as in the SB3 path.
* ``ppo.normalize_reward``: each env runner divides its rewards by the running std of the
  discounted return (the SB3 path's scaling, kept per env runner, not saved in checkpoints).
* Checkpoints are RLlib's (``Algorithm.save_to_path``), written to a temp folder and renamed,
  with a SHA256SUMS over their files checked before ``--resume`` restores one. They are
  pickles (RLlib's format): resume only runs of your own; share the bundles.
* Ctrl-C during an iteration is deferred to its end (then a checkpoint, status ``interrupted``).

Ray is imported only here (and in marl_ems.trainers.tune / marl_ems.evaluate_ray).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.agents import kind_folder
from marl_ems.config import ConfigError, ScenarioConfig, load_scenario
from marl_ems.interrupts import deferred_interrupts
from marl_ems.results import atomic_write_text, file_sha256, read_sums, sums_text, umask_mode
from marl_ems.trainers.config import TrainConfig
from marl_ems.trainers.run import (
    RESUME_NOTE,
    CheckpointError,
    CsvLog,
    RunState,
    TrainingFailed,
    bundle_meta,
    drive,
    has_tensorboard,
    kept_logs,
    mark_interrupted_in_set_up,
    non_finite_tensors,
    refuse_complete,
    start_meta,
    write_run_json,
)
from marl_ems.versions import provenance

CKPT_STATE = "marl_ems_state.json"  # the project's part of an RLlib checkpoint
# The string hash seed of a run's processes: RLlib iterates sets of module ids, so with several
# policies the weights of one seed depend on it (marl-ems train re-executes itself with it; the
# env runners get it through Ray's runtime env).
HASH_SEED = "0"

# SB3 MlpPolicy names of the RLModule's parameters (the bundle's layout)
_SB3_NAMES = (
    ("encoder.actor_encoder.net.mlp.", "mlp_extractor.policy_net."),
    ("encoder.critic_encoder.net.mlp.", "mlp_extractor.value_net."),
    ("pi.net.mlp.0.", "action_net."),
    ("vf.net.mlp.0.", "value_net."),
)


# --- the training config, translated ---------------------------------------------------------


def ppo_settings(tcfg: TrainConfig, num_agents: int) -> dict[str, Any]:
    """RLlib PPOConfig.training() keywords from the ``ppo:`` section. The SB3 path's rollout is
    ``n_steps`` per CAV row per worker, so a train batch is n_steps x agents x env runners (in
    agent steps, which RLlib counts here as the SB3 path counts CAV rows). Settings RLlib has no
    equivalent of are refused rather than silently dropped."""
    p, r = tcfg.ppo, tcfg.rllib
    for key, value, default in (
        ("ppo.mask_inactive", p.mask_inactive, False),
        ("ppo.overlap_update", p.overlap_update, False),
        ("ppo.target_kl", p.target_kl, 0.0),
        ("ppo.init_action_mean", p.init_action_mean, 0.0),
        ("ppo.init_hold_logit", p.init_hold_logit, 0.0),
    ):
        if value != default:
            raise ConfigError(
                f"{key}: {value!r} has no RLlib equivalent (--backend rllib); set it to "
                f"{default!r} or train with --backend sb3"
            )
    samplers = max(1, r.num_env_runners) * r.envs_per_env_runner
    batch = p.n_steps * num_agents * samplers
    if p.batch_size > batch:
        raise ConfigError(
            f"ppo.batch_size: {p.batch_size} is more than an iteration's batch, ppo.n_steps x "
            f"agents x env runners = {p.n_steps} x {num_agents} x {samplers} = {batch}"
        )
    return {
        "lr": p.learning_rate,
        "gamma": p.gamma,
        "lambda_": p.gae_lambda,
        "clip_param": p.clip_range,
        "entropy_coeff": p.ent_coef,
        "vf_loss_coeff": p.vf_coef,
        "vf_clip_param": r.vf_clip_param or math.inf,
        "grad_clip": p.max_grad_norm,
        "grad_clip_by": "global_norm",  # SB3's clip_grad_norm_
        "num_epochs": p.n_epochs,
        "minibatch_size": p.batch_size,
        "train_batch_size_per_learner": batch,
        "use_kl_loss": r.use_kl_loss,
        "kl_coeff": r.kl_coeff,
        "kl_target": r.kl_target,
    }


def policy_for(agent: str, mapping: dict[str, str]) -> str:
    """The policy of an agent: the mapping's longest prefix that the name starts with."""
    best = ""
    for prefix in mapping:
        if agent.startswith(prefix) and len(prefix) >= len(best):
            best = prefix
    if not best and "" not in mapping:
        raise ConfigError(
            f"rllib.policy_mapping: agent '{agent}' matches no prefix of {sorted(mapping)}"
        )
    return mapping[best]


def check_rllib_config(tcfg: TrainConfig, agents: list[str]) -> dict[str, str]:
    """{agent: policy id} after checking what RLlib and libsumo allow."""
    r = tcfg.rllib
    if r.envs_per_env_runner > 1 and r.env_backend == "libsumo":
        raise ConfigError(
            f"rllib.envs_per_env_runner: {r.envs_per_env_runner} sub-envs in one env runner "
            "need rllib.env_backend: traci (libsumo runs one simulation per process); or raise "
            "rllib.num_env_runners instead"
        )
    for k, v in r.policy_mapping.items():
        if not isinstance(k, str) or not isinstance(v, str) or not v:
            raise ConfigError(f"rllib.policy_mapping: {k!r}: {v!r} must map a name prefix to a "
                              "policy id (strings)")  # fmt: skip
    return {a: policy_for(a, r.policy_mapping) for a in agents}


# --- the env, as RLlib takes it ------------------------------------------------------------


class _ReturnScale:
    """The SB3 path's reward scaling for one env runner: rewards / running std of the
    discounted return (per agent row, statistics pooled), clipped to +-10."""

    def __init__(self, gamma: float, clip: float = 10.0, eps: float = 1e-8):
        self.gamma, self.clip, self.eps = gamma, clip, eps
        self.count, self.mean, self.m2 = 1e-4, 0.0, 1e-4  # RunningMeanStd's start (var 1)
        self.ret: dict[str, float] = {}

    def new_episode(self) -> None:
        self.ret.clear()

    def __call__(self, rewards: dict[str, float]) -> dict[str, float]:
        for a, r in rewards.items():
            g = self.ret.get(a, 0.0) * self.gamma + r
            self.ret[a] = g
            # one-sample merge into (count, mean, M2), as RunningMeanStd's batch update
            self.count += 1.0
            delta = g - self.mean
            self.mean += delta / self.count
            self.m2 += delta * (g - self.mean)
        std = math.sqrt(self.m2 / self.count + self.eps)
        c = self.clip
        return {a: min(c, max(-c, r / std)) for a, r in rewards.items()}


def _env_class():
    """The MultiAgentEnv class (defined on first use: RLlib is imported only here)."""
    from ray.rllib.env.multi_agent_env import MultiAgentEnv

    class CorridorMultiAgentEnv(MultiAgentEnv):
        """``EmsCorridorEnv`` as an RLlib MultiAgentEnv, without PettingZoo's wrapper: SUMO
        starts at the first reset (RLlib's seeded one), not when the env is built; every CAV
        slot is in every step (inactive slots carry zero observations, as in the SB3 path), a
        signal at its decision steps."""

        def __init__(self, config: dict[str, Any] | None = None):
            super().__init__()
            from marl_ems.trainers.frozen import make_training_env

            config = dict(config or {})
            self.env = make_training_env({"scenario": config["scenario"],
                                          "backend": config.get("backend", "libsumo"),
                                          "frozen": config.get("frozen")})  # fmt: skip
            self.possible_agents = list(self.env.possible_agents)
            self.agents = list(self.possible_agents)
            self.observation_spaces = {a: self.env.observation_space(a) for a in self.agents}
            self.action_spaces = {a: self.env.action_space(a) for a in self.agents}
            gamma = config.get("normalize_gamma")
            self._scale = _ReturnScale(gamma) if gamma is not None else None
            self._raw = 0.0
            self.last_summary: dict[str, Any] | None = None
            self.action_rng: np.random.Generator | None = None

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            if seed is not None or self.action_rng is None:
                # the exploration noise's generator (LeanModuleToEnv), from RLlib's seed
                self.action_rng = np.random.default_rng([0 if seed is None else seed, 7])
            obs, infos = self.env.reset(seed=seed, options=options)
            self.agents = list(self.possible_agents)
            self._raw = 0.0
            if self._scale is not None:
                self._scale.new_episode()
            # every agent observes at the reset (an episode that starts with none to act made
            # RLlib's sampler stall for its 60 s timeout when only signals learn)
            return obs, infos

        @staticmethod
        def _deciding(obs: dict[str, Any], infos: dict[str, Any]):
            """Only agents whose action the env reads next step observe (and so act): a
            signal between its decision steps (infos ``decides`` false) does not, and RLlib
            adds its rewards up until it next does. Samples of actions the env would ignore
            would only add noise to the signal policy's gradient."""
            skip = [a for a, i in infos.items() if i.get("decides") is False]
            if not skip:
                return obs, infos
            return ({a: o for a, o in obs.items() if a not in skip},
                    {a: i for a, i in infos.items() if a not in skip})  # fmt: skip

        def step(self, actions: dict[str, Any]):
            obs, rew, term, trunc, infos = self.env.step(actions)
            self._raw += sum(rew.values())
            if self._scale is not None:
                rew = self._scale(rew)
            done = not self.env.agents
            term = dict(term)
            trunc = dict(trunc)
            term["__all__"] = done and any(term.values())
            trunc["__all__"] = done and not term["__all__"]
            if done:
                first = self.possible_agents[0]
                self.last_summary = {
                    "r": self._raw / len(self.possible_agents),
                    **infos[first].get("episode_summary", {}),
                }
                return obs, rew, term, trunc, infos  # every agent's last observation
            obs, infos = self._deciding(obs, infos)
            return obs, rew, term, trunc, infos

        def close(self) -> None:
            self.env.close()

    return CorridorMultiAgentEnv


def _callbacks_class():
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class CorridorMetrics(RLlibCallback):
        """Episode facts (the project's progress columns) into RLlib's metrics, per iteration."""

        def on_episode_end(self, *, episode, env_runner=None, metrics_logger=None, env=None,
                           env_index=0, rl_module=None, **kwargs) -> None:  # fmt: skip
            if metrics_logger is None or env is None:
                return
            summary = env.envs[env_index].unwrapped.last_summary or {}
            for key in ("r", "T_ev", "T_cav", "q", "collisions"):
                v = summary.get(key)
                if isinstance(v, int | float) and not (isinstance(v, float) and math.isnan(v)):
                    metrics_logger.log_value(("marl_ems", key), float(v), reduce="mean",
                                             window=10**6)  # fmt: skip
            metrics_logger.log_value(("marl_ems", "episodes"), 1, reduce="sum")

    return CorridorMetrics


def _module_class():
    """The PPO RLModule with SB3's layout and a lean sampling forward pass."""
    import torch
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import (
        DefaultPPOTorchRLModule,
    )
    from ray.rllib.core.columns import Columns

    from marl_ems.policy import NumpyActorCritic

    class CorridorPPOModule(DefaultPPOTorchRLModule):
        """RLlib's default PPO module (``free_log_std``, separate encoders: SB3's MlpPolicy).
        Its sampling pass (env runners) is the project's numpy forward of the same weights,
        on the numpy batch of the lean connectors: RLlib's generic pass switches the module to
        eval() and back at every step and maps its encoder over a nested dict, which cost more
        than SUMO's step. The numpy copy is refreshed whenever weights are loaded (RLlib syncs
        env runners through set_state); training (forward_train) is RLlib's torch pass."""

        def setup(self) -> None:
            super().setup()
            init = float(self.model_config.get("log_std_init", 0.0))
            if hasattr(self.pi, "log_std"):  # a Gaussian (Box actions); Discrete: logits only
                with torch.no_grad():
                    self.pi.log_std.fill_(init)
            self._np_net: NumpyActorCritic | None = None

        def _numpy_net(self) -> NumpyActorCritic:
            if self._np_net is None:
                state = {k: v.detach().cpu().numpy() for k, v in self.state_dict().items()}
                self._np_net = NumpyActorCritic(sb3_state_dict(state))
                if self._np_net.log_std is not None:
                    clip = float(self.pi.log_std_clip_param_const)
                    self._np_net.log_std = np.clip(self._np_net.log_std, -clip, clip)
            return self._np_net

        def set_state(self, state: Any) -> None:
            super().set_state(state)
            self._np_net = None

        def load_state_dict(self, *args: Any, **kwargs: Any) -> Any:
            self._np_net = None
            return super().load_state_dict(*args, **kwargs)

        def _lean(self, batch: dict[str, Any]) -> dict[str, Any]:
            obs = batch[Columns.OBS]
            if isinstance(obs, np.ndarray):  # from LeanEnvToModule
                net = self._numpy_net()
                mean = net.mean(obs)  # a Gaussian's mean, or a categorical's logits
                if net.log_std is None:
                    return {Columns.ACTION_DIST_INPUTS: mean}
                log_std = np.broadcast_to(net.log_std, mean.shape)
                return {Columns.ACTION_DIST_INPUTS: np.concatenate([mean, log_std], axis=-1)}
            with torch.no_grad():
                mean = self.pi.net.mlp(self.encoder.actor_encoder.net.mlp(obs))
                if not hasattr(self.pi, "log_std"):
                    return {Columns.ACTION_DIST_INPUTS: mean}
                clip = self.pi.log_std_clip_param_const
                log_std = torch.clamp(self.pi.log_std, -clip, clip).expand_as(mean)
                return {Columns.ACTION_DIST_INPUTS: torch.cat([mean, log_std], dim=-1)}

        def forward_exploration(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
            return self._lean(batch)

        def forward_inference(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
            return self._lean(batch)

    return CorridorPPOModule


_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _gaussian(
    inputs: np.ndarray, explore: bool, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Samples (the mean when not exploring) of diagonal Gaussians given as [mean, log_std]
    rows, as RLlib's TorchDiagGaussian, and their log-probabilities."""
    k = inputs.shape[1] // 2
    mean, log_std = inputs[:, :k], inputs[:, k:]
    if explore:
        noise = (rng or np.random.default_rng()).standard_normal(mean.shape, dtype=np.float32)
        act = mean + np.exp(log_std) * noise
    else:
        noise = np.zeros_like(mean)
        act = mean
    return act, (-0.5 * noise * noise - log_std - _HALF_LOG_2PI).sum(axis=-1)


def _categorical(
    logits: np.ndarray, explore: bool, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Samples (the argmax when not exploring) of categoricals given by logit rows, as RLlib's
    TorchCategorical, and their log-probabilities."""
    z = logits - logits.max(axis=1, keepdims=True)
    logp_all = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
    if explore:
        u = (rng or np.random.default_rng()).random((len(z), 1))
        act = (np.cumsum(np.exp(logp_all), axis=1) < u).sum(axis=1)
        act = np.minimum(act, logits.shape[1] - 1)
    else:
        act = logits.argmax(axis=1)
    return act.astype(np.int64), logp_all[np.arange(len(z)), act].astype(np.float32)


def _connector_classes():
    """The env runners' connectors: observations to the module's batch and its Gaussian's
    samples back to the agents, in numpy, in place of RLlib's default pipelines (nine
    connectors, each timed in the metrics, converting to torch and back every step). Valid for
    what this env gives: flat Box observations, every agent every step, and Box(-1, 1) actions
    (a diagonal Gaussian: CAVs) or Discrete ones (a categorical: signals)."""
    import gymnasium
    from ray.rllib.connectors.connector_v2 import ConnectorV2
    from ray.rllib.core.columns import Columns

    rows_key = "marl_ems_rows"

    class LeanEnvToModule(ConnectorV2):
        """Each ongoing episode's last observation per agent, stacked per policy."""

        def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None,
                     **kwargs):  # fmt: skip
            rows: dict[str, list[tuple[int, str]]] = {}
            obs: dict[str, list[np.ndarray]] = {}
            for i, ep in enumerate(episodes):
                if ep.is_done:
                    continue
                for aid, o in ep.get_observations(-1).items():
                    mid = ep.module_for(aid)
                    rows.setdefault(mid, []).append((i, aid))
                    obs.setdefault(mid, []).append(o)
            if shared_data is not None:
                shared_data[rows_key] = rows
            return {m: {Columns.OBS: np.asarray(v, dtype=np.float32)} for m, v in obs.items()}

    class LeanModuleToEnv(ConnectorV2):
        """Actions sampled from the diagonal Gaussian (mean and log-std, as RLlib's
        TorchDiagGaussian; the mean when not exploring), with their log-probabilities and the
        distribution inputs that PPO's loss reads from the episodes. Unclipped samples go to
        the env (it clips to [-1, 1]), as in the SB3 path. The noise comes from the first
        sub-env's own generator, seeded at its first (RLlib-seeded) reset: numpy's global
        generator is shared with whatever else runs in the env runner's process (under load
        two runs with one seed drew different noise from it)."""

        def __init__(self, env: Any = None, **kwargs: Any) -> None:
            super().__init__(**kwargs)
            envs = getattr(env, "envs", None) or []
            self._wrapper = envs[0].unwrapped if envs else None

        def __call__(self, *, rl_module, batch, episodes, explore=None, shared_data=None,
                     **kwargs):  # fmt: skip
            rows = shared_data[rows_key]
            n = len(episodes)
            acts: list[dict] = [{} for _ in range(n)]
            logps: list[dict] = [{} for _ in range(n)]
            dists: list[dict] = [{} for _ in range(n)]
            for mid, data in batch.items():
                logits = np.asarray(data[Columns.ACTION_DIST_INPUTS], dtype=np.float32)
                rng = getattr(self._wrapper, "action_rng", None)
                if isinstance(rl_module[mid].action_space, gymnasium.spaces.Discrete):
                    act, logp = _categorical(logits, explore, rng)
                else:
                    act, logp = _gaussian(logits, explore, rng)
                for j, (i, aid) in enumerate(rows[mid]):
                    acts[i][aid] = act[j]
                    logps[i][aid] = logp[j]
                    dists[i][aid] = logits[j]
            return {Columns.ACTIONS: acts, Columns.ACTION_LOGP: logps,
                    Columns.ACTION_DIST_INPUTS: dists}  # fmt: skip

    return LeanEnvToModule, LeanModuleToEnv


# --- the algorithm -----------------------------------------------------------------------


def algorithm_config(tcfg: TrainConfig, scfg: ScenarioConfig, seed: int, lean: bool = True):
    """The RLlib PPOConfig of a run (new API stack). ``lean=False``: RLlib's default env-runner
    connectors and torch forward pass (what marl-ems bench compares the lean ones with)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.policy.policy import PolicySpec

    r = tcfg.rllib
    spaces = agent_spaces(scfg, tcfg.frozen)
    mapping = check_rllib_config(tcfg, list(spaces))
    policy_spaces = _policy_spaces(spaces, mapping)

    specs = _module_specs(tcfg, policy_spaces, lean)
    prefixes = dict(r.policy_mapping)

    def mapping_fn(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
        return policy_for(agent_id, prefixes)

    connectors = _lean_connectors() if lean else {}
    env_config = {
        "scenario": scfg,
        "backend": r.env_backend,
        "frozen": tcfg.frozen,
        "normalize_gamma": tcfg.ppo.gamma if tcfg.ppo.normalize_reward else None,
    }
    return (
        PPOConfig()
        .environment(_env_class(), env_config=env_config, disable_env_checking=True)
        .framework("torch", torch_compile_learner=False)
        .multi_agent(
            policies={
                p: PolicySpec(observation_space=o, action_space=a)
                for p, (o, a) in policy_spaces.items()
            },
            policy_mapping_fn=mapping_fn,
            policies_to_train=list(policy_spaces),
            count_steps_by="agent_steps",
        )  # fmt: skip
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs=specs))
        .env_runners(
            **connectors,
            num_env_runners=r.num_env_runners,
            num_envs_per_env_runner=r.envs_per_env_runner,
            num_cpus_per_env_runner=1,
            rollout_fragment_length="auto",
            batch_mode="truncate_episodes",
        )
        .learners(num_learners=0)  # the update in the driver, as the SB3 path's
        .training(**ppo_settings(tcfg, len(spaces)))
        .callbacks(_callbacks_class())
        .fault_tolerance(restart_failed_env_runners=False)
        .reporting(metrics_num_episodes_for_smoothing=1)
        .debugging(seed=seed, log_level="ERROR")
    )


def _module_specs(tcfg: TrainConfig, policy_spaces: dict[str, tuple[Any, Any]],
                  lean: bool) -> dict[str, Any]:  # fmt: skip
    """policy id -> RLModuleSpec: SB3's MlpPolicy layout (separate tanh MLPs, a free log-std
    for a Box action); the lean module (numpy sampling) or RLlib's default one."""
    import gymnasium
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    def model(box: bool) -> DefaultModelConfig:
        return DefaultModelConfig(
            fcnet_hiddens=list(tcfg.ppo.net_arch),
            fcnet_activation="tanh",
            vf_share_layers=False,
            head_fcnet_hiddens=[],
            free_log_std=box,  # a Gaussian's state-independent log-std (SB3's layout)
        )

    if lean:
        module_cls = _module_class()
    else:
        from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import (
            DefaultPPOTorchRLModule as module_cls,
        )
    return {
        pid: RLModuleSpec(
            module_class=module_cls,
            observation_space=obs,
            action_space=act,
            model_config={
                **asdict(model(isinstance(act, gymnasium.spaces.Box))),
                "log_std_init": tcfg.ppo.log_std_init,
            },
        )
        for pid, (obs, act) in policy_spaces.items()
    }


def _lean_connectors() -> dict[str, Any]:
    """The env runners' lean connector pipelines in place of RLlib's defaults."""
    to_module, to_env = _connector_classes()
    return {
        "env_to_module_connector": lambda env=None, spaces=None, device=None: to_module(),
        "module_to_env_connector": lambda env=None, spaces=None: to_env(env),
        "add_default_connectors_to_env_to_module_pipeline": False,
        "add_default_connectors_to_module_to_env_pipeline": False,
    }


def agent_spaces(
    scfg: ScenarioConfig, frozen: dict[str, str] | None = None
) -> dict[str, tuple[Any, Any]]:
    """{agent: (observation space, action space)} of the learning agents of the scenario's env
    (built, not started; ``frozen`` kinds' agents left out)."""
    from marl_ems.trainers.frozen import make_training_env

    env = make_training_env({"scenario": scfg, "frozen": frozen})
    return {a: (env.observation_space(a), env.action_space(a)) for a in env.possible_agents}


def _policy_spaces(
    spaces: dict[str, tuple[Any, Any]], mapping: dict[str, str]
) -> dict[str, tuple[Any, Any]]:
    """Each policy's spaces: those of its agents, which must all be the same."""
    out: dict[str, tuple[Any, Any]] = {}
    for agent, pid in sorted(mapping.items()):
        if pid in out and out[pid] != spaces[agent]:
            raise ConfigError(
                f"rllib.policy_mapping: policy '{pid}' would serve agents of different "
                f"spaces ({agent}: {spaces[agent]} vs {out[pid]}): map each kind to its own"
            )
        out.setdefault(pid, spaces[agent])
    return dict(sorted(out.items()))


def sb3_state_dict(module_state: dict[str, Any]) -> dict[str, Any]:
    """An RLModule's weights under SB3 MlpPolicy's names (the bundle layout); buffers that are
    constants of RLlib's heads are left out."""
    out: dict[str, Any] = {}
    for k, v in module_state.items():
        if k == "pi.log_std":
            out["log_std"] = v
            continue
        for src, dst in _SB3_NAMES:
            if k.startswith(src):
                out[dst + k[len(src) :]] = v
                break
    return out


# --- the run -----------------------------------------------------------------------------


@dataclass(kw_only=True)
class RllibRun(RunState):
    """An RLlib run while it runs: the algorithm, its policies, and whether Ray was started
    here (then stopped at the end)."""

    algo: Any
    policies: list[str]
    started_ray: bool
    tb: Any = None  # TensorBoard writer of the progress columns (tb/), as the SB3 path's
    step_count: int = 0
    iteration: int = 0
    unsafe_phase: str = "iteration"

    def steps(self) -> int:
        return self.step_count

    def learning_kinds(self) -> list[str]:
        return list(self.policies)

    def state(self) -> dict[str, Any]:
        return {"steps": self.step_count, "iteration": self.iteration, "wall_s": self.wall(),
                "best_score": self.best_score, "first_beat_wall_s": self.first_beat}  # fmt: skip

    def module_state(self, pid: str) -> dict[str, Any]:
        return self.algo.get_module(pid).state_dict()

    def iterate(self) -> None:
        train_iteration(self)

    def save_checkpoint(self) -> None:
        save_checkpoint(self)

    def has_checkpoint(self, steps: int) -> bool:
        return (_ckpt_dir(self.path) / f"iter_{steps:012d}").exists()

    def export_policies(self, folder: Path, facts: dict[str, Any] | None = None) -> Path:
        return export_policies(self, folder, facts)

    def saves_at_start(self) -> bool:
        return False  # an RLlib run before its first iteration has nothing to checkpoint

    def final_facts(self) -> dict[str, Any]:
        return {"iterations": self.iteration}

    def run_error(self, e: BaseException) -> bool:
        return _is_ray_error(e)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        with contextlib.suppress(Exception):
            self.algo.stop()
        if self.started_ray:
            import ray

            ray.shutdown()


def _ckpt_dir(run: Path) -> Path:
    return run / "checkpoints"


def _checkpoint_or_none(run: Path) -> Path | None:
    """A resumed run's last checkpoint; None for a run stopped before its first (it starts
    over, with its own config)."""
    return (
        latest_checkpoint(run) if any(p.is_dir() for p in _ckpt_dir(run).glob("iter_*")) else None
    )


def latest_checkpoint(run: Path) -> Path:
    ckpts = sorted(p for p in _ckpt_dir(run).glob("iter_*") if p.is_dir())
    if not ckpts:
        raise CheckpointError(f"{run} has no RLlib checkpoint (checkpoints/iter_*) to resume")
    return ckpts[-1]


def save_checkpoint(r: RllibRun) -> Path:
    """RLlib's checkpoint of the algorithm, the project's state beside it and a SHA256SUMS,
    written into a temp folder that is renamed into place; the oldest beyond keep removed."""
    ckdir = _ckpt_dir(r.path)
    ckdir.mkdir(parents=True, exist_ok=True)
    final = ckdir / f"iter_{r.steps():012d}"
    tmp = Path(tempfile.mkdtemp(prefix=".iter.", dir=ckdir))
    try:
        os.chmod(tmp, umask_mode(directory=True))
        r.algo.save_to_path(str(tmp.absolute()))  # pyarrow's filesystem takes no relative path
        atomic_write_text(tmp / CKPT_STATE, json.dumps(r.state(), indent=1) + "\n")
        atomic_write_text(tmp / "SHA256SUMS", sums_text(tmp))
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for old in sorted(p for p in ckdir.glob("iter_*") if p.is_dir())[: -r.tcfg.keep_checkpoints]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def check_checkpoint(path: Path) -> dict[str, Any]:
    """The project's state of an RLlib checkpoint after checking every file's SHA-256
    (CheckpointError naming the first bad file)."""
    sums = path / "SHA256SUMS"
    if not sums.exists():
        raise CheckpointError(f"{path}: no SHA256SUMS (not a complete checkpoint)")
    try:
        listed = read_sums(sums)
    except ValueError as e:
        raise CheckpointError(f"{e} (corrupt)") from None
    for name, digest in listed.items():
        f = path / name
        if not f.is_file():
            raise CheckpointError(f"{path}: {name} is missing")
        if file_sha256(f) != digest:
            raise CheckpointError(f"{f} does not match its SHA-256 (truncated or altered)")
    if CKPT_STATE not in listed:
        raise CheckpointError(f"{path}: {CKPT_STATE} is missing")
    return json.loads((path / CKPT_STATE).read_text())


def _env_runner_nodes(algo: Any) -> dict[str, int]:
    """How many env runners each Ray node holds (node IP: count), for run.json."""
    import ray

    if not algo.config.num_env_runners:
        return {ray.util.get_node_ip_address(): 0}
    ips = algo.env_runner_group.foreach_env_runner(
        lambda runner: ray.util.get_node_ip_address(), local_env_runner=False
    )
    ids = algo.env_runner_group.foreach_env_runner(
        lambda runner: ray.get_runtime_context().get_node_id()[:8], local_env_runner=False
    )
    out: dict[str, int] = {}
    for ip, nid in zip(ips, ids, strict=True):
        key = f"{ip}/{nid}"  # the node id too: nodes of a one-host cluster share the IP
        out[key] = out.get(key, 0) + 1
    return out


def _init_ray(address: str | None, num_env_runners: int) -> bool:
    """Connect to ``address`` or start a local Ray (with a CPU per env runner and one for the
    driver); True if this call started it."""
    import ray

    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "configure_logging": False,
                              "runtime_env": {"env_vars": {"PYTHONHASHSEED": HASH_SEED}}}  # fmt: skip
    if address:
        kwargs["address"] = address
    else:
        kwargs["num_cpus"] = max(num_env_runners, 1) + 1
    from marl_ems.evaluate_ray import init_ray

    try:
        init_ray(**kwargs)  # a SIGTERM to the process group is this driver's alone
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise ValueError(f"cannot start or reach Ray at {address or 'local'}: {e}") from None
    return True


def _record_seeds(meta: dict[str, Any], tcfg: TrainConfig, mapping: dict[str, str],
                  seed: int) -> None:  # fmt: skip
    """The run's seeds, hash seed and resume semantics into run.json's ``meta``."""
    meta["seeds"] = {
        "rllib_seed": seed,
        "env_runner_first_reset": "rllib_seed + env runner index (RLlib), later episodes from "
        "the env's own seeded RNG",
        "learner_torch_numpy_python": "rllib_seed (RLlib seeds the driver's learner)",
        # the first reset's seed of each env runner (index 0: sampling in the driver)
        "env_runners": {
            str(i): seed + i
            for i in (
                range(1, tcfg.rllib.num_env_runners + 1) if tcfg.rllib.num_env_runners else [0]
            )
        },
    }
    meta["seeds"]["python_hash_seed"] = os.environ.get("PYTHONHASHSEED", "random")
    if len(set(mapping.values())) > 1 and os.environ.get("PYTHONHASHSEED") != HASH_SEED:
        from marl_ems.errors import warn

        warn(f"PYTHONHASHSEED is not {HASH_SEED}: with several policies RLlib's results then "
             "depend on the hash seed too (marl-ems train sets it)")  # fmt: skip
    meta["resume_exact"] = False
    meta["resume_note"] = RESUME_NOTE.replace("the trainer's torch/numpy/python RNGs, ", "") + (
        "; with --backend rllib: RLlib's checkpoint (modules, optimizer, counters); the env "
        "runners' reward scaling starts over"
    )


def _start_algo(meta: dict[str, Any], run: Path, tcfg: TrainConfig, scfg: ScenarioConfig,
                seed: int, ckpt: Path | None, address: str | None):  # fmt: skip
    """Ray (started here unless connected), the algorithm (restored from ``ckpt``), run.json
    written before and after the env runners exist; (algo, whether Ray was started here)."""
    started = _init_ray(address, tcfg.rllib.num_env_runners)
    try:
        import ray

        meta["ray"] = {"address": address or "local",
                       "cluster_cpus": ray.cluster_resources().get("CPU")}  # fmt: skip
        write_run_json(run, meta)
        algo = algorithm_config(tcfg, scfg, seed).build_algo()
        meta["ray"]["env_runner_nodes"] = _env_runner_nodes(algo)
        write_run_json(run, meta)
        if ckpt is not None:
            algo.restore_from_path(str(Path(ckpt).absolute()))
    except BaseException:
        if started:
            import ray

            ray.shutdown()
        raise
    return algo, started


def set_up(tcfg: TrainConfig | None, run: Path, resume: bool, progress: bool,
           address: str | None) -> RllibRun:  # fmt: skip
    """Run folder and run.json, Ray, the algorithm (new, or restored from the last checkpoint),
    logs and the progress bar."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ValueError("--backend rllib needs Ray: pip install -e '.[ray]'") from None
    if address:  # before anything is written: ray.init retries a dead address for ever
        from marl_ems.evaluate_ray import _probe, check_ray

        check_ray(address)
        _probe(address)
    tcfg, meta, ckpt, state = start_meta(tcfg, run, resume, "rllib", _checkpoint_or_none,
                                         check_checkpoint)  # fmt: skip
    scfg = load_scenario(tcfg.scenario, tcfg.scenario_overrides or None)
    agents = list(agent_spaces(scfg, tcfg.frozen))
    mapping = check_rllib_config(tcfg, agents)
    ppo_settings(tcfg, len(agents))  # refuse untranslatable settings before Ray starts
    seed = tcfg.seed + 7919 * len(meta.get("resumes", []))
    meta.update(scenario_config=scfg.to_dict(), **provenance(), status="running", backend="rllib")
    meta.pop("failure", None)
    meta["policy_mapping"] = mapping
    _record_seeds(meta, tcfg, mapping, seed)
    run.mkdir(parents=True, exist_ok=True)
    import torch

    torch.set_num_threads(tcfg.torch_threads)  # the update runs here (as the SB3 path's)
    algo, started = _start_algo(meta, run, tcfg, scfg, seed, ckpt, address)
    steps = int(state["steps"]) if state else 0
    progress_rows, eval_rows = kept_logs(run, steps) if state is not None else ([], [])
    from tqdm import tqdm

    bar = tqdm(total=tcfg.total_steps, initial=steps, unit="step", disable=not progress,
               desc=f"train {scfg.name} (rllib)", smoothing=0.1)  # fmt: skip
    r = RllibRun(path=run, tcfg=tcfg, scfg=scfg, meta=meta, algo=algo,
                 policies=sorted(set(mapping.values())),
                 progress_log=CsvLog(run / "progress.csv", progress_rows),
                 eval_log=CsvLog(run / "evals.csv", eval_rows), bar=bar, started_ray=started,
                 step_count=steps)  # fmt: skip

    if has_tensorboard():
        from torch.utils.tensorboard import SummaryWriter

        r.tb = SummaryWriter(str(run / "tb"))
    if state is not None:
        r.iteration = int(state.get("iteration", 0))
        r.restore_counters(state)
    r.start_schedule()
    return r


def _count(v: Any) -> int:
    """An RLlib count (0 when missing or NaN: an iteration that finished no episode)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return 0
    return int(f) if math.isfinite(f) else 0


def _get(result: dict[str, Any], *keys: str, default: float = math.nan) -> Any:
    cur: Any = result
    for k in keys:
        if not isinstance(cur, dict) or k not in cur:
            return default
        cur = cur[k]
    return cur


def train_iteration(r: RllibRun) -> None:
    """One RLlib iteration (sample, then the PPO update) and its progress row."""
    r.phase = "iteration"
    t = time.perf_counter()
    with deferred_interrupts():
        result = r.algo.train()
    dt = time.perf_counter() - t
    r.iteration += 1
    before = r.step_count
    # agent steps, summed over agents (the SB3 path counts every learning agent every step)
    per_agent = _get(result, "env_runners", "num_agent_steps_sampled_lifetime", default={})
    if isinstance(per_agent, dict):
        r.step_count = int(sum(per_agent.values()))
    for pid in r.policies:
        bad = non_finite_tensors(r.module_state(pid))
        if bad:
            raise TrainingFailed(f"policy '{pid}' became non-finite at {r.step_count} steps "
                                 f"({', '.join(bad[:3])}); nothing of this update is saved")  # fmt: skip
    r.phase = "logging"
    sample_s = _get(result, "timers", "env_runner_sampling_timer")
    update_s = _get(result, "timers", "learner_update_timer")
    n_new = r.step_count - before
    mm = _get(result, "env_runners", "marl_ems", default={})
    mm = mm if isinstance(mm, dict) else {}
    row = {
        "steps": r.step_count,
        "wall_s": round(r.wall(), 2),
        "steps_per_s": round(n_new / dt, 1) if dt > 0 else math.nan,
        "collect_s": round(float(sample_s), 3) if not math.isnan(sample_s) else math.nan,
        "update_s": round(float(update_s), 3) if not math.isnan(update_s) else math.nan,
        # agent steps sampled per second of sampling, all env runners together
        "sample_steps_per_s": round(n_new / sample_s, 1) if sample_s and sample_s > 0 else math.nan,
        "episodes": _count(mm.get("episodes")),
        "ep_reward": float(mm.get("r", math.nan)),
        "T_ev": float(mm.get("T_ev", math.nan)),
        "T_cav": float(mm.get("T_cav", math.nan)),
        "q": float(mm.get("q", math.nan)),
        "collisions": float(mm.get("collisions", math.nan)),
        "iteration": r.iteration,
    }
    r.progress_log.add(row)
    if r.tb is not None:
        for k in ("ep_reward", "T_ev", "T_cav", "q", "collisions", "steps_per_s"):
            if not math.isnan(float(row[k])):
                r.tb.add_scalar(f"marl_ems/{k}", float(row[k]), r.step_count)
        r.tb.flush()
    r.bar.update(n_new)
    r.bar.set_postfix(steps_s=f"{row['steps_per_s']:.0f}", T_cav=f"{row['T_cav']:.1f}",
                      T_ev=f"{row['T_ev']:.1f}")  # fmt: skip


def export_policies(r: RllibRun, folder: Path, facts: dict[str, Any] | None = None) -> Path:
    """Each policy as a bundle: ``folder`` for ``cav``, ``folder_<id>`` for any other."""
    from marl_ems.policy import export_bundle

    meta = bundle_meta(r.tcfg, r.scfg, r.steps(), r.wall(), r.path)
    meta["training"].update(backend="rllib", **(facts or {}))
    out: Path | None = None
    for pid in r.policies:
        target = kind_folder(folder, pid)
        state = sb3_state_dict(r.module_state(pid))
        kind, observation, action = _policy_kind(r.scfg, pid, r.meta["policy_mapping"])
        export_bundle(state, target, {**meta, "policy_id": pid, "kind": kind}, r.scfg,
                      observation=observation, action=action)  # fmt: skip
        if pid == "cav" or out is None:
            out = target
    assert out is not None
    return out


def _policy_kind(scfg: ScenarioConfig, pid: str, mapping: dict[str, str]):
    """(kind, observation override, action text) of a policy's bundle: ``cav`` (the scenario's
    CAV observation) for a policy of CAVs only, else the other kind it serves (``tls``: the
    signal observation, a categorical over keep/advance; marl_ems.trainers.frozen.bundle_layout)."""
    from marl_ems.agents import kind_of
    from marl_ems.trainers.frozen import bundle_layout

    agents = sorted(a for a, p in mapping.items() if p == pid)
    kinds = {kind_of(a) for a in agents}
    kind = "cav" if kinds == {"cav"} else min(kinds - {"cav"})
    return (kind, *bundle_layout(scfg, kind))


def train_rllib(
    tcfg: TrainConfig | None,
    out: str | os.PathLike,
    resume: bool = False,
    progress: bool = True,
    on_eval: Callable[[dict[str, Any]], None] | None = None,
    address: str | None = None,
) -> Path:
    """Train (or resume) with RLlib into run folder ``out``; returns the ``cav`` policy's
    bundle. The same contract as marl_ems.trainers.sb3.train (statuses, errors, RunComplete)."""
    run = Path(out)
    if resume:
        if not (run / "run.json").exists():
            raise CheckpointError(f"{run} is not a training run (no run.json) to resume")
        refuse_complete(run)
    try:
        r = set_up(tcfg, run, resume, progress, address)
    except KeyboardInterrupt:
        mark_interrupted_in_set_up(run)
        raise
    return drive(r, on_eval)


def _is_ray_error(e: BaseException) -> bool:
    """An env runner that died or raised (a SUMO failure inside it): a run failure to report
    in one line, not a bug of this module."""
    return type(e).__module__.split(".")[0] == "ray"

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
import math
import os
import random
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.agents import kind_folder
from marl_ems.config import load_scenario
from marl_ems.interrupts import deferred_interrupts
from marl_ems.results import atomic_write_text, file_sha256, umask_mode
from marl_ems.summary import nanmean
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

CHECKPOINT_FORMAT = 1


def check_sb3_kinds(tcfg: TrainConfig, scfg) -> None:
    """Some kind must learn: frozen.tls on a scenario without signal agents means nothing."""
    from marl_ems.config import ConfigError

    if "tls" in tcfg.frozen and not scfg.signals.agents:
        raise ConfigError(f"frozen.tls: scenario '{scfg.name}' has no signal agents "
                          "(signals.agents: false)")  # fmt: skip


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
    # (ppo.init_action_mean / init_hold_logit fit the CAV action: trainers.config._checked)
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


@dataclass(kw_only=True)
class Sb3Run(RunState):
    """An SB3 run while it runs: the rollout workers and one SB3 PPO (with its reward
    normalization) per learning kind."""

    workers: Any
    model: Any
    norm: RunningReturnNorm | None
    # the kind ``model`` trains (the workers' first: cav when it learns), and every other
    # learning kind's (model, reward normalization): one PPO update per kind
    kind: str = "cav"
    others: dict[str, tuple[Any, RunningReturnNorm | None]] = field(default_factory=dict)

    def steps(self) -> int:
        return run_steps(self.model, self.others)

    def learners(self) -> dict[str, tuple[Any, RunningReturnNorm | None]]:
        """kind -> (model, reward normalization), the workers' first kind first."""
        return {self.kind: (self.model, self.norm), **self.others}

    def learning_kinds(self) -> list[str]:
        return list(self.learners())

    def extra(self) -> dict[str, Any]:
        return {"wall_s": self.wall(), "best_score": self.best_score,
                "first_beat_wall_s": self.first_beat}  # fmt: skip

    def iterate(self) -> None:
        collect_and_update(self)

    def save_checkpoint(self) -> None:
        save_checkpoint(self.path, self.model, self.norm, self.extra(), self.tcfg.keep_checkpoints,
                        self.others)  # fmt: skip

    def has_checkpoint(self, steps: int) -> bool:
        return (self.path / "checkpoints" / f"ckpt_{steps:012d}.pt").exists()

    def export_policies(self, folder: Path, facts: dict[str, Any] | None = None) -> Path:
        return export_policies(self, folder, facts)

    def close(self) -> None:
        self.workers.close()


def set_up(tcfg: TrainConfig | None, run: Path, resume: bool, progress: bool) -> Sb3Run:
    """Run folder and run.json, seeds, rollout workers, the SB3 model (from scratch, from
    ``init_policy`` or from the checkpoint), logs and the progress bar."""
    import torch

    tcfg, meta, _, state = start_meta(tcfg, run, resume, "sb3", latest_checkpoint, load_checkpoint)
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
    write_run_json(run, meta)

    torch.set_num_threads(tcfg.torch_threads)
    random.seed(tcfg.seed)
    np.random.seed(tcfg.seed)
    torch.manual_seed(tcfg.seed)
    # Workers of a resumed run get fresh seeds (their env state cannot be restored).
    worker_seed = tcfg.seed + 7919 * len(meta.get("resumes", []))
    from marl_ems.trainers.rollout_workers import RolloutWorkers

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
            progress_rows, eval_rows = kept_logs(run, run_steps(model, learners))
        for m in [model, *(m for m, _ in learners.values())]:
            m._setup_learn(tcfg.total_steps, None, reset_num_timesteps=False, progress_bar=False)
            m._total_timesteps = tcfg.total_steps
    except BaseException:
        workers.close()
        raise
    from tqdm import tqdm

    bar = tqdm(total=tcfg.total_steps, initial=run_steps(model, learners), unit="step",
               disable=not progress, desc=f"train {scfg.name}", smoothing=0.1)  # fmt: skip
    r = Sb3Run(path=run, tcfg=tcfg, scfg=scfg, meta=meta, workers=workers, model=model, norm=norm,
               progress_log=CsvLog(run / "progress.csv", progress_rows),
               eval_log=CsvLog(run / "evals.csv", eval_rows), bar=bar, kind=workers.primary,
               others=learners)  # fmt: skip
    if state is not None:
        r.restore_counters(state)
    r.start_schedule()
    return r


def _make_learner(tcfg: TrainConfig, env, kind: str, run: Path, primary: bool):
    """A kind's (SB3 PPO, reward normalization); its TensorBoard scalars under tb/ (the
    workers' first kind) or tb/<kind>."""
    from stable_baselines3.common.logger import configure

    model = make_model(tcfg, env, kind)
    tb = run / "tb" if primary else run / "tb" / kind
    model.set_logger(configure(str(tb), ["tensorboard"] if has_tensorboard() else []))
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


def ppo_train(model, update: str = "fast") -> None:
    """One PPO update of ``model`` on its filled rollout buffer (``ppo.update``)."""
    if update == "sb3":
        model.train()
    else:
        from marl_ems.trainers.ppo_update import train as fast_train

        fast_train(model)


def collect_and_update(r: Sb3Run) -> None:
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
        with _unchecked_distributions(), deferred_interrupts():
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
        "ep_reward": nanmean([e["r"] for e in episodes]),
        **{f"ep_reward_{k}": nanmean([e[f"r_{k}"] for e in episodes]) for k in r.others},
        "ep_length": nanmean([e["l"] for e in episodes]),
        "T_ev": nanmean([e["T_ev"] for e in episodes]),
        "T_cav": nanmean([e["T_cav"] for e in episodes]),
        "q": nanmean([e["q"] for e in episodes]),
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
    if resume:
        refuse_complete(run)
    try:
        r = set_up(tcfg, run, resume, progress)
    except KeyboardInterrupt:
        mark_interrupted_in_set_up(run)
        raise
    return drive(r, on_eval)


def export_policies(r: Sb3Run, folder: Path, facts: dict[str, Any] | None = None) -> Path:
    """Each learning kind's policy as a bundle (kind_folder); returns the CAVs' (else the
    first one's)."""
    from marl_ems.policy import export_bundle
    from marl_ems.trainers.frozen import bundle_layout

    meta = bundle_meta(r.tcfg, r.scfg, r.steps(), r.wall(), r.path)
    meta["training"].update(facts or {})
    out: list[Path] = []
    for kind, (m, _) in r.learners().items():
        observation, action = bundle_layout(r.scfg, kind)
        kind_meta = meta if not r.others and kind == "cav" else {**meta, "kind": kind,
                                                                  "policy_id": kind}  # fmt: skip
        out.append(export_bundle(m.policy.state_dict(), kind_folder(folder, kind), kind_meta,
                                 r.scfg, observation=observation, action=action))  # fmt: skip
    return out[0]

"""The rollout worker's loop: what each worker process of ``RolloutWorkers`` runs.

Kept apart from ``marl_ems.rollout_workers`` (which subclasses stable-baselines3's VecEnv) so a
spawned worker imports numpy, the env and the numpy policy, not torch and stable-baselines3
(about a second per worker at start-up).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np


class WorkerError(RuntimeError):
    """An env inside a worker process failed; the message carries its traceback."""


@dataclass
class Rollout:
    obs: np.ndarray  # (n_steps, n_agents, obs_dim)
    actions: np.ndarray  # (n_steps, n_agents, 1), unclipped samples
    rewards: np.ndarray  # (n_steps, n_agents), the env's reward
    terminal_values: np.ndarray  # (n_steps, n_agents): V(terminal obs) where truncated, else 0
    episode_starts: np.ndarray  # (n_steps, n_agents)
    values: np.ndarray  # (n_steps, n_agents)
    log_probs: np.ndarray  # (n_steps, n_agents)
    active: np.ndarray  # (n_steps, n_agents) bool: the slot held a CAV in the network
    last_obs: np.ndarray  # (n_agents, obs_dim)
    last_episode_start: np.ndarray  # (n_agents,)
    episodes: list[dict[str, Any]]  # finished episodes: return, length, summary
    # Where the worker's time went (s): the whole rollout, SUMO's own steps, episode resets.
    worker_s: float = 0.0
    sumo_s: float = 0.0
    reset_s: float = 0.0


def _die_with_parent() -> None:
    """Linux: the kernel SIGKILLs this worker when the process that started it dies, even by
    SIGKILL (which gives it no chance to close its workers); otherwise a worker would step on
    until its next message to the dead parent, and a hung one for ever. The signal follows
    the parent *thread* that started the worker: RolloutWorkers must live in one thread."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1  # <linux/prctl.h>
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    parent = mp.parent_process()
    if parent is not None and os.getppid() != parent.pid:
        os._exit(1)  # the parent died before the prctl: nobody is left to work for


def _worker(conn, env_kwargs: dict[str, Any], env_seed: int, noise_seed: list[int]) -> None:
    # Its own process group (with any SUMO it starts over traci), so that RolloutWorkers can
    # kill a hung worker and everything it started at once (os.killpg).
    os.setpgrp()
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    env = None
    try:
        from marl_ems.frozen import make_training_env
        from marl_ems.policy import NumpyActorCritic

        env = make_training_env(env_kwargs)  # frozen kinds' agents act inside it
        agents = env.possible_agents
        n = len(agents)
        obs_dim = env.observation_space(agents[0]).shape[0]
        rng = np.random.default_rng(noise_seed)

        def new_episode(seed: int | None = None) -> tuple[np.ndarray, list[bool]]:
            obs_d, infos = env.reset(seed=seed)
            return np.array([obs_d[a] for a in agents]), [infos[a]["active"] for a in agents]

        obs, active = new_episode(env_seed)
        is_start = np.ones(n, dtype=np.float32)
        not_start = np.zeros(n, dtype=np.float32)
        start = is_start
        ep_sum = 0.0  # the episode's reward summed over steps and agents
        ep_len = 0
        conn.send(
            ("ok", (n, obs_dim, env.observation_space(agents[0]), env.action_space(agents[0])))
        )
        while True:
            cmd, data = conn.recv()
            if cmd == "close":
                conn.send(("ok", None))
                break
            if cmd != "rollout":
                conn.send(("error", f"unknown command {cmd!r}"))
                continue
            params, n_steps = data
            t_start = time.perf_counter()
            reset_s = 0.0
            sim = env.simulation
            sim.sumo_seconds = 0.0  # the adapter adds SUMO's own step time (two clock reads)
            net = NumpyActorCritic(params)
            out = Rollout(
                obs=np.zeros((n_steps, n, obs_dim), np.float32),
                actions=np.zeros((n_steps, n, 1), np.float32),
                rewards=np.zeros((n_steps, n), np.float32),
                terminal_values=np.zeros((n_steps, n), np.float32),
                episode_starts=np.zeros((n_steps, n), np.float32),
                values=np.zeros((n_steps, n), np.float32),
                log_probs=np.zeros((n_steps, n), np.float32),
                active=np.zeros((n_steps, n), bool),
                last_obs=obs,
                last_episode_start=start,
                episodes=[],
            )
            # Per step only the action mean is computed (the policy half of the MLP); values,
            # log-probs and terminal values come from batched passes after the rollout, where
            # numpy's per-call overhead is paid once. The action noise is drawn up front.
            noise = rng.standard_normal((n_steps, n, 1), dtype=np.float32)
            actions = out.actions
            actions[:] = noise * np.exp(net.log_std)
            terminal: list[tuple[int, np.ndarray]] = []
            mean = net.mean
            for t in range(n_steps):
                out.obs[t] = obs
                out.episode_starts[t] = start
                out.active[t] = active
                act = actions[t]
                act += mean(obs)
                # Unclipped samples are stored (PPO's log-probs refer to them); the env clips.
                obs_d, rew, term, trunc, infos = env.step(dict(zip(agents, act, strict=True)))
                out.rewards[t] = [rew[a] for a in agents]
                # whether each slot's observation of the next step comes from a CAV
                active = [infos[a]["active"] for a in agents]
                ep_sum += sum(rew.values())
                ep_len += 1
                obs = np.array([obs_d[a] for a in agents])  # float32 rows (np.stack: 4x slower)
                if env.agents:
                    start = not_start
                    continue
                # The episode ended. A time-limit end is not a real one: bootstrap from V.
                if trunc[agents[0]] and not term[agents[0]]:
                    terminal.append((t, obs))
                out.episodes.append(
                    {"r": ep_sum / n, "l": ep_len, **infos[agents[0]]["episode_summary"]}
                )
                t_reset = time.perf_counter()
                obs, active = new_episode()
                reset_s += time.perf_counter() - t_reset
                start = is_start
                ep_sum = 0.0
                ep_len = 0
            flat = out.obs.reshape(n_steps * n, obs_dim)
            out.values[:] = net.value(flat).reshape(n_steps, n)
            out.log_probs[:] = net.log_prob(noise)
            for t, term_obs in terminal:
                out.terminal_values[t] = net.value(term_obs)
            out.last_obs, out.last_episode_start = obs, start
            out.sumo_s, out.reset_s = sim.sumo_seconds, reset_s
            out.worker_s = time.perf_counter() - t_start
            conn.send(("ok", out))
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass
    except Exception as e:  # noqa: BLE001 - report anything to the trainer, as text
        with contextlib.suppress(BrokenPipeError, OSError):
            conn.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    finally:
        if env is not None:
            env.close()
        conn.close()

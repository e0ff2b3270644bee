"""The rollout worker's loop: what each worker process of ``RolloutWorkers`` runs.

Kept apart from ``marl_ems.trainers.rollout_workers`` (which subclasses stable-baselines3's VecEnv) so a
spawned worker imports numpy, the env and the numpy policy, not torch and stable-baselines3
(about a second per worker at start-up).
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

from marl_ems.interrupts import die_with_parent


class WorkerError(RuntimeError):
    """An env inside a worker process failed; the message carries its traceback."""


@dataclass
class Rollout:
    """One agent kind's rollout from one worker (rows: the kind's agents)."""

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


def _kinds_of(env) -> dict[str, list[str]]:
    """The learning agents grouped by kind (marl_ems.agents: cav, then tls, then the
    scenario's own kinds), in the env's agent order."""
    from marl_ems.agents import kind_of

    out: dict[str, list[str]] = {}
    for a in env.possible_agents:
        out.setdefault(kind_of(a), []).append(a)
    return out


class _Kind:
    """One agent kind's share of a worker's rollout: its agents (rows), its numpy policy, and
    how it samples (a diagonal Gaussian's mean + noise, or a categorical by the Gumbel-max
    trick over noise drawn up front)."""

    def __init__(self, agents: list[str], obs_space: Any, act_space: Any) -> None:
        self.agents = agents
        self.n = len(agents)
        self.obs_dim = obs_space.shape[0]
        self.n_actions = int(getattr(act_space, "n", 0))  # 0: a Box (continuous) action
        self.spaces = (obs_space, act_space)

    def start(self, params: dict[str, np.ndarray], n_steps: int, rng: np.random.Generator,
              obs: np.ndarray, start: np.ndarray) -> Rollout:  # fmt: skip
        from marl_ems.policy import NumpyActorCritic

        n = self.n
        self.net = NumpyActorCritic(params)
        self.out = Rollout(
            obs=np.zeros((n_steps, n, self.obs_dim), np.float32),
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
        if self.n_actions:
            self.noise = rng.gumbel(size=(n_steps, n, self.n_actions)).astype(np.float32)
        else:
            self.noise = rng.standard_normal((n_steps, n, 1), dtype=np.float32)
            self.out.actions[:] = self.noise * np.exp(self.net.log_std)
        self.terminal: list[tuple[int, np.ndarray]] = []
        return self.out

    def act(self, t: int, obs: np.ndarray) -> list[Any]:
        """Step t's actions for the env (Gaussian samples are stored unclipped: PPO's
        log-probs refer to them; the env clips)."""
        if self.n_actions:
            a = (self.net.mean(obs) + self.noise[t]).argmax(axis=1)
            self.out.actions[t, :, 0] = a
            return a.tolist()
        act = self.out.actions[t]
        act += self.net.mean(obs)
        return list(act)

    def finish(self, obs: np.ndarray, start: np.ndarray) -> None:
        """Values, log-probs and terminal values, batched over the rollout."""
        out, net = self.out, self.net
        steps = out.obs.shape[0]
        flat = out.obs.reshape(steps * self.n, self.obs_dim)
        out.values[:] = net.value(flat).reshape(steps, self.n)
        if self.n_actions:
            z = net.mean(flat)
            z = z - z.max(axis=1, keepdims=True)
            logp = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
            chosen = out.actions.reshape(steps * self.n).astype(np.int64)
            out.log_probs[:] = logp[np.arange(len(chosen)), chosen].reshape(steps, self.n)
        else:
            out.log_probs[:] = net.log_prob(self.noise)
        for t, term_obs in self.terminal:
            out.terminal_values[t] = net.value(term_obs)
        out.last_obs, out.last_episode_start = obs, start


class _Episodes:
    """A worker's env and its kinds' rows across rollouts: the observations and active flags
    of the current step, whether it starts an episode, and each kind's episode reward."""

    def __init__(self, env: Any, noise_seed: list[int]) -> None:
        self.env = env
        self.kinds = {
            k: _Kind(a, env.observation_space(a[0]), env.action_space(a[0]))
            for k, a in _kinds_of(env).items()
        }
        self.rng = np.random.default_rng(noise_seed)
        self.is_start = {k: np.ones(s.n, dtype=np.float32) for k, s in self.kinds.items()}
        self.not_start = {k: np.zeros(s.n, dtype=np.float32) for k, s in self.kinds.items()}

    def layout(self) -> dict[str, tuple]:
        """kind -> (agents, obs_dim, observation space, action space), for the trainer."""
        return {k: (s.agents, s.obs_dim, *s.spaces) for k, s in self.kinds.items()}

    def new_episode(self, seed: int | None = None) -> None:
        obs_d, infos = self.env.reset(seed=seed)
        self.obs, self.active = self.rows(obs_d, infos)
        self.start = self.is_start
        self.ep_sum = dict.fromkeys(self.kinds, 0.0)  # each kind's reward, over steps and agents
        self.ep_len = 0

    def rows(self, obs_d: dict, infos: dict) -> tuple[dict, dict]:
        # float32 rows per kind (np.stack: 4x slower); a signal's sample counts (active)
        # only at its decision steps, where its action is read
        return (
            {k: np.array([obs_d[a] for a in s.agents]) for k, s in self.kinds.items()},
            {k: [infos[a]["active"] and infos[a].get("decides", True) for a in s.agents]
             for k, s in self.kinds.items()},
        )  # fmt: skip

    def rollout(self, params: dict[str, Any], n_steps: int) -> dict[str, Rollout]:
        """n_steps steps of every kind's policy (episodes reset as they end)."""
        kinds, env = self.kinds, self.env
        t_start = time.perf_counter()
        reset_s = 0.0
        sim = env.simulation
        sim.sumo_seconds = 0.0  # the adapter adds SUMO's own step time (two clock reads)
        # Per step only the policy half of each MLP runs; values, log-probs and terminal
        # values come from batched passes after the rollout, where numpy's per-call
        # overhead is paid once. The sampling noise is drawn up front, kind by kind.
        outs = {k: s.start(params[k], n_steps, self.rng, self.obs[k], self.start[k])
                for k, s in kinds.items()}  # fmt: skip
        for t in range(n_steps):
            actions: dict[str, Any] = {}
            for k, s in kinds.items():
                o = s.out
                o.obs[t] = self.obs[k]
                o.episode_starts[t] = self.start[k]
                o.active[t] = self.active[k]
                actions.update(zip(s.agents, s.act(t, self.obs[k]), strict=True))
            obs_d, rew, term, trunc, infos = env.step(actions)
            for k, s in kinds.items():
                r = [rew[a] for a in s.agents]
                s.out.rewards[t] = r
                self.ep_sum[k] += sum(r)
            self.ep_len += 1
            self.obs, self.active = self.rows(obs_d, infos)
            if env.agents:
                self.start = self.not_start
                continue
            self._end_episode(t, term, trunc, infos)
            t_reset = time.perf_counter()
            self.new_episode()
            reset_s += time.perf_counter() - t_reset
        for k, s in kinds.items():
            s.finish(self.obs[k], self.start[k])
            s.out.sumo_s, s.out.reset_s = sim.sumo_seconds, reset_s
            s.out.worker_s = time.perf_counter() - t_start
        return outs

    def _end_episode(self, t: int, term: dict, trunc: dict, infos: dict) -> None:
        """The episode ended at step t: its rows per kind, and a time-limit end (not a real
        one) bootstrapped from V."""
        first = next(iter(self.kinds.values())).agents[0]
        truncated = trunc[first] and not term[first]
        summary = infos[first]["episode_summary"]
        for k, s in self.kinds.items():
            if truncated:
                s.terminal.append((t, self.obs[k]))
            s.out.episodes.append({"r": self.ep_sum[k] / s.n, "l": self.ep_len, **summary})


def _worker(conn, env_kwargs: dict[str, Any], env_seed: int, noise_seed: list[int]) -> None:
    # Its own process group (with any SUMO it starts over traci), so that RolloutWorkers can
    # kill a hung worker and everything it started at once (os.killpg).
    os.setpgrp()
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    env = None
    try:
        from marl_ems.trainers.frozen import make_training_env

        env = make_training_env(env_kwargs)  # frozen kinds' agents act inside it
        episodes = _Episodes(env, noise_seed)
        episodes.new_episode(env_seed)
        conn.send(("ok", episodes.layout()))
        _serve(conn, episodes)
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass
    except Exception as e:  # noqa: BLE001 - report anything to the trainer, as text
        with contextlib.suppress(BrokenPipeError, OSError):
            conn.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    finally:
        if env is not None:
            env.close()
        conn.close()


def _serve(conn, episodes: _Episodes) -> None:
    """The trainer's commands until ``close``: ``rollout`` (params, n_steps) -> the rollouts."""
    while True:
        cmd, data = conn.recv()
        if cmd == "close":
            conn.send(("ok", None))
            return
        if cmd != "rollout":
            conn.send(("error", f"unknown command {cmd!r}"))
            continue
        params, n_steps = data
        conn.send(("ok", episodes.rollout(params, n_steps)))

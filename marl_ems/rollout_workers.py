"""Rollout workers: one SUMO per process, each running the current policy itself.

Stepping an env in another process costs a pipe round trip per step (about 100 us here, more
than SUMO's own step), and SB3's rollout loop adds a torch forward pass per step. So each worker
holds a numpy copy of the policy (a 3x32 MLP: microseconds per forward pass), collects a whole
rollout of ``n_steps`` on its own, and sends it back in one message: one round trip per rollout
instead of one per step. This is the rollout-worker design of RLlib; the PPO update itself stays
stable-baselines3's (``FastPPO`` in ``marl_ems.training``).

Every worker runs one env (all CAV slots, one row each, one shared policy) and is seeded
explicitly: env seed ``seed * 1000 + i`` (its env then draws a distinct SUMO ``--seed`` per
episode) and action-noise seed ``[seed, i]``. Workers ignore Ctrl-C (the trainer handles it
and closes them) and report errors as text (libsumo exceptions do not pickle).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices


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
    last_obs: np.ndarray  # (n_agents, obs_dim)
    last_episode_start: np.ndarray  # (n_agents,)
    episodes: list[dict[str, Any]]  # finished episodes: return, length, summary


def _worker(conn, env_kwargs: dict[str, Any], env_seed: int, noise_seed: list[int]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    env = None
    try:
        from marl_ems.ems_corridor_v0 import EmsCorridorEnv
        from marl_ems.policy import NumpyActorCritic

        env = EmsCorridorEnv(**env_kwargs)
        agents = env.possible_agents
        n = len(agents)
        obs_dim = env.observation_space(agents[0]).shape[0]
        rng = np.random.default_rng(noise_seed)
        obs_d, _ = env.reset(seed=env_seed)
        obs = np.stack([obs_d[a] for a in agents])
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
            net = NumpyActorCritic(params)
            out = Rollout(
                obs=np.zeros((n_steps, n, obs_dim), np.float32),
                actions=np.zeros((n_steps, n, 1), np.float32),
                rewards=np.zeros((n_steps, n), np.float32),
                terminal_values=np.zeros((n_steps, n), np.float32),
                episode_starts=np.zeros((n_steps, n), np.float32),
                values=np.zeros((n_steps, n), np.float32),
                log_probs=np.zeros((n_steps, n), np.float32),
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
                act = actions[t]
                act += mean(obs)
                # Unclipped samples are stored (PPO's log-probs refer to them); the env clips.
                obs_d, rew, term, trunc, infos = env.step(dict(zip(agents, act, strict=True)))
                out.rewards[t] = [rew[a] for a in agents]
                ep_sum += sum(rew.values())
                ep_len += 1
                obs = np.stack([obs_d[a] for a in agents])
                if env.agents:
                    start = not_start
                    continue
                # The episode ended. A time-limit end is not a real one: bootstrap from V.
                if trunc[agents[0]] and not term[agents[0]]:
                    terminal.append((t, obs))
                out.episodes.append(
                    {"r": ep_sum / n, "l": ep_len, **infos[agents[0]]["episode_summary"]}
                )
                obs_d, _ = env.reset()
                obs = np.stack([obs_d[a] for a in agents])
                start = is_start
                ep_sum = 0.0
                ep_len = 0
            flat = out.obs.reshape(n_steps * n, obs_dim)
            out.values[:] = net.value(flat).reshape(n_steps, n)
            out.log_probs[:] = (-0.5 * noise**2 - net.log_std - 0.5 * np.log(2 * np.pi)).sum(axis=2)
            for t, term_obs in terminal:
                out.terminal_values[t] = net.value(term_obs)
            out.last_obs, out.last_episode_start = obs, start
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


class RolloutWorkers(VecEnv):
    """``num_workers`` processes x CAV slots. Looks like a VecEnv to SB3 (spaces, num_envs) but
    is driven by ``collect(params, n_steps)``; per-step stepping is deliberately absent."""

    def __init__(self, env_kwargs: dict[str, Any], num_workers: int, seed: int) -> None:
        if num_workers < 1:
            raise ValueError(f"workers must be >= 1, got {num_workers}")
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        for i in range(num_workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(
                target=_worker, args=(child, env_kwargs, seed * 1000 + i, [seed, i]), daemon=True
            )
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
        self._closed = False
        try:
            first = [self._recv(c) for c in self._conns]
        except BaseException:
            self.close()
            raise
        n, obs_dim, obs_space, act_space = first[0]
        self.num_workers = num_workers
        self.agents_per_worker = n
        self.obs_dim = obs_dim
        super().__init__(num_workers * n, obs_space, act_space)

    def _recv(self, conn) -> Any:
        try:
            status, payload = conn.recv()
        except (EOFError, ConnectionResetError):
            raise WorkerError("a rollout worker died (see its output above)") from None
        if status != "ok":
            raise WorkerError(payload)
        return payload

    def collect(self, params: dict[str, np.ndarray], n_steps: int) -> list[Rollout]:
        for c in self._conns:
            c.send(("rollout", (params, n_steps)))
        return [self._recv(c) for c in self._conns]

    # --- the VecEnv surface SB3 touches at set-up ---------------------------------------
    def reset(self):
        return np.zeros((self.num_envs, self.obs_dim), dtype=np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        raise NotImplementedError("RolloutWorkers collect whole rollouts: use collect()")

    def step_wait(self):
        raise NotImplementedError("RolloutWorkers collect whole rollouts: use collect()")

    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        for c in self._conns:
            try:
                c.send(("close", None))
                c.recv()
            except (BrokenPipeError, EOFError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None] * len(list(self._get_indices(indices)))
        raise AttributeError(attr_name)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise NotImplementedError

    def env_method(
        self, method_name: str, *args, indices: VecEnvIndices = None, **kwargs
    ) -> list[Any]:
        raise NotImplementedError

    def env_is_wrapped(self, wrapper_class, indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(list(self._get_indices(indices)))

    def seed(self, seed: int | None = None):
        return [None] * self.num_envs  # seeded at construction, per worker

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

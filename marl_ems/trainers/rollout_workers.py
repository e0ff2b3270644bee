"""Rollout workers: one SUMO per process, each running the current policy itself.

Stepping an env in another process costs a pipe round trip per step (about 100 us here, more
than SUMO's own step), and SB3's rollout loop adds a torch forward pass per step. So each worker
holds a numpy copy of the policy (a 3x32 MLP: microseconds per forward pass), collects a whole
rollout of ``n_steps`` on its own, and sends it back in one message: one round trip per rollout
instead of one per step. This is the rollout-worker design of RLlib; the PPO update itself stays
stable-baselines3's (its ``PPO.train()``, called by ``marl_ems.trainers.sb3``).

Every worker runs one env: every learning agent one row, grouped by kind (``cav`` slots, then
``tls`` signals when the scenario has signal agents), each kind's rows sampled by its own shared
policy (a diagonal Gaussian for CAVs, a categorical for signals), so that the trainer updates
one PPO per kind. A worker is seeded
explicitly: env seed ``seed * 1000 + i`` (its env then draws a distinct SUMO ``--seed`` per
episode) and action-noise seed ``[seed, i]``. Workers ignore Ctrl-C (the trainer handles it
and closes them) and report errors as text (libsumo exceptions do not pickle).

Hangs: with ``rollout_timeout_s`` a worker that has sent nothing that long after its start or
after ``start()`` is a WorkerError naming it, raised after every worker has been killed. Each
worker is the leader of its own process group (SUMO started over traci included), so a kill
is ``os.killpg``; on Linux a worker also dies with the process that started it (SIGKILL
included), so no worker or SUMO outlives a killed trainer.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import signal
import time
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from marl_ems.interrupts import deferred_interrupts, exit_how
from marl_ems.trainers.worker_loop import Rollout, WorkerError, _worker

__all__ = ["Rollout", "RolloutWorkers", "SpacesVecEnv", "WorkerError", "death_message"]

# How long close() waits for workers to finish an uncollected rollout and say goodbye when no
# rollout_timeout_s is set; then they are killed (the rollout is thrown away anyway).
CLOSE_WAIT_S = 60.0


def death_message(i: int, proc: mp.process.BaseProcess) -> str:
    """What is known of a worker whose pipe closed: index, pid, exit code or signal (a
    SIGKILL, e.g. from the kernel's out-of-memory killer, leaves no output of its own)."""
    how = exit_how(proc)
    if proc.exitcode is not None and proc.exitcode > 0:  # (a signal's is < 0)
        how += " (its traceback, if any, is above)"
    return f"rollout worker {i} (pid {proc.pid}) {how}"


class SpacesVecEnv(VecEnv):
    """Only what SB3's PPO reads of an env when it is built (spaces, the number of rows):
    stepping is the rollout workers' (start/finish), never SB3's."""

    def __init__(self, num_envs: int, obs_space: Any, act_space: Any, obs_dim: int) -> None:
        self.obs_dim = obs_dim
        super().__init__(num_envs, obs_space, act_space)

    def reset(self):
        return np.zeros((self.num_envs, self.obs_dim), dtype=np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        raise NotImplementedError("RolloutWorkers collect whole rollouts: start()/finish()")

    def step_wait(self):
        raise NotImplementedError("RolloutWorkers collect whole rollouts: start()/finish()")

    def close(self) -> None:
        pass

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


class RolloutWorkers(SpacesVecEnv):
    """``num_workers`` processes x CAV slots. Looks like a VecEnv to SB3 (spaces, num_envs) but
    is driven by ``start(params, n_steps)`` and ``finish()``; per-step stepping is deliberately
    absent."""

    def __init__(
        self,
        env_kwargs: dict[str, Any],
        num_workers: int,
        seed: int,
        rollout_timeout_s: float | None = None,
    ) -> None:
        if num_workers < 1:
            raise ValueError(f"workers must be >= 1, got {num_workers}")
        if rollout_timeout_s is not None and not (
            isinstance(rollout_timeout_s, int | float)
            and math.isfinite(rollout_timeout_s)
            and rollout_timeout_s > 0
        ):
            raise ValueError(
                f"rollout_timeout_s must be a number of seconds > 0 or None, got "
                f"{rollout_timeout_s!r}"
            )
        self.rollout_timeout_s = rollout_timeout_s
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        self._closed = False
        self._in_flight = False
        try:
            # a Ctrl-C or SIGTERM while a worker is spawned waits for its start: cut between
            # the fork and the hand-over, the child prints multiprocessing's EOFError
            with deferred_interrupts():
                for i in range(num_workers):
                    parent, child = ctx.Pipe()
                    p = ctx.Process(target=_worker, daemon=True,
                                    args=(child, env_kwargs, seed * 1000 + i, [seed, i]))  # fmt: skip
                    p.start()
                    child.close()
                    self._conns.append(parent)
                    self._procs.append(p)
            self._deadline = self._deadline_from_now()  # the envs' start counts as a rollout
            first = [self._recv(i, "while starting its env") for i in range(num_workers)]
        except BaseException:
            self.close()
            raise
        # kind -> (agents, obs_dim, observation space, action space); the first kind (cav
        # when it learns) is the VecEnv's own face, every kind has a view()
        self.kinds: dict[str, tuple[list[str], int, Any, Any]] = first[0]
        self.primary = next(iter(self.kinds))
        agents, obs_dim, obs_space, act_space = self.kinds[self.primary]
        self.num_workers = num_workers
        self.agents_per_worker = len(agents)
        self.obs_dim = obs_dim
        super().__init__(num_workers * len(agents), obs_space, act_space, obs_dim)

    def _deadline_from_now(self) -> float | None:
        t = self.rollout_timeout_s
        return None if t is None else time.monotonic() + t

    def _recv(self, i: int, during: str = "during a rollout") -> Any:
        if self._deadline is not None and not self._conns[i].poll(
            max(self._deadline - time.monotonic(), 0.0)
        ):
            pid = self._procs[i].pid
            self.kill()
            raise WorkerError(
                f"rollout worker {i} (pid {pid}) sent nothing for {self.rollout_timeout_s:g} s "
                f"{during} (rollout_timeout_s = {self.rollout_timeout_s:g}): it hangs; all "
                f"{len(self._procs)} workers were killed"
            )
        try:
            status, payload = self._conns[i].recv()
        except (EOFError, ConnectionResetError):
            raise WorkerError(death_message(i, self._procs[i])) from None
        if status != "ok":
            raise WorkerError(f"rollout worker {i} (pid {self._procs[i].pid}): {payload}")
        return payload

    def view(self, kind: str) -> SpacesVecEnv:
        """A VecEnv of one kind's spaces and rows (all workers), for its SB3 model."""
        agents, obs_dim, obs_space, act_space = self.kinds[kind]
        return SpacesVecEnv(self.num_workers * len(agents), obs_space, act_space, obs_dim)

    def start(self, params: dict[str, Any], n_steps: int) -> None:
        """Send every worker the policies (kind -> weights; a single kind's weights alone
        also do) and let it collect ``n_steps`` while the caller goes on (e.g. with the
        update); ``finish()`` or ``finish_kinds()`` waits for the rollouts."""
        if not all(isinstance(v, dict) for v in params.values()):
            params = {self.primary: params}
        if set(params) != set(self.kinds):
            raise ValueError(f"policies for {sorted(params)}; the workers' kinds: "
                             f"{sorted(self.kinds)}")  # fmt: skip
        if self._in_flight:
            raise RuntimeError("a rollout is already being collected: finish() it first")
        if self._closed:
            raise WorkerError("the rollout workers are closed (or were killed after an error)")
        for i, c in enumerate(self._conns):
            try:
                c.send(("rollout", (params, n_steps)))
            except (BrokenPipeError, ConnectionResetError):
                raise WorkerError(death_message(i, self._procs[i])) from None
        self._deadline = self._deadline_from_now()
        self._in_flight = True

    @property
    def in_flight(self) -> bool:
        """A rollout has been started and not yet finished."""
        return self._in_flight

    def finish_kinds(self) -> list[dict[str, Rollout]]:
        """Each worker's rollouts, kind -> Rollout."""
        if not self._in_flight:
            raise RuntimeError("no rollout is being collected: start() one first")
        self._in_flight = False
        return [self._recv(i) for i in range(len(self._conns))]

    def finish(self) -> list[Rollout]:
        """Each worker's rollout of the one kind the workers run (see finish_kinds)."""
        if len(self.kinds) > 1 and self._in_flight:
            raise RuntimeError(f"the workers run {sorted(self.kinds)}: use finish_kinds()")
        return [r[self.primary] for r in self.finish_kinds()]

    def close(self) -> None:
        """Ask every worker to close its env (an uncollected rollout is taken and dropped
        first); workers that do not answer within rollout_timeout_s (else CLOSE_WAIT_S) are
        killed with their process groups."""
        if getattr(self, "_closed", True):
            return
        self._closed = True
        wait = self.rollout_timeout_s if self.rollout_timeout_s is not None else CLOSE_WAIT_S
        deadline = time.monotonic() + wait
        in_flight, self._in_flight = self._in_flight, False
        for c in self._conns:
            try:
                if in_flight and c.poll(max(deadline - time.monotonic(), 0.0)):
                    c.recv()
                c.send(("close", None))
                if c.poll(max(deadline - time.monotonic(), 0.0)):
                    c.recv()
            except (BrokenPipeError, EOFError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=max(deadline - time.monotonic(), 1.0))
        self.kill()

    def kill(self) -> None:
        """SIGKILL every worker still alive, with its process group (a SUMO it started over
        traci), and reap them. Idempotent; the workers cannot be used afterwards."""
        self._closed = True
        self._in_flight = False
        for p in self._procs:
            if p.exitcode is not None:
                continue
            try:
                os.killpg(p.pid, signal.SIGKILL)  # its group: the worker made itself leader
            except (ProcessLookupError, PermissionError):
                # not yet its own group (killed while starting): the worker alone
                with contextlib.suppress(OSError):
                    p.kill()
        for p in self._procs:
            p.join(timeout=5)
        for c in self._conns:
            c.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

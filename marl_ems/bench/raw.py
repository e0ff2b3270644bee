"""Raw SUMO stepping, the benchmarks' reference: plain libsumo steps of the episodes the env
would start (nothing subscribed or read), in this process or in several at once; and the
benchmarks' check of their rounds."""

from __future__ import annotations

import statistics
import time
from queue import Empty

from marl_ems.env.corridor import EmsCorridorEnv


def raw_episode(sim, seed: int, plan, steps: int) -> float:
    """Steps/s of plain SUMO stepping (nothing subscribed or read) of one episode: SUMO
    restarted with ``--seed seed`` and the start state ``plan``; the stepping time only."""
    sim.reset(seed, plan, subscribe=False, restart=True)
    t = time.perf_counter()
    for _ in range(steps):
        sim.raw_step()
    return steps / (time.perf_counter() - t)


def raw_rates(cfg, episodes: int, first_seed: int = 10_000) -> list[float]:
    """Raw stepping of ``episodes`` episodes as the env would start them from ``cfg`` (its
    start states, per-episode SUMO seeds), each ``cfg.sim.horizon`` steps."""
    env = EmsCorridorEnv(cfg)
    try:
        rates = []
        for ep in range(episodes):
            env.reset(seed=first_seed + ep)  # a seeded reset: SUMO restarts with this seed
            rates.append(raw_episode(env.simulation, env.sumo_seed, env.start_plan,
                                      cfg.sim.horizon))  # fmt: skip
        return rates
    finally:
        env.close()


def _raw_rates_child(cfg, episodes: int, first_seed: int, barrier, queue) -> None:
    try:
        barrier.wait()  # every process steps at the same time (broken if one never arrives)
        queue.put(statistics.median(raw_rates(cfg, episodes, first_seed)))
    except Exception as e:  # noqa: BLE001 - reported to the parent, which would wait otherwise
        queue.put(f"{type(e).__name__}: {e}")


def raw_parallel_rate(cfg, processes: int, episodes: int) -> float:
    """Total raw steps/s of ``processes`` SUMOs stepping at once, one per process (as the
    rollout workers run): what the cores give SUMO alone, without env, policy or update."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(processes, timeout=120), ctx.Queue()
    procs = [
        ctx.Process(
            target=_raw_rates_child, args=(cfg, episodes, 20_000 + 1000 * i, barrier, queue)
        )
        for i in range(processes)
    ]
    for p in procs:
        p.start()
    rates: list[float | str] = []
    deadline = time.monotonic() + 900
    try:
        while len(rates) < processes:
            try:
                rates.append(queue.get(timeout=1.0))
            except Empty:
                # a process killed outright (e.g. by a signal) sends nothing: do not wait for it
                dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise RuntimeError(
                        f"a raw-stepping process died (exit code {dead[0]})"
                    ) from None
                if time.monotonic() > deadline:
                    raise RuntimeError("raw stepping in parallel took over 15 minutes") from None
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    failed = [r for r in rates if isinstance(r, str)]
    if failed:
        raise RuntimeError(f"raw stepping failed in a benchmark process: {failed[0]}")
    return sum(rates)


def check_rounds(episodes: int, flag: str = "--episodes") -> None:
    """A benchmark's rounds: at least one (its figures are medians over them), checked before
    any SUMO starts."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"{flag} must be at least 1 (the benchmark reports medians over its "
                         f"rounds), got {episodes!r}")  # fmt: skip

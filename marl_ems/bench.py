"""Benchmarks that print figures (never timed tests).

``bench_env``: env steps/s over 600-step episodes next to raw libsumo stepping of the same
generated scenario and start state, measured in the same process, and the env's reset time.
``bench_soak``: memory and processes over many episodes (one env, then the evaluate pool).
``bench_sweep``: the default sweep's wall time, on the local pool and (``backend="ray"``) on Ray.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from queue import Empty
from typing import Any

import numpy as np

from marl_ems.config import load_scenario
from marl_ems.env.corridor import EmsCorridorEnv
from marl_ems.start_state import EMS_ID


def _raw_episode(sim, seed: int, plan, steps: int) -> float:
    """Steps/s of plain SUMO stepping (nothing subscribed or read) of one episode: SUMO
    restarted with ``--seed seed`` and the start state ``plan``; the stepping time only."""
    sim.reset(seed, plan, subscribe=False, restart=True)
    t = time.perf_counter()
    for _ in range(steps):
        sim.raw_step()
    return steps / (time.perf_counter() - t)


def _raw_rates(cfg, episodes: int, first_seed: int = 10_000) -> list[float]:
    """Raw stepping of ``episodes`` episodes as the env would start them from ``cfg`` (its
    start states, per-episode SUMO seeds), each ``cfg.sim.horizon`` steps."""
    env = EmsCorridorEnv(cfg)
    try:
        rates = []
        for ep in range(episodes):
            env.reset(seed=first_seed + ep)  # a seeded reset: SUMO restarts with this seed
            rates.append(_raw_episode(env.simulation, env.sumo_seed, env.start_plan,
                                      cfg.sim.horizon))  # fmt: skip
        return rates
    finally:
        env.close()


def _raw_rates_child(cfg, episodes: int, first_seed: int, barrier, queue) -> None:
    try:
        barrier.wait()  # every process steps at the same time (broken if one never arrives)
        queue.put(statistics.median(_raw_rates(cfg, episodes, first_seed)))
    except Exception as e:  # noqa: BLE001 - reported to the parent, which would wait otherwise
        queue.put(f"{type(e).__name__}: {e}")


def _raw_parallel_rate(cfg, processes: int, episodes: int) -> float:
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


def bench_env(
    scenario: str = "paper_1x2", episodes: int = 10, steps: int = 600
) -> dict[str, float]:
    """Env steps/s next to raw libsumo stepping, interleaved episode by episode in one process.

    Each round runs the same start state and SUMO seed three ways: raw (plain SUMO stepping,
    no subscriptions, nothing read), the env with idle actions (None: SUMO's IDM drives the
    CAV, so exactly the raw run's traffic and the ratio is the env's own cost), and the env
    commanding a = +1 m/s^2 (adds setSpeed, on slightly different traffic). Interleaving and
    per-round ratios cancel the slow drifts of a shared machine's speed.
    """
    check_rounds(episodes)
    # Run the full horizon whatever happens, so both sides step the same 600 steps.
    cfg = load_scenario(scenario, {"sim.end_on_clear": False, "sim.horizon": steps})
    env = EmsCorridorEnv(cfg)
    idle = dict.fromkeys(env.possible_agents, None)
    cmd = {a: np.full(1, 1.0 / 3.0, dtype=np.float32) for a in env.possible_agents}
    raw, env_r, cmd_r, resets = [], [], [], []
    try:
        env.reset(seed=0)  # the first reset starts SUMO; later ones reload it
        for ep in range(episodes):
            for kind in ("raw", "idle", "cmd"):
                t = time.perf_counter()
                env.reset(seed=1000 + ep)
                resets.append(time.perf_counter() - t)
                if kind == "raw":  # the same start state and seed, nothing subscribed
                    raw.append(_raw_episode(env.simulation, env.sumo_seed, env.start_plan, steps))
                    continue
                action = idle if kind == "idle" else cmd
                t = time.perf_counter()
                n = 0
                while env.agents and n < steps:
                    env.step(action)
                    n += 1
                (env_r if kind == "idle" else cmd_r).append(n / (time.perf_counter() - t))
    finally:
        env.close()
    fast = _fast_reset_ms(cfg, episodes)
    med = statistics.median
    out = {
        "fast_reset_ms": fast,
        "raw_steps_per_s": med(raw),
        "env_steps_per_s": med(env_r),
        "ratio": med(e / r for e, r in zip(env_r, raw, strict=True)),
        "env_commanded_steps_per_s": med(cmd_r),
        "commanded_ratio": med(e / r for e, r in zip(cmd_r, raw, strict=True)),
        "reset_ms": 1000 * med(resets),
    }
    print(f"scenario {cfg.name}: {episodes} rounds x {steps} steps, medians (ratios per round)")
    print(f"  raw libsumo stepping            : {out['raw_steps_per_s']:8.0f} steps/s")
    print(
        f"  env, idle CAV (same traffic)    : {out['env_steps_per_s']:8.0f} steps/s   "
        f"({out['ratio']:.2f}x raw)"
    )
    print(
        f"  env, commanded CAV              : {out['env_commanded_steps_per_s']:8.0f} steps/s   "
        f"({out['commanded_ratio']:.2f}x raw)"
    )
    print(f"  env reset (SUMO restarts, seeded): {out['reset_ms']:8.1f} ms")
    print(f"  env reset (sim.fast_reset reload): {fast:8.1f} ms")
    return out


def _fast_reset_ms(cfg, episodes: int) -> float:
    """Median time of an unseeded reset with sim.fast_reset (SUMO's saved empty state is
    reloaded), each after a 240-step episode."""
    env = EmsCorridorEnv(cfg, fast_reset=True)
    idle = dict.fromkeys(env.possible_agents, None)
    times = []
    try:
        env.reset(seed=0)
        for _ in range(episodes):
            for _ in range(240):
                env.step(idle)
            t = time.perf_counter()
            env.reset()
            times.append(time.perf_counter() - t)
    finally:
        env.close()
    return 1000 * statistics.median(times)


def _timed_sweep(scenario: str, seeds: int, workers: int, backend: str = "local",
                 address: str | None = None) -> tuple[float, dict]:  # fmt: skip
    """Wall time and manifest of the default sweep (idle, shockwave, oracle x default grid x
    seeds) into a temporary folder, worker start-up included."""
    import json
    import tempfile
    from pathlib import Path

    from marl_ems.evaluate import evaluate

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        path = evaluate(
            scenario, ["idle", "shockwave", "oracle"], seeds=seeds, workers=workers, out=tmp,
            progress=False, backend=backend, address=address,
        )  # fmt: skip
        wall = time.perf_counter() - t
        return wall, json.loads((Path(path).parent / "manifest.json").read_text())


def tree_cpu_s() -> float:
    """CPU seconds (user + system) this process and its living descendants have used: a
    pool's workers, or a local Ray's GCS, raylet, agents and workers (Ray started from here
    runs them as its children)."""
    from pathlib import Path

    tick = os.sysconf("SC_CLK_TCK")
    parent, cpu = {}, {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # gone meanwhile
        parent[int(d.name)] = int(fields[1])
        cpu[int(d.name)] = int(fields[11]) + int(fields[12])  # utime, stime
    tree, grew = {os.getpid()}, True
    while grew:
        more = {pid for pid, pp in parent.items() if pp in tree} - tree
        tree |= more
        grew = bool(more)
    return sum(cpu.get(pid, 0) for pid in tree) / tick


def _steady_episode_s(scenario: str, seeds: int, workers: int, backend: str,
                      address: str | None) -> tuple[float, float]:  # fmt: skip
    """Wall and CPU seconds per episode once every worker has returned its first row (the
    CPU of this process's tree, so not of a cluster's nodes): the sweep's simulated
    tasks straight through the backend's runner (no results folder), so neither the pool's
    spawn nor Ray's worker start-up is counted."""
    import contextlib

    from marl_ems.episodes import SWEEP_WORK, Task, parse_grid, sumo_seed_for
    from marl_ems.pool import run_pool

    cfg = load_scenario(scenario)
    tasks = [Task(i, a, d, c, s, sumo_seed_for(cfg.evaluation.base_seed, i, s), False)
             for c in ("idle", "shockwave") for i, (a, d) in enumerate(parse_grid(cfg, "default"))
             for s in range(seeds)]  # fmt: skip
    if backend == "ray":
        from marl_ems.evaluate_ray import run_ray

        rows = run_ray(cfg, tasks, workers, {}, address, {})
    else:
        rows = run_pool(cfg, tasks, workers, {}, SWEEP_WORK)
    k = min(workers, len(tasks) - 1)  # the first row of each worker: start-up behind it
    marks: dict[int, tuple[float, float]] = {}
    with contextlib.closing(rows):  # sampled before closing: the pool's workers exit then
        for n, _ in enumerate(rows, 1):
            if n in (k, len(tasks)):
                marks[n] = (time.perf_counter(), tree_cpu_s())
    (t0, c0), (t1, c1) = marks[k], marks[len(tasks)]
    return (t1 - t0) / (len(tasks) - k), (c1 - c0) / (len(tasks) - k)


def bench_sweep(scenario: str = "paper_1x2", seeds: int = 5, workers: int = 2,
                backend: str = "local", address: str | None = None,
                rounds: int = 3) -> dict[str, float]:  # fmt: skip
    """Wall time of the default sweep on the local pool; with ``backend="ray"`` the same
    sweep then on Ray (a local Ray with ``workers`` CPUs, or the cluster at ``address``),
    timed end to end with and without ray.init, and both backends' steady-state time per
    episode (``rounds`` interleaved passes each): Ray's overhead per episode against the
    pool."""
    from marl_ems.evaluate import check_backend

    check_backend(backend, address)
    wall, m = _timed_sweep(scenario, seeds, workers)
    sims = m["rows_total"] * 2 // 3
    out = {"wall_s": wall, "rows": m["rows_total"], "episodes_per_s": sims / wall}
    print(
        f"sweep {scenario}: {m['rows_total']} rows ({sims} simulated episodes of "
        f"{m['config']['evaluation']['episode_steps']} steps + oracle) on {workers} workers: "
        f"{wall:.1f} s, {out['episodes_per_s']:.1f} episodes/s"
    )
    if backend != "ray":
        return out
    import ray

    from marl_ems.evaluate_ray import ray_session

    t = time.perf_counter()
    with ray_session(address, workers):  # timed apart: the sweeps below find Ray started
        init = time.perf_counter() - t
        cpus = int(ray.cluster_resources().get("CPU", 0))
        ray_wall, rm = _timed_sweep(scenario, seeds, workers, "ray", address)
        # interleaved rounds, medians: this machine's speed drifts over seconds
        steady: dict[str, list[tuple[float, float]]] = {"local": [], "ray": []}
        for _ in range(rounds):
            for b in ("local", "ray"):
                steady[b].append(_steady_episode_s(scenario, seeds, workers, b, address))
    med = {b: [statistics.median(v[i] for v in steady[b]) for i in (0, 1)] for b in steady}
    (local_ep, local_cpu), (ray_ep, ray_cpu) = med["local"], med["ray"]
    total = init + ray_wall
    out.update(ray_init_s=init, ray_wall_s=ray_wall, ray_cpus=cpus,
               ray_episodes_per_s=sims / total, ray_episodes_per_s_after_init=sims / ray_wall,
               local_steady_ms=1000 * local_ep, ray_steady_ms=1000 * ray_ep,
               overhead_pct=100 * (ray_ep - local_ep) / local_ep,
               end_to_end_pct=100 * (total - wall) / wall,
               after_init_pct=100 * (ray_wall - wall) / wall)  # fmt: skip
    nodes = ", ".join(f"{n['ip']}: {n['tasks']}" for n in rm["ray"]["nodes"].values())
    print(f"  on Ray ({address or 'local'}, {cpus} CPUs; tasks per node {nodes}): ray.init "
          f"{init:.1f} s, then the sweep {ray_wall:.1f} s, {sims / ray_wall:.1f} episodes/s "
          f"({sims / total:.1f} with ray.init)")  # fmt: skip
    print(f"  end to end vs the pool: {out['after_init_pct']:+.1f} % after ray.init, "
          f"{out['end_to_end_pct']:+.1f} % with it (each backend's start-up included)")  # fmt: skip
    ms = {b: ", ".join(f"{1000 * v[0]:.1f}" for v in steady[b]) for b in steady}
    print(f"  steady state, wall per episode (after each worker's first row; {rounds} "
          f"interleaved rounds, median): pool {1000 * local_ep:.1f} ms ({ms['local']}), Ray "
          f"{1000 * ray_ep:.1f} ms ({ms['ray']}): Ray's overhead per episode "
          f"{out['overhead_pct']:+.1f} % (target < 10 %)")  # fmt: skip
    if address is None:  # a cluster's processes are not this session's: not counted
        out.update(local_cpu_ms=1000 * local_cpu, ray_cpu_ms=1000 * ray_cpu,
                   cpu_overhead_pct=100 * (ray_cpu - local_cpu) / local_cpu)  # fmt: skip
        print(f"  steady state, CPU per episode (every process: driver, workers, and Ray's "
              f"raylet, GCS, agents): pool {1000 * local_cpu:.1f} ms, Ray {1000 * ray_cpu:.1f} "
              f"ms: {out['cpu_overhead_pct']:+.1f} %")  # fmt: skip
    return out


def bench_train(scenario: str = "paper_1x2", steps: int = 40_000, workers: int = 2,
                baseline: bool = True, overrides: dict | None = None) -> dict[str, float]:  # fmt: skip
    """End-to-end training env-steps/s next to one core's raw libsumo stepping of the same
    scenario, measured in the same run: marl-ems's rollout workers (policy in the workers, one
    message per rollout) and, for reference, the straightforward SB3 + SuperSuit per-step setup
    (one process per simulation, a policy call and a pipe round trip per step)."""
    from marl_ems.trainers.config import default_train_config_path, load_train_config

    # the env benchmark's episode (the scenario's own start state, 600 steps), for reference
    cfg = load_scenario(scenario, {"sim.end_on_clear": False, "sim.horizon": 600})
    raw_bench = statistics.median(_raw_rates(cfg, 5))
    tcfg = load_train_config(
        default_train_config_path(scenario),
        {**(overrides or {}), "scenario": scenario, "total_steps": steps, "workers": workers,
         "eval_every": 0, "checkpoint_every": 10**9},
    )  # fmt: skip
    rows, wall, raw_before, raw_after = _timed_training(tcfg, scenario)
    train_scfg = load_scenario(scenario, tcfg.scenario_overrides or None)
    raw_par = _raw_parallel_rate(train_scfg, workers, 10)
    out = _train_figures(rows, tcfg, workers, raw_before + raw_after, raw_par, wall)
    out["raw_bench_steps_per_s"] = raw_bench
    _print_train(out, tcfg, scenario, workers, overrides, len(rows) - 1,
                 statistics.median(raw_before), statistics.median(raw_after))  # fmt: skip
    if tcfg.ppo.overlap_update:  # the bounds assume the workers wait for the update
        for k in ("ceiling_steps_per_s", "ceiling_traffic_steps_per_s",
                  "overlap_bound_steps_per_s"):  # fmt: skip
            del out[k]
    _print_targets(out["update_s"] * 2048 / out["per_rollout"],
                   out["train_loop_steps_per_s"] / out["raw_steps_per_s"], out["rest_us"])  # fmt: skip
    if baseline:
        rate = _supersuit_sb3_rate(scenario, tcfg, min(steps, 20_000), workers)
        out["supersuit_sb3_steps_per_s"] = rate
        print(f"  SB3 PPO + SuperSuit, per-step IPC    : {rate:8.0f} steps/s   "
              f"({rate / out['raw_steps_per_s']:.2f}x raw)")  # fmt: skip
    return out


def _timed_training(tcfg, scenario: str) -> tuple[list[dict[str, str]], float, list[float],
                                                     list[float]]:  # fmt: skip
    """(progress.csv rows, wall s, raw rates before, after) of one timed training run. The
    fair reference is raw stepping of the episodes training runs (its start ranges and episode
    length: a queue discharging through both signals, heavier than the env benchmark's
    600-step episode), measured before and after: this shared machine's speed drifts."""
    import csv
    import tempfile
    from pathlib import Path

    from marl_ems.trainers.sb3 import train

    train_scfg = load_scenario(scenario, tcfg.scenario_overrides or None)
    raw_before = _raw_rates(train_scfg, 10)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        train(tcfg, Path(tmp) / "run", progress=False)
        wall = time.perf_counter() - t
        with open(Path(tmp) / "run" / "progress.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
    return rows, wall, raw_before, _raw_rates(train_scfg, 10)


def _train_figures(rows: list[dict[str, str]], tcfg, workers: int, raws: list[float],
                   raw_par: float, wall: float) -> dict[str, float]:  # fmt: skip
    """The benchmark's figures from a run's progress rows (medians over the rollouts after the
    first) and the raw rates."""
    raw = statistics.median(raws)

    def med(key: str) -> float:
        return statistics.median(float(r[key]) for r in rows[1:])

    done = int(rows[-1]["steps"])
    update, n_w = med("update_s"), tcfg.ppo.n_steps  # env steps per worker per rollout
    # per worker step (us): the whole rollout, SUMO's own step, resets
    w_us, sumo_us, reset_us = (1e6 * med(k) / n_w
                               for k in ("worker_s", "worker_sumo_s", "worker_reset_s"))  # fmt: skip
    per_rollout = n_w * workers  # env steps (one CAV row each in these scenarios)
    cores = os.cpu_count() or 1
    return {
        "raw_steps_per_s": raw, "raw_parallel_steps_per_s": raw_par,
        "train_steps_per_s": done / wall, "train_loop_steps_per_s": med("steps_per_s"),
        "update_s": update, "collect_s": med("collect_s"), "steps": done,
        # sync PPO if env, policy and resets cost nothing: the SUMOs at the parallel raw rate,
        # then the measured update while they wait
        "ceiling_steps_per_s": per_rollout / (per_rollout / raw_par + update),
        # the same with SUMO's step at its in-training cost (a learning policy's traffic)
        "ceiling_traffic_steps_per_s": per_rollout / (n_w * sumo_us / 1e6 + update),
        "worker_step_us": w_us, "worker_sumo_us": sumo_us, "worker_reset_us": reset_us,
        "raw_parallel_step_us": 1e6 * workers / raw_par,
        # async PPO (a policy lag) at best spreads workers' and update's time over the cores
        "overlap_bound_steps_per_s": per_rollout / ((workers * n_w * w_us / 1e6 + update)
                                                    / min(cores, workers + 1)),
        "rest_us": w_us - sumo_us - reset_us, "per_rollout": per_rollout,
    }  # fmt: skip


def _print_train(f: dict[str, float], tcfg, scenario: str, workers: int, overrides: dict | None,
                 rollouts: int, raw_before: float, raw_after: float) -> None:  # fmt: skip
    """bench --train's report of _train_figures."""
    raw, loop, raw_par = (
        f["raw_steps_per_s"],
        f["train_loop_steps_per_s"],
        f["raw_parallel_steps_per_s"],
    )
    print(f"training benchmark, {scenario}, {workers} workers, {f['steps']} steps"
          + (f", {overrides}" if overrides else ""))  # fmt: skip
    print(
        f"  raw libsumo, env benchmark episode   : {f['raw_bench_steps_per_s']:8.0f} steps/s   (for reference)"
    )
    print(f"  raw libsumo, training's episodes, one core: {raw:8.0f} steps/s   (the 1.00x below; "
          f"before {raw_before:.0f}, after {raw_after:.0f})")  # fmt: skip
    e2e = f["train_steps_per_s"]
    print(
        f"  marl-ems train, end to end           : {e2e:8.0f} steps/s   ({e2e / raw:.2f}x raw; start-up included)"
    )
    print(f"  marl-ems train, rollout + update loop: {loop:8.0f} steps/s   ({loop / raw:.2f}x raw)")
    kind = "SB3's update" if tcfg.ppo.update == "sb3" else "update (ppo.update fast)"
    print(f"    per {f['per_rollout']}-step rollout: collect {f['collect_s']:.3f} s, {kind} "
          f"{f['update_s']:.3f} s (medians over {rollouts} rollouts)")  # fmt: skip
    print(f"  raw libsumo, {workers} processes at once   : {raw_par:8.0f} steps/s   "
          f"({raw_par / raw:.2f}x one core)")  # fmt: skip
    sync = not tcfg.ppo.overlap_update
    if sync:
        c = f["ceiling_steps_per_s"]
        print(f"  ceiling: those SUMOs + the update    : {c:8.0f} steps/s   ({c / raw:.2f}x raw; "
              "env, policy and resets free)")  # fmt: skip
    print(f"  a worker's step while collecting     : {f['worker_step_us']:8.1f} us = SUMO's own step "
          f"{f['worker_sumo_us']:.1f} (raw, {workers} at once: {f['raw_parallel_step_us']:.1f}) + resets "
          f"{f['worker_reset_us']:.1f} + env, policy, rest {f['rest_us']:.1f}")  # fmt: skip
    if not sync:
        print("  (ppo.overlap_update: the update ran during the collection; no bounds printed)")
        return
    ct, ob = f["ceiling_traffic_steps_per_s"], f["overlap_bound_steps_per_s"]
    cores = min(os.cpu_count() or 1, workers + 1)
    print(f"  ceiling at SUMO's in-training cost   : {ct:8.0f} steps/s   ({ct / raw:.2f}x raw; "
          "the policy's traffic, env, policy and resets free)")  # fmt: skip
    print(f"  bound if the update overlapped       : {ob:8.0f} steps/s   ({ob / raw:.2f}x raw; "
          f"async PPO, a policy lag: workers' and update's time over {cores} cores)")  # fmt: skip


# The speed targets of the training loop (issue 21), as bench --train checks them.
TARGET_UPDATE_S = 0.04  # per 2048-sample rollout (10 epochs x 4 minibatches of 512)
TARGET_LOOP_X_RAW = 0.8  # rollout + update against one core's raw libsumo rate
TARGET_REST_US = 60.0  # env + policy + rest per worker step


def _print_targets(update_2048: float, loop_x: float, rest_us: float) -> None:
    """The targets, each with the measured value and whether it is met."""

    def mark(ok: bool) -> str:
        return "met" if ok else "NOT met"

    print("  targets:")
    print(f"    update per 2048 samples <= {TARGET_UPDATE_S:.3f} s : {update_2048:.3f} s  "
          f"{mark(update_2048 <= TARGET_UPDATE_S)}")  # fmt: skip
    print(f"    rollout + update loop   >= {TARGET_LOOP_X_RAW:.2f}x raw: {loop_x:.2f}x  "
          f"{mark(loop_x >= TARGET_LOOP_X_RAW)}")  # fmt: skip
    print(f"    env + policy + rest     <= {TARGET_REST_US:.0f} us   : {rest_us:.1f} us  "
          f"{mark(rest_us <= TARGET_REST_US)}")  # fmt: skip


def _supersuit_sb3_rate(scenario: str, tcfg, steps: int, workers: int) -> float:
    import supersuit as ss
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    env = EmsCorridorEnv(
        scenario, **{k.replace(".", "__"): v for k, v in tcfg.scenario_overrides.items()}
    )
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(vec, workers, num_cpus=workers, base_class="stable_baselines3")
    p = tcfg.ppo
    model = PPO("MlpPolicy", vec, n_steps=p.n_steps, batch_size=p.batch_size, n_epochs=p.n_epochs,
                learning_rate=p.learning_rate, gamma=p.gamma, device="cpu",
                policy_kwargs={"net_arch": {"pi": list(p.net_arch), "vf": list(p.net_arch)}})  # fmt: skip
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    rate = model.num_timesteps / (time.perf_counter() - t)
    vec.close()
    return rate


def bench_penetration(scenario: str = "paper_1x2", episodes: int = 5, steps: int = 240,
                      rate: float = 0.5, max_cavs: int = 64) -> dict[str, float]:  # fmt: skip
    """Env steps/s at penetration ``rate`` next to p = 0 (same slots), in the same run, every
    CAV commanded (a = +1 m/s^2). SUMO's own step time is measured apart, so the per-step
    ratio splits into what SUMO itself needs for the extra CAVs (their commands, leader and
    follower subscriptions, different traffic) and what the env adds."""
    check_rounds(episodes)
    clock = time.perf_counter
    per: dict[float, dict[str, list[float]]] = {
        p: {"rates": [], "sumo_us": [], "cavs": []} for p in (0.0, rate)
    }
    # Rounds of one episode at each rate, interleaved (the machine's speed drifts); one
    # libsumo per process, so each episode gets a fresh env (its start-up is not timed).
    for ep in range(episodes):
        for p in (0.0, rate):
            env = EmsCorridorEnv(scenario, placement="penetration", penetration=p,
                                 num_cavs=max_cavs, end_on_clear=False, horizon=steps)  # fmt: skip
            act = {a: np.full(1, 1 / 3, dtype=np.float32) for a in env.possible_agents}
            try:
                env.reset(seed=100 + ep)
                sim = env.simulation
                sim.sumo_seconds = 0.0  # the adapter times SUMO's own steps
                t, n, present = clock(), 0, 0
                while env.agents:
                    env.step(act)
                    n += 1
                    present += len(env.snapshot.vehicles) - (EMS_ID in env.snapshot.vehicles)
                per[p]["rates"].append(n / (clock() - t))
                per[p]["sumo_us"].append(1e6 * sim.sumo_seconds / n)
                per[p]["cavs"].append(present / n)
            finally:
                env.close()
    med = statistics.median
    out: dict[float, dict[str, float]] = {}
    for p, r in per.items():
        rate_p = med(r["rates"])
        out[p] = {"steps_per_s": rate_p, "sumo_us": med(r["sumo_us"]), "cavs": med(r["cavs"]),
                  "env_us": 1e6 / rate_p - med(r["sumo_us"])}  # fmt: skip
    a, b = out[0.0], out[rate]
    print(
        f"penetration benchmark {scenario}, {max_cavs} slots, {episodes} x {steps} steps, medians"
    )
    for p, r in out.items():
        print(f"  p = {p:<4g} : {r['steps_per_s']:8.0f} steps/s   {r['cavs']:5.1f} CAVs present; "
              f"per step SUMO {r['sumo_us']:6.1f} us + env {r['env_us']:6.1f} us")  # fmt: skip
    print(f"  per step, p = {rate:g} vs 0: {a['steps_per_s'] / b['steps_per_s']:.2f}x slower "
          f"(SUMO alone {b['sumo_us'] / a['sumo_us']:.2f}x; env alone {b['env_us'] / a['env_us']:.2f}x, "
          f"{(b['env_us'] - a['env_us']) / max(b['cavs'], 1e-9):.1f} us per CAV)")  # fmt: skip
    return {"ratio": a["steps_per_s"] / b["steps_per_s"], "p0": a, "p": b}


# --- soak: memory and processes over many episodes ------------------------------------------


def rss_mb(pid: int | str = "self") -> float | None:
    """Resident memory of a process (MB, from /proc/PID/status VmRSS); None if it is gone."""
    from pathlib import Path

    try:
        status = Path(f"/proc/{pid}/status").read_text(errors="replace")
    except OSError:
        return None
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return None  # a kernel thread, or a process between exit and reaping


def _proc_table() -> list[tuple[int, int, int, str, str]]:
    """(pid, ppid, session id, comm, cmdline) of every living process that can be read."""
    from pathlib import Path

    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        head, tail = stat.rsplit(")", 1)
        if tail.split()[0] in ("Z", "X"):  # a zombie runs nothing and holds no memory
            continue
        fields = tail.split()
        out.append((int(d.name), int(fields[1]), int(fields[3]), head.split("(", 1)[1],
                    cmd.strip()))  # fmt: skip
    return out


def process_counts() -> dict[str, int]:
    """SUMO processes (sumo, sumo-gui) of this process's session and this process's children.
    The session, not the machine: a SUMO orphaned by a dead worker keeps it (its parent becomes
    init), while other people's runs on a shared machine are not counted."""
    me, sid = os.getpid(), os.getsid(0)
    table = _proc_table()
    return {
        "sumo": sum(1 for _, _, s, comm, _ in table if s == sid and comm in ("sumo", "sumo-gui")),
        "children": sum(1 for _, ppid, _, _, _ in table if ppid == me),
    }


def growth(start: float, end: float) -> float:
    """Relative growth (end - start) / start: 100 MB -> 104 MB is 0.04."""
    return (end - start) / start


def _counts_line(before: dict[str, int], after: dict[str, int]) -> str:
    return (
        f"  processes: sumo/sumo-gui of this session {before['sumo']} before, {after['sumo']} "
        f"after; children of this process {before['children']} before, {after['children']} "
        "after"
    )


def _soak_one_env(cfg, n: int, setting: tuple[float, float]) -> dict[str, float]:
    from marl_ems.controllers import make_controller
    from marl_ems.rollout import run_episode

    before = process_counts()
    env = EmsCorridorEnv(cfg, record=True, end_on_clear=False,
                         horizon=cfg.evaluation.episode_steps)  # fmt: skip
    idle = make_controller("idle")
    mid = max(n // 2, 1)
    rss: dict[str, float] = {}
    t = time.perf_counter()
    try:
        for ep in range(1, n + 1):
            run_episode(env, idle, seed=ep, x_a=setting[0], d=setting[1])
            # start: after the first episode (libsumo's own start-up is not a leak)
            for name, at in (("start", 1), ("middle", mid), ("end", n)):
                if ep == at:
                    rss[name] = rss_mb() or math.nan
    finally:
        env.close()
    wall = time.perf_counter() - t
    after = process_counts()
    g = growth(rss["start"], rss["end"])
    print(f"one env in this process: setting x_a = {setting[0]:g}, d = {setting[1]:g}, "
          f"seeds 1..{n}")  # fmt: skip
    print(f"  RSS of this process: start (after episode 1) {rss['start']:.1f} MB, middle "
          f"(episode {mid}) {rss['middle']:.1f} MB, end (episode {n}) {rss['end']:.1f} MB: "
          f"{100 * g:+.1f} %")  # fmt: skip
    print(f"  {n / wall:.2f} episodes/s ({wall:.1f} s)")
    print(_counts_line(before, after))
    return {"growth": g, "episodes_per_s": n / wall,
            "leaked": after["sumo"] - before["sumo"] + after["children"] - before["children"]}  # fmt: skip


def _soak_pool(cfg, n: int, workers: int) -> dict[str, Any]:
    import json
    import tempfile
    import threading
    from pathlib import Path

    from marl_ems.episodes import parse_grid
    from marl_ems.evaluate import evaluate

    grid = parse_grid(cfg, "default")
    pairs = [grid[i % len(grid)] for i in range(n)]  # n rows: the grid cycled, seed 0 each
    samples: list[tuple[int, dict[int, float], float]] = []  # (rows done, worker RSS, own RSS)
    stop = threading.Event()
    me = os.getpid()

    def sample(manifest: Path) -> None:
        # evaluate() writes rows_done to its manifest every 2 s or so: the episode count.
        while not stop.wait(0.25):
            try:
                done = int(json.loads(manifest.read_text())["rows_done"])
            except (OSError, ValueError, KeyError):
                continue
            pool = {pid: rss_mb(pid) for pid, ppid, _, _, cmd in _proc_table()
                    if ppid == me and "spawn_main" in cmd}  # fmt: skip
            pool = {pid: r for pid, r in pool.items() if r is not None}
            if pool:
                samples.append((done, pool, rss_mb() or math.nan))

    before = process_counts()
    with tempfile.TemporaryDirectory() as tmp:
        manifest = Path(tmp) / cfg.name / "manifest.json"
        sampler = threading.Thread(target=sample, args=(manifest,), daemon=True)
        sampler.start()
        t = time.perf_counter()
        try:
            evaluate(cfg, ["idle"], grid=pairs, seeds=1, workers=workers, out=tmp,
                     progress=False)  # fmt: skip
        finally:
            stop.set()
            sampler.join()
        wall = time.perf_counter() - t
    time.sleep(0.5)  # the pool's workers are joined by now; give the kernel a moment
    after = process_counts()
    # Start: after a warm-up of a tenth of the rows (at least two per worker), so that every
    # worker has run episodes (its first ones allocate SUMO's and Python's working memory).
    warm = max(2 * workers, n // 10)
    note = f"after a warm-up of {warm} rows"
    if not samples:
        raise ValueError(f"the pool ran {n} episodes too fast to sample its memory: soak more")
    if len({x[0] for x in samples if x[0] >= warm}) >= 2:  # evaluate counts rows every 2 s
        samples = [x for x in samples if x[0] >= warm]
    else:
        note = "too short a run for a warm-up: start is the first sample, memory not judged"
    first = samples[0]
    # end: the last sample of the same workers alive (the pool's own exit kills them one by one)
    whole = [x for x in samples if set(first[1]) <= set(x[1])]
    last = whole[-1]
    mid = min(whole, key=lambda s: abs(s[0] - n / 2))
    print(f"evaluate pool ({workers} workers, {n} rows: the default grid's {len(grid)} "
          f"settings cycled, one SUMO seed each, into a temporary folder)")  # fmt: skip
    print(f"  RSS of this process: start {first[2]:.1f} MB, end {last[2]:.1f} MB ({note})")
    worst = 0.0
    for pid in sorted(first[1]):
        if pid not in last[1]:
            print(f"  worker pid {pid}: gone before the end (replaced by the pool?)")
            continue
        g = growth(first[1][pid], last[1][pid])
        worst = g if abs(g) > abs(worst) else worst
        print(f"  RSS of worker pid {pid}: start (row {first[0]}) {first[1][pid]:.1f} MB, "
              f"middle (row {mid[0]}) {mid[1].get(pid, math.nan):.1f} MB, end (row {last[0]}) "
              f"{last[1][pid]:.1f} MB: {100 * g:+.1f} %")  # fmt: skip
    print(f"  {n / wall:.2f} episodes/s ({wall:.1f} s, pool start-up included)")
    print(_counts_line(before, after))
    judged = not note.startswith("too short")
    return {"growth": worst if judged else None, "episodes_per_s": n / wall,
            "leaked": after["sumo"] - before["sumo"] + after["children"] - before["children"]}  # fmt: skip


def bench_soak(scenario: str = "paper_1x2", n: int = 1000, workers: int = 2) -> dict[str, Any]:
    """``n`` full evaluation episodes (idle controller) through one env in this process, then
    ``n`` rows through the evaluate pool, printing resident memory at start, middle and end,
    SUMO processes and this process's children before and after, and episodes/s; then one
    verdict per target: memory flat within 5 % ((end - start) / start) and no leaked
    process."""
    if n < 2:
        raise ValueError(f"--soak needs at least 2 episodes, got {n}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    from multiprocessing import resource_tracker

    from marl_ems.episodes import parse_grid

    # multiprocessing's resource tracker (a child kept until this process exits) starts now,
    # so that it is counted before as well as after and is not mistaken for a leak.
    resource_tracker.ensure_running()
    cfg = load_scenario(scenario)
    print(f"soak {cfg.name}: {n} episodes of {cfg.evaluation.episode_steps} steps "
          "(evaluation.episode_steps), idle controller")  # fmt: skip
    one = _soak_one_env(cfg, n, parse_grid(cfg, "default")[0])
    pool = _soak_pool(cfg, n, workers)
    leaked = one["leaked"] + pool["leaked"]
    if pool["growth"] is None:
        flat = None
        print("verdict: memory flat within 5 %: not judged (too short a run to sample the pool "
              f"after a warm-up; one env {100 * one['growth']:+.1f} %)")  # fmt: skip
    else:
        flat = max(abs(one["growth"]), abs(pool["growth"])) <= 0.05
        print(f"verdict: memory flat within 5 %: one env {100 * one['growth']:+.1f} %, pool "
              f"workers {100 * pool['growth']:+.1f} % (the worst): {'PASS' if flat else 'FAIL'}")  # fmt: skip
    print(f"verdict: zero leaked processes: {leaked:+d} (sumo and children, after - before, "
          f"both parts): {'PASS' if leaked == 0 else 'FAIL'}")  # fmt: skip
    return {"one_env": one, "pool": pool, "flat": flat, "no_leaks": leaked == 0}

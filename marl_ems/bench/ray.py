"""The benchmarks that run Ray, the only benchmark module that imports it (lazily, inside the
functions, as marl_ems.trainers.rllib does).

``sweep_on_ray``: ``bench --sweep --backend ray``, the default sweep on Ray after the local pool
(marl_ems.bench.sweep), end to end and per episode in the steady state.

``bench_rllib``: ``marl-ems bench --train --backend rllib``, RLlib against the project's
rollout workers. Three measurements on one scenario, the same training config and the same
cores:

1. Sampling per sampler: a ``marl-ems train`` rollout worker's env steps per second of its
   rollouts (progress.csv ``worker_s``) against an RLlib env runner's (``sample_steps_per_s``
   over the env runners), each with ``samplers`` of them.
2. End to end: CAV-row steps per second of wall time of the whole run (updates included).
3. Where an RLlib env-runner step goes: one env runner in this process sampling, RLlib's own
   timers (the env's step, the env-to-module and module-to-env connectors, the module's
   forward pass) and the rest (episode bookkeeping and per-step metrics), with the project's
   lean connectors and numpy forward pass, and with RLlib's defaults.
"""

from __future__ import annotations

import csv
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from marl_ems.bench.timing import steady_episode_s, timed_sweep
from marl_ems.config import load_scenario


def sweep_on_ray(scenario: str, seeds: int, workers: int, address: str | None, rounds: int,
                 wall: float, sims: int, out: dict[str, float]) -> dict[str, float]:  # fmt: skip
    """bench_sweep's part on Ray, after the pool's sweep (``wall`` s, ``sims`` simulated
    episodes): Ray's start, the same sweep on it, and ``rounds`` interleaved steady-state
    passes on both backends; printed, and added to ``out``, which it returns."""
    import ray

    from marl_ems.evaluate_ray import ray_session

    t = time.perf_counter()
    with ray_session(address, workers):  # timed apart: the sweeps below find Ray started
        init = time.perf_counter() - t
        cpus = int(ray.cluster_resources().get("CPU", 0))
        ray_wall, rm = timed_sweep(scenario, seeds, workers, "ray", address)
        # interleaved rounds, medians: this machine's speed drifts over seconds
        steady: dict[str, list[tuple[float, float]]] = {"local": [], "ray": []}
        for _ in range(rounds):
            for b in ("local", "ray"):
                steady[b].append(steady_episode_s(scenario, seeds, workers, b, address))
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


# --- RLlib against the project's rollout workers (bench --train --backend rllib) ---------


def _rows(run: Path) -> list[dict[str, str]]:
    with open(run / "progress.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _training_config(scenario: str, steps: int, samplers: int, overrides: dict | None):
    from marl_ems.trainers.config import default_train_config_path, load_train_config

    return load_train_config(
        default_train_config_path(scenario),
        {**(overrides or {}), "scenario": scenario, "total_steps": steps, "workers": samplers,
         "rllib.num_env_runners": samplers, "eval_every": 0, "checkpoint_every": 10**9,
         "checkpoint_every_s": 0},
    )  # fmt: skip


def bench_sb3(tcfg) -> dict[str, float]:
    """The project's rollout workers: per-worker sampling rate and end to end."""
    from marl_ems.trainers.sb3 import train

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        train(tcfg, Path(tmp) / "run", progress=False)
        wall = time.perf_counter() - t
        rows = _rows(Path(tmp) / "run")
    per_worker = statistics.median(tcfg.ppo.n_steps / float(r["worker_s"]) for r in rows[1:])
    return {"sample_per_sampler": per_worker, "end_to_end": int(rows[-1]["steps"]) / wall,
            "wall_s": wall}  # fmt: skip


def bench_rllib_train(tcfg) -> dict[str, float]:
    """RLlib with ``rllib.num_env_runners`` env runners: per-runner sampling rate, end to end
    (Ray's start and the algorithm's build included: they are part of a run)."""
    from marl_ems.trainers.rllib import train_rllib

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        train_rllib(tcfg, Path(tmp) / "run", progress=False)
        wall = time.perf_counter() - t
        rows = _rows(Path(tmp) / "run")
    n = max(1, tcfg.rllib.num_env_runners)
    per_runner = statistics.median(float(r["sample_steps_per_s"]) for r in rows[1:]) / n
    first = float(rows[0]["wall_s"]) - float(rows[0]["steps"]) / float(rows[0]["steps_per_s"])
    return {"sample_per_sampler": per_runner, "end_to_end": int(rows[-1]["steps"]) / wall,
            "wall_s": wall, "set_up_s": max(0.0, wall - float(rows[-1]["wall_s"]) + first)}  # fmt: skip


def step_breakdown(tcfg, lean: bool, seconds: float = 8.0) -> dict[str, float]:
    """Microseconds per env step of one env runner in this process (RLlib's timers, means over
    the sampling), and its env steps per second."""
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    from marl_ems.trainers.rllib import algorithm_config

    scfg = load_scenario(tcfg.scenario, tcfg.scenario_overrides or None)
    runner = MultiAgentEnvRunner(config=algorithm_config(tcfg, scfg, 0, lean=lean), worker_index=1)
    try:
        runner.sample(num_timesteps=500)
        runner.get_metrics()  # drop the warm-up's timers
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < seconds:
            n += sum(e.env_steps() for e in runner.sample(num_timesteps=1000))
        total = (time.perf_counter() - t) / n
        m = runner.get_metrics()
    finally:
        runner.stop()

    def timer(*keys: str) -> float:
        cur: Any = m
        for k in keys:
            cur = cur.get(k, {}) if isinstance(cur, dict) else {}
        if hasattr(cur, "peek"):  # RLlib's Stats objects (EMA of the timings)
            cur = cur.peek()
        return float(cur) if isinstance(cur, int | float) else 0.0

    parts = {
        "env_step": timer("env_step_timer"),
        "env_to_module": timer("env_to_module_connector", "connector_pipeline_timer"),
        "module_forward": timer("rlmodule_inference_timer"),
        "module_to_env": timer("module_to_env_connector", "connector_pipeline_timer"),
    }
    us = {k: 1e6 * v for k, v in parts.items()}
    us["rest"] = 1e6 * total - sum(us.values())  # episodes, metrics, the loop itself
    us["total"] = 1e6 * total
    us["steps_per_s"] = 1.0 / total
    return us


def bench_rllib(scenario: str = "paper_1x2", steps: int = 40_000, samplers: int = 1,
                overrides: dict | None = None) -> dict[str, Any]:  # fmt: skip
    """Run the three measurements and print them; returns the figures."""
    import os

    tcfg = _training_config(scenario, steps, samplers, overrides)
    print(f"{scenario}: {steps} CAV-row steps per run, {samplers} sampler(s), "
          f"{os.cpu_count()} cores, os.getloadavg {os.getloadavg()[0]:.2f}", flush=True)  # fmt: skip
    lean = step_breakdown(tcfg, lean=True)
    default = step_breakdown(tcfg, lean=False)
    print("one RLlib env runner, us per env step (RLlib's timers):")
    print(f"  {'part':16s} {'lean (project)':>15s} {'RLlib defaults':>15s}")
    for k in ("env_step", "env_to_module", "module_forward", "module_to_env", "rest", "total"):
        print(f"  {k:16s} {lean[k]:15.0f} {default[k]:15.0f}")
    print(f"  {'env steps/s':16s} {lean['steps_per_s']:15.0f} {default['steps_per_s']:15.0f}")
    sb3 = bench_sb3(tcfg)
    rl = bench_rllib_train(tcfg)
    ratio = rl["sample_per_sampler"] / sb3["sample_per_sampler"]
    print(f"{'':28s} {'marl-ems train':>15s} {'--backend rllib':>15s}")
    print(
        f"{'sampled steps/s per sampler':28s} {sb3['sample_per_sampler']:15.0f} "
        f"{rl['sample_per_sampler']:15.0f}   (rllib / marl-ems {ratio:.2f}; target >= 0.5)"
    )
    print(f"{'end to end steps/s':28s} {sb3['end_to_end']:15.0f} {rl['end_to_end']:15.0f}   "
          f"(rllib: {rl['set_up_s']:.1f} s of Ray start and build included)")  # fmt: skip
    print(f"os.getloadavg after: {os.getloadavg()[0]:.2f}")
    return {"lean": lean, "default": default, "sb3": sb3, "rllib": rl, "ratio": ratio}

"""``marl-ems bench --train --backend rllib``: RLlib against the project's rollout workers.

Three measurements on one scenario, the same training config and the same cores:

1. Sampling per sampler: a ``marl-ems train`` rollout worker's env steps per second of its
   rollouts (progress.csv ``worker_s``) against an RLlib env runner's (``sample_steps_per_s``
   over the env runners), each with ``samplers`` of them.
2. End to end: CAV-row steps per second of wall time of the whole run (updates included).
3. Where an RLlib env-runner step goes: one env runner in this process sampling, RLlib's own
   timers (the env's step, the env-to-module and module-to-env connectors, the module's
   forward pass) and the rest (episode bookkeeping and per-step metrics), with the project's
   lean connectors and numpy forward pass, and with RLlib's defaults.

Ray is imported through marl_ems.trainers.rllib only.
"""

from __future__ import annotations

import csv
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from marl_ems.config import load_scenario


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

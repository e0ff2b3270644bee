"""``bench_train``: end-to-end training env-steps/s next to one core's raw libsumo stepping,
with the loop's parts and its speed targets; SB3 + SuperSuit for reference."""

from __future__ import annotations

import os
import statistics
import time

from marl_ems.bench.raw import raw_parallel_rate, raw_rates
from marl_ems.config import load_scenario
from marl_ems.env.corridor import EmsCorridorEnv


def bench_train(scenario: str = "paper_1x2", steps: int = 40_000, workers: int = 2,
                baseline: bool = True, overrides: dict | None = None) -> dict[str, float]:  # fmt: skip
    """End-to-end training env-steps/s next to one core's raw libsumo stepping of the same
    scenario, measured in the same run: marl-ems's rollout workers (policy in the workers, one
    message per rollout) and, for reference, the straightforward SB3 + SuperSuit per-step setup
    (one process per simulation, a policy call and a pipe round trip per step)."""
    from marl_ems.trainers.config import default_train_config_path, load_train_config

    # the env benchmark's episode (the scenario's own start state, 600 steps), for reference
    cfg = load_scenario(scenario, {"sim.end_on_clear": False, "sim.horizon": 600})
    raw_bench = statistics.median(raw_rates(cfg, 5))
    tcfg = load_train_config(
        default_train_config_path(scenario),
        {**(overrides or {}), "scenario": scenario, "total_steps": steps, "workers": workers,
         "eval_every": 0, "checkpoint_every": 10**9},
    )  # fmt: skip
    rows, wall, raw_before, raw_after = _timed_training(tcfg, scenario)
    train_scfg = load_scenario(scenario, tcfg.scenario_overrides or None)
    raw_par = raw_parallel_rate(train_scfg, workers, 10)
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
    raw_before = raw_rates(train_scfg, 10)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        train(tcfg, Path(tmp) / "run", progress=False)
        wall = time.perf_counter() - t
        with open(Path(tmp) / "run" / "progress.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
    return rows, wall, raw_before, raw_rates(train_scfg, 10)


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

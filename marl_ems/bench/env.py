"""``bench_env``: env steps/s over 600-step episodes next to raw libsumo stepping of the same
generated scenario and start state, measured in the same process, and the env's reset time.
``bench_penetration``: env steps/s with several CAVs (a penetration rate) next to p = 0."""

from __future__ import annotations

import statistics
import time

import numpy as np

from marl_ems.bench.raw import check_rounds, raw_episode
from marl_ems.config import load_scenario
from marl_ems.env.corridor import EmsCorridorEnv
from marl_ems.start_state import EMS_ID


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
                    raw.append(raw_episode(env.simulation, env.sumo_seed, env.start_plan, steps))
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

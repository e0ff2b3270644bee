"""Step cost of the signal agents: the env with ``tls_*`` agents against the same traffic
without them (``signals.agents: false``), interleaved episode by episode in one process.

With signal agents the benchmark sets ``signals.max_green`` to the plan's green and keeps every
signal (action 0): the env then ends each green exactly when SUMO's own plan does (as the
``fixed`` controller would, tests/test_signals.py), so both sides simulate exactly the same
vehicles and no controller runs inside the timed loop. The difference is what the signal agents
cost: SUMO's lane-area detectors, their reads, the safety rules, the observations, rewards and
infos. The CAV drives by SUMO's IDM on both sides. The issue's target: under 15 % per step.
"""

from __future__ import annotations

import statistics
import time

from marl_ems.bench.raw import check_rounds
from marl_ems.config import load_scenario
from marl_ems.env.corridor import EmsCorridorEnv

TARGET_OVERHEAD_PCT = 15.0


def _episode(env: EmsCorridorEnv, seed: int, steps: int) -> tuple[float, float, float]:
    """(wall us, CPU us, us in SUMO's own step) per env.step over one episode from a seeded
    reset. CPU time leaves out the time other processes take the core (a shared machine)."""
    env.reset(seed=seed)
    actions = {**dict.fromkeys(env.cav_agents), **dict.fromkeys(env.tls_agents, 0)}
    sim = env.simulation
    sim.sumo_seconds = 0.0
    n = 0
    wall, cpu = time.perf_counter(), time.process_time()
    while env.agents and n < steps:
        env.step(actions)
        n += 1
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    sumo, sim.sumo_seconds = sim.sumo_seconds, None
    return 1e6 * wall / n, 1e6 * cpu / n, 1e6 * sumo / n


def bench_signals(
    scenario: str = "paper_1x2_signals", episodes: int = 10, steps: int = 600
) -> dict[str, float]:
    """us per env step with and without the signal agents on the same traffic: medians over
    ``episodes`` rounds; overheads are medians of the per-round ratios, which cancel a shared
    machine's slow drifts. Prints the figures and returns them."""
    check_rounds(episodes)  # before any SUMO: medians over no rounds are no figures
    base = {"sim.end_on_clear": False, "sim.horizon": steps}
    without_cfg = load_scenario(scenario, {**base, "signals.agents": False})
    green = without_cfg.signals.green
    with_cfg = load_scenario(scenario, {**base, "signals.agents": True, "signals.max_green": green})
    rows: dict[str, list[tuple[float, float, float]]] = {"without": [], "with": []}
    for ep in range(episodes):
        for kind, cfg in (("without", without_cfg), ("with", with_cfg)):
            env = EmsCorridorEnv(cfg)  # libsumo: one SUMO per process, so one env at a time
            try:
                env.reset(seed=0)  # SUMO's first start and the scenario build are not timed
                rows[kind].append(_episode(env, 1000 + ep, steps))
            finally:
                env.close()
    med = statistics.median
    w, wo = rows["with"], rows["without"]

    def overhead(i: int) -> float:
        return 100 * (med(a[i] / b[i] for a, b in zip(w, wo, strict=True)) - 1)

    out = {
        "us_per_step_without": med(r[0] for r in wo),
        "us_per_step_with": med(r[0] for r in w),
        "cpu_us_per_step_without": med(r[1] for r in wo),
        "cpu_us_per_step_with": med(r[1] for r in w),
        "sumo_us_without": med(r[2] for r in wo),
        "sumo_us_with": med(r[2] for r in w),
        "overhead_pct": overhead(0),
        "cpu_overhead_pct": overhead(1),
        "sumo_overhead_pct": overhead(2),
    }
    n_tls = with_cfg.network.intersections
    print(f"scenario {with_cfg.name}: {episodes} rounds x {steps} steps, medians (overheads: "
          "medians of per-round ratios)")  # fmt: skip
    for label, key in (("without signal agents", "without"),
                       (f"with {n_tls} signal agent(s)", "with")):  # fmt: skip
        print(f"  {label:24s}: {out['us_per_step_' + key]:6.1f} us/step wall, "
              f"{out['cpu_us_per_step_' + key]:6.1f} CPU; SUMO's own step "
              f"{out['sumo_us_' + key]:6.1f}")  # fmt: skip
    verdict = "meets" if out["overhead_pct"] < TARGET_OVERHEAD_PCT else "misses"
    print(f"  overhead                : {out['overhead_pct']:+5.1f} % wall, "
          f"{out['cpu_overhead_pct']:+5.1f} % CPU (SUMO's step {out['sumo_overhead_pct']:+5.1f} %, "
          f"its lane-area detectors); {verdict} the {TARGET_OVERHEAD_PCT:g} % target")  # fmt: skip
    return out


if __name__ == "__main__":  # python -m marl_ems.bench.signals [scenario] [episodes]
    import sys

    bench_signals(*(sys.argv[1:2] or ["paper_1x2_signals"]),
                  *(int(x) for x in sys.argv[2:3]))  # fmt: skip

"""``bench_sweep``: the default sweep's wall time on the local pool and (``backend="ray"``), in
marl_ems.bench.ray, on Ray."""

from __future__ import annotations

from marl_ems.bench.timing import timed_sweep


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
    wall, m = timed_sweep(scenario, seeds, workers)
    sims = m["rows_total"] * 2 // 3
    out = {"wall_s": wall, "rows": m["rows_total"], "episodes_per_s": sims / wall}
    print(
        f"sweep {scenario}: {m['rows_total']} rows ({sims} simulated episodes of "
        f"{m['config']['evaluation']['episode_steps']} steps + oracle) on {workers} workers: "
        f"{wall:.1f} s, {out['episodes_per_s']:.1f} episodes/s"
    )
    if backend != "ray":
        return out
    from marl_ems.bench.ray import sweep_on_ray

    return sweep_on_ray(scenario, seeds, workers, address, rounds, wall, sims, out)

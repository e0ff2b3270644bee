"""The sweep's timings, on either backend: the default sweep end to end into a temporary
folder, the steady-state time per episode straight through the backend's runner, and the CPU
seconds of this process's tree."""

from __future__ import annotations

import os
import time

from marl_ems.config import load_scenario


def timed_sweep(scenario: str, seeds: int, workers: int, backend: str = "local",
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


def steady_episode_s(scenario: str, seeds: int, workers: int, backend: str,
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

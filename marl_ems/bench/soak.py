"""``bench_soak``: memory and processes over many episodes (one env, then the evaluate pool)."""

from __future__ import annotations

import math
import os
import time
from typing import Any

from marl_ems.config import load_scenario
from marl_ems.env.corridor import EmsCorridorEnv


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

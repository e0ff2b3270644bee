"""Evaluation sweeps: every (x_a, d) setting x controller x seed, one SUMO per worker process.

Results go to ``<out>/<scenario>/episodes.csv`` (one tidy row per setting x controller x seed)
and ``manifest.json`` (resolved config, seeds, versions, git commit, wall time, status), both
written atomically. A rerun with the same config skips rows already complete; a crashed run is
left with ``"status": "incomplete"`` and its completed rows.

The SUMO seed of a row depends only on the scenario's ``evaluation.base_seed``, the setting's
index and the seed index, so every controller meets the same traffic (paired comparisons) and
results do not depend on the number of workers.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import multiprocessing as mp
import os
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.config import ScenarioConfig, load_scenario
from marl_ems.versions import command_line, provenance

KEY_COLUMNS = ("scenario", "controller", "setting", "x_a_req", "d_req", "seed")
INFO_COLUMNS = ("x_a", "d", "sumo_seed", "steps")
ANALYTIC = ("oracle",)


@dataclass(frozen=True)
class Task:
    setting: int
    x_a_req: float
    d_req: float
    controller: str
    seed: int  # seed index 0..n-1
    sumo_seed: int
    record: bool  # save this episode's corridor trajectories

    def key(self, scenario: str) -> tuple:
        return (scenario, self.controller, self.setting, self.x_a_req, self.d_req, self.seed)


def sumo_seed_for(base_seed: int, setting: int, seed: int) -> int:
    return int(
        np.random.SeedSequence([base_seed, setting, seed]).generate_state(1)[0] % (2**31 - 1)
    )


def validate_controllers(names: Sequence[str]) -> list[str]:
    from marl_ems.controllers import SIMULATED

    out = []
    for n in names:
        n = n.strip()
        if not n:
            continue
        if n in SIMULATED or n in ANALYTIC:
            out.append(n)
        elif n.startswith("rl:"):
            path = Path(n[3:])
            if not path.exists():
                raise ValueError(f"controller '{n}': no policy bundle at {path}")
            out.append(n)
        else:
            raise ValueError(
                f"unknown controller '{n}'; known: {', '.join(SIMULATED + ANALYTIC)}, rl:PATH"
            )
    if not out:
        raise ValueError("no controllers given")
    if len(set(out)) != len(out):
        raise ValueError(f"controllers listed twice: {out}")
    return out


def parse_grid(
    cfg: ScenarioConfig, grid: str | Sequence[tuple[float, float]]
) -> list[tuple[float, float]]:
    """``"default"`` (the scenario's evaluation.grid), ``"held_out"``, or 'x_a,d;x_a,d;...'."""
    if isinstance(grid, str):
        if grid == "default":
            pairs = list(cfg.evaluation.grid)
        elif grid == "held_out":
            pairs = list(cfg.evaluation.held_out)
        else:
            try:
                pairs = [
                    tuple(float(v) for v in item.split(",")) for item in grid.split(";") if item
                ]
            except ValueError:
                raise ValueError(f"grid '{grid}': write 'default' or 'x_a,d;x_a,d'") from None
    else:
        pairs = [tuple(map(float, p)) for p in grid]
    if not pairs:
        raise ValueError(f"scenario '{cfg.name}' has an empty grid '{grid}'")
    for p in pairs:
        if len(p) != 2:
            raise ValueError(f"grid entry {p} is not an (x_a, d) pair")
    # Every setting must be placeable in this scenario: the config's own check names the bad one.
    from marl_ems.config import apply_overrides

    apply_overrides(cfg, {"evaluation.grid": [list(p) for p in pairs]}, source=f"grid '{grid}'")
    return [(float(a), float(b)) for a, b in pairs]


def config_hash(cfg: ScenarioConfig) -> str:
    return hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


# --- atomic files ------------------------------------------------------------------------


def atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    return str(v)


def rows_to_csv(rows: list[dict[str, Any]], columns: list[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r.get(c, math.nan)) for c in columns])
    return buf.getvalue()


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of an episodes.csv, numbers parsed (analysis reads results through this)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for r in rows:
        d: dict[str, Any] = {}
        for k, v in r.items():
            if k in ("scenario", "controller"):
                d[k] = v
            elif v in ("True", "False"):
                d[k] = v == "True"
            elif v == "":
                d[k] = math.nan
            else:
                try:
                    d[k] = int(v)
                except ValueError:
                    d[k] = float(v)
        out.append(d)
    return out


def _columns(rows: Iterable[dict[str, Any]]) -> list[str]:
    cols = list(KEY_COLUMNS + INFO_COLUMNS)
    extra = sorted({k for r in rows for k in r} - set(cols))
    return cols + extra


def _sort_key(r: dict[str, Any]) -> tuple:
    return (r["controller"], int(r["setting"]), int(r["seed"]))


# --- workers -----------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _worker_init(
    cfg: ScenarioConfig, out_dir: str, policies: dict[str, tuple[dict, dict]] | None = None
) -> None:
    from marl_ems.ems_corridor_v0 import EmsCorridorEnv

    # One env (one libsumo) per worker process, reused for all its episodes.
    _WORKER["env"] = EmsCorridorEnv(
        cfg,
        record=True,
        end_on_clear=False,
        horizon=cfg.evaluation.episode_steps,
        fast_reset=False,  # every episode is repeatable from its own SUMO seed
    )
    _WORKER["cfg"] = cfg
    _WORKER["out"] = Path(out_dir)
    _WORKER["controllers"] = {}
    _WORKER["policies"] = policies or {}


def _controller(name: str):
    from marl_ems.controllers import make_controller

    cache = _WORKER["controllers"]
    if name not in cache:  # bundles come read and checked by the parent: no torch here
        cache[name] = make_controller(name, _WORKER["policies"])
    return cache[name]


def run_task(task: Task) -> dict[str, Any]:
    """One episode in this worker (raises RuntimeError with SUMO's message on failure)."""
    from marl_ems.metrics import episode_metrics
    from marl_ems.records import corridor_trajectories
    from marl_ems.rollout import run_episode

    cfg: ScenarioConfig = _WORKER["cfg"]
    env = _WORKER["env"]
    env.record_corridor = task.record  # read at the next reset
    try:
        res = run_episode(
            env, _controller(task.controller), seed=task.sumo_seed, x_a=task.x_a_req,
            d=task.d_req, sumo_seed=task.sumo_seed,
        )  # fmt: skip
    except Exception as e:  # libsumo exceptions do not pickle: send the message
        raise RuntimeError(f"{task}: {type(e).__name__}: {e}") from None
    rec = res.record
    row: dict[str, Any] = dict(zip(KEY_COLUMNS, task.key(cfg.name), strict=True))
    row.update(x_a=rec.meta["x_a"][0], d=rec.meta["d"], sumo_seed=task.sumo_seed, steps=res.steps)
    row.update(episode_metrics(rec, tuple(env.possible_agents), cfg.network.speed_limit))
    if cfg.agents.placement == "penetration":
        row.update(penetration=cfg.agents.penetration, cav_overflow=rec.meta["cav_overflow"])
    if task.record:
        traj = corridor_trajectories(env.episode_snapshots)
        path = trajectory_path(_WORKER["out"], task.controller, task.setting, task.seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=path.parent)
        os.close(fd)
        np.savez_compressed(tmp, x_a=row["x_a"], d=row["d"], controller=task.controller, **traj)
        os.replace(tmp, path)
    return row


def trajectory_path(out_dir: Path, controller: str, setting: int, seed: int) -> Path:
    """Where a sweep saves the corridor trajectories of one (controller, setting, seed)."""
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in controller)
    return Path(out_dir) / "trajectories" / f"{safe}_set{setting}_seed{seed}.npz"


def oracle_row(cfg: ScenarioConfig, task: Task) -> dict[str, Any]:
    from marl_ems.oracle import oracle_times
    from marl_ems.start_state import plan_start

    plan = plan_start(cfg, task.x_a_req, task.d_req)
    row: dict[str, Any] = dict(zip(KEY_COLUMNS, task.key(cfg.name), strict=True))
    row.update(x_a=plan.x_a[0], d=plan.d, sumo_seed=-1, steps=0)
    row.update(oracle_times(cfg, plan.x_a[0], plan.d))
    return row


# --- the sweep ---------------------------------------------------------------------------


def evaluate(
    scenario: str | ScenarioConfig,
    controllers: Sequence[str],
    grid: str | Sequence[tuple[float, float]] = "default",
    seeds: int = 5,
    workers: int = 2,
    out: str | os.PathLike = "results",
    record: str | Sequence[int] = "none",
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
) -> Path:
    """Run a sweep and return the path of its episodes.csv. Inputs are checked before any
    simulation starts."""
    cfg = load_scenario(scenario, overrides)
    names = validate_controllers(controllers)
    pairs = parse_grid(cfg, grid)
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if record == "none":
        rec_settings: set[int] = set()
    elif record == "all":
        rec_settings = set(range(len(pairs)))
    else:
        rec_settings = {int(i) for i in record}
        bad = [i for i in rec_settings if not 0 <= i < len(pairs)]
        if bad:
            raise ValueError(
                f"record: setting indices {bad} are not in the grid (0..{len(pairs) - 1})"
            )
    out_dir = Path(out) / cfg.name
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=out_dir, prefix=".probe", delete=True)  # noqa: SIM115
        probe.close()
    except OSError as e:
        raise ValueError(f"output folder {out_dir} is not writable: {e}") from None

    csv_path, manifest_path = out_dir / "episodes.csv", out_dir / "manifest.json"
    chash = config_hash(cfg)
    done: dict[tuple, dict[str, Any]] = {}
    if manifest_path.exists() and csv_path.exists():
        old = json.loads(manifest_path.read_text())
        if old.get("config_hash") != chash:
            raise ValueError(
                f"{out_dir} holds results of a different configuration (hash "
                f"{old.get('config_hash')} vs {chash}); choose another --out or delete it"
            )
        for r in read_rows(csv_path):
            done[tuple(r[k] for k in KEY_COLUMNS)] = r

    tasks = [
        Task(
            i,
            a,
            d,
            c,
            s,
            sumo_seed_for(cfg.evaluation.base_seed, i, s),
            i in rec_settings and s == 0,
        )
        for c in names
        for i, (a, d) in enumerate(pairs)
        for s in range(seeds)
    ]
    todo = [t for t in tasks if t.key(cfg.name) not in done]
    # Saved trajectories count as done only if their file exists.
    todo += [
        t for t in tasks
        if t.key(cfg.name) in done and t.record and t.controller not in ANALYTIC
        and not trajectory_path(out_dir, t.controller, t.setting, t.seed).exists()
    ]  # fmt: skip
    manifest: dict[str, Any] = {
        "scenario": cfg.name,
        "config_hash": chash,
        "config": cfg.to_dict(),
        "controllers": names,
        "grid": [list(p) for p in pairs],
        "seeds": seeds,
        "sumo_seeds": "SeedSequence([evaluation.base_seed, setting, seed]) per row (column sumo_seed)",
        "workers": workers,
        "command": command_line(),
        "rows_total": len(tasks),
        "rows_run": len(todo),  # the rest were complete from an earlier run
        **provenance(),
    }
    t_start = time.perf_counter()
    rows = dict(done)
    last_flush = [time.perf_counter()]

    def flush(status: str) -> None:
        ordered = sorted(rows.values(), key=_sort_key)
        atomic_write_text(csv_path, rows_to_csv(ordered, _columns(ordered)))
        manifest.update(
            status=status,
            rows_done=len(rows),
            wall_s=round(time.perf_counter() - t_start, 3),
            finished=time.strftime("%Y-%m-%dT%H:%M:%S%z") if status == "complete" else None,
        )
        atomic_write_text(manifest_path, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        last_flush[0] = time.perf_counter()

    def add(row: dict[str, Any]) -> None:
        rows[tuple(row[k] for k in KEY_COLUMNS)] = row
        if time.perf_counter() - last_flush[0] > 2.0:
            flush("incomplete")

    for t in [t for t in todo if t.controller in ANALYTIC]:
        add(oracle_row(cfg, t))
    sim_tasks = [t for t in todo if t.controller not in ANALYTIC]
    flush("incomplete")
    if sim_tasks:
        from tqdm import tqdm

        n_proc = min(workers, len(sim_tasks))
        ctx = mp.get_context("spawn")
        # Bundles are read (hash-checked, torch.load weights_only) once here and sent to the
        # workers as numpy arrays, so a worker starts without importing torch.
        from marl_ems.policy import load_bundle

        policies = {n: load_bundle(n[3:]) for n in {t.controller for t in sim_tasks}
                    if n.startswith("rl:")}  # fmt: skip
        bar = tqdm(
            total=len(sim_tasks), desc=f"{cfg.name} episodes", unit="ep", disable=not progress
        )
        try:
            with ctx.Pool(
                n_proc, initializer=_worker_init, initargs=(cfg, str(out_dir), policies)
            ) as pool:
                # Long tasks first keeps both workers busy to the end.
                for row in pool.imap_unordered(run_task, sim_tasks, chunksize=1):
                    add(row)
                    bar.update(1)
        finally:
            bar.close()
            flush("incomplete")
    manifest["episodes_per_s"] = round(len(sim_tasks) / max(time.perf_counter() - t_start, 1e-9), 2)
    flush("complete")
    return csv_path


def evaluate_penetration(
    scenario: str | ScenarioConfig,
    controllers: Sequence[str],
    rates: Sequence[float],
    max_cavs: int = 64,
    out: str | os.PathLike = "results",
    overrides: dict[str, Any] | None = None,
    **kwargs: Any,
) -> list[Path]:
    """The sweep at each penetration rate p (``agents.placement: penetration``, ``max_cavs``
    slots), into ``<out>/penetration_<p>/<scenario>/``: the same tidy rows, with columns
    ``penetration`` and ``cav_overflow`` (CAVs that found no free slot and drove as humans)."""
    paths = []
    for p in rates:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"penetration rates must lie in [0, 1], got {p}")
    for p in rates:
        over = dict(overrides or {})
        over.update({"agents.placement": "penetration", "agents.penetration": float(p),
                     "agents.num_cavs": max_cavs})  # fmt: skip
        paths.append(evaluate(scenario, controllers, out=Path(out) / f"penetration_{p:g}",
                              overrides=over, **kwargs))  # fmt: skip
    return paths


def sweep_summary(csv_path: Path) -> str:
    """Mean T_ev, T_cav and q per controller: a few lines for the terminal."""
    rows = read_rows(csv_path)
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["controller"], []).append(r)

    def mean(vals: list[float]) -> float:
        v = [x for x in vals if isinstance(x, float | int) and not math.isnan(x)]
        return sum(v) / len(v) if v else math.nan

    lines = [
        f"{'controller':12s} {'rows':>5s} {'T_ev (s)':>9s} {'T_cav (s)':>10s} {'q (veh/h)':>10s} {'collisions':>10s}"
    ]
    for c, rs in by.items():
        lines.append(
            f"{c:12s} {len(rs):5d} {mean([r['T_ev'] for r in rs]):9.2f} "
            f"{mean([r['T_cav'] for r in rs]):10.2f} {mean([r.get('q', math.nan) for r in rs]):10.0f} "
            f"{sum(r.get('collisions', 0) or 0 for r in rs if isinstance(r.get('collisions'), int)):10d}"
        )
    return "\n".join(lines)

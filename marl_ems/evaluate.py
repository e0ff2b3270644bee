"""Evaluation sweeps: every (x_a, d) setting x controller x seed, one SUMO per worker process.

Results go to ``<out>/<scenario>/episodes.csv`` (one tidy row per setting x controller x seed)
and ``manifest.json`` (resolved config, seeds, versions, git commit, wall time, status), both
written atomically with the modes the umask gives. A rerun with the same config skips rows
already complete; a crashed or interrupted run is left with ``"status": "incomplete"`` and its
completed rows. One ``evaluate`` at a time writes a results folder: it holds ``flock`` on
``<out>/<scenario>/.lock`` for the whole call, and a second waits for it, then reads the rows
the first wrote and adds its own.

The SUMO seed of a row depends only on the scenario's ``evaluation.base_seed``, the setting's
index and the seed index, so every controller meets the same traffic (paired comparisons) and
results do not depend on the number of workers. A later run into the same folder must give each
setting index the setting it had there (its grid extends the folder's, or starts it); another
numbering is refused (``merged_grid``), as its rows would not pair with the folder's.

A local pool worker that dies (SIGKILL, out of memory, ``os._exit``) is seen at once: its task
runs again once in a fresh worker; a task that loses two workers, a failing controller
(``ControllerError``) or a failing simulation (``SweepError``) ends the sweep with one message
naming it, the rows done kept, and the same command resumes.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

from marl_ems.config import ScenarioConfig, load_scenario
from marl_ems.episodes import (
    ANALYTIC,
    SWEEP_WORK,
    SweepError,
    Task,
    oracle_row,
    parse_grid,
    sumo_seed_for,
    validate_controllers,
    validate_signal_controllers,
)
from marl_ems.pool import run_pool
from marl_ems.results import (
    ResultsError,
    atomic_write_text,
    columns,
    config_hash,
    key_columns,
    read_rows,
    results_lock,
    rows_to_csv,
    save_trajectory,
    sort_key,
    trajectory_path,
)
from marl_ems.versions import command_line, provenance


class EvaluationInterrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep, after the rows done so far were written; the message says
    how many and how to go on."""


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
    strict: bool = False,
    backend: str = "local",
    address: str | None = None,
    signal_controllers: Sequence[str] | None = None,
) -> Path:
    """Run a sweep and return the path of its episodes.csv. Inputs are checked before any
    simulation starts; a policy trained on another scenario is warned about (refused with
    ``strict``). Ctrl-C writes the rows done and raises EvaluationInterrupted.

    ``backend``: ``local`` (a pool of ``workers`` processes) or ``ray`` (a Ray task per
    episode: a local Ray with ``workers`` CPUs, or the cluster at ``address``).
    ``signal_controllers`` (scenarios with signal agents; default ``fixed``): every controller
    runs with each, one row per pair (column ``signal_controller``)."""
    check_backend(backend, address)
    cfg = load_scenario(scenario, overrides)
    names = validate_controllers(controllers)
    signal_names = validate_signal_controllers(cfg, signal_controllers)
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
    with results_lock(out_dir):
        return _evaluate_locked(cfg, names, pairs, seeds, workers, out_dir, rec_settings,
                                progress, strict, backend, address, signal_names)  # fmt: skip


BACKENDS = ("local", "ray")


def check_backend(backend: str, address: str | None) -> None:
    """A known backend, ``address`` only with Ray, and Ray installed when asked for."""
    if backend not in BACKENDS:
        raise ValueError(f"backend '{backend}': choose one of {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError("--address names a Ray cluster: it needs --backend ray")
    if backend == "ray":
        from marl_ems.evaluate_ray import check_ray

        check_ray(address)


@contextlib.contextmanager
def backend_session(backend: str, address: str | None, workers: int):
    """Keep one Ray session over several sweeps (a penetration study, ``reproduce``), so
    that Ray and its workers start once; nothing for the local pool."""
    check_backend(backend, address)
    if backend != "ray":
        yield
        return
    from marl_ems.evaluate_ray import ray_session

    with ray_session(address, workers):
        yield


def _grid_text(pairs: Iterable[Sequence[float]]) -> str:
    return ";".join(f"{a:g},{d:g}" for a, d in pairs)


def merged_grid(
    out_dir: Path,
    old: dict[str, Any],
    rows: Iterable[dict[str, Any]],
    pairs: list[tuple[float, float]],
) -> list[list[float]]:
    """The settings of a results folder by index, once this run's ``pairs`` join them.

    A row's key and SUMO seed hold its setting's index in the grid (so that every controller
    meets the same traffic at a setting), so a second run into a folder must give each index
    the setting it had: a grid that extends the folder's (or is a start of it) adds its rows;
    one that puts a setting at another index, or another setting at an index, is a
    ResultsError naming both grids (its rows would not pair with the folder's)."""
    known: dict[int, tuple[float, float]] = {}
    for r in rows:  # the rows say which setting each index held when they were run
        i, p = int(r["setting"]), (float(r["x_a_req"]), float(r["d_req"]))
        if known.setdefault(i, p) != p:
            raise ResultsError(
                f"{out_dir} holds rows of two grids (setting {i} is {_grid_text([known[i]])} "
                f"and {_grid_text([p])}): their rows do not pair; start it over or choose "
                "another --out"
            )
    for i, p in enumerate(old.get("grid") or []):
        known.setdefault(i, (float(p[0]), float(p[1])))
    at = {p: i for i, p in known.items()}
    clash = [(i, p) for i, p in enumerate(pairs)
             if known.get(i, p) != p or at.get(p, i) != i]  # fmt: skip
    if clash:
        i, p = clash[0]
        theirs = [known[k] for k in sorted(known)]
        why = (f"{_grid_text([p])} is setting {at[p]} there, {i} here" if at.get(p, i) != i
               else f"setting {i} is {_grid_text([known[i]])} there, {_grid_text([p])} here")  # fmt: skip
        raise ResultsError(
            f"{out_dir} holds rows of the grid '{_grid_text(theirs)}'; --grid "
            f"'{_grid_text(pairs)}' numbers its settings otherwise ({why}), and rows and SUMO "
            "seeds are keyed by a setting's index, so the controllers would not meet the same "
            "traffic: choose another --out, or a grid that starts with the folder's"
        )
    n = max([len(pairs), *(i + 1 for i in known)])
    return [list(pairs[i]) if i < len(pairs) else list(known[i]) for i in range(n) if
            i < len(pairs) or i in known]  # fmt: skip


def _earlier_results(out_dir: Path, chash: str,
                     keys: Sequence[str]) -> tuple[dict[str, Any], dict[tuple, dict[str, Any]]]:  # fmt: skip
    """(the folder's manifest, its rows by key) from an earlier run into ``out_dir``, read under
    the lock (rows another run wrote before this one started are kept); a corrupt manifest or
    another configuration's folder is refused."""
    csv_path, manifest_path = out_dir / "episodes.csv", out_dir / "manifest.json"
    if not (manifest_path.exists() and csv_path.exists()):
        return {}, {}
    try:
        old = json.loads(manifest_path.read_text(encoding="utf-8"))
        if not isinstance(old, dict):
            raise ValueError("not a JSON object")
    except (ValueError, UnicodeDecodeError) as e:
        raise ResultsError(
            f"{manifest_path} is corrupt ({e}): delete it to start {out_dir} over, or "
            "choose another --out"
        ) from None
    if old.get("config_hash") != chash:
        raise ValueError(
            f"{out_dir} holds results of a different configuration (hash "
            f"{old.get('config_hash')} vs {chash}); choose another --out or delete it"
        )
    return old, {tuple(r[k] for k in keys): r for r in read_rows(csv_path)}


def _bundles(
    cfg: ScenarioConfig, sim_names: set[str], strict: bool
) -> dict[str, tuple[dict, dict]]:
    """The bundles of the ``rl:`` names, read (hash-checked, torch.load weights_only) once here
    and sent to the workers as numpy arrays, so a worker starts without importing torch."""
    policies: dict[str, tuple[dict, dict]] = {}
    if any(n.startswith("rl:") for n in sim_names):
        from marl_ems.policy import check_bundle_fits, load_bundle

        for n in sorted(n for n in sim_names if n.startswith("rl:")):
            policies[n] = load_bundle(n[3:])
            check_bundle_fits(policies[n][1], cfg, n[3:], strict=strict)
    return policies


def _with_kept_rows(e: Exception, kept: int, total: int, csv_path: Path) -> Exception:
    """The error as one line (a worker's traceback after it): what failed, then what is kept."""
    head, sep, tb = str(e).partition("\nTraceback (most recent call last):")
    note = (f"; {kept} of {total} rows are kept in {csv_path}: run the same command again to "
            "resume (only the missing rows run)")  # fmt: skip
    return type(e)(head.rstrip() + note + sep + tb)


def _sweep_tasks(cfg: ScenarioConfig, names: list[str], pairs: list[tuple[float, float]],
                 seeds: int, rec_settings: set[int], signal_names: list[str] | None,
                 done: dict[tuple, dict[str, Any]], out_dir: Path) -> tuple[list[Task], list[Task]]:  # fmt: skip
    """(every task of the sweep, those still to run): the rows not in ``done``, and recorded
    episodes whose trajectory file is missing."""
    tasks = [
        Task(
            i,
            a,
            d,
            c,
            s,
            sumo_seed_for(cfg.evaluation.base_seed, i, s),
            i in rec_settings and s == 0,
            sc,
        )
        for c in names
        for sc in (signal_names or [""])
        for i, (a, d) in enumerate(pairs)
        for s in range(seeds)
    ]
    todo = [t for t in tasks if t.key(cfg.name) not in done]
    # Saved trajectories count as done only if their file exists.
    todo += [
        t for t in tasks
        if t.key(cfg.name) in done and t.record and t.controller not in ANALYTIC
        and not trajectory_path(out_dir, t.pair, t.setting, t.seed).exists()
    ]  # fmt: skip
    return tasks, todo


def _sweep_manifest(cfg: ScenarioConfig, chash: str, old: dict[str, Any], names: list[str],
                    signal_names: list[str] | None, grid: Any, seeds: int, workers: int,
                    backend: str, rows_total: int, rows_run: int) -> dict[str, Any]:  # fmt: skip
    """manifest.json of a sweep (before its status, counts and times are added)."""
    earlier = [c for c in old.get("controllers", []) if c not in names]
    manifest: dict[str, Any] = {
        "scenario": cfg.name,
        "config_hash": chash,
        "config": cfg.to_dict(),
        "controllers": earlier + names,  # those of earlier runs into this folder first
        "signal_controllers": signal_names,
        "grid": grid,  # this run's settings and those of earlier runs, by index
        "seeds": seeds,
        "sumo_seeds": "SeedSequence([evaluation.base_seed, setting, seed]) per row (column sumo_seed)",
        "workers": workers,
        "backend": backend,
        "command": command_line(),
        "rows_total": rows_total,
        "rows_run": rows_run,  # the rest were complete from an earlier run
        **provenance(),
    }
    return manifest


def _sim_results(cfg: ScenarioConfig, tasks: list[Task], workers: int, policies: dict,
                 backend: str, address: str | None, manifest: dict[str, Any]) -> Iterator[Any]:  # fmt: skip
    """The simulated tasks' (row, trajectories) as they finish: Ray tasks (the cluster's
    address, resources and tasks per node into the manifest) or the local pool."""
    if backend == "ray":
        from marl_ems.evaluate_ray import run_ray

        manifest["ray"] = {}
        return run_ray(cfg, tasks, workers, policies, address, manifest["ray"])
    return _run_local(cfg, tasks, workers, policies)


def _run_local(cfg: ScenarioConfig, tasks: list[Task], workers: int,
               policies: dict) -> Iterator[Any]:  # fmt: skip
    """The local pool's (row, trajectories) (the Python API runs Controller instances in its
    own process instead: marl_ems.api)."""
    return run_pool(cfg, tasks, workers, policies, SWEEP_WORK)


def _evaluate_locked(
    cfg: ScenarioConfig,
    names: list[str],
    pairs: list[tuple[float, float]],
    seeds: int,
    workers: int,
    out_dir: Path,
    rec_settings: set[int],
    progress: bool,
    strict: bool,
    backend: str = "local",
    address: str | None = None,
    signal_names: list[str] | None = None,
) -> Path:
    csv_path, manifest_path = out_dir / "episodes.csv", out_dir / "manifest.json"
    chash = config_hash(cfg)
    keys = key_columns(cfg)
    old, done = _earlier_results(out_dir, chash, keys)
    grid = merged_grid(out_dir, old, done.values(), pairs)

    tasks, todo = _sweep_tasks(cfg, names, pairs, seeds, rec_settings, signal_names, done,
                               out_dir)  # fmt: skip
    policies = _bundles(cfg, _simulated_names(todo), strict)
    manifest = _sweep_manifest(cfg, chash, old, names, signal_names, grid, seeds, workers,
                               backend, len({t.key(cfg.name) for t in tasks} | set(done)),
                               len(todo))  # fmt: skip
    writer = _SweepWriter(csv_path, manifest_path, manifest, keys, done)
    for t in [t for t in todo if t.controller in ANALYTIC]:
        writer.add(oracle_row(cfg, t))
    sim_tasks = [t for t in todo if t.controller not in ANALYTIC]
    writer.flush("incomplete")
    if sim_tasks:
        _run_simulated(cfg, sim_tasks, workers, policies, backend, address, writer, out_dir,
                       progress)  # fmt: skip
    elapsed = time.perf_counter() - writer.t_start
    manifest["episodes_per_s"] = round(len(sim_tasks) / max(elapsed, 1e-9), 2)
    writer.flush("complete")
    return csv_path


def _simulated_names(todo: list[Task]) -> set[str]:
    """The controllers the tasks to run simulate, and their ``rl:`` signal controllers."""
    sim_names = {t.controller for t in todo if t.controller not in ANALYTIC}
    sim_names |= {t.signal_controller for t in todo if t.signal_controller.startswith("rl:")}
    return sim_names


class _SweepWriter:
    """A sweep's rows (the folder's earlier ones first) and manifest, written atomically to its
    folder at each flush, and every 2 s or so as rows are added."""

    def __init__(self, csv_path: Path, manifest_path: Path, manifest: dict[str, Any],
                 keys: tuple[str, ...], done: dict[tuple, dict[str, Any]]) -> None:  # fmt: skip
        self.csv_path, self.manifest_path = csv_path, manifest_path
        self.manifest = manifest
        self.keys = keys
        self.t_start = time.perf_counter()
        self.rows = dict(done)
        self.last_flush = time.perf_counter()

    def flush(self, status: str) -> None:
        ordered = sorted(self.rows.values(), key=sort_key)
        atomic_write_text(self.csv_path, rows_to_csv(ordered, columns(ordered)))
        self.manifest.update(
            status=status,
            rows_done=len(self.rows),
            wall_s=round(time.perf_counter() - self.t_start, 3),
            finished=time.strftime("%Y-%m-%dT%H:%M:%S%z") if status == "complete" else None,
        )
        atomic_write_text(self.manifest_path,
                          json.dumps(self.manifest, indent=1, sort_keys=True) + "\n")  # fmt: skip
        self.last_flush = time.perf_counter()

    def add(self, row: dict[str, Any]) -> None:
        self.rows[tuple(row[k] for k in self.keys)] = row
        if time.perf_counter() - self.last_flush > 2.0:
            self.flush("incomplete")


def _run_simulated(cfg: ScenarioConfig, sim_tasks: list[Task], workers: int, policies: dict,
                   backend: str, address: str | None, writer: _SweepWriter, out_dir: Path,
                   progress: bool) -> None:  # fmt: skip
    """Run the simulated tasks on the backend, each row (its trajectory file first) added to
    ``writer`` as it comes; the rows so far are written whatever happens."""
    from tqdm import tqdm

    from marl_ems.rollout import ControllerError

    manifest, csv_path = writer.manifest, writer.csv_path
    results = _sim_results(cfg, sim_tasks, workers, policies, backend, address, manifest)
    bar = tqdm(total=len(sim_tasks), desc=f"{cfg.name} episodes", unit="ep", disable=not progress)
    try:
        with contextlib.closing(results):  # closing it stops the workers, on errors too
            for row, traj in results:
                if traj is not None:  # written before its row: a row means its file exists
                    save_trajectory(out_dir, row, traj)
                writer.add(row)
                bar.update(1)
    except KeyboardInterrupt:  # the rows so far are written by the finally below
        raise EvaluationInterrupted(
            f"{len(writer.rows)} of {manifest['rows_total']} rows are kept in {csv_path}; run "
            "the same command again to resume (only the missing rows run)"
        ) from None
    except (ControllerError, SweepError) as e:
        raise _with_kept_rows(e, len(writer.rows), manifest["rows_total"], csv_path) from None
    finally:
        bar.close()
        writer.flush("incomplete")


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
    with backend_session(kwargs.get("backend", "local"), kwargs.get("address"),
                         kwargs.get("workers", 2)):  # fmt: skip
        for p in rates:
            over = dict(overrides or {})
            over.update({"agents.placement": "penetration", "agents.penetration": float(p),
                         "agents.num_cavs": max_cavs})  # fmt: skip
            paths.append(evaluate(scenario, controllers, out=Path(out) / f"penetration_{p:g}",
                                  overrides=over, **kwargs))  # fmt: skip
    return paths

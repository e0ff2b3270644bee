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
import csv
import fcntl
import hashlib
import io
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.config import ScenarioConfig, load_scenario
from marl_ems.errors import warn
from marl_ems.resources import resolve_policy
from marl_ems.versions import command_line, provenance

KEY_COLUMNS = ("scenario", "controller", "setting", "x_a_req", "d_req", "seed")
INFO_COLUMNS = ("x_a", "d", "sumo_seed", "steps")
ANALYTIC = ("oracle",)


class ResultsError(ValueError):
    """A results folder that cannot be used as it is (corrupt rows or manifest)."""


class SweepError(RuntimeError):
    """An episode of a sweep could not run: its worker failed, or died twice on it; the
    message names the worker (pid, how it ended) and the task. The rows done are kept."""


class EvaluationInterrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep, after the rows done so far were written; the message says
    how many and how to go on."""


@dataclass(frozen=True)
class Task:
    setting: int
    x_a_req: float
    d_req: float
    controller: str
    seed: int  # seed index 0..n-1
    sumo_seed: int
    record: bool  # save this episode's corridor trajectories
    # scenarios with signal agents: the controller of the tls_* agents (fixed, preempt, ...)
    signal_controller: str = ""

    def key(self, scenario: str) -> tuple:
        """The row's key: KEY_COLUMNS' values, then the signal controller's if it has one
        (key_columns)."""
        k = (scenario, self.controller, self.setting, self.x_a_req, self.d_req, self.seed)
        return (*k, self.signal_controller) if self.signal_controller else k

    @property
    def pair(self) -> str:
        """The controller's name with the signal controller's: a file name's part."""
        return (
            f"{self.controller}+{self.signal_controller}"
            if self.signal_controller
            else self.controller
        )


def key_columns(cfg: ScenarioConfig) -> tuple[str, ...]:
    """A row's key columns: KEY_COLUMNS, and ``signal_controller`` where signals are agents."""
    return (*KEY_COLUMNS, "signal_controller") if cfg.signals.agents else KEY_COLUMNS


def validate_signal_controllers(cfg: ScenarioConfig, names: Sequence[str] | None) -> list[str]:
    """The signal controllers of a sweep: ``fixed`` (the plan) unless given; none for a
    scenario without signal agents (naming one there is an error)."""
    from marl_ems.controllers.signals import SIGNAL_CONTROLLERS

    names = [n.strip() for n in (names or []) if n.strip()]
    if not cfg.signals.agents:
        if names:
            raise ValueError(f"--signal-controllers: scenario '{cfg.name}' has no signal agents "
                             "(signals.agents: false); try paper_1x2_signals")  # fmt: skip
        return []
    names = names or ["fixed"]
    for n in names:
        if n.startswith("rl:"):
            if not resolve_policy(n[3:]).exists():
                raise ValueError(f"signal controller '{n}': no policy bundle at {n[3:]}")
        elif n.startswith("py:"):
            from marl_ems.controllers import make_controller

            make_controller(n)  # fails here, before any simulation, if it cannot load or build
        elif n not in SIGNAL_CONTROLLERS:
            raise ValueError(f"unknown signal controller '{n}'; known: "
                             f"{', '.join(SIGNAL_CONTROLLERS)}, rl:PATH, py:MODULE:CLASS")  # fmt: skip
    if len(set(names)) != len(names):
        raise ValueError(f"signal controllers listed twice: {names}")
    return names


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
        elif n.startswith("hold:"):
            from marl_ems.controllers import hold_name, parse_hold

            out.append(hold_name(parse_hold(n)))  # canonical: hold:10.0 and hold:10 are one
        elif n.startswith("rl:"):
            path = resolve_policy(n[3:])
            if not path.exists():
                raise ValueError(f"controller '{n}': no policy bundle at {path}")
            out.append(n)
        elif n.startswith("py:"):
            from marl_ems.controllers import make_controller

            make_controller(n)  # fails here, before any simulation, if it cannot load or build
            out.append(n)
        else:
            raise ValueError(
                f"unknown controller '{n}'; known: {', '.join(SIMULATED + ANALYTIC)}, hold:T, "
                "rl:PATH, py:MODULE:CLASS"
            )
    if not out:
        raise ValueError("no controllers given")
    if len(set(out)) != len(out):
        raise ValueError(f"controllers listed twice: {out}")
    return out


def parse_grid(
    cfg: ScenarioConfig, grid: str | Sequence[tuple[float, float]]
) -> list[tuple[float, float]]:
    """``"default"`` (the scenario's evaluation.grid), ``"held_out"``, ``"test"`` (settings
    no selection sees), or 'x_a,d;x_a,d;...', whose items may also be ``default``,
    ``held_out`` or ``test`` ('held_out;1,61': those and one more)."""
    if isinstance(grid, str):
        named = {"default": cfg.evaluation.grid, "held_out": cfg.evaluation.held_out,
                 "test": cfg.evaluation.test}  # fmt: skip
        pairs = []
        try:
            for item in (i.strip() for i in grid.split(";")):
                if item in named:
                    pairs += list(named[item])
                elif item:
                    pairs.append(tuple(float(v) for v in item.split(",")))
        except ValueError:
            raise ValueError(
                f"grid '{grid}': write default, held_out, test or 'x_a,d;x_a,d' (items may "
                "be default, held_out or test)"
            ) from None
    else:
        pairs = [tuple(map(float, p)) for p in grid]
    if not pairs:
        raise ValueError(f"scenario '{cfg.name}' has an empty grid '{grid}'")
    seen: set[tuple[float, float]] = set()
    for p in pairs:
        if len(p) != 2:
            raise ValueError(f"grid entry {p} is not an (x_a, d) pair")
        if p in seen:  # its rows would be the same episodes twice, counted twice in a mean
            raise ValueError(f"grid '{grid}' names the setting x_a={p[0]:g}, d={p[1]:g} twice: "
                             "give each setting once")  # fmt: skip
        seen.add(p)
    # Every setting must be placeable in this scenario: the config's own check names the bad one.
    from marl_ems.config import apply_overrides

    apply_overrides(cfg, {"evaluation.grid": [list(p) for p in pairs], "evaluation.test": []},
                    source=f"grid '{grid}'")  # fmt: skip
    return [(float(a), float(b)) for a, b in pairs]


def config_hash(cfg: ScenarioConfig) -> str:
    """The scenario's identity for results: every key but evaluation.test (a list of settings
    to sweep, which changes no episode), so that adding a test set keeps older results."""
    d = cfg.to_dict()
    d.get("evaluation", {}).pop("test", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# --- atomic files ------------------------------------------------------------------------


def umask_mode(directory: bool = False) -> int:
    """The mode open() or mkdir() would give a new file (0o666) or folder (0o777) under the
    process's umask (mkstemp and mkdtemp give 0600 and 0700 whatever the umask)."""
    try:  # Linux >= 4.7 reports the umask without changing it (os.umask sets it to read it)
        with open("/proc/self/status", encoding="ascii") as fh:
            mask = next(int(ln.split()[1], 8) for ln in fh if ln.startswith("Umask:"))
    except (OSError, StopIteration, ValueError, IndexError):
        mask = os.umask(0o022)
        os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``path`` whole or not at all (a temp file renamed over it), with the umask's mode."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, umask_mode())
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


def _parse_value(v: str) -> Any:
    if v in ("True", "False"):
        return v == "True"
    if v == "":
        return math.nan
    try:
        return int(v)
    except ValueError:
        return float(v)  # ValueError for anything else: a corrupt field


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of an episodes.csv, numbers parsed (analysis reads results through this).

    Every row of the project's CSVs ends with a newline, so a last line without one was cut
    during a write: it is dropped with a warning (a rerun of the sweep recomputes it). Any
    other malformed row is a ResultsError naming the file and the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ResultsError(f"{path}: not a text CSV file ({e})") from None
    if text and not text.endswith("\n"):
        cut = text.rfind("\n") + 1
        lineno = text.count("\n", 0, cut) + 1
        warn(
            f"{path}: line {lineno} is incomplete (cut during a write?) and is dropped: "
            f"{text[cut:][:60]!r}"
        )
        text = text[:cut]
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None:
        return []
    out = []
    for fields in reader:
        if not fields:
            continue  # a blank line
        where = f"{path}, line {reader.line_num}"
        if len(fields) != len(header):
            raise ResultsError(
                f"{where}: {len(fields)} fields where the header has {len(header)} (a corrupt "
                "row: restore the file or delete it and rerun)"
            )
        d: dict[str, Any] = {}
        for k, v in zip(header, fields, strict=True):
            if k in ("scenario", "controller", "signal_controller"):
                d[k] = v
                continue
            try:
                d[k] = _parse_value(v)
            except ValueError:
                raise ResultsError(f"{where}: column {k} holds {v!r}, not a number") from None
        out.append(d)
    return out


def _columns(rows: Iterable[dict[str, Any]]) -> list[str]:
    rows = list(rows)
    keys = KEY_COLUMNS
    if any("signal_controller" in r for r in rows):  # after the controller, in the key
        keys = (*KEY_COLUMNS[:2], "signal_controller", *KEY_COLUMNS[2:])
    cols = list(keys + INFO_COLUMNS)
    extra = sorted({k for r in rows for k in r} - set(cols))
    return cols + extra


def _sort_key(r: dict[str, Any]) -> tuple:
    return (r["controller"], r.get("signal_controller", ""), int(r["setting"]), int(r["seed"]))


# --- workers -----------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def eval_env(cfg: ScenarioConfig):
    """The env a sweep worker runs every episode in (one libsumo per process, reused)."""
    from marl_ems.ems_corridor_v0 import EmsCorridorEnv

    return EmsCorridorEnv(
        cfg,
        record=True,
        end_on_clear=False,
        horizon=cfg.evaluation.episode_steps,
        fast_reset=False,  # every episode is repeatable from its own SUMO seed
    )


def _worker_init(cfg: ScenarioConfig, policies: dict[str, tuple[dict, dict]] | None = None) -> None:
    # Ctrl-C is the parent's to handle (it writes the rows and stops the pool); a worker
    # that took it too would print a KeyboardInterrupt traceback from multiprocessing.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER["env"] = eval_env(cfg)
    _WORKER["cfg"] = cfg
    _WORKER["controllers"] = {}
    _WORKER["policies"] = policies or {}


def cached_controller(cache: dict[Any, Any], name: str, policies: dict[str, tuple[dict, dict]],
                      signal: str = ""):  # fmt: skip
    """The controller of a row (with a signal controller: both, as a JointController),
    made once per worker."""
    from marl_ems.controllers import make_controller

    key = (name, signal)
    if key not in cache:  # bundles come read and checked by the parent: no torch here
        ctl = make_controller(name, policies)
        if signal:
            from marl_ems.controllers.signals import JointController, make_signal_controller

            tls = make_controller(signal, policies) if signal.startswith(("rl:", "py:")) else (
                make_signal_controller(signal))  # fmt: skip
            ctl = JointController(ctl, tls)
        cache[key] = ctl
    return cache[key]


def task_where(cfg: ScenarioConfig, task: Task) -> str:
    """The episode of a task, for messages: scenario, setting, seed."""
    return (
        f"scenario {cfg.name}, setting {task.setting} (x_a {task.x_a_req:g} m, d "
        f"{task.d_req:g} m), seed {task.seed} (SUMO --seed {task.sumo_seed})"
    )


def describe_task(cfg: ScenarioConfig, task: Task) -> str:
    """A task for messages: its controller and its episode."""
    return f"controller {task.pair}, {task_where(cfg, task)}"


def episode_row(
    cfg: ScenarioConfig, env, controller, task: Task
) -> tuple[dict[str, Any], dict | None]:
    """One episode in ``env``: its row and, for a recorded task, its corridor trajectories
    (arrays for the driver to save). A controller's failure is a ControllerError, any other
    (SUMO's) a SweepError naming the task, with the message (libsumo's do not pickle)."""
    from marl_ems.metrics import episode_metrics
    from marl_ems.records import corridor_trajectories
    from marl_ems.rollout import ControllerError, run_episode

    env.record_corridor = task.record  # read at the next reset
    try:
        res = run_episode(
            env, controller, seed=task.sumo_seed, x_a=task.x_a_req, d=task.d_req,
            sumo_seed=task.sumo_seed, label=task.pair, where=task_where(cfg, task),
        )  # fmt: skip
    except ControllerError:
        raise  # names the controller, the setting and the seed already
    except Exception as e:  # libsumo exceptions do not pickle: send the message
        raise SweepError(f"{describe_task(cfg, task)}: {type(e).__name__}: {e}") from None
    rec = res.record
    row: dict[str, Any] = dict(zip(key_columns(cfg), task.key(cfg.name), strict=True))
    row.update(x_a=rec.meta["x_a"][0], d=rec.meta["d"], sumo_seed=task.sumo_seed, steps=res.steps)
    row.update(episode_metrics(rec, tuple(env.cav_agents), cfg.network.speed_limit))
    if "signals" in rec.meta:
        from marl_ems.metrics import signal_metrics

        row.update(signal_metrics(rec.meta["signals"]))
    if cfg.agents.placement == "penetration":
        row.update(penetration=cfg.agents.penetration, cav_overflow=rec.meta["cav_overflow"])
    traj = corridor_trajectories(env.episode_snapshots) if task.record else None
    return row, traj


def run_task(task: Task) -> tuple[dict[str, Any], dict | None]:
    """One episode in this pool worker: (row, trajectories or None)."""
    ctrl = cached_controller(_WORKER["controllers"], task.controller, _WORKER["policies"],
                             task.signal_controller)  # fmt: skip
    return episode_row(_WORKER["cfg"], _WORKER["env"], ctrl, task)


def save_trajectory(out_dir: Path, row: dict[str, Any], traj: dict) -> None:
    """Write the trajectories of a row's episode atomically (by the driver: on a cluster,
    the workers' disks are not its disk)."""
    name = row["controller"]
    if row.get("signal_controller"):
        name = f"{name}+{row['signal_controller']}"
    path = trajectory_path(out_dir, name, row["setting"], row["seed"])
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=path.parent)
    try:
        os.fchmod(fd, umask_mode())
        os.close(fd)
        np.savez_compressed(tmp, x_a=row["x_a"], d=row["d"], controller=row["controller"], **traj)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def trajectory_path(out_dir: Path, controller: str, setting: int, seed: int) -> Path:
    """Where a sweep saves the corridor trajectories of one (controller, setting, seed)."""
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in controller)
    return Path(out_dir) / "trajectories" / f"{safe}_set{setting}_seed{seed}.npz"


def oracle_row(cfg: ScenarioConfig, task: Task) -> dict[str, Any]:
    from marl_ems.oracle import oracle_times
    from marl_ems.start_state import plan_start

    plan = plan_start(cfg, task.x_a_req, task.d_req)
    row: dict[str, Any] = dict(zip(key_columns(cfg), task.key(cfg.name), strict=True))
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
    with _results_lock(out_dir):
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


@contextlib.contextmanager
def _results_lock(out_dir: Path):
    """Hold ``flock`` on ``out_dir/.lock`` (waiting, with a message, while another evaluate
    holds it), so two sweeps into one folder add their rows instead of replacing them."""
    lock_path = out_dir / ".lock"
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, umask_mode())
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            print(f"{out_dir} is being written by another evaluate (pid {holder}); waiting for "
                  "it to finish", file=sys.stderr, flush=True)  # fmt: skip
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def _sigint_ignored():
    """Processes started in the block begin with SIGINT ignored (an ignored signal stays so
    across exec), so a Ctrl-C while a worker imports cannot print a traceback from it."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may set handlers (and receives SIGINT)
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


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
    return _run_pool(cfg, tasks, workers, policies)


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
    sim_names = {t.controller for t in todo if t.controller not in ANALYTIC}
    sim_names |= {t.signal_controller for t in todo if t.signal_controller.startswith("rl:")}
    policies = _bundles(cfg, sim_names, strict)
    manifest = _sweep_manifest(cfg, chash, old, names, signal_names, grid, seeds, workers,
                               backend, len({t.key(cfg.name) for t in tasks} | set(done)),
                               len(todo))  # fmt: skip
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
        rows[tuple(row[k] for k in keys)] = row
        if time.perf_counter() - last_flush[0] > 2.0:
            flush("incomplete")

    for t in [t for t in todo if t.controller in ANALYTIC]:
        add(oracle_row(cfg, t))
    sim_tasks = [t for t in todo if t.controller not in ANALYTIC]
    flush("incomplete")
    if sim_tasks:
        from tqdm import tqdm

        from marl_ems.rollout import ControllerError

        results = _sim_results(cfg, sim_tasks, workers, policies, backend, address, manifest)
        bar = tqdm(
            total=len(sim_tasks), desc=f"{cfg.name} episodes", unit="ep", disable=not progress
        )
        try:
            with contextlib.closing(results):  # closing it stops the workers, on errors too
                for row, traj in results:
                    if traj is not None:  # written before its row: a row means its file exists
                        save_trajectory(out_dir, row, traj)
                    add(row)
                    bar.update(1)
        except KeyboardInterrupt:  # the rows so far are written by the finally below
            raise EvaluationInterrupted(
                f"{len(rows)} of {manifest['rows_total']} rows are kept in {csv_path}; run the "
                "same command again to resume (only the missing rows run)"
            ) from None
        except (ControllerError, SweepError) as e:
            raise _with_kept_rows(e, len(rows), manifest["rows_total"], csv_path) from None
        finally:
            bar.close()
            flush("incomplete")
    manifest["episodes_per_s"] = round(len(sim_tasks) / max(time.perf_counter() - t_start, 1e-9), 2)
    flush("complete")
    return csv_path


@dataclass(frozen=True)
class PoolWork:
    """What a pool worker does (top-level functions, so that a spawned worker can import
    them): ``init(cfg, policies)`` once, ``run(task)`` per task; ``describe(cfg, task)`` names
    a task in messages. The default is a sweep's episode (episode rows); ``marl-ems audit``
    gives its own, with the same handling of dead workers, errors and Ctrl-C."""

    init: Any
    run: Any
    describe: Any
    name: str = "evaluate"


SWEEP_WORK = PoolWork(init=_worker_init, run=run_task, describe=describe_task)


def _pool_worker(conn, cfg: ScenarioConfig, policies: dict[str, tuple[dict, dict]],
                 work: PoolWork | None = None) -> None:  # fmt: skip
    """A sweep worker: tasks in over ``conn``, one message back per task ("ok", result),
    ("controller", message) or ("error", message); None (or the parent gone) ends it."""
    import traceback

    from marl_ems.rollout import ControllerError
    from marl_ems.worker_loop import _die_with_parent

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()  # a worker never outlives its evaluate, even a SIGKILLed one
    work = work or SWEEP_WORK
    try:
        work.init(cfg, policies)
    except BaseException as e:  # noqa: BLE001 - sent to the parent, which raises it
        with contextlib.suppress(OSError):
            conn.send(("init", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
        return
    try:
        while True:
            try:
                task = conn.recv()
            except (EOFError, OSError):
                return  # the parent went away
            if task is None:
                return
            try:
                msg: tuple = ("ok", work.run(task))
            except ControllerError as e:
                msg = ("controller", str(e))
            except BaseException as e:  # noqa: BLE001 - sent to the parent, which raises it
                msg = ("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
            conn.send(msg)
    finally:
        with contextlib.suppress(Exception):
            _WORKER["env"].close()  # the sweep's; the audit's workers end with their process


def _exit_how(proc: mp.process.BaseProcess) -> str:
    """How a worker ended: killed by SIGNAME or exited with code N."""
    proc.join(timeout=5)  # its exit code is known only once it is reaped
    code = proc.exitcode
    if code is None:
        return "closed its pipe but is still running"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name}" + (" (out of memory?)" if -code == signal.SIGKILL else "")
    return f"exited with code {code}"


@dataclass
class _Slot:
    proc: Any
    conn: Any
    task: Task | None = None


def _run_pool(
    cfg: ScenarioConfig,
    tasks: list[Task],
    workers: int,
    policies: dict[str, tuple[dict, dict]],
    work: PoolWork | None = None,
) -> Iterator[Any]:
    """(row, trajectories or None) of every task (``work.run``'s value: PoolWork), in the
    order they finish, from ``workers``
    spawned processes (one SUMO each), one task at a time each; closing the generator stops
    them. A worker that dies (a SIGKILL, the out-of-memory killer, ``os._exit`` in a
    controller) is seen at once (its process's sentinel): its task runs again once, in a
    fresh worker (with a warning); a task that loses a second worker is a SweepError naming
    both workers, how they ended, and the task. A controller's error is a ControllerError,
    any other failure in a worker a SweepError (with the worker's traceback)."""
    from multiprocessing.connection import wait

    work = work or SWEEP_WORK
    ctx = mp.get_context("spawn")
    todo = list(reversed(tasks))  # popped from the end: in the given order
    lost: dict[Task, str] = {}  # tasks whose worker died once: how that worker ended
    slots: list[_Slot] = []

    def start() -> _Slot:
        here, there = ctx.Pipe()
        with _sigint_ignored():
            proc = ctx.Process(target=_pool_worker, args=(there, cfg, policies, work),
                               daemon=True, name=f"marl-ems {work.name} worker")  # fmt: skip
            proc.start()
        there.close()  # the worker's end: a dead worker is EOF here
        slot = _Slot(proc, here)
        slots.append(slot)
        return slot

    def give(slot: _Slot, task: Task) -> None:
        slot.task = task
        with contextlib.suppress(OSError):  # a worker dead already: its sentinel says so
            slot.conn.send(task)

    def died(slot: _Slot) -> None:
        task = slot.task
        assert task is not None
        how = f"{work.name} worker (pid {slot.proc.pid}) {_exit_how(slot.proc)}"
        slot.conn.close()
        slots.remove(slot)
        if task in lost:
            raise SweepError(
                f"{how} running {work.describe(cfg, task)}, as did {lost[task]} before it: "
                "the task kills its worker (a controller calling os._exit, memory?)"
            )
        lost[task] = how
        warn(f"{how} running {work.describe(cfg, task)}; running it again in a new worker")
        give(start(), task)

    try:
        for _ in range(min(workers, len(tasks))):
            give(start(), todo.pop())
        while any(s.task is not None for s in slots):
            busy = [s for s in slots if s.task is not None]
            ready = set(wait([s.conn for s in busy] + [s.proc.sentinel for s in busy]))
            for slot in busy:
                if slot.conn not in ready and slot.proc.sentinel not in ready:
                    continue
                try:
                    if not slot.conn.poll():  # the sentinel alone: the process has ended
                        raise EOFError
                    msg = slot.conn.recv()
                except (EOFError, OSError):
                    died(slot)
                    continue
                value = _pool_result(cfg, slot, msg, work)  # raises on a worker's error
                slot.task = None
                if todo:
                    give(slot, todo.pop())
                yield value
    finally:
        _stop_workers(slots)


def _pool_result(cfg: ScenarioConfig, slot: _Slot, msg: tuple[str, Any],
                 work: PoolWork | None = None) -> Any:  # fmt: skip
    """A worker's message: the value of an "ok", else the error it stands for."""
    work = work or SWEEP_WORK
    from marl_ems.rollout import ControllerError

    kind, value = msg
    if kind == "ok":
        return value
    if kind == "controller":
        raise ControllerError(value)
    if kind == "init":
        raise SweepError(f"{work.name} worker (pid {slot.proc.pid}) could not start "
                         f"its simulation: {value}")  # fmt: skip
    what = work.describe(cfg, slot.task)
    raise SweepError(f"{work.name} worker (pid {slot.proc.pid}) failed" + (
        f": {value}" if value.startswith(what) or what in value.split("\n")[0]
        else f" running {what}: {value}"))  # fmt: skip


def _stop_workers(slots: list[_Slot]) -> None:
    """Idle workers end on None; busy ones (an error, Ctrl-C) are terminated; all joined."""
    for slot in slots:
        with contextlib.suppress(OSError):
            if slot.task is None:
                slot.conn.send(None)
            else:
                slot.proc.terminate()
    for slot in slots:
        slot.proc.join(timeout=10)
        if slot.proc.exitcode is None:
            slot.proc.kill()
            slot.proc.join()
        slot.conn.close()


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


def sweep_summary(csv_path: Path) -> str:
    """Mean T_ev, T_cav and q per controller (per controller and signal controller where
    signals are agents, with the cross street's delay): a few lines for the terminal."""
    rows = read_rows(csv_path)
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        name = r["controller"]
        if r.get("signal_controller"):
            name = f"{name} + {r['signal_controller']}"
        by.setdefault(name, []).append(r)
    signals = any("cross_delay" in r for r in rows)

    def mean(vals: list[float]) -> float:
        v = [x for x in vals if isinstance(x, float | int) and not math.isnan(x)]
        return sum(v) / len(v) if v else math.nan

    width = max([12, *(len(c) for c in by)])
    head = (f"{'controller':{width}s} {'rows':>5s} {'T_ev (s)':>9s} {'T_cav (s)':>10s} "
            f"{'q (veh/h)':>10s} {'collisions':>10s}")  # fmt: skip
    lines = [head + (f" {'cross delay (veh s)':>20s}" if signals else "")]
    for c, rs in by.items():
        line = (
            f"{c:{width}s} {len(rs):5d} {mean([r['T_ev'] for r in rs]):9.2f} "
            f"{mean([r['T_cav'] for r in rs]):10.2f} {mean([r.get('q', math.nan) for r in rs]):10.0f} "
            f"{sum(r.get('collisions', 0) or 0 for r in rs if isinstance(r.get('collisions'), int)):10d}"
        )
        if signals:
            line += f" {mean([r.get('cross_delay', math.nan) for r in rs]):20.0f}"
        lines.append(line)
    return "\n".join(lines)

"""What every training backend shares: the run folder and its run.json (new, resumed, status),
the CSV logs, the checkpoint and evaluation schedule, the held-out evaluation step, and
``drive``, which runs a run's steps (set-up, iterate, evaluate, checkpoint, finish) from the
first to the last and ends every way out (complete, interrupted, stopped by Ray Tune, failed)
with an honest status in run.json.

A backend is a ``RunState`` subclass: it adds what it runs on (rollout workers and SB3 models,
marl_ems.trainers.sb3; an RLlib algorithm, marl_ems.trainers.rllib) and implements the
backend's part, the abstract methods below (its steps, one iteration, its checkpoint files,
its bundles, closing). The two backends stand side by side and import nothing of each other.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.errors import is_user_error
from marl_ems.results import atomic_write_text
from marl_ems.trainers.config import TrainConfig, load_train_config_from_dict
from marl_ems.trainers.selection import held_out_evaluation, references, score_evaluation
from marl_ems.versions import command_line, provenance

OnEval = Callable[[dict[str, Any]], None] | None  # told every held-out evaluation's row


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used (truncated, corrupt, or from another run)."""


class TrainingFailed(RuntimeError):
    """The run stopped on an error; run.json says ``failed`` with the reason."""


# What --resume restores exactly, and what it cannot (recorded in run.json).
RESUME_NOTE = (
    "restored exactly: policy and optimizer state, step count, reward normalization, the "
    "trainer's torch/numpy/python RNGs, logs, best score; not restored: the rollout workers' "
    "environments (episodes in progress and SUMO's state) - resumed workers start fresh "
    "episodes with new seeds (seed + 7919 x resumes), so a resumed run differs from an "
    "uninterrupted one after the resume point"
)


# --- run.json and the logs -------------------------------------------------------------------


def write_run_json(run: Path, meta: dict[str, Any]) -> None:
    atomic_write_text(
        run / "run.json", json.dumps(meta, indent=1, sort_keys=True, default=str) + "\n"
    )


def refuse_complete(run: Path) -> None:
    """``--resume`` of a complete run (its bundles exported): RunComplete, nothing changed."""
    if (run / "run.json").exists():
        meta = json.loads((run / "run.json").read_text())
        if meta.get("status") == "complete" and any(run.glob("policy*/SHA256SUMS")):
            raise RunComplete(run)


def start_meta(
    tcfg: TrainConfig | None,
    run: Path,
    resume: bool,
    backend: str,
    find_checkpoint: Callable[[Path], Path | None],
    load_checkpoint: Callable[[Path], dict[str, Any]],
) -> tuple[TrainConfig, dict[str, Any], Path | None, dict[str, Any] | None]:
    """(training config, run.json's content, the checkpoint to restore and its state): a new
    run's, or the resumed run's with a ``resumes`` entry. ``find_checkpoint`` gives the run's
    latest checkpoint (None: the run starts over; it may raise CheckpointError instead)."""
    run_json = run / "run.json"
    if not resume:
        assert tcfg is not None
        if run_json.exists():
            raise ValueError(
                f"{run} already holds a run: pass --resume {run} or choose another --out"
            )
        return (
            tcfg,
            {"train_config": asdict(tcfg), "resumed": False, "command": command_line()},
            None,
            None,
        )
    if not run_json.exists():
        raise CheckpointError(f"{run} is not a training run (no run.json) to resume")
    meta = json.loads(run_json.read_text())
    if meta.get("backend", "sb3") != backend:
        raise CheckpointError(f"{run} was trained with --backend {meta.get('backend', 'sb3')}, "
                              f"not {backend}")  # fmt: skip
    tcfg = load_train_config_from_dict(meta["train_config"])
    ckpt = find_checkpoint(run)
    state = load_checkpoint(ckpt) if ckpt is not None else None
    at = state.get("steps", state.get("num_timesteps", 0)) if state is not None else 0
    meta.setdefault("resumes", []).append(
        {"from_checkpoint": ckpt.name if ckpt is not None else None, "at_steps": at,
         "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": command_line()}
    )  # fmt: skip
    meta["resumed"] = True
    return tcfg, meta, ckpt, state


def kept_logs(run: Path, steps: int) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """progress.csv's and evals.csv's rows up to a restored checkpoint's step."""
    progress_rows: list[dict[str, Any]] = []
    eval_rows: list[dict[str, Any]] = []
    for name, rows in (("progress.csv", progress_rows), ("evals.csv", eval_rows)):
        if (run / name).exists():
            with open(run / name, newline="") as fh:
                rows.extend(r for r in csv.DictReader(fh) if int(r["steps"]) <= steps)
    return progress_rows, eval_rows


class CsvLog:
    """Append-free CSV: the whole table is rewritten atomically at each row."""

    def __init__(self, path: Path, rows: list[dict[str, Any]] | None = None):
        self.path, self.rows = path, list(rows or [])

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        cols: list[str] = []
        for r in self.rows:
            cols += [k for k in r if k not in cols]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
        w.writeheader()
        w.writerows(self.rows)
        atomic_write_text(self.path, buf.getvalue())


def bundle_meta(tcfg: TrainConfig, scfg, steps: int, wall: float, run: Path) -> dict[str, Any]:
    from marl_ems.network import build_hash
    from marl_ems.results import config_hash

    return {
        "scenario": {
            "name": scfg.name,
            "config_hash": config_hash(scfg),
            "build_hash": build_hash(scfg),
        },
        "training": {
            "total_steps": steps,
            "wall_s": round(wall, 1),
            "seed": tcfg.seed,
            "workers": tcfg.workers,
            # the run folder relative to the bundle (which lies in it: policy/, best/): no
            # machine's path; the command (--out) names it as a user would
            "run": "..",
            "train_config": asdict(tcfg),
        },
        **provenance(),
    }


# --- the run while it runs ---------------------------------------------------------------


@dataclass(kw_only=True)
class RunState(ABC):
    """A training run while it runs, either backend's: what its steps (set-up, iterate,
    evaluate, checkpoint, finish) share. A backend subclasses it with what it runs on and
    implements the abstract methods, the backend's part."""

    path: Path
    tcfg: TrainConfig
    scfg: Any
    meta: dict[str, Any]
    progress_log: CsvLog
    eval_log: CsvLog
    bar: Any
    wall_before: float = 0.0
    t0: float = 0.0
    best_score: float = math.inf
    first_beat: float | None = None
    next_ckpt: float = math.inf
    next_eval: float = math.inf
    next_ckpt_wall: float = math.inf
    refs: dict[str, dict[str, float]] = field(default_factory=dict)  # held-out references
    # where the run is: a failure during ``unsafe_phase`` may leave half-updated weights
    phase: str = "set-up"
    unsafe_phase: str = "update"

    # --- the backend's part ---
    @abstractmethod
    def steps(self) -> int:
        """Agent steps so far, of every learning kind."""

    @abstractmethod
    def learning_kinds(self) -> list[str]:
        """The kinds whose policies this run trains (bundles: kind_folder)."""

    @abstractmethod
    def iterate(self) -> None:
        """One rollout (or RLlib iteration) and its update, and a progress row."""

    @abstractmethod
    def save_checkpoint(self) -> None:
        """The backend's checkpoint files at ``steps()``, written atomically."""

    @abstractmethod
    def has_checkpoint(self, steps: int) -> bool:
        """Whether a checkpoint of ``steps`` steps exists."""

    @abstractmethod
    def export_policies(self, folder: Path, facts: dict[str, Any] | None = None) -> Path:
        """Each learning kind's policy as a bundle (kind_folder); returns the CAVs' (else the
        first kind's)."""

    @abstractmethod
    def close(self) -> None:
        """Stop what the run started (workers; an algorithm and Ray)."""

    def run_error(self, e: BaseException) -> bool:
        """An error of the backend's machinery that is a run's failure, not a bug."""
        return False

    def saves_at_start(self) -> bool:
        """Whether finish() checkpoints a run that has not yet stepped."""
        return True

    def final_facts(self) -> dict[str, Any]:
        """What run.json records beside the status at the end (e.g. RLlib's iterations)."""
        return {}

    # --- shared ---
    def wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.t0

    def restore_counters(self, state: dict[str, Any]) -> None:
        """Wall time, best score and first beat as a checkpoint's state left them."""
        self.wall_before = float(state.get("wall_s", 0.0))
        self.best_score = float(state.get("best_score", math.inf))
        self.first_beat = state.get("first_beat_wall_s")

    def start_schedule(self) -> None:
        """The clock started, the next checkpoint and evaluation from the steps so far."""
        self.t0 = time.perf_counter()
        n, tc, te = self.steps(), self.tcfg.checkpoint_every, self.tcfg.eval_every
        self.next_ckpt = (n // tc + 1) * tc
        self.next_eval = (n // te + 1) * te if te else math.inf
        self.next_ckpt_wall = self.wall() + (self.tcfg.checkpoint_every_s or math.inf)

    def write_meta(self) -> None:
        write_run_json(self.path, self.meta)

    def evaluate(self, on_eval: OnEval) -> None:
        """The held-out settings against the references; a better score exports best/."""
        self.phase = "evaluate"
        self.next_eval += self.tcfg.eval_every
        rl = held_out_evaluation(self)
        score_evaluation(self, self.steps(), rl,
                         lambda facts: self.export_policies(self.path / "best", facts), on_eval)  # fmt: skip

    def checkpoint(self) -> None:
        """A checkpoint every ``checkpoint_every`` steps and every ``checkpoint_every_s`` s."""
        self.phase = "checkpoint"
        while self.next_ckpt <= self.steps():  # a wall-time checkpoint keeps the step grid
            self.next_ckpt += self.tcfg.checkpoint_every
        self.next_ckpt_wall = self.wall() + (self.tcfg.checkpoint_every_s or math.inf)
        self.save_checkpoint()

    def finish(self, status: str, reason: str = "") -> Path | None:
        """Close the run: a last checkpoint (unless the weights may be half-updated), policy/
        only for a complete run, run.json's status (with the reason of a failure), then what
        the run started stopped. run.json is written first: a Ray Tune trial's process may be
        torn down soon after the trial is told to stop."""
        self.bar.close()
        bundle = None
        try:
            # a failure inside the update may leave half-updated weights; a Ctrl-C cannot (it
            # is deferred to the update's end, marl_ems.interrupts)
            consistent = not (status == "failed" and self.phase == self.unsafe_phase)
            n = self.steps()
            if consistent and (n or self.saves_at_start()) and not self.has_checkpoint(n):
                self.save_checkpoint()
            if status == "complete":
                bundle = self.export_policies(self.path / "policy", {
                    "command": self.meta["command"],
                    "first_beats_shockwave_wall_s": self.first_beat})  # fmt: skip
        finally:
            self.meta.update(status=status, steps=self.steps(), wall_s=round(self.wall(), 1),
                             first_beats_shockwave_wall_s=self.first_beat,
                             **self.final_facts())  # fmt: skip
            if reason:
                self.meta["failure"] = {"reason": reason, "phase": self.phase,
                                        "at_steps": self.steps()}  # fmt: skip
            self.write_meta()
            self.close()
        return bundle


def drive(r: RunState, on_eval: OnEval) -> Path:
    """A run of either backend from its set-up to its end: references, then iterate, evaluate
    and checkpoint on their schedules until total_steps; every way out ends in ``finish`` with
    its status (interrupted, stopped by Ray Tune, failed with the reason, complete)."""
    run = r.path
    try:
        r.phase = "evaluate"
        if r.tcfg.eval_every:
            r.refs = references(r.scfg, r.tcfg, run)
        while r.steps() < r.tcfg.total_steps:
            r.iterate()
            n = r.steps()
            if n >= r.next_eval or (r.tcfg.eval_every and n >= r.tcfg.total_steps):
                r.evaluate(on_eval)
            if n >= r.next_ckpt or r.wall() >= r.next_ckpt_wall:
                r.checkpoint()
    except KeyboardInterrupt:
        r.finish("interrupted")
        raise
    except SystemExit:
        # Ray Tune ends a trial (ASHA's stop, or its step budget reached) by sys.exit(0) in
        # tune.report: the run stopped as asked; complete if it got to total_steps
        done = r.steps() >= r.tcfg.total_steps and r.phase == "evaluate"
        r.finish("complete" if done else "stopped")
        raise
    except BaseException as e:
        reason = f"{type(e).__name__}: {e}"
        r.finish("failed", reason)
        if not is_user_error(e) and not r.run_error(e):
            raise  # a bug keeps its traceback (run.json says failed all the same)
        raise TrainingFailed(
            f"training {run} failed at {r.steps()} steps ({r.phase}): {reason}; "
            f"run.json says so; continue with marl-ems train --resume {run}"
        ) from e
    bundle = r.finish("complete")
    assert bundle is not None
    return bundle


class RunComplete(Exception):
    """``--resume`` of a run that is already complete: nothing to do, nothing changed."""

    def __init__(self, run: Path):
        super().__init__(f"{run} is complete (run.json status 'complete'); nothing to resume")
        self.run = run


def mark_interrupted_in_set_up(run: Path) -> None:
    """Ctrl-C (or SIGTERM) before the first iteration: a run.json set-up wrote says so
    instead of ``running`` (``--resume`` starts a new run over, a resumed one from its
    checkpoint)."""
    path = run / "run.json"
    with contextlib.suppress(OSError, ValueError):
        meta = json.loads(path.read_text())
        if meta.get("status") != "running":
            return
        meta.update(status="interrupted", steps=meta.get("steps", 0))
        meta["failure"] = {"reason": "interrupted during set-up", "phase": "set-up"}
        write_run_json(run, meta)


def set_total_steps(run: str | os.PathLike, total_steps: int) -> None:
    """``train --resume RUN --total-steps N``: the run's budget becomes N steps before it is
    resumed (a complete run too: it goes on from its last checkpoint, and its bundles are
    exported again at N), as SB3's ``reset_num_timesteps=False`` continues a model. run.json
    records it (``train_config.total_steps``, and the change in ``total_steps_changes``). N
    must exceed the steps the run has trained (its last checkpoint's); the PPO settings are
    not changed (their rates are constants, not schedules over the budget)."""
    run = Path(run)
    path = run / "run.json"
    if not path.exists():
        raise CheckpointError(f"{run} is not a training run (no run.json) to resume")
    meta = json.loads(path.read_text())
    old = int(meta["train_config"]["total_steps"])
    done = int(meta.get("steps") or 0)
    ckpts = [*(run / "checkpoints").glob("ckpt_*.pt"), *(run / "checkpoints").glob("iter_*")]
    for ckpt in ckpts:  # SB3's (ckpt_N.pt) and RLlib's (iter_N): the steps in the name
        with contextlib.suppress(ValueError):
            done = max(done, int(ckpt.stem.split("_")[1]))
    if total_steps == old:
        return  # a resume as asked, the budget unchanged
    if total_steps <= done:
        raise ValueError(f"{run} has trained {done:,} steps (of {old:,}): --total-steps "
                         f"{total_steps} does not extend it; give more than {done}")  # fmt: skip
    meta["train_config"]["total_steps"] = total_steps
    meta.setdefault("total_steps_changes", []).append(
        {"from": old, "to": total_steps, "at_steps": done, "status_before": meta.get("status"),
         "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": command_line()}
    )  # fmt: skip
    if meta.get("status") == "complete":
        meta["status"] = "extended"  # resumed, no longer complete at its new budget
    write_run_json(run, meta)


def non_finite_tensors(tensors: dict[str, Any]) -> list[str]:
    """Names of the tensors (torch or numpy; nested dicts, e.g. an optimizer state) and the
    floats (a reward normalization's running mean, variance, count, returns) holding a NaN or
    an infinity."""
    import torch

    bad: list[str] = []

    def walk(obj: Any, name: str) -> None:
        if isinstance(obj, torch.Tensor):
            if obj.is_floating_point() and not bool(torch.isfinite(obj).all()):
                bad.append(name)
        elif isinstance(obj, np.ndarray):
            if obj.dtype.kind == "f" and not np.isfinite(obj).all():
                bad.append(name)
        elif isinstance(obj, float):
            if not np.isfinite(obj):
                bad.append(name)
        elif isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, f"{name}.{k}" if name else str(k))
        elif isinstance(obj, list | tuple):
            for i, v in enumerate(obj):
                walk(v, f"{name}[{i}]")

    walk(tensors, "")
    return bad


def has_tensorboard() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True

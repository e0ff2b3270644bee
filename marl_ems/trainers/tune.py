"""``marl-ems tune``: a search over reward weights, PPO settings, episode design and training
budget on Ray Tune, as the paper searched its reward weights.

Every trial is a ``marl-ems train`` run (its own Ray worker process, which starts its own rollout
workers, one SUMO each) with an explicit seed; its held-out evaluations are reported to Tune,
so ASHA can stop the trials that fall behind. Steps:

1. ``set_up``: the search YAML (a typed, frozen :class:`SearchConfig`), the search folder and
   its ``search.json`` (resolved config, versions, git commit).
2. ``references``: idle, shockwave and the oracle on the same held-out settings and seeds
   (``references.csv``), the points a trial is compared with.
3. ``run_tuner``: Ray Tune (local by default, ``address`` for a cluster), resumable after
   Ctrl-C (``--resume``: finished trials are kept, unfinished ones restart from scratch, so
   each stays reproducible from its row).
4. ``write_trials``: ``trials.csv``, one tidy row per trial: its parameters (``param:KEY``), the
   best held-out evaluation (selection by the paper's criterion: EMS travel time kept within
   ``ems_tolerance`` of the shockwave controller's, then CAV travel time), and the
   ``marl-ems train`` command that reruns it bit for bit.

Search YAML (see train/tune/): ``space`` maps a key to one of ``{grid: [..]}``,
``{choice: [..]}``, ``{uniform: [lo, hi]}``, ``{loguniform: [lo, hi]}``, ``{randint: [lo, hi]}``
(Tune's samplers; grid values multiply, sampled ones are drawn ``num_samples`` times with the
search's seed). A key is a training-config key (``ppo.gamma``, ``seed``, ``total_steps``) or a
scenario key (``reward.nu1``, ``sim.horizon``), which becomes a scenario override.
Ray is imported only here, and only when a search runs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import shlex
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from marl_ems.config import ConfigError, _rng, dataclass_from_yaml, load_scenario
from marl_ems.resources import data_root
from marl_ems.results import atomic_write_text, read_rows, rows_to_csv
from marl_ems.trainers.config import TrainConfig, load_train_config
from marl_ems.versions import command_line, portable_path, provenance, recorded_command

REPO = data_root()
SAMPLERS = ("grid", "choice", "uniform", "loguniform", "randint")
REFERENCE_CONTROLLERS = ("idle", "shockwave", "oracle")


@dataclass(frozen=True)
class TrialSettings:
    total_steps: int = field(default=600_000, metadata=_rng(1, 10**10))  # per trial, at most
    eval_every: int = field(default=50_000, metadata=_rng(1, 10**10))  # Tune hears every eval
    workers: int = field(default=2, metadata=_rng(1, 256))  # rollout workers (= CPUs) a trial
    eval_workers: int = field(default=2, metadata=_rng(1, 64))


@dataclass(frozen=True)
class SchedulerSettings:
    type: Literal["none", "asha"] = "asha"
    grace_steps: int = field(default=150_000, metadata=_rng(1, 10**10))  # before a first stop
    reduction_factor: float = field(default=3.0, metadata=_rng(1.0, 100.0, lo_open=True))


@dataclass(frozen=True)
class SearchConfig:
    name: str = ""
    train_config: str = ""  # the base training YAML (relative to the repository or absolute)
    space: dict[str, Any] = field(default_factory=dict)
    num_samples: int = field(default=1, metadata=_rng(1, 100_000))
    search_seed: int = field(default=0, metadata=_rng(0, 2**31 - 1))
    max_concurrent: int = field(default=0, metadata=_rng(0, 1024))  # 0: what the CPUs hold
    ems_tolerance: float = field(default=0.01, metadata=_rng(0.0, 1.0))
    selection: Literal["paper", "penetration"] = "paper"  # training's selection, every trial
    # The held-out settings every trial is selected on; empty: the scenario's at the search's
    # start, written into search.json and every trial's command (so an edit of the scenario
    # file during a search, or after it, changes no trial).
    held_out: tuple[tuple[float, float], ...] = ()
    # Configurations tried first (Tune's points_to_evaluate), by name, e.g. the paper's
    # weights with the shipped PPO settings: each maps every space key to a value.
    points: dict[str, Any] = field(default_factory=dict)
    trial: TrialSettings = field(default_factory=TrialSettings)
    scheduler: SchedulerSettings = field(default_factory=SchedulerSettings)
    # marl-ems audit as a first stage: the space's reward weights and ppo.gamma (grid or
    # choice) are scored on the held-out settings before any training, and only the vectors
    # whose audited optimum meets the claim (EMS within ems_tolerance of shockwave, CAV at
    # least 9 % faster, throughput higher) are trained, as one joint key "audited".
    audit_prefilter: bool = False
    audit_seeds: int = field(default=3, metadata=_rng(1, 100))


# --- the search YAML ------------------------------------------------------------------------


def _resolve(path: str, base: Path) -> Path:
    p = Path(path)
    cands = [p] if p.is_absolute() else [Path.cwd() / p, base / p, REPO / p]
    for cand in cands:
        if cand.exists():
            return cand.resolve()
    raise ConfigError(f"train_config '{path}' not found (looked in {', '.join(map(str, cands))})")


def train_key(key: str) -> str:
    """The training-config form of a search key: scenario keys go under scenario_overrides."""
    top = key.split(".", 1)[0]
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    return key if top in train_fields else f"scenario_overrides.{key}"


def _check_space(space: dict[str, Any], source: str) -> None:
    for key, spec in space.items():
        if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in SAMPLERS:
            raise ConfigError(
                f"{source}: 'space.{key}' must be one mapping {{KIND: values}} with KIND one of "
                f"{', '.join(SAMPLERS)}"
            )
        kind, vals = next(iter(spec.items()))
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"{source}: 'space.{key}.{kind}' must be a non-empty list")
        if kind in ("uniform", "loguniform", "randint"):
            ok = len(vals) == 2 and all(isinstance(v, int | float) for v in vals)
            if not ok or vals[0] >= vals[1] or (kind == "loguniform" and vals[0] <= 0):
                raise ConfigError(f"{source}: 'space.{key}.{kind}' must be [low, high], low < high")


def load_search(path: str | os.PathLike, overrides: dict[str, Any] | None = None) -> SearchConfig:
    """The search YAML with overrides; every space key and value is checked by building the
    training config it gives (unknown keys and bad values named with the file)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"search config {path} not found")
    cfg = dataclass_from_yaml(SearchConfig, path, overrides)
    source = str(path)
    if not cfg.name or not cfg.train_config:
        raise ConfigError(f"{source}: 'name' and 'train_config' are required")
    if not cfg.space:
        raise ConfigError(f"{source}: 'space' is empty: nothing to search")
    _check_space(cfg.space, source)
    base = _resolve(cfg.train_config, path.parent)
    cfg = dataclasses.replace(cfg, train_config=str(base))
    if not cfg.held_out:
        tcfg = trial_train_config(cfg, {}, 0)
        scfg = load_scenario(tcfg.scenario, tcfg.scenario_overrides or None)
        cfg = dataclasses.replace(cfg, held_out=tuple(tuple(p) for p in scfg.evaluation.held_out))
    for name, point in cfg.points.items():
        if not isinstance(point, dict) or set(point) != set(cfg.space):
            raise ConfigError(f"{source}: 'points.{name}' must set exactly the space's keys "
                              f"{sorted(cfg.space)}")  # fmt: skip
        trial_train_config(cfg, point, seed=0)
    for key, spec in cfg.space.items():  # every value the space can take must load
        kind, vals = next(iter(spec.items()))
        for v in vals if kind in ("grid", "choice") else [vals[0], vals[1]]:
            try:
                trial_train_config(cfg, {key: v}, seed=0)
            except ConfigError as e:
                raise ConfigError(f"{source}: 'space.{key}' value {v!r}: {e}") from None
    return cfg


def search_from_dict(d: dict[str, Any], shipped_config: bool = False) -> SearchConfig:
    """The resolved search config back from search.json (or a trial's setup). With
    ``shipped_config`` (reproduce and --rerank of a shipped search, which ran elsewhere: its
    search.json holds the absolute path there), a recorded train_config path that is not on
    this machine is taken from the shipped configs by its file name, where one is there; a
    search's own resume, collect and trials use the path it recorded."""
    train_config = str(d.get("train_config", ""))
    shipped = REPO / "train" / "configs" / Path(train_config).name
    if shipped_config and train_config and not Path(train_config).exists() and shipped.exists():
        train_config = str(shipped)
    return SearchConfig(**{
        **d, "trial": TrialSettings(**d["trial"]), "scheduler": SchedulerSettings(**d["scheduler"]),
        "held_out": tuple(tuple(p) for p in d["held_out"]), "points": d.get("points", {}),
        "train_config": train_config,
    })  # fmt: skip


def trial_overrides(cfg: SearchConfig, params: dict[str, Any], seed: int) -> dict[str, Any]:
    """Training-config overrides of one trial (what its ``marl-ems train --set`` carries)."""
    t = cfg.trial
    over: dict[str, Any] = {
        "total_steps": t.total_steps,
        "eval_every": t.eval_every,
        "workers": t.workers,
        "eval_workers": t.eval_workers,
        "selection_ems_tolerance": cfg.ems_tolerance,
        "selection": cfg.selection,
        "seed": seed,
    }
    if cfg.held_out:
        over["scenario_overrides.evaluation.held_out"] = [list(p) for p in cfg.held_out]
    for k, v in params.items():  # the audited joint key carries several weights
        over.update(
            {train_key(kk): vv for kk, vv in v.items()} if k == AUDITED else {train_key(k): v}
        )
    return over


def trial_train_config(cfg: SearchConfig, params: dict[str, Any], seed: int) -> TrainConfig:
    return load_train_config(cfg.train_config, trial_overrides(cfg, params, seed))


TRIAL_ENV = "OMP_NUM_THREADS=1"  # what a Ray worker runs with, written before the command


def trial_command(cfg: SearchConfig, params: dict[str, Any], seed: int, out: str) -> str:
    """The ``marl-ems train`` command, run from the root of a checkout, that reruns a trial
    bit for bit (same weights) into ``out``: the training config as a path in the source
    tree (train/configs/x.yaml, whichever copy of the tree the search ran in; absolute only
    for a config outside any), the trial's every setting a ``--set``, and the one BLAS thread
    Ray gives its workers (``OMP_NUM_THREADS=1``: with the machine's default thread count
    the weights differ in their last bits)."""
    over = trial_overrides(cfg, params, seed)
    sets = " ".join(f"--set {shlex.quote(f'{k}={json.dumps(v)}')}" for k, v in over.items())
    cfg_path = portable_path(cfg.train_config)
    return (f"{TRIAL_ENV} marl-ems train --config {shlex.quote(cfg_path)} {sets} "
            f"--out {shlex.quote(out)}")  # fmt: skip


def rerun_command(cfg: SearchConfig, params: dict[str, Any], trial_id: str) -> str:
    """A trial's command as every record of it has it (trials.csv, its run.json, its
    bundles' policy.json and model cards): into runs/rerun/SEARCH/TRIAL."""
    return trial_command(cfg, params, _trial_seed(params), f"runs/rerun/{cfg.name}/{trial_id}")


def _trial_seed(params: dict[str, Any]) -> int:
    return int(params.get("seed", 0))


# --- the trial (runs in a Ray worker process) ------------------------------------------------


def trial_dir(out: Path, trial_id: str) -> Path:
    return out / "trials" / trial_id


def _tune_metrics(row: dict[str, Any]) -> dict[str, Any]:
    keys = ("T_ev", "T_cav", "q", "human_tt", "collisions", "ems_failed")
    m = {k: float(row[f"rl_{k}"]) for k in keys}
    m.update(steps=int(row["steps"]), score=float(row["score"]), wall_s=float(row["wall_s"]),
             best_score=float(row["best_score"]), beats_shockwave=bool(row["beats_shockwave"]))  # fmt: skip
    return m


def run_trial(config: dict[str, Any], setup: dict[str, Any]) -> None:
    """One trial: a ``marl-ems train`` run in ``trials/<trial id>``, its evaluations reported."""
    from ray import tune

    from marl_ems.trainers.sb3 import train

    cfg = search_from_dict(setup["search"])
    trial_id = tune.get_context().get_trial_id()
    run = trial_dir(Path(setup["out"]), trial_id)
    if run.exists():  # an unfinished trial of an interrupted search restarts from scratch
        shutil.rmtree(run)
    tcfg = trial_train_config(cfg, config, _trial_seed(config))
    last: list[dict[str, Any]] = []

    def report(row: dict[str, Any]) -> None:
        # The evaluation at the end of the budget is reported after train() has returned: Tune
        # ends a trial that reached its budget at that report (sys.exit in tune.report) and may
        # tear the process down while train() is still exporting policy/ and closing workers.
        if int(row["steps"]) >= tcfg.total_steps:
            last.append(row)
        else:
            tune.report(_tune_metrics(row))

    # run.json, the bundles and their cards record the marl-ems command that reruns the
    # trial, not this process's (Ray's default_worker.py with its node's address)
    with recorded_command(rerun_command(cfg, config, trial_id)):
        train(tcfg, run, progress=False, on_eval=report)
    if last:
        tune.report(_tune_metrics(last[-1]))


# --- the search ------------------------------------------------------------------------------


def _space(cfg: SearchConfig) -> dict[str, Any]:
    from ray import tune

    make = {
        "grid": tune.grid_search,
        "choice": tune.choice,
        "uniform": lambda v: tune.uniform(*v),
        "loguniform": lambda v: tune.loguniform(*v),
        "randint": lambda v: tune.randint(v[0], v[1] + 1),  # inclusive, as the YAML reads
    }
    return {k: make[kind](vals) for k, spec in cfg.space.items() for kind, vals in spec.items()}


def set_up(config: str | os.PathLike | None, out: str | os.PathLike | None, resume: bool,
           overrides: dict[str, Any] | None) -> tuple[SearchConfig, Path]:  # fmt: skip
    """The resolved search config and folder. A new search writes search.json; a resumed one
    takes its config from there (the YAML may have changed since), adding a ``resumes`` entry."""
    if resume:
        if out is None:
            raise ConfigError("--resume needs --out DIR, the folder of the search to continue")
        out_dir = Path(out).resolve()
        meta_path = out_dir / "search.json"
        if not meta_path.exists():
            raise ConfigError(f"{out_dir} holds no search (search.json) to resume")
        if overrides:
            raise ConfigError("a resumed search keeps the config of its search.json: drop --set")
        if config is not None:
            raise ConfigError("a resumed search keeps the config of its search.json: drop "
                              f"--config {config}")  # fmt: skip
        try:
            meta = json.loads(meta_path.read_text())
            cfg = search_from_dict(meta["search"])
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"{meta_path} is not a readable search record ({e})") from None
        meta.setdefault("resumes", []).append({"command": command_line(), **provenance()})
    else:
        if config is None:
            raise ConfigError("--config SEARCH.yaml is required (or --resume --out DIR)")
        cfg = load_search(config, overrides)
        out_dir = (Path(out) if out else Path("runs") / "tune" / cfg.name).resolve()
        if (out_dir / "search.json").exists():
            raise ConfigError(f"{out_dir} already holds a search: pass --resume or another --out")
        if cfg.audit_prefilter:
            cfg, meta_audit = audit_prefilter(cfg, out_dir)
        meta = {"command": command_line(), "search": asdict(cfg), **provenance()}
        if cfg.audit_prefilter:
            meta["audit"] = meta_audit
    meta["status"] = "running"  # until finish() says complete or interrupted
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "search.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return cfg, out_dir


AUDITED = "audited"  # the joint space key of the weight vectors an audit kept


def audit_prefilter(cfg: SearchConfig, out: Path) -> tuple[SearchConfig, dict[str, Any]]:
    """The search with its reward-weight keys (and ppo.gamma) replaced by one joint key whose
    values are the weight vectors the audit keeps; what was kept and dropped, for search.json.
    The audit's episodes go to ``out/audit`` (marl_ems.audit)."""
    from itertools import product

    from marl_ems.audit import CLAIM_CAV_GAIN, audit, meets, point, table
    from marl_ems.audit import returns as audit_returns
    from marl_ems.rewards import reward_weights

    base = trial_train_config(cfg, {}, 0)
    scfg = load_scenario(base.scenario, base.scenario_overrides or None)
    weight_keys = [k for k in cfg.space if k.startswith("reward.") or k == "ppo.gamma"]
    if "reward.kind" in weight_keys:
        raise ConfigError("audit_prefilter: the space may not search reward.kind")
    if not weight_keys:
        raise ConfigError("audit_prefilter: the space has no reward.* or ppo.gamma key to audit")
    for k in weight_keys:
        if next(iter(cfg.space[k])) not in ("grid", "choice"):
            raise ConfigError(f"audit_prefilter: 'space.{k}' must be a grid or a choice")
    values = {k: next(iter(cfg.space[k].values())) for k in weight_keys}
    gammas = sorted({float(g) for g in values.get("ppo.gamma", [base.ppo.gamma])})
    held = ";".join(f"{x:g},{d:g}" for x, d in cfg.held_out)
    res = audit(cfg.train_config, settings=held, seeds=cfg.audit_seeds, gammas=gammas,
                out=out / "audit", workers=cfg.trial.workers, progress=False,
                tolerance=cfg.ems_tolerance, overrides=trial_overrides(cfg, {}, 0))  # fmt: skip
    tab = table(res.rows, scfg.sim.horizon * scfg.sim.step_length)
    kept, dropped = [], []
    for combo in product(*values.values()):
        vec = dict(zip(weight_keys, combo, strict=True))
        nu = dataclasses.replace(scfg.reward, **{k.split(".", 1)[1]: v for k, v in vec.items()
                                                 if k.startswith("reward.")})  # fmt: skip
        gamma = float(vec.get("ppo.gamma", base.ppo.gamma))
        p = point(tab, audit_returns(tab, nu.kind, reward_weights(nu), gamma).argmax(axis=1))
        (kept if meets(p, cfg.ems_tolerance, CLAIM_CAV_GAIN) else dropped).append({**vec, **p})
    if not kept:
        raise ConfigError(f"audit_prefilter: no weight vector of the space puts the audited "
                          f"optimum where the claim is ({len(dropped)} tried; {out / 'audit'})")  # fmt: skip
    kind = "grid" if any(next(iter(cfg.space[k])) == "grid" for k in weight_keys) else "choice"
    space = {k: v for k, v in cfg.space.items() if k not in weight_keys}
    space[AUDITED] = {kind: [{k: r[k] for k in weight_keys} for r in kept]}
    points = {n: {**{k: v for k, v in pt.items() if k not in weight_keys},
                  AUDITED: {k: pt[k] for k in weight_keys}} for n, pt in cfg.points.items()}  # fmt: skip
    return dataclasses.replace(cfg, space=space, points=points), {
        "folder": str(out / "audit"),
        "kept": kept,
        "dropped": len(dropped),
    }


def references(cfg: SearchConfig, out: Path) -> Path:
    """idle, shockwave and the oracle on the trials' held-out settings and evaluation seeds."""
    from marl_ems.evaluate import evaluate
    from marl_ems.trainers.selection import held_out_means

    tcfg = trial_train_config(cfg, {}, 0)
    scfg = load_scenario(tcfg.scenario, tcfg.scenario_overrides or None)
    controllers = (
        [*REFERENCE_CONTROLLERS]
        if scfg.agents.placement != "penetration"
        else ["idle", "shockwave", "platoon_split"]
    )
    csv_path = evaluate(scfg, controllers, grid="held_out", seeds=tcfg.eval_seeds,
                        workers=cfg.trial.eval_workers, out=out / "references", progress=False)  # fmt: skip
    rows = [{"controller": c, **held_out_means(csv_path, c)} for c in controllers]
    path = out / "references.csv"
    atomic_write_text(path, _csv(rows))
    return path


def run_tuner(cfg: SearchConfig, out: Path, address: str | None, resume: bool,
              signals: list[int] | None = None):  # fmt: skip
    """Tune's results; a Ctrl-C or SIGTERM during the search stops it gracefully and is
    appended to ``signals`` (see _graceful_stop)."""
    import ray
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler
    from ray.tune.search.basic_variant import BasicVariantGenerator

    if not ray.is_initialized():
        from marl_ems.evaluate_ray import init_ray

        # Ray's processes block SIGTERM (and SIGINT): a signal to the process group is this
        # driver's, which stops the search gracefully (_graceful_stop)
        init_ray(address=address, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)  # fmt: skip
    setup = {"search": asdict(cfg), "out": str(out)}
    trainable = tune.with_resources(
        tune.with_parameters(run_trial, setup=setup), {"cpu": cfg.trial.workers}
    )
    signals = [] if signals is None else signals
    exp = out / "tune"
    if resume and tune.Tuner.can_restore(str(exp / cfg.name)):
        tuner = tune.Tuner.restore(str(exp / cfg.name), trainable, resume_unfinished=True,
                                   resume_errored=False, restart_errored=True)  # fmt: skip
    else:
        if cfg.scheduler.type == "asha":
            scheduler = ASHAScheduler(time_attr="steps", max_t=cfg.trial.total_steps,
                                      grace_period=cfg.scheduler.grace_steps,
                                      reduction_factor=cfg.scheduler.reduction_factor)  # fmt: skip
        else:
            scheduler = FIFOScheduler()
        tuner = tune.Tuner(
            trainable,
            param_space=_space(cfg),
            tune_config=tune.TuneConfig(
                metric="best_score",
                mode="min",
                num_samples=cfg.num_samples,
                scheduler=scheduler,
                search_alg=BasicVariantGenerator(
                    random_state=cfg.search_seed,
                    max_concurrent=cfg.max_concurrent,
                    points_to_evaluate=[dict(p) for p in cfg.points.values()] or None,
                ),
            ),  # fmt: skip
            # Tune's own status tables off: the console carries the project's trial lines
            run_config=tune.RunConfig(
                name=cfg.name, storage_path=str(exp), verbose=0, callbacks=[_trial_lines(out)]
            ),  # fmt: skip
        )
    with _graceful_stop(signals):
        return tuner.fit()


def trial_line(trial_id: str, event: str, params: dict[str, Any],
               result: dict[str, Any] | None = None) -> str:  # fmt: skip
    """The console's line for a trial's start, end or failure."""
    line = f"trial {trial_id} {event}"
    if params:
        line += ": " + ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                                 for k, v in sorted(params.items()))  # fmt: skip
    if result and "steps" in result:
        beats = "yes" if result.get("beats_shockwave") else "no"
        line += (f"; {int(result['steps']):,} steps, best score {result['best_score']:.2f} "
                 f"(T_ev {result['T_ev']:.1f} s, T_cav {result['T_cav']:.1f} s, beats "
                 f"shockwave: {beats})")  # fmt: skip
    return line


def _trial_lines(out: Path):
    """A Tune callback that prints one line per trial started, ended or failed (Tune's status
    tables are off: verbose=0). It is a progress reporter of Tune's output engine because Tune
    prints its experiment banner (a configuration table, the results folder, a TensorBoard
    command into Ray's temp folder) through the first such reporter whatever the verbosity:
    here that is this one, which prints none of it (Ray 2.61, ray.tune.experimental.output)."""
    from ray.tune.experimental.output import AirVerbosity, ProgressReporter

    class TrialLines(ProgressReporter):
        # the thresholds Tune's own reporters set: at SILENT, its per-result lines are skipped
        _heartbeat_threshold = AirVerbosity.DEFAULT
        _intermediate_result_verbosity = AirVerbosity.VERBOSE
        _start_end_verbosity = AirVerbosity.DEFAULT

        def __init__(self):
            super().__init__(AirVerbosity.SILENT)

        def experiment_started(self, *args, **kwargs):  # noqa: ANN002, ANN003
            pass

        def print_heartbeat(self, *args, **kwargs):  # noqa: ANN002, ANN003
            pass  # the status table every 30 s

        def on_trial_start(self, iteration, trials, trial, **info):  # noqa: ANN001
            print(trial_line(trial.trial_id, "started", trial.config), flush=True)

        def on_trial_complete(self, iteration, trials, trial, **info):  # noqa: ANN001
            print(trial_line(trial.trial_id, "ended", trial.config, trial.last_result),
                  flush=True)  # fmt: skip

        def on_trial_error(self, iteration, trials, trial, **info):  # noqa: ANN001
            where = trial_dir(out, trial.trial_id)
            print(trial_line(trial.trial_id, f"failed (its run folder: {where})", trial.config),
                  flush=True)  # fmt: skip

    return TrialLines()


class SearchInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM during a search, after trials.csv and search.json (status
    ``interrupted``) were written; ``signum`` is the signal (the exit status is 128 + it)."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum


# Tune's own lines on a stop it was asked for: its advice (Tuner.restore) is not this
# toolkit's (marl-ems tune --resume), which SearchInterrupted's one line gives.
_TUNE_STOP_LINES = ("Stop signal received", "Experiment has been interrupted",
                    "Trials did not complete", "Training has been interrupted")  # fmt: skip


@contextlib.contextmanager
def _graceful_stop(signals: list[int]):
    """Ctrl-C (SIGINT) and SIGTERM (timeout, Slurm, docker stop) during ``tuner.fit()`` both
    take Tune's graceful stop (its experiment state saved, the running trials stopped, fit
    returning what it has), recorded in ``signals``; a second signal stops at once
    (KeyboardInterrupt). Tune's stop is its SIGUSR1 handler, which fit installs."""
    import logging
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may set handlers
        return

    def stop(signum, frame):
        first = not signals
        signals.append(signum)
        tune_stop = signal.getsignal(signal.SIGUSR1)
        if not first or not callable(tune_stop):  # again, or before fit has its handler
            raise KeyboardInterrupt
        tune_stop(signal.SIGUSR1, frame)

    class Quiet(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return not (signals and str(record.msg).startswith(_TUNE_STOP_LINES))

    quiet = Quiet()
    log = logging.getLogger("ray.tune.tune")
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    env = os.environ.get("TUNE_DISABLE_SIGINT_HANDLER")
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"  # ours above, which calls Tune's stop
    log.addFilter(quiet)
    try:
        yield
    finally:
        log.removeFilter(quiet)
        if env is None:
            os.environ.pop("TUNE_DISABLE_SIGINT_HANDLER", None)
        else:
            os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = env
        for s, h in old.items():
            signal.signal(s, h)


def _csv(rows: list[dict[str, Any]]) -> str:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    return rows_to_csv(rows, cols)


def _best_eval(run: Path) -> dict[str, Any]:
    """The trial's best held-out evaluation (lowest score; the first of equals), from evals.csv."""
    path = run / "evals.csv"
    if not path.exists():
        return {}
    rows = read_rows(path)
    if not rows:
        return {}
    return min(rows, key=lambda r: (float(r["score"]), int(r["steps"])))


def _settled_meta(run: Path, wait_s: float = 120.0) -> dict[str, Any]:
    """The trial's run.json once its run has finished writing it: Tune counts a trial done when
    its last report returns, while train() may still be exporting and closing its workers."""
    import time

    deadline = time.monotonic() + wait_s
    while True:
        meta = json.loads((run / "run.json").read_text()) if (run / "run.json").exists() else {}
        if meta.get("status") != "running" or time.monotonic() > deadline:
            return meta
        time.sleep(0.2)


def trial_row(cfg: SearchConfig, trial_id: str, status: str, params: dict[str, Any],
              out: Path) -> dict[str, Any]:  # fmt: skip
    """One trials.csv row: identity, parameters, the best held-out evaluation, the command."""
    run = trial_dir(out, trial_id)
    # an interrupted trial's process is gone: its run.json is what it left
    meta = _settled_meta(run, wait_s=0.0 if status == INTERRUPTED else 120.0)
    best = _best_eval(run)
    evals = read_rows(run / "evals.csv") if (run / "evals.csv").exists() else []
    row: dict[str, Any] = {"trial": trial_id, "status": status, "seed": _trial_seed(params)}
    row.update({f"param:{k}": params[k] for k in sorted(params)})
    row.update(
        steps=int(evals[-1]["steps"]) if evals else 0,
        wall_s=float(evals[-1]["wall_s"]) if evals else math.nan,
        best_steps=int(best["steps"]) if best else 0,
        T_ev=float(best.get("rl_T_ev", math.nan)),
        T_cav=float(best.get("rl_T_cav", math.nan)),
        q=float(best.get("rl_q", math.nan)),
        human_tt=float(best.get("rl_human_tt", math.nan)),
        collisions=int(float(best.get("rl_collisions", 0) or 0)),
        ems_failed=int(float(best.get("rl_ems_failed", 0) or 0)),
        # an interrupted trial is not ranked: its evaluations so far are no result
        score=math.nan if status == INTERRUPTED else float(best.get("score", math.nan)),
        beats_shockwave=status != INTERRUPTED and bool(best.get("beats_shockwave", False)),
        shockwave_T_ev=float(best.get("shockwave_T_ev", math.nan)),
        shockwave_T_cav=float(best.get("shockwave_T_cav", math.nan)),
        shockwave_human_tt=float(best.get("shockwave_human_tt", math.nan)),
        run_status=meta.get("status", "missing"),
        run=os.path.relpath(run, out),
        command=rerun_command(cfg, params, trial_id),
    )
    return row


def _trial_id(result) -> str:
    """Tune's trial id of a result (from its metrics, or its folder name when it never
    reported: ``run_trial_<id>_<index>_<params>``)."""
    if result.metrics and result.metrics.get("trial_id"):
        return str(result.metrics["trial_id"])
    m = re.search(r"run_trial_([0-9a-f]+_\d{5})", Path(result.path).name)
    return m.group(1) if m else Path(result.path).name


def _tune_statuses(results) -> list[str | None]:
    """Tune's own status of each result's trial (TERMINATED, ERROR; RUNNING, PAUSED or
    PENDING for a trial a stopped search left unfinished), None where it is not known."""
    try:
        trials = results._experiment_analysis.trials
        if len(trials) == len(results):
            return [str(t.status) for t in trials]
    except AttributeError:
        pass
    return [None] * len(results)


INTERRUPTED = "INTERRUPTED"  # a trial a stopped search (Ctrl-C, SIGTERM) left unfinished


def write_trials(cfg: SearchConfig, out: Path, results, interrupted: bool = False) -> Path:
    """trials.csv: one row per trial that ran, best first. A trial a stopped search left
    unfinished (Tune has it running, paused or pending; or ``interrupted``, this invocation
    was stopped, and it neither reached its budget nor was ended by the scheduler before) is
    ``INTERRUPTED``: no score, ranked after every other (``--resume`` runs it again)."""
    rows = []
    for r, tune_status in zip(results, _tune_statuses(results), strict=True):
        tid = _trial_id(r)
        reached = bool(r.metrics) and r.metrics.get("steps", 0) >= cfg.trial.total_steps
        unfinished = tune_status not in (None, "TERMINATED", "ERROR") or (
            interrupted and tune_status is None
        )
        if r.config is None or (unfinished and not r.error and not trial_dir(out, tid).exists()):
            continue  # a trial a stopped search never started: nothing to record
        if r.error:
            status = "ERROR"
        elif reached:
            status = "TERMINATED"
        elif unfinished:
            status = INTERRUPTED
        else:
            status = "EARLY_STOPPED"
        rows.append(trial_row(cfg, tid, status, dict(r.config), out))
    rows.sort(key=lambda r: (r["status"] == INTERRUPTED, math.isnan(r["score"]), r["score"],
                             r["trial"]))  # fmt: skip
    path = out / "trials.csv"
    atomic_write_text(path, _csv(rows))
    return path


def collect(out: str | os.PathLike) -> Path:
    """trials.csv of a search from its saved Tune experiment, running no trial (after a search
    was stopped, or crashed before writing it); references.csv too if it is missing."""
    from ray import tune

    out = Path(out).resolve()
    meta_path = out / "search.json"
    if not meta_path.exists():
        raise ConfigError(f"{out} holds no search (search.json)")
    cfg = search_from_dict(json.loads(meta_path.read_text())["search"])
    exp = out / "tune" / cfg.name
    if not tune.Tuner.can_restore(str(exp)):
        raise ConfigError(f"{exp} holds no Tune experiment to collect")
    if not (out / "references.csv").exists():  # e.g. removed to redo it with today's oracle
        references(cfg, out)
    return write_trials(cfg, out, _saved_results(cfg, out))


def _saved_results(cfg: SearchConfig, out: Path):
    """The results of the search's saved Tune experiment, with the statuses it saved last:
    a trial a stopped search left running reads PENDING (it reruns on --resume)."""
    from ray import tune

    setup = {"search": asdict(cfg), "out": str(out)}
    tuner = tune.Tuner.restore(str(out / "tune" / cfg.name),
                               tune.with_parameters(run_trial, setup=setup))  # fmt: skip
    return tuner.get_results()


def rerank(out: str | os.PathLike, workers: int = 2) -> Path:
    """Every trial's selected policy (``best/``) evaluated again on the held-out settings the
    scenario file names now (e.g. after they were made representative), against the same
    references, scored by the search's own selection: ``reranked.csv``, best first. The search
    and its trials are not changed; a rerun reuses the evaluated rows."""
    from marl_ems.evaluate import evaluate
    from marl_ems.trainers.selection import held_out_means, selection_beats, selection_score

    out = Path(out).resolve()
    meta = json.loads((out / "search.json").read_text())
    cfg = search_from_dict(meta["search"], shipped_config=True)
    base = trial_train_config(cfg, {}, 0)
    held = load_scenario(base.scenario).evaluation.held_out  # the file's, not the pinned ones
    cfg_now = dataclasses.replace(cfg, held_out=tuple(tuple(p) for p in held))
    from marl_ems.analysis.pareto import read_trials

    rows = []
    for t in read_trials(out / "trials.csv"):
        bundle = out / t["run"] / "best"
        if not (bundle / "SHA256SUMS").exists():
            continue
        params = {k[len("param:") :]: v for k, v in t.items() if k.startswith("param:")}
        tcfg = trial_train_config(cfg_now, params, int(float(t["seed"])))
        scfg = load_scenario(tcfg.scenario, tcfg.scenario_overrides or None)
        refs_names = ["shockwave"] + (["idle"] if tcfg.selection == "penetration" else [])
        rl = f"rl:{bundle}"
        path = evaluate(scfg, [rl, *refs_names], grid="held_out", seeds=tcfg.eval_seeds,
                        workers=workers, out=out / "rerank" / t["trial"], progress=False)  # fmt: skip
        means = held_out_means(path, rl)
        refs = {c: held_out_means(path, c) for c in refs_names}
        rows.append({"trial": t["trial"], "status": t["status"], "seed": t["seed"],
                     **{k: v for k, v in t.items() if k.startswith("param:")},
                     **means, "score": selection_score(tcfg, means, refs),
                     "beats_shockwave": selection_beats(tcfg, means, refs),
                     "first_score": t["score"], "run": t["run"],
                     **{f"{c}_{k}": v for c in refs for k, v in refs[c].items()}})  # fmt: skip
    rows.sort(key=lambda r: (math.isnan(r["score"]), r["score"], r["trial"]))
    path = out / "reranked.csv"
    atomic_write_text(path, _csv(rows))
    meta["reranked_on"] = [list(p) for p in held]
    atomic_write_text(out / "search.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return path


def run_search(config: str | os.PathLike, out: str | os.PathLike | None = None,
               address: str | None = None, resume: bool = False,
               overrides: dict[str, Any] | None = None) -> Path:  # fmt: skip
    """Run (or resume) a search; returns the path of its trials.csv."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError("marl-ems tune needs Ray: pip install -e '.[ray]'") from None
    import time

    import ray

    t0 = time.perf_counter()
    cfg, out_dir = set_up(config, out, resume, overrides)
    signals: list[int] = []  # a Ctrl-C or SIGTERM that stopped the search gracefully
    resume_with = f"marl-ems tune --out {shlex.quote(str(out_dir))} --resume"
    try:
        if not (out_dir / "references.csv").exists():
            references(cfg, out_dir)
        ours = not ray.is_initialized()  # a Ray this search starts, it stops
        try:
            results = run_tuner(cfg, out_dir, address, resume, signals)
            if signals:  # Tune's statuses as its last saved state has them (trials still
                results = _saved_results(cfg, out_dir)  # running then), not after it stopped them
            path = write_trials(cfg, out_dir, results, interrupted=bool(signals))
        finally:
            if ours and ray.is_initialized():
                ray.shutdown()
    except KeyboardInterrupt as e:  # before the trials (references) or a second signal
        finish(out_dir, time.perf_counter() - t0, "interrupted")
        raise SearchInterrupted(
            f"search {out_dir} stopped before its trials.csv was written; search.json says "
            f"interrupted; resume with {resume_with}", (signals or [None])[0] or getattr(
                e, "signum", None)) from None  # fmt: skip
    if not signals:
        finish(out_dir, time.perf_counter() - t0, "complete")
        return path
    finish(out_dir, time.perf_counter() - t0, "interrupted")
    from marl_ems.analysis.pareto import read_trials

    trials = read_trials(path)
    cut = sum(t["status"] == INTERRUPTED for t in trials)
    raise SearchInterrupted(
        f"search {out_dir} stopped: {len(trials)} trials in {path} ({cut} {INTERRUPTED}, not "
        f"ranked); search.json says interrupted; resume with {resume_with}",
        signals[0],
    )


def finish(out: Path, wall_s: float, status: str = "complete") -> None:
    """search.json gains the wall time of this invocation (``wall_s``, summed over resumes in
    ``wall_s_total``), its ``status`` (complete, or interrupted by Ctrl-C or SIGTERM) and the
    trial count; the summary of a complete search is printed."""
    from marl_ems.analysis.pareto import read_trials

    meta = json.loads((out / "search.json").read_text())
    meta.setdefault("invocations_wall_s", []).append(round(wall_s, 1))
    meta["wall_s_total"] = round(sum(meta["invocations_wall_s"]), 1)
    meta["status"] = status
    trials = read_trials(out / "trials.csv") if (out / "trials.csv").exists() else []
    meta["trials"] = len(trials)
    meta["trial_steps_total"] = sum(t["steps"] for t in trials)
    atomic_write_text(out / "search.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")
    if status != "complete":
        return
    print(f"{len(trials)} trials, {meta['trial_steps_total']:,} training steps, "
          f"{meta['wall_s_total'] / 60:.1f} min wall time (this machine: {os.cpu_count()} CPUs)")  # fmt: skip

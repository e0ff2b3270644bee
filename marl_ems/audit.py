"""``marl-ems audit``: where a reward's optimum lies, before any training.

PPO finds the optimum of the reward it is given. Every reward kind here is linear in its
weights for a given trajectory (``marl_ems.rewards.COMPONENTS``), so one set of episodes of a
family of policies that a CAV can carry out on the paper's observation, ``hold:T`` (brake
for the EMS vehicle at most T s) next to ``idle`` and ``shockwave`` (plus any ``rl:`` / ``py:``
controller), records each episode's metrics and its discounted reward components once. Any
weight vector is then scored without training:

- per setting, the reward's first choice (the controller of highest mean return) and the
  selection criterion's (EMS time within ``tolerance`` of shockwave's, then the least CAV
  time), and how many settings they agree on;
- where the reward's per-setting optimum lands against shockwave (EMS, CAV, throughput over
  the settings), next to the criterion's envelope, the best a per-setting choice reaches;
- ``search_weights``: a grid of weights and gammas, and which of them put the optimum where
  the claim is (EMS within tolerance, CAV at least ``cav_gain`` better).

The steps: ``audit_tasks`` (settings x controllers x seeds), ``run_audit`` (episodes in a pool
of processes, one SUMO each; rows written atomically, resumed like ``evaluate``),
``summarize`` and ``search_weights`` (pure functions of the rows), ``audit_figure``.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import partial
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.config import RewardConfig, ScenarioConfig, load_scenario
from marl_ems.rewards import (
    COMPONENTS,
    STOOD_SPEED,
    fork_components,
    paper_components,
    reward_weights,
)
from marl_ems.sim import Snapshot
from marl_ems.start_state import EMS_ID

HOLD_TS = (4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 17.0, 20.0, 30.0)  # s, the family
BASE_CONTROLLERS = ("idle", "shockwave")
KEY = ("controller", "x_a_req", "d_req", "seed")
METRICS = ("T_ev", "T_cav", "q", "human_tt", "collisions")
CRITERIA = ("paper", "penetration")
REFERENCE = "shockwave"
CLAIM_TOLERANCE = 0.01  # the claim: EMS mean within 1 % of shockwave's
CLAIM_CAV_GAIN = 0.09  # and the CAV mean at least 9 % lower


class AuditError(ValueError):
    """An audit that cannot run or be resumed as asked; the message says why."""


def component_column(kind: str, name: str, gamma: float) -> str:
    """The CSV column of one discounted reward component: ``travel_time.ems_s@0.999``."""
    return f"{kind}.{name}@{gamma:g}"


# --- components of one episode (pure) -----------------------------------------------------


def step_components(
    snapshots: Sequence[Snapshot], vid: str, nu: RewardConfig, v_free: float, exit_x: float,
    dt: float,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Per kind, the (steps, components) array of the rewards of CAV ``vid`` in an episode
    whose snapshots (reset's first) were recorded with ``record_corridor``: the env's reward
    at step k is ``reward_weights(nu, kind) @ out[kind][k - 1]``."""
    first = snapshots[0].vehicles
    stood = {v for v, st in first.items() if st.speed < STOOD_SPEED}
    ev_lane0 = first[EMS_ID].lane if EMS_ID in first else 0
    passed: set[str] = set()
    out: dict[str, list[tuple[float, ...]]] = {k: [] for k in COMPONENTS}
    for snap in snapshots[1:]:
        vehicles = snap.vehicles
        # travel time: in the corridor at the step's start (not passed by the last snapshot)
        ems_in, cav_in = EMS_ID not in passed, vid not in passed
        humans = sum(1 for v, x, _, _ in snap.corridor if x > exit_x and v not in (EMS_ID, vid))
        for v in (EMS_ID, vid):
            st = vehicles.get(v)
            if st is None or st.x <= exit_x:
                passed.add(v)
        out["travel_time"].append((dt * ems_in, dt * cav_in, dt * humans))
        out["paper"].append(paper_components(snap, vid, nu, v_free))
        for v, st in vehicles.items():
            if st.speed < STOOD_SPEED:
                stood.add(v)
        me, ems = vehicles.get(vid), vehicles.get(EMS_ID)
        out["fork"].append(
            fork_components(
                None if me is None else me.speed,
                me.x if me else 0.0,
                None if ems is None else ems.speed,
                ems.x if ems else 0.0,
                ems.lane if ems else 0,
                ev_lane0,
                EMS_ID in stood and vid in stood,
                v_free,
            )  # fmt: skip
        )
    return {k: np.array(v, dtype=float).reshape(-1, len(COMPONENTS[k])) for k, v in out.items()}


def discounted(components: np.ndarray, gamma: float) -> np.ndarray:
    """sum_k gamma^k components[k] (k from 0: the first step's reward is undiscounted)."""
    return (gamma ** np.arange(len(components))) @ components


# --- tasks and the pool -------------------------------------------------------------------


@dataclass(frozen=True)
class AuditTask:
    controller: str
    x_a_req: float
    d_req: float
    seed: int
    sumo_seed: int


def audit_seed(base_seed: int, x_a: float, d: float, seed: int) -> int:
    """The SUMO seed of a (setting, seed): keyed by the setting itself, so every controller
    (and every grid naming that setting) meets the same traffic there."""
    key = [base_seed, int(round(x_a * 100)) + 10**6, int(round(d * 100)), seed]
    return int(np.random.SeedSequence(key).generate_state(1)[0] % (2**31 - 1))


def audit_controllers(holds: Iterable[float], extra: Iterable[str] = ()) -> list[str]:
    from marl_ems.controllers import hold_name
    from marl_ems.episodes import validate_controllers

    names = [*BASE_CONTROLLERS, *(hold_name(t) for t in holds), *extra]
    return validate_controllers(list(dict.fromkeys(names)))


def audit_settings(cfg: ScenarioConfig, settings: str) -> list[tuple[float, float]]:
    """``default`` (evaluation.grid; ``grid`` too), ``held_out``, ``test``, ``train`` (every
    queue-slot pair in the config's start ranges), or the evaluate verb's 'x_a,d;x_a,d'."""
    from marl_ems.episodes import parse_grid

    if settings == "train":

        def inside(v: float, r: Any) -> bool:
            lo, hi = (r, r) if isinstance(r, int | float) else r
            return lo - 1e-6 <= v <= hi + 1e-6

        pairs = [(x, d) for d in cfg.ems_slot_xs() for x in cfg.cav_slot_xs()
                 if inside(x, cfg.start.x_a) and inside(d, cfg.start.d)]  # fmt: skip
        if not pairs:
            raise AuditError("settings 'train': no queue slot lies in the start ranges")
        return pairs
    return parse_grid(cfg, "default" if settings == "grid" else settings)


def audit_tasks(cfg: ScenarioConfig, controllers: Sequence[str],
                pairs: Sequence[tuple[float, float]], seeds: int) -> list[AuditTask]:  # fmt: skip
    base = cfg.evaluation.base_seed
    return [
        AuditTask(c, x, d, s, audit_seed(base, x, d, s))
        for (x, d), s, c in product(pairs, range(seeds), controllers)
    ]


_WORKER: dict[str, Any] = {}


def _worker_init(cfg: ScenarioConfig, policies: dict, gammas: tuple[float, ...] = ()) -> None:
    from marl_ems.env.corridor import EmsCorridorEnv

    _WORKER.update(
        cfg=cfg, gammas=gammas, policies=policies, controllers={},
        env=EmsCorridorEnv(cfg, record=True, record_corridor=True, end_on_clear=False,
                           horizon=cfg.sim.horizon, fast_reset=False),
    )  # fmt: skip


def _run_task(task: AuditTask) -> dict[str, Any]:
    return audit_row(_WORKER["cfg"], _WORKER["env"], task, _WORKER["gammas"],
                     _WORKER["controllers"], _WORKER["policies"])  # fmt: skip


def describe_task(cfg: ScenarioConfig, task: AuditTask) -> str:
    """An audit episode for messages: its controller, setting and seed."""
    return (f"controller {task.controller}, {cfg.name} x_a {task.x_a_req:g} m, d "
            f"{task.d_req:g} m, seed {task.seed}")  # fmt: skip


def audit_row(cfg: ScenarioConfig, env, task: AuditTask, gammas: Sequence[float],
              cache: dict, policies: dict) -> dict[str, Any]:  # fmt: skip
    """One episode: its metrics and the discounted components of every reward kind."""
    from marl_ems.episodes import cached_controller
    from marl_ems.metrics import episode_metrics
    from marl_ems.rollout import run_episode

    ctrl = cached_controller(cache, task.controller, policies)
    res = run_episode(env, ctrl, seed=task.sumo_seed, x_a=task.x_a_req, d=task.d_req,
                      sumo_seed=task.sumo_seed)  # fmt: skip
    row: dict[str, Any] = {k: getattr(task, k) for k in KEY}
    row.update(x_a=res.record.meta["x_a"][0], d=res.record.meta["d"], sumo_seed=task.sumo_seed)
    m = episode_metrics(res.record, tuple(env.cav_agents), cfg.network.speed_limit)
    row.update({k: m[k] for k in METRICS})
    g = env.files.geometry
    comps = step_components(env.episode_snapshots, env.cav_agents[0], cfg.reward,
                            cfg.network.speed_limit, g.lane_x0[f"{g.last_exit_edge}_0"],
                            cfg.sim.step_length)  # fmt: skip
    for kind, arr in comps.items():
        for gamma in gammas:
            for name, v in zip(COMPONENTS[kind], discounted(arr, gamma), strict=True):
                row[component_column(kind, name, gamma)] = float(v)
    return row


def _key(row: dict[str, Any]) -> tuple:
    return (row["controller"], float(row["x_a_req"]), float(row["d_req"]), int(row["seed"]))


def run_audit(
    cfg: ScenarioConfig,
    controllers: Sequence[str],
    pairs: Sequence[tuple[float, float]],
    seeds: int,
    gammas: Sequence[float],
    out_dir: Path,
    workers: int = 2,
    progress: bool = True,
    meta: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Run the episodes not yet in ``out_dir/audit.csv`` and return every row. A folder made
    for another scenario config or other gammas is refused (``AuditError``)."""
    from marl_ems.results import atomic_write_text, config_hash, read_rows, rows_to_csv

    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, man_path = out_dir / "audit.csv", out_dir / "manifest.json"
    manifest = {"config_hash": config_hash(cfg), "gammas": [float(g) for g in gammas],
                **(meta or {})}  # fmt: skip
    rows: list[dict[str, Any]] = []
    if csv_path.exists() and man_path.exists():
        old = json.loads(man_path.read_text(encoding="utf-8"))
        for k in ("config_hash", "gammas"):
            if old.get(k) != manifest[k]:
                raise AuditError(f"{out_dir}: made with another {k} ({old.get(k)} here, "
                                 f"{manifest[k]} asked): use another --out")  # fmt: skip
        rows = read_rows(csv_path)
    done = {_key(r) for r in rows}
    todo = [t for t in audit_tasks(cfg, controllers, pairs, seeds) if _key(t.__dict__) not in done]
    atomic_write_text(man_path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")

    def flush() -> None:
        cols = list(dict.fromkeys(k for r in rows for k in r))
        rows.sort(key=_key)
        atomic_write_text(csv_path, rows_to_csv(rows, cols))

    tty = sys.stdout.isatty()
    if todo:
        # evaluate's pool: a dead worker's episode reruns once in a fresh worker, errors are
        # one line naming the episode, Ctrl-C stops the workers (multiprocessing.Pool hangs on
        # a killed worker)
        from marl_ems.errors import ControllerError
        from marl_ems.pool import PoolWork, run_pool

        work = PoolWork(init=partial(_worker_init, gammas=tuple(gammas)), run=_run_task,
                        describe=describe_task, name="audit",
                        user_error=ControllerError)  # fmt: skip
        try:
            results = run_pool(cfg, todo, workers, _read_policies(controllers), work)
            for i, row in enumerate(results, 1):
                rows.append(row)
                if progress and (i == len(todo) or i % 25 == 0 or tty):
                    print(f"\raudit: {i}/{len(todo)} episodes", end="" if tty else "\n",
                          flush=True)  # fmt: skip
                if i % 50 == 0:
                    flush()
        except BaseException:
            flush()  # what finished is kept: a rerun resumes from it
            raise
        if progress and tty:
            print()
        flush()
    return rows


def _read_policies(controllers: Sequence[str]) -> dict:
    if not any(c.startswith("rl:") for c in controllers):
        return {}
    from marl_ems.policy import load_bundle

    return {c: load_bundle(c[3:]) for c in controllers if c.startswith("rl:")}


# --- scoring (pure functions of the rows) -------------------------------------------------


@dataclass(frozen=True)
class Table:
    """Rows averaged over seeds: per setting s and controller c."""

    settings: list[tuple[float, float]]
    controllers: list[str]
    metrics: dict[str, np.ndarray]  # name -> (S, C); a vehicle that never passed counts the window
    components: dict[str, np.ndarray]  # column -> (S, C)


def table(rows: Sequence[dict[str, Any]], window_s: float) -> Table:
    settings = sorted(
        {(float(r["x_a_req"]), float(r["d_req"])) for r in rows}, key=lambda p: (p[1], p[0])
    )
    ctrls = list(
        dict.fromkeys(r["controller"] for r in sorted(rows, key=lambda r: r["controller"]))
    )
    si = {p: i for i, p in enumerate(settings)}
    ci = {c: i for i, c in enumerate(ctrls)}
    cols = [k for k in rows[0] if "@" in k] if rows else []
    sums = {k: np.zeros((len(settings), len(ctrls))) for k in (*METRICS, *cols)}
    n = np.zeros((len(settings), len(ctrls)))
    for r in rows:
        i, j = si[(float(r["x_a_req"]), float(r["d_req"]))], ci[r["controller"]]
        n[i, j] += 1
        for k in sums:
            v = float(r.get(k, math.nan))  # human_tt: absent in rows of older audits
            sums[k][i, j] += window_s if (k in ("T_ev", "T_cav") and math.isnan(v)) else v
    if (n == 0).any():
        missing = [(settings[i], ctrls[j]) for i, j in zip(*np.nonzero(n == 0), strict=True)]
        raise AuditError(f"the rows miss settings x controllers, e.g. {missing[:3]}")
    mean = {k: v / n for k, v in sums.items()}
    return Table(settings, ctrls, {k: mean[k] for k in METRICS}, {k: mean[k] for k in cols})


def returns(tab: Table, kind: str, weights: Sequence[float], gamma: float) -> np.ndarray:
    """(S, C) mean discounted return of each controller at each setting under these weights."""
    comps = [tab.components[component_column(kind, c, gamma)] for c in COMPONENTS[kind]]
    return sum(w * c for w, c in zip(weights, comps, strict=True))


def criterion_choice(tab: Table, tolerance: float, criterion: str = "paper") -> np.ndarray:
    """Per setting, the controller index the selection criterion picks. ``paper``: EMS mean
    time within ``tolerance`` of shockwave's there, then the least CAV time (then the least
    EMS time). ``penetration`` (several CAVs): the humans' mean travel time no higher than
    under shockwave, then the least EMS time."""
    ref = tab.controllers.index(REFERENCE)
    t_ev, t_cav = tab.metrics["T_ev"], tab.metrics["T_cav"]
    if criterion == "penetration":
        hum = tab.metrics["human_tt"]
        score = np.where(hum <= hum[:, [ref]] + 1e-9, t_ev + 1e-6 * hum, np.inf)
        return np.argmin(score, axis=1)
    ok = t_ev <= t_ev[:, [ref]] * (1 + tolerance) + 1e-9
    score = np.where(ok, t_cav + 1e-6 * t_ev, np.inf)
    return np.argmin(score, axis=1)


def point(tab: Table, choice: np.ndarray) -> dict[str, float]:
    """Where a per-setting choice lands against shockwave: relative differences of the means
    over the settings (EMS, CAV: negative is faster; q: positive is more throughput), and in
    how many settings the CAV is at least 25 % faster and q higher."""
    ref = tab.controllers.index(REFERENCE)
    rows = np.arange(len(tab.settings))
    out: dict[str, float] = {}
    for k in ("T_ev", "T_cav", "q", "human_tt"):
        got, base = tab.metrics[k][rows, choice], tab.metrics[k][:, ref]
        out[k] = float(got.mean() / base.mean() - 1)
    if "idle" in tab.controllers:  # the penetration study's EMS reference
        idle = tab.metrics["T_ev"][:, tab.controllers.index("idle")]
        out["T_ev_vs_idle"] = float(tab.metrics["T_ev"][rows, choice].mean() / idle.mean() - 1)
    t_cav, q = tab.metrics["T_cav"], tab.metrics["q"]
    out["cav25"] = int((t_cav[rows, choice] <= 0.75 * t_cav[:, ref]).sum())
    out["q_higher"] = int((q[rows, choice] > q[:, ref] + 1e-9).sum())
    out["collisions"] = float(tab.metrics["collisions"][rows, choice].sum())
    return out


def meets(p: dict[str, float], tolerance: float, cav_gain: float, criterion: str = "paper") -> bool:
    """``paper``, the claim: EMS within tolerance of shockwave, CAV at least cav_gain faster,
    q higher. ``penetration``: EMS faster than idle, humans no slower than under shockwave."""
    if criterion == "penetration":
        return p.get("T_ev_vs_idle", 0.0) < 0 and p["human_tt"] <= 1e-12
    return p["T_ev"] <= tolerance and p["T_cav"] <= -cav_gain and p["q"] > 0


def _same_outcome(tab: Table, i: int, a: int, b: int) -> bool:
    m = tab.metrics
    return all(abs(m[k][i, a] - m[k][i, b]) < 1e-9 for k in ("T_ev", "T_cav"))


def summarize(tab: Table, kind: str, weights: Sequence[float], gamma: float,
              tolerance: float, criterion: str = "paper") -> dict[str, Any]:  # fmt: skip
    """The reward's and the criterion's choice per setting, agreement, and both points."""
    ret = returns(tab, kind, weights, gamma)
    reward_pick = np.argmax(ret, axis=1)
    crit_pick = criterion_choice(tab, tolerance, criterion)
    agree = sum(
        _same_outcome(tab, i, a, b)
        for i, (a, b) in enumerate(zip(reward_pick, crit_pick, strict=True))
    )
    per_setting = [
        {"x_a": x, "d": d, "reward_choice": tab.controllers[a], "criterion_choice": tab.controllers[b],
         "agree": _same_outcome(tab, i, a, b)}
        for i, ((x, d), a, b) in enumerate(zip(tab.settings, reward_pick, crit_pick, strict=True))
    ]  # fmt: skip
    return {
        "kind": kind, "weights": [float(w) for w in weights], "gamma": gamma,
        "criterion": criterion,
        "agree": int(agree), "settings": len(tab.settings),
        "optimum": point(tab, reward_pick), "envelope": point(tab, crit_pick),
        "controllers": {c: point(tab, np.full(len(tab.settings), j))
                        for j, c in enumerate(tab.controllers)},
        "per_setting": per_setting,
    }  # fmt: skip


# The weight grids of search_weights: per kind, levels of each weight.
SEARCH_LEVELS: dict[str, tuple[tuple[float, ...], ...]] = {
    "paper": ((0.0, 0.25, 0.5, 0.75, 1.0),) * 4,  # nu1..nu4 (the v_cav-otherwise term stays 1)
    "fork": ((0.0, 0.1, 0.3, 0.6, 1.0), (-0.5, 0.0, 0.3, 0.6, 0.9)),  # fork_ev, fork_cav
    "travel_time": ((1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0), (1.0,), (0.0, 0.05, 0.1, 0.3, 1.0)),
}
WEIGHT_NAMES = {"paper": ("nu1", "nu2", "nu3", "nu4"), "fork": ("fork_ev", "fork_cav"),
                "travel_time": ("w_ev", "w_cav", "w_humans")}  # fmt: skip


def kind_weights(kind: str, values: Sequence[float]) -> tuple[float, ...]:
    """The component weights of a kind's named weights (``WEIGHT_NAMES[kind]``)."""
    return reward_weights(
        RewardConfig(kind=kind, **dict(zip(WEIGHT_NAMES[kind], values, strict=True)))
    )  # type: ignore[arg-type]  # noqa: E501


def search_weights(tab: Table, kind: str, gammas: Sequence[float], tolerance: float,
                   cav_gain: float, levels: Sequence[Sequence[float]] | None = None,
                   criterion: str = "paper") -> list[dict[str, Any]]:  # fmt: skip
    """Every weight vector of the grid at every gamma: where its optimum over the audited
    controllers lands (``point``) and whether it meets the claim; best (meets, then CAV) first."""
    out = []
    for gamma in gammas:
        for values in product(*(levels or SEARCH_LEVELS[kind])):
            pick = np.argmax(returns(tab, kind, kind_weights(kind, values), gamma), axis=1)
            p = point(tab, pick)
            out.append({**dict(zip(WEIGHT_NAMES[kind], values, strict=True)), "gamma": gamma,
                        **p, "meets": meets(p, tolerance, cav_gain, criterion)})  # fmt: skip
    if criterion == "penetration":
        out.sort(key=lambda r: (not r["meets"], r.get("T_ev_vs_idle", 0.0)))
    else:
        out.sort(key=lambda r: (not r["meets"], r["T_ev"] > tolerance, r["T_cav"]))
    return out


# --- the verb -----------------------------------------------------------------------------


@dataclass(frozen=True)
class AuditResult:
    out_dir: Path
    rows: list[dict[str, Any]]
    summaries: list[dict[str, Any]]  # the config's reward at each gamma
    weights: list[dict[str, Any]]  # search_weights' rows (empty without a search)
    tolerance: float = CLAIM_TOLERANCE
    cav_gain: float = CLAIM_CAV_GAIN
    criterion: str = "paper"


def config_reward(cfg: ScenarioConfig) -> tuple[str, tuple[float, ...]]:
    """The kind and component weights of the reward a training config trains on."""
    return cfg.reward.kind, reward_weights(cfg.reward)


def audit(
    config: str | Path,
    controllers: Sequence[str] = (),
    holds: Sequence[float] = HOLD_TS,
    settings: str = "default",
    seeds: int = 5,
    gammas: Sequence[float] | None = None,
    out: str | Path = "audit",
    workers: int = 2,
    search: bool = False,
    search_kind: str | None = None,
    tolerance: float | None = None,
    cav_gain: float = CLAIM_CAV_GAIN,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    criterion: str | None = None,
) -> AuditResult:
    """Audit the reward of the training config at ``config``: run (or resume) the family's
    episodes into ``out``, score the config's reward at each gamma (default: its ppo.gamma),
    and with ``search`` every weight vector of ``SEARCH_LEVELS[search_kind]``."""
    from marl_ems.trainers.config import load_train_config
    from marl_ems.versions import provenance

    tcfg = load_train_config(config, overrides)
    cfg = load_scenario(tcfg.scenario, tcfg.scenario_overrides or None)
    gammas = tuple(float(g) for g in (gammas or (tcfg.ppo.gamma,)))
    if any(not 0 < g <= 1 for g in gammas):
        raise AuditError(f"gammas must be in (0, 1], got {list(gammas)}")
    if seeds < 1:
        raise AuditError(f"seeds must be >= 1, got {seeds}")
    # the claim's tolerance (EMS within 1 % of shockwave), not the config's selection one
    tol = CLAIM_TOLERANCE if tolerance is None else tolerance
    if not 0 <= tol < 1:
        raise AuditError(f"tolerance must be in [0, 1), got {tol}")
    # the criterion of the config's selection: penetration for several CAVs, else the claim's
    criterion = criterion or ("penetration" if tcfg.selection == "penetration" else "paper")
    if criterion not in CRITERIA:
        raise AuditError(f"criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    names = audit_controllers(holds, controllers)
    pairs = audit_settings(cfg, settings)
    out_dir = Path(out)
    meta = {"config": str(config), "settings": settings, "provenance": provenance()}
    rows = run_audit(cfg, names, pairs, seeds, gammas, out_dir, workers, progress, meta)
    # only this audit's settings and controllers (a resumed folder may hold more)
    want = {(c, x, d) for c in names for x, d in pairs}
    rows = [r for r in rows if (r["controller"], float(r["x_a_req"]), float(r["d_req"])) in want]
    tab = table(rows, cfg.sim.horizon * cfg.sim.step_length)
    kind, weights = config_reward(cfg)
    summaries = [summarize(tab, kind, weights, g, tol, criterion) for g in gammas]
    found = (search_weights(tab, search_kind or kind, gammas, tol, cav_gain, criterion=criterion)
             if search else [])  # fmt: skip
    write_outputs(out_dir, tab, summaries, found, tol, cav_gain, str(config))
    return AuditResult(out_dir, rows, summaries, found, tol, cav_gain, criterion)


def write_outputs(out_dir: Path, tab: Table, summaries: list[dict[str, Any]],
                  found: list[dict[str, Any]], tolerance: float, cav_gain: float,
                  title: str) -> None:  # fmt: skip
    from marl_ems.results import atomic_write_text, rows_to_csv

    atomic_write_text(
        out_dir / "summary.json",
        json.dumps({"tolerance": tolerance, "cav_gain": cav_gain, "summaries": summaries}, indent=1)
        + "\n",
    )
    per = [{**p, "gamma": s["gamma"]} for s in summaries for p in s["per_setting"]]
    atomic_write_text(out_dir / "choices.csv", rows_to_csv(per, list(per[0])))
    if found:  # one file per searched kind: a folder's audits of several kinds keep each
        kind = next(k for k, names in WEIGHT_NAMES.items() if names[0] in found[0])
        atomic_write_text(out_dir / f"weights_{kind}.csv", rows_to_csv(found, list(found[0])))
    audit_figure(out_dir / "audit.png", summaries[0], title)


def summary_lines(res: AuditResult) -> list[str]:
    """What the verb prints: per gamma, agreement and the two points; the search's best."""
    tolerance, cav_gain = res.tolerance, res.cav_gain

    pen = res.criterion == "penetration"

    def fmt(p: dict[str, float]) -> str:
        if pen:
            return (f"EMS {100 * p.get('T_ev_vs_idle', math.nan):+.1f} % vs idle, humans "
                    f"{100 * p['human_tt']:+.1f} % vs shockwave")  # fmt: skip
        return (f"EMS {100 * p['T_ev']:+.1f} %, CAV {100 * p['T_cav']:+.1f} %, "
                f"q {100 * p['q']:+.1f} % vs shockwave")  # fmt: skip

    lines = []
    for s in res.summaries:
        lines.append(f"reward {s['kind']} {s['weights']} at gamma {s['gamma']:g}: its first choice "
                     f"is the criterion's in {s['agree']} of {s['settings']} settings")  # fmt: skip
        lines.append(
            f"  reward's per-setting optimum: {fmt(s['optimum'])}"
            + (
                "  (meets the criterion)"
                if meets(s["optimum"], tolerance, cav_gain, res.criterion)
                else ""
            )  # fmt: skip
        )
        lines.append(f"  criterion's envelope (best per setting): {fmt(s['envelope'])}")
    if res.weights:
        n = sum(r["meets"] for r in res.weights)
        lines.append(f"weight search: {n} of {len(res.weights)} vectors x gammas put the optimum "
                     f"where the {res.criterion} criterion is met (weights_KIND.csv)")  # fmt: skip
        for r in res.weights[:3]:
            w = {k: v for k, v in r.items() if k in sum(WEIGHT_NAMES.values(), ())}
            lines.append(f"  {w} gamma {r['gamma']:g}: {fmt(r)}")
    lines.append(f"{res.out_dir}/audit.csv, summary.json, choices.csv, audit.png")
    return lines


def audit_figure(path: Path, summary: dict[str, Any], title: str) -> None:
    """EMS against CAV time of each audited controller relative to shockwave (penetration:
    EMS against idle's, humans against shockwave's), with the reward's per-setting optimum and
    the criterion's envelope."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from marl_ems.results import umask_mode

    pen = summary.get("criterion") == "penetration"
    xk, yk = ("human_tt", "T_ev_vs_idle") if pen else ("T_cav", "T_ev")
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    # controllers close together share one label ("hold:14, 17, 20"), so that no two labels
    # print over each other: greedy clusters within 8 % of each axis's span
    pts = {n: (100 * p[xk], 100 * p.get(yk, math.nan)) for n, p in summary["controllers"].items()}
    pts = {n: v for n, v in pts.items() if all(map(math.isfinite, v))}
    for n, (x, y) in pts.items():
        ax.scatter(x, y, s=22, color="0.45" if n.startswith("hold") else "C0")
    xs, ys = [v[0] for v in pts.values()] or [0.0], [v[1] for v in pts.values()] or [0.0]
    sx, sy = (max(xs) - min(xs)) or 1.0, (max(ys) - min(ys)) or 1.0
    clusters: list[list[str]] = []
    for n in sorted(pts, key=lambda k: pts[k]):
        for c in clusters:
            cx, cy = pts[c[0]]
            if abs(pts[n][0] - cx) < 0.08 * sx and abs(pts[n][1] - cy) < 0.08 * sy:
                c.append(n)
                break
        else:
            clusters.append([n])
    for names in clusters:
        holds = [n.split(":")[1] for n in names if n.startswith("hold:")]
        label = ", ".join([n for n in names if not n.startswith("hold:")]
                          + ([f"hold:{', '.join(holds)}"] if holds else []))  # fmt: skip
        ax.annotate(label, pts[names[0]], fontsize=7, xytext=(3, 3), textcoords="offset points")
    o, e = summary["optimum"], summary["envelope"]
    ax.scatter(100 * o[xk], 100 * o.get(yk, math.nan), marker="*", s=160, color="C3",
               label="reward's per-setting optimum", zorder=3)  # fmt: skip
    ax.scatter(100 * e[xk], 100 * e.get(yk, math.nan), marker="D", s=60, color="C2",
               label="criterion's envelope (per-setting best)", zorder=3)  # fmt: skip
    if pen:
        ax.set_xlabel("humans' mean travel time vs shockwave (%)")
        ax.set_ylabel("EMS mean travel time vs idle (%)")
    else:
        ax.set_xlabel("CAV mean travel time vs shockwave (%)")
        ax.set_ylabel("EMS mean travel time vs shockwave (%)")
    ax.axhline(0, color="0.8", lw=0.8)
    ax.axvline(0, color="0.8", lw=0.8)
    ax.set_title(f"audit of {Path(title).name}: reward {summary['kind']}, gamma {summary['gamma']:g}",
                 fontsize=9)  # fmt: skip
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.chmod(umask_mode())
    tmp.replace(path)

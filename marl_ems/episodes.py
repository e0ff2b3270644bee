"""One sweep episode: a task (controller, setting, seed and its SUMO seed), the controllers and
grids a sweep accepts, the env a worker runs episodes in, and the row an episode gives.

Both evaluation backends (the local pool, marl_ems.pool; Ray, marl_ems.evaluate_ray) run these
tasks; marl_ems.evaluate orchestrates a sweep over them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from marl_ems.config import ScenarioConfig
from marl_ems.errors import ControllerError
from marl_ems.pool import PoolWork, SweepError
from marl_ems.resources import resolve_policy
from marl_ems.results import key_columns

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


# --- workers -----------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def eval_env(cfg: ScenarioConfig):
    """The env a sweep worker runs every episode in (one libsumo per process, reused)."""
    from marl_ems.env.corridor import EmsCorridorEnv

    return EmsCorridorEnv(
        cfg,
        record=True,
        end_on_clear=False,
        horizon=cfg.evaluation.episode_steps,
        fast_reset=False,  # every episode is repeatable from its own SUMO seed
    )


def _worker_init(cfg: ScenarioConfig, policies: dict[str, tuple[dict, dict]] | None = None) -> None:
    # (Ctrl-C is the parent's: the pool's workers ignore it, marl_ems.pool)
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
    from marl_ems.rollout import run_episode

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


def oracle_row(cfg: ScenarioConfig, task: Task) -> dict[str, Any]:
    from marl_ems.oracle import oracle_times
    from marl_ems.start_state import plan_start

    plan = plan_start(cfg, task.x_a_req, task.d_req)
    row: dict[str, Any] = dict(zip(key_columns(cfg), task.key(cfg.name), strict=True))
    row.update(x_a=plan.x_a[0], d=plan.d, sumo_seed=-1, steps=0)
    row.update(oracle_times(cfg, plan.x_a[0], plan.d))
    return row


def _worker_close() -> None:
    _WORKER["env"].close()


SWEEP_WORK = PoolWork(init=_worker_init, run=run_task, describe=describe_task,
                      close=_worker_close, user_error=ControllerError)  # fmt: skip

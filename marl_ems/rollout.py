"""Run one episode of the env under a controller and collect its record."""

from __future__ import annotations

import time
from dataclasses import dataclass

from marl_ems.controllers import Controller, EpisodeContext
from marl_ems.env.corridor import ActionError, EmsCorridorEnv
from marl_ems.errors import ControllerError  # noqa: F401 - its users' home
from marl_ems.records import EpisodeRecord, record_from_snapshots
from marl_ems.start_state import EMS_ID


def controller_label(controller: Controller) -> str:
    """The controller's name, or its class's where it keeps the default (a ``py:`` class)."""
    name = getattr(controller, "name", "")
    if name and name != Controller.name:
        return str(name)
    cls = type(controller)
    return f"{cls.__module__.removeprefix('_marl_ems_user_')}:{cls.__qualname__}"


def _failed(e: BaseException) -> str:
    if isinstance(e, SystemExit):
        return f"called sys.exit({e.code!r})"
    return f"raised {type(e).__name__}: {e}"


@dataclass
class EpisodeResult:
    record: EpisodeRecord
    steps: int
    terminated: bool
    wall_s: float
    total_reward: dict[str, float]


def episode_context(env: EmsCorridorEnv) -> EpisodeContext:
    """What a controller learns at an episode's start (after ``env.reset``)."""
    plan = env.start_plan
    return EpisodeContext(
        cfg=env.cfg,
        agents=tuple(env.cav_agents),
        x_a=plan.x_a,
        d=plan.d,
        stop_line_gap=env.files.geometry.stop_line_gap,
        cav_lanes=plan.cav_lanes,
        tls_agents=tuple(env.tls_agents),
        signals=env.signal_layouts(),
    )


def run_episode(
    env: EmsCorridorEnv,
    controller: Controller,
    seed: int | None = None,
    x_a: float | None = None,
    d: float | None = None,
    sumo_seed: int | None = None,
    label: str | None = None,
    where: str | None = None,
) -> EpisodeResult:
    """One episode; ``env`` must have been made with ``record=True``. A failure of the
    controller (see ControllerError) is a ControllerError naming ``label`` (default: the
    controller's name) and ``where`` (default: the scenario, x_a, d and seed of the episode);
    SUMO's own errors pass unchanged."""
    if not env.record:
        raise ValueError("run_episode needs an env made with record=True")
    options = {k: v for k, v in (("x_a", x_a), ("d", d), ("sumo_seed", sumo_seed)) if v is not None}
    t_start = time.perf_counter()
    obs, infos = env.reset(seed=seed, options=options)
    plan = env.start_plan

    def fail(what: str, step: int) -> ControllerError:
        at = where or (
            f"scenario {env.cfg.name}, x_a {plan.x_a[0]:g} m, d {plan.d:g} m, seed {seed}"
            f" (SUMO --seed {env.sumo_seed})"
        )
        return ControllerError(
            f"controller {label or controller_label(controller)}: {what} at step {step} of "
            f"the episode ({at})"
        )

    try:
        controller.reset(episode_context(env))
    except (Exception, SystemExit) as e:  # noqa: BLE001 - the user's class: its error is theirs
        raise fail(f"reset() {_failed(e)}", 0) from None
    total = dict.fromkeys(env.possible_agents, 0.0)
    last_info = next(iter(infos.values()), {})
    steps, terminated = 0, False
    while env.agents:
        try:
            actions = controller.act(obs)
        except (Exception, SystemExit) as e:  # noqa: BLE001 - the user's class: its error is theirs
            raise fail(f"act() {_failed(e)}", steps) from None
        try:
            obs, rewards, terms, truncs, infos = env.step(actions)
        except ActionError as e:
            raise fail(f"its actions were refused: {e}", steps) from None
        last_info = next(iter(infos.values()), {})
        steps += 1
        for a, r in rewards.items():
            total[a] += r
        terminated = any(terms.values())
    wall = time.perf_counter() - t_start
    rec = record_from_snapshots(
        env.episode_snapshots,
        env.files.geometry,
        (EMS_ID, *env.cav_agents),  # vehicles only (not the signal agents)
        env.cfg.sim.step_length,
        start_x={s.veh_id: s.x for s in plan.spawns},
        hard_brake_decel=env.cfg.vehicles.decel,
    )
    rec.meta = {
        "x_a": list(plan.x_a),
        "cav_overflow": last_info.get("cav_overflow", plan.overflow),
        "d": plan.d,
        "sumo_seed": env.sumo_seed,
        "steps": steps,
        "terminated": terminated,
        "controller": controller.name,
    }
    if env.tls_agents:  # the signals' counts and sums of the episode (metrics.signal_metrics)
        rec.meta["signals"] = dict(last_info.get("episode_summary", {}))
    return EpisodeResult(rec, steps, terminated, wall, total)

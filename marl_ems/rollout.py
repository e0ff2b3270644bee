"""Run one episode of the env under a controller and collect its record."""

from __future__ import annotations

import time
from dataclasses import dataclass

from marl_ems.controllers import Controller, EpisodeContext
from marl_ems.ems_corridor_v0 import EmsCorridorEnv
from marl_ems.records import EpisodeRecord, record_from_snapshots
from marl_ems.start_state import EMS_ID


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
) -> EpisodeResult:
    """One episode; ``env`` must have been made with ``record=True``."""
    if not env.record:
        raise ValueError("run_episode needs an env made with record=True")
    options = {k: v for k, v in (("x_a", x_a), ("d", d), ("sumo_seed", sumo_seed)) if v is not None}
    t_start = time.perf_counter()
    obs, infos = env.reset(seed=seed, options=options)
    plan = env.start_plan
    controller.reset(episode_context(env))
    total = dict.fromkeys(env.possible_agents, 0.0)
    last_info = next(iter(infos.values()), {})
    steps, terminated = 0, False
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step(controller.act(obs))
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

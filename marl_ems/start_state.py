"""The start state of an episode: standing queues at t0 with the EMS vehicle and the CAVs placed
at the paper's (x_a, d). Pure: turns a config and two distances into a list of vehicles to insert.

Queue slot k of an approach has its front bumper ``1 + k * (length + min_gap)`` m before the stop
line (1, 8.5, 16, ... m with the paper's 7.5 m jam spacing, which hits the paper's named settings
d = 16, d = 8.5 and x_a = 1 exactly). Requested distances snap to the nearest slot; the actual
distances are returned so they can be reported.
"""

from __future__ import annotations

from dataclasses import dataclass

from marl_ems.config import ConfigError, ScenarioConfig

EMS_ID = "ems"


def cav_id(i: int) -> str:
    return f"cav_{i}"


@dataclass(frozen=True)
class Spawn:
    veh_id: str
    vtype: str  # "human" | "cav" | "ems"
    route: str  # "corridor" (from the entrance) | "corridor_from2" (from intersection 1's exit)
    lane: int  # lane index, 0 = right
    x: float  # corridor coordinate of the front bumper, m upstream of stop line 1
    depart_pos: float  # SUMO lane position of the front bumper


@dataclass(frozen=True)
class StartPlan:
    spawns: tuple[Spawn, ...]
    x_a: tuple[float, ...]  # actual x of every CAV, cav_0 first
    d: float  # actual distance of the EMS vehicle


def _snap(x: float, first: float, spacing: float, n: int) -> int:
    k = round((x - first) / spacing)
    return min(max(k, 0), n - 1)


def plan_start(cfg: ScenarioConfig, x_a: float, d: float) -> StartPlan:
    """Vehicles standing at t0. Raises ConfigError when (x_a, d) cannot be placed."""
    dmd, ag = cfg.demand, cfg.agents
    first, spacing = cfg.upstream_slot_x(0), cfg.slot_spacing
    length = cfg.network.approach_length
    if d < 0 or d > cfg.upstream_slot_x(dmd.queue_slots - 1) + spacing / 2:
        raise ConfigError(
            f"d = {d} m is outside the right-lane queue [0, {cfg.upstream_slot_x(dmd.queue_slots - 1):g}] m"
        )
    k_d = _snap(d, first, spacing, dmd.queue_slots)

    downstream = x_a < 0
    if downstream:
        if cfg.network.intersections < 2 or dmd.downstream_queue_slots == 0:
            raise ConfigError(
                f"x_a = {x_a} m is downstream of intersection 1: needs 2 intersections and a "
                "downstream queue (demand.downstream_queue_slots)"
            )
        # Downstream slots measured from stop line 2, x = -(z - dist).
        z = cfg.stop_line_gap
        dist2 = z + x_a
        n_slots = dmd.downstream_queue_slots
        if dist2 < -spacing / 2 or dist2 > first + (n_slots - 1) * spacing + spacing / 2:
            raise ConfigError(
                f"x_a = {x_a} m is outside the queue before intersection 2 "
                f"[{cfg.downstream_slot_x(0):g}, {cfg.downstream_slot_x(n_slots - 1):g}] m"
            )
        k_a = _snap(dist2, first, spacing, n_slots)
    else:
        n_slots = dmd.queue_slots
        if x_a > cfg.upstream_slot_x(n_slots - 1) + spacing / 2:
            raise ConfigError(f"x_a = {x_a} m is beyond the left-lane queue")
        k_a = _snap(x_a, first, spacing, n_slots)
    cav_slots = [k_a + i * ag.cav_spacing_slots for i in range(ag.num_cavs)]
    if cav_slots[-1] >= n_slots:
        raise ConfigError(
            f"{ag.num_cavs} CAVs from slot {k_a} every {ag.cav_spacing_slots} slots need slot "
            f"{cav_slots[-1]}, but the queue has {n_slots} slots"
        )

    spawns: list[Spawn] = []
    x_cav: dict[int, float] = {}

    def queue(which: int, slots: int) -> None:
        for lane in range(cfg.network.lanes):
            for k in range(slots):
                dist = first + k * spacing
                x = dist if which == 0 else -(cfg.stop_line_gap - dist)
                vid, vtype = f"q{which}_{lane}_{k}", "human"
                if which == 0 and lane == 0 and k == k_d:
                    vid, vtype = EMS_ID, "ems"
                elif lane == 1 and (which == 1) == downstream and k in cav_slots:
                    i = cav_slots.index(k)
                    vid, vtype = cav_id(i), "cav"
                    x_cav[i] = x
                route = "corridor" if which == 0 else "corridor_from2"
                spawns.append(Spawn(vid, vtype, route, lane, round(x, 6), round(length - dist, 6)))

    queue(0, dmd.queue_slots)
    if cfg.network.intersections >= 2 and dmd.downstream_queue_slots > 0:
        queue(1, dmd.downstream_queue_slots)
    return StartPlan(
        spawns=tuple(spawns),
        x_a=tuple(x_cav[i] for i in range(ag.num_cavs)),
        d=first + k_d * spacing,
    )

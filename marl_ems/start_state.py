"""The start state of an episode: standing queues at t0 with the EMS vehicle and the CAVs placed
at the paper's (x_a, d). Pure: turns a config and two distances into a list of vehicles to insert.

Queue slot k of an approach has its front bumper ``1 + k * (length + min_gap)`` m before the stop
line (1, 8.5, 16, ... m with the paper's 7.5 m jam spacing, which hits the paper's named settings
d = 16, d = 8.5 and x_a = 1 exactly). The EMS vehicle and cav_0 stand exactly where asked: each
takes the slot at or nearer the stop line than the request, and the queue of its lane (that lane
of that queue only) is shifted back by the remainder (0 to 7.5 m) so it stands at the request.
Snapping instead would change the paper's conditions: its x_a = -191 m (Fig. 12) is 4.8 m before
stop line 2, where Eq. 8 holds; the nearest slot, 8.5 m before it, is where Eq. 8 fails. A request
on a slot gives exactly the unshifted queue. Requests nearer a stop line than the first slot
(0 to 1 m) shift that queue forward; ``agents.placed`` positions still snap to the nearest slot
(several CAVs can share a lane). The actual distances are returned so they can be reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marl_ems.config import ConfigError, ScenarioConfig

EMS_ID = "ems"
_ON_SLOT_M = 1e-6  # a request this close to a slot is on it (float noise of x = -(z - dist))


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
    x_a: tuple[float, ...]  # actual x of every CAV slot at t0 (nan: slot unused at t0)
    d: float  # actual distance of the EMS vehicle
    cav_lanes: tuple[int, ...] = ()  # lane of every CAV slot at t0 (-1: unused)
    overflow: int = 0  # queued vehicles drawn as CAVs beyond the slots: they drive as humans


def _snap(x: float, first: float, spacing: float, n: int) -> int:
    k = round((x - first) / spacing)
    return min(max(k, 0), n - 1)


def slot_and_shift(dist: float, first: float, spacing: float, n: int) -> tuple[int, float]:
    """(slot k, shift) that puts a vehicle at ``dist`` m before the stop line: k is the slot at
    or nearer the stop line (floor), shift = dist - slot_k in [0, spacing), or negative (down to
    -first) before the first slot. On a slot (within 1e-6 m) the shift is exactly 0.0.
    E.g. first 1, spacing 7.5: 16 -> (2, 0.0); 4.8 -> (0, 3.8); 0.4 -> (0, -0.6)."""
    k = min(max(math.floor((dist - first) / spacing + _ON_SLOT_M / spacing), 0), n - 1)
    shift = dist - (first + k * spacing)
    return k, 0.0 if abs(shift) < _ON_SLOT_M else shift


def _queue_distance(cfg: ScenarioConfig, x: float, what: str) -> tuple[int, float]:
    """(queue, distance before its stop line) of x: queue 0 before intersection 1, 1 before
    intersection 2. Raises ConfigError outside the queues (half a slot beyond the last)."""
    dmd = cfg.demand
    first, spacing = cfg.upstream_slot_x(0), cfg.slot_spacing
    if x < 0:
        if cfg.network.intersections < 2 or dmd.downstream_queue_slots == 0:
            raise ConfigError(
                f"{what} = {x} m is downstream of intersection 1: needs 2 intersections and a "
                "downstream queue (demand.downstream_queue_slots)"
            )
        dist2 = cfg.stop_line_gap + x  # downstream slots measured from stop line 2
        n = dmd.downstream_queue_slots
        if dist2 < 0 or dist2 > first + (n - 1) * spacing + spacing / 2:
            raise ConfigError(
                f"{what} = {x} m is outside the queue before intersection 2 "
                f"[{-cfg.stop_line_gap:g}, {cfg.downstream_slot_x(n - 1) + spacing / 2:g}] m "
                f"(stop line 2 is at {-cfg.stop_line_gap:g} m)"
            )
        return 1, dist2
    n = dmd.queue_slots
    if x > cfg.upstream_slot_x(n - 1) + spacing / 2:
        raise ConfigError(f"{what} = {x} m is beyond the queue ({n} slots)")
    return 0, x


@dataclass
class _Slots:
    """The queue slots of one start state: where slot k of a lane's queue stands, with the
    shifts that put the EMS vehicle and cav_0 exactly at d and x_a."""

    cfg: ScenarioConfig
    first: float  # m before the stop line of slot 0
    spacing: float  # m between slots
    sizes: dict[int, int]  # queue (0: before intersection 1, 1: before 2) -> its slots
    # (queue, lane) -> m the whole queue of that lane stands further back (the EMS vehicle's
    # and cav_0's lanes only: they stand exactly at d and x_a)
    shift: dict[tuple[int, int], float]

    def dist(self, q: int, lane: int, k: int) -> float:
        return self.first + k * self.spacing + self.shift.get((q, lane), 0.0)

    def x(self, q: int, lane: int, k: int) -> float:
        dist = self.dist(q, lane, k)
        return dist if q == 0 else -(self.cfg.stop_line_gap - dist)

    def positions(self) -> list[tuple[int, int, int]]:
        """Every (queue, lane, slot), queue by queue, lane by lane, front to back."""
        lanes = range(self.cfg.network.lanes)
        return [(q, lane, k) for q, n in self.sizes.items() for lane in lanes for k in range(n)]


def plan_start(
    cfg: ScenarioConfig, x_a: float, d: float, rng: np.random.Generator | None = None
) -> StartPlan:
    """Vehicles standing at t0. Raises ConfigError when the setting cannot be placed.
    ``rng`` draws the CAVs of ``agents.placement: penetration`` (the env's seeded RNG)."""
    slots, k_d = _queue_slots(cfg, d)
    positions = slots.positions()
    ems_at = (0, 0, k_d)
    cav_at, overflow = _place_cavs(cfg, slots, positions, ems_at, x_a, rng)
    _check_on_the_approach(cfg, slots)
    spawns, x_cav, lanes = _spawns(cfg, slots, positions, ems_at, cav_at)
    return StartPlan(tuple(spawns), tuple(x_cav), slots.dist(0, 0, k_d), tuple(lanes), overflow)


def _queue_slots(cfg: ScenarioConfig, d: float) -> tuple[_Slots, int]:
    """The queues' slots with the EMS vehicle's lane shifted to stand at ``d``, and the EMS
    vehicle's slot. Raises ConfigError for a ``d`` outside the right-lane queue."""
    dmd = cfg.demand
    first, spacing = cfg.upstream_slot_x(0), cfg.slot_spacing
    if d < 0 or d > cfg.upstream_slot_x(dmd.queue_slots - 1) + spacing / 2:
        raise ConfigError(
            f"d = {d} m is outside the right-lane queue [0, {cfg.upstream_slot_x(dmd.queue_slots - 1):g}] m"
        )
    k_d, shift_d = slot_and_shift(d, first, spacing, dmd.queue_slots)
    sizes = {0: dmd.queue_slots}
    if cfg.network.intersections >= 2 and dmd.downstream_queue_slots > 0:
        sizes[1] = dmd.downstream_queue_slots
    return _Slots(cfg, first, spacing, sizes, {(0, 0): shift_d}), k_d


def _place_cavs(cfg: ScenarioConfig, slots: _Slots, positions: list[tuple[int, int, int]],
                ems_at: tuple[int, int, int], x_a: float,
                rng: np.random.Generator | None) -> tuple[dict[tuple[int, int, int], int], int]:  # fmt: skip
    """((queue, lane, slot) -> agent slot index, overflow) by ``agents.placement``."""
    placement = cfg.agents.placement
    if placement == "spaced":
        return _spaced_cavs(cfg, slots, x_a)
    if placement == "placed":
        return _placed_cavs(cfg, slots, ems_at), 0
    return _penetration_cavs(cfg, slots, positions, ems_at, rng)


def _spaced_cavs(cfg: ScenarioConfig, slots: _Slots,
                 x_a: float) -> tuple[dict[tuple[int, int, int], int], int]:  # fmt: skip
    """cav_0 exactly at x_a (its lane's queue shifted), the others behind it; those the queue
    cannot hold (the 4-slot queue before intersection 2) drive as humans: their slots stay
    empty, counted as overflow."""
    ag = cfg.agents
    q, dist_a = _queue_distance(cfg, x_a, "x_a")
    n_slots = slots.sizes[q]
    k_a, slots.shift[(q, 1)] = slot_and_shift(dist_a, slots.first, slots.spacing, n_slots)
    ks = [k_a + i * ag.cav_spacing_slots for i in range(ag.num_cavs)]
    kept = [k for k in ks if k < n_slots]
    return {(q, 1, k): i for i, k in enumerate(kept)}, len(ks) - len(kept)


def _placed_cavs(cfg: ScenarioConfig, slots: _Slots,
                 ems_at: tuple[int, int, int]) -> dict[tuple[int, int, int], int]:  # fmt: skip
    """``agents.placed``: each CAV at the slot nearest its (lane, x)."""
    cav_at: dict[tuple[int, int, int], int] = {}
    for i, (lane, x) in enumerate(cfg.agents.placed):
        q, dist = _queue_distance(cfg, x, f"agents.placed[{i}] x")
        k = _snap(dist, slots.first, slots.spacing, slots.sizes[q])
        key = (q, int(lane), k)
        if key == ems_at or key in cav_at:
            raise ConfigError(f"agents.placed[{i}] = {(lane, x)} takes an occupied queue slot")
        cav_at[key] = i
    return cav_at


def _penetration_cavs(cfg: ScenarioConfig, slots: _Slots, positions: list[tuple[int, int, int]],
                      ems_at: tuple[int, int, int],
                      rng: np.random.Generator | None) -> tuple[dict[tuple[int, int, int], int], int]:  # fmt: skip
    """Penetration: a fixed draw order, slots to the front-most CAVs."""
    ag = cfg.agents
    if rng is None:
        raise ConfigError("agents.placement: penetration needs the env's RNG")
    drawn = [pos for pos in positions if pos != ems_at and rng.random() < ag.penetration]
    drawn.sort(key=lambda pos: (slots.x(*pos), pos[1]))
    return {pos: i for i, pos in enumerate(drawn[: ag.num_cavs])}, max(0, len(drawn) - ag.num_cavs)


def _check_on_the_approach(cfg: ScenarioConfig, slots: _Slots) -> None:
    """Raises ConfigError where an exact placement pushes a lane's last queued vehicle off the
    approach."""
    length, veh_length = cfg.network.approach_length, cfg.vehicles.length
    for (q, lane), s in slots.shift.items():
        back = slots.dist(q, lane, slots.sizes[q] - 1)
        if s > 0 and back + veh_length > length:
            raise ConfigError(
                f"placing {'d' if (q, lane) == (0, 0) else 'x_a'} exactly pushes the last queued "
                f"vehicle of lane {lane} to {back:g} m, off the {length:g} m approach "
                "(fewer demand queue slots, or a setting on a slot)"
            )


def _spawns(cfg: ScenarioConfig, slots: _Slots, positions: list[tuple[int, int, int]],
            ems_at: tuple[int, int, int], cav_at: dict[tuple[int, int, int], int],
            ) -> tuple[list[Spawn], list[float], list[int]]:  # fmt: skip
    """(a spawn per queue slot, x of every CAV slot, lane of every CAV slot)."""
    n_cavs, length = cfg.agents.num_cavs, cfg.network.approach_length
    spawns: list[Spawn] = []
    x_cav = [math.nan] * n_cavs
    lanes = [-1] * n_cavs
    for q, lane, k in positions:
        x, dist = slots.x(q, lane, k), slots.dist(q, lane, k)
        vid, vtype = f"q{q}_{lane}_{k}", "human"
        if (q, lane, k) == ems_at:
            vid, vtype = EMS_ID, "ems"
        elif (q, lane, k) in cav_at:
            i = cav_at[(q, lane, k)]
            vid, vtype = cav_id(i), "cav"
            x_cav[i], lanes[i] = round(x, 6), lane
        route = "corridor" if q == 0 else "corridor_from2"
        spawns.append(Spawn(vid, vtype, route, lane, round(x, 6), round(length - dist, 6)))
    return spawns, x_cav, lanes

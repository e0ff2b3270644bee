"""What the simulation adapter returns: one plain :class:`Snapshot` per step (and its parts),
the only view of SUMO the rest of the code reads. SUMO ids and sentinels stay in marl_ems.sim."""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple


class VehicleState(NamedTuple):
    """One tracked vehicle (EMS or CAV) in one step. Distances in m, speeds in m/s."""

    x: float  # corridor coordinate: m upstream of stop line 1 (negative: downstream of it)
    speed: float
    lane: int  # lane index, 0 = right
    lane_id: str
    leader_gap: float | None = None  # bumper-to-bumper gap minus minGap, None: no leader in range
    leader_speed: float | None = None
    follower_gap: float | None = None
    follower_speed: float | None = None


class Crossing(NamedTuple):
    intersection: int  # 0-based index along the corridor
    lane: int
    veh_id: str
    time: float  # s, interpolated moment the front bumper reached the stop-line detector


class Collision(NamedTuple):
    collider: str
    victim: str
    kind: str
    time: float


class LaneAreas(NamedTuple):
    """One signal's lane-area (E2) detectors in one step, per lane in ``SignalGeometry.e2_ids``
    order (approach, then lane); a lane no vehicle can enter has no detector and reads 0."""

    halting: tuple[int, ...]  # vehicles slower than 1.39 m/s (5 km/h, SUMO's E2 default)
    occupancy: tuple[float, ...]  # % of the detector's length occupied


class Snapshot(NamedTuple):
    """Everything the env, observations, rewards and metrics read about one step."""

    time: float  # s since t0 (the corridor green onset at intersection 1)
    vehicles: Mapping[str, VehicleState]  # tracked vehicles still in the network
    signals: tuple[str, ...]  # corridor through-movement state per intersection: 'G', 'y' or 'r'
    crossings: tuple[Crossing, ...]  # stop-line crossings this step (see read_crossings_at)
    collisions: tuple[Collision, ...]  # collisions SUMO detected during this step
    # Teleports started this step (read_events only, else 0; stays 0 with teleporting off).
    teleports: int
    # Every vehicle that left the network / was inserted this step (read_events only, else ()).
    arrived: tuple[str, ...]
    departed: tuple[str, ...]
    # With record_corridor: (veh_id, x, lane index, speed) of every vehicle on a corridor lane.
    corridor: tuple[tuple[str, float, int, float], ...] = ()
    # With signal agents: each signal's E2 detectors (else ()).
    lane_areas: tuple[LaneAreas, ...] = ()
    # With agents.spat and the fixed-time plan: per intersection, the time (s since t0) at
    # which the corridor movement's state (signals) next changes (else ()).
    signal_switch: tuple[float, ...] = ()
    # With count_humans: vehicles other than the tracked ones (EMS, CAVs) on the corridor's
    # lanes before the last intersection's exit road (the travel-time reward's w_humans term).
    corridor_humans: int = 0

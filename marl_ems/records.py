"""Per-episode records: the facts of every step that metrics are computed from.

``EpisodeRecord`` is plain data (lists and floats) built from the env's snapshots by a pure
function, and it round-trips through JSON, so metrics can be recomputed later from saved files.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from marl_ems.config import JUNCTION_CROSSING_M
from marl_ems.network import CorridorGeometry
from marl_ems.sim import Snapshot


@dataclass
class Track:
    """One tracked vehicle; nan where it was not in the network."""

    x: list[float] = field(default_factory=list)  # m upstream of stop line 1
    speed: list[float] = field(default_factory=list)  # m/s
    lane: list[int] = field(default_factory=list)  # lane index, -1 when absent


@dataclass
class EpisodeRecord:
    step_length: float
    stop_line_x: list[float]  # x of each corridor stop line
    exit_x: list[float]  # x where the road after each corridor intersection begins
    time: list[float] = field(default_factory=list)  # s since t0
    tracks: dict[str, Track] = field(default_factory=dict)
    signals: list[str] = field(default_factory=list)  # per step, one char per intersection
    crossings: list[tuple[int, int, str, float]] = field(default_factory=list)
    collisions: list[tuple[str, str, str, float]] = field(default_factory=list)
    teleports: int = 0
    # Human vehicles: (veh_id, depart time, arrival time or nan, free-flow route length in m).
    trips: list[tuple[str, float, float, float]] = field(default_factory=list)
    hard_brake_decel: float = 3.0  # m/s^2: a tracked vehicle braking harder counts as hard
    meta: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> EpisodeRecord:
        d = dict(d)
        d["tracks"] = {k: Track(**v) for k, v in d["tracks"].items()}
        d["crossings"] = [tuple(c) for c in d["crossings"]]
        d["collisions"] = [tuple(c) for c in d["collisions"]]
        d["trips"] = [tuple(t) for t in d.get("trips", [])]
        return cls(**d)


def record_from_snapshots(
    snapshots: list[Snapshot],
    geometry: CorridorGeometry,
    tracked: tuple[str, ...],
    step_length: float,
    start_x: dict[str, float] | None = None,
    hard_brake_decel: float = 3.0,
) -> EpisodeRecord:
    """Build the record of one episode. ``start_x``: corridor x of the vehicles standing at t0
    (the rest enter at the corridor entrance, or on a cross street)."""
    exit_x = [geometry.lane_x0[f"{it.exit_edge}_0"] for it in geometry.intersections]
    last_edge = geometry.edges[-1]
    end_x = geometry.lane_x0[f"{last_edge}_0"] - geometry.lane_length[f"{last_edge}_0"]
    entrance_x = geometry.lane_x0[f"{geometry.edges[0]}_0"]
    cross_m = 2 * geometry.approach_length + JUNCTION_CROSSING_M
    start_x = start_x or {}
    rec = EpisodeRecord(
        step_length=step_length,
        stop_line_x=[it.stop_line_x for it in geometry.intersections],
        exit_x=exit_x,
        hard_brake_decel=hard_brake_decel,
    )
    rec.tracks = {v: Track() for v in tracked}
    departs: dict[str, float] = {}
    arrives: dict[str, float] = {}
    for s in snapshots:
        rec.time.append(s.time)
        rec.signals.append("".join(s.signals))
        for vid, tr in rec.tracks.items():
            st = s.vehicles.get(vid)
            if st is None:
                tr.x.append(math.nan)
                tr.speed.append(math.nan)
                tr.lane.append(-1)
            else:
                tr.x.append(st.x)
                tr.speed.append(st.speed)
                tr.lane.append(st.lane)
        rec.crossings.extend((c.intersection, c.lane, c.veh_id, c.time) for c in s.crossings)
        rec.collisions.extend((c.collider, c.victim, c.kind, c.time) for c in s.collisions)
        rec.teleports += s.teleports
        # The standing queues are inserted at t0 (reported in the first snapshot, t = one step).
        t_dep = 0.0 if s is snapshots[0] else s.time
        for vid in s.departed:
            departs.setdefault(vid, t_dep)
        for vid in s.arrived:
            arrives.setdefault(vid, s.time)
    skip = set(tracked)
    for vid, t_dep in departs.items():
        if vid in skip:
            continue
        if vid in start_x:
            dist = start_x[vid] - end_x
        elif vid.startswith("cross"):
            dist = cross_m
        else:
            dist = entrance_x - end_x
        rec.trips.append((vid, t_dep, arrives.get(vid, math.nan), dist))
    return rec


def corridor_trajectories(snapshots: list[Snapshot]) -> dict[str, Any]:
    """Every corridor vehicle's (step, x, lane, speed) as flat arrays, for time-space diagrams
    (needs an env made with record_corridor=True)."""
    import numpy as np

    ids: dict[str, int] = {}
    step, veh, x, lane, speed = [], [], [], [], []
    for k, s in enumerate(snapshots):
        for vid, vx, vl, vs in s.corridor:
            step.append(k)
            veh.append(ids.setdefault(vid, len(ids)))
            x.append(vx)
            lane.append(vl)
            speed.append(vs)
    return {
        "time": np.array([s.time for s in snapshots], dtype=np.float64),
        "signals": np.array(["".join(s.signals) for s in snapshots]),
        "step": np.array(step, dtype=np.int32),
        "vehicle": np.array(veh, dtype=np.int32),
        "x": np.array(x, dtype=np.float32),
        "lane": np.array(lane, dtype=np.int8),
        "speed": np.array(speed, dtype=np.float32),
        "vehicle_ids": np.array(list(ids)),
    }

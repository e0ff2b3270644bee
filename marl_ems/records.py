"""Per-episode records: the facts of every step that metrics are computed from.

``EpisodeRecord`` is plain data (lists and floats) built from the env's snapshots by a pure
function, and it round-trips through JSON, so metrics can be recomputed later from saved files.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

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
    meta: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> EpisodeRecord:
        d = dict(d)
        d["tracks"] = {k: Track(**v) for k, v in d["tracks"].items()}
        d["crossings"] = [tuple(c) for c in d["crossings"]]
        d["collisions"] = [tuple(c) for c in d["collisions"]]
        return cls(**d)


def record_from_snapshots(
    snapshots: list[Snapshot],
    geometry: CorridorGeometry,
    tracked: tuple[str, ...],
    step_length: float,
) -> EpisodeRecord:
    exit_x = [geometry.lane_x0[f"{it.exit_edge}_0"] for it in geometry.intersections]
    rec = EpisodeRecord(
        step_length=step_length,
        stop_line_x=[it.stop_line_x for it in geometry.intersections],
        exit_x=exit_x,
    )
    rec.tracks = {v: Track() for v in tracked}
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
    return rec

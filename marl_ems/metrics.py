"""Metrics as the paper defines them, pure functions of an ``EpisodeRecord``."""

from __future__ import annotations

import math

from marl_ems.records import EpisodeRecord, Track


def passage_time(time: list[float], track: Track, x_line: float) -> float:
    """First moment (s since t0) the vehicle's front reaches ``x_line`` (moving downstream),
    linearly interpolated between the two steps around it; nan if it never does during the
    record or was already past the line when first seen. A vehicle that left the network (nan
    after being seen upstream of the line) is taken to pass it in the step it vanished."""
    prev_t = prev_x = None
    for t, x in zip(time, track.x, strict=True):
        if math.isnan(x):
            if prev_x is not None:
                return t
            continue
        if x <= x_line:
            if prev_x is None:
                return math.nan
            return prev_t + (prev_x - x_line) / (prev_x - x) * (t - prev_t)
        prev_t, prev_x = t, x
    return math.nan


def passage_times(rec: EpisodeRecord, veh_id: str) -> list[float]:
    """t_end per corridor intersection: when the vehicle enters the road after it."""
    track = rec.tracks[veh_id]
    return [passage_time(rec.time, track, x) for x in rec.exit_x]

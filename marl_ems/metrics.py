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


def green_end(rec: EpisodeRecord, k: int, after: float) -> float:
    """End of the corridor green at intersection k that is running at time ``after``: the time
    of the first step at or after it whose state is not green (step resolution); inf if the
    record ends in green."""
    for t, sig in zip(rec.time, rec.signals, strict=True):
        if t >= after and sig[k] != "G":
            return t
    return math.inf


def green_start(rec: EpisodeRecord, k: int, at: float) -> float:
    """Start of the corridor green at intersection k that runs at time ``at`` (step
    resolution; t0 = 0 for the green that starts the episode)."""
    start = 0.0
    for t, sig in zip(rec.time, rec.signals, strict=True):
        if t > at:
            break
        if sig[k] != "G":
            start = t
    return start


def throughput(rec: EpisodeRecord, k: int, disruptor: str = "ems") -> tuple[float, int]:
    """q_inter = N / sum(h_i) (paper Eq. 3) at corridor intersection k, in veh/h per lane.

    The N vehicles whose front crosses the stop line after the disruptor (the EMS vehicle)
    within the same green phase; h_i is vehicle i's time headway: the time since the previous
    crossing in its lane (the EMS vehicle's included; the green's start if the lane had none),
    as traffic engineers measure headways. Returns (q, N); q is nan when the EMS vehicle never
    crossed or nobody followed it in that green.
    """
    t_ems = next((t for (i, _, v, t) in rec.crossings if i == k and v == disruptor), math.nan)
    if math.isnan(t_ems):
        return math.nan, 0
    end = green_end(rec, k, t_ems)
    begin = green_start(rec, k, t_ems)
    prev: dict[int, float] = {}
    n, total = 0, 0.0
    for i, lane, v, t in sorted(rec.crossings, key=lambda c: c[3]):
        if i != k or t < begin:
            continue
        if t > end:
            break
        if v != disruptor and t > t_ems:
            n += 1
            total += t - prev.get(lane, begin)
        prev[lane] = t
    if n == 0:
        return math.nan, 0
    return 3600.0 * n / total, n


def human_travel(rec: EpisodeRecord, speed_limit: float) -> dict[str, float]:
    """Mean travel time and delay (travel time minus route length / speed limit) of the human
    vehicles that entered and left the network within the record; how many were still in it."""
    done = [(arr - dep, dist) for (_, dep, arr, dist) in rec.trips if not math.isnan(arr)]
    n_open = sum(1 for t in rec.trips if math.isnan(t[2]))
    if not done:
        return {
            "human_tt": math.nan,
            "human_delay": math.nan,
            "humans_done": 0,
            "humans_open": n_open,
        }
    tt = [t for t, _ in done]
    delay = [t - dist / speed_limit for t, dist in done]
    return {
        "human_tt": sum(tt) / len(tt),
        "human_delay": sum(delay) / len(delay),
        "humans_done": len(done),
        "humans_open": n_open,
    }


def stops(track: Track, moving: float = 0.1) -> int:
    """Times the vehicle came to a stop (speed below ``moving`` m/s) after having moved."""
    n, was_moving = 0, False
    for v in track.speed:
        if math.isnan(v):
            continue
        if v >= moving:
            was_moving = True
        elif was_moving:
            n += 1
            was_moving = False
    return n


def lane_changes(track: Track) -> int:
    """Lane changes of a tracked vehicle (consecutive steps in the network, lane index changed)."""
    seen = [ln for ln in track.lane if ln >= 0]
    return sum(1 for a, b in zip(seen, seen[1:], strict=False) if a != b)


def hard_brakes(rec: EpisodeRecord) -> int:
    """Steps in which a tracked vehicle (EMS vehicle, CAVs) braked harder than the vTypes'
    decel, i.e. SUMO's emergency braking."""
    n = 0
    limit = rec.hard_brake_decel + 1e-6
    for tr in rec.tracks.values():
        for a, b in zip(tr.speed, tr.speed[1:], strict=False):
            if not (math.isnan(a) or math.isnan(b)) and (a - b) / rec.step_length > limit:
                n += 1
    return n


def collision_pairs(rec: EpisodeRecord) -> int:
    """Collisions from SUMO's records, each pair of vehicles counted once."""
    return len({frozenset((c[0], c[1])) for c in rec.collisions})


def episode_metrics(
    rec: EpisodeRecord, cavs: tuple[str, ...], speed_limit: float
) -> dict[str, float]:
    """One tidy row of every metric of an episode (times in s since t0, throughput in veh/h)."""
    n = len(rec.exit_x)
    t_ev = passage_times(rec, "ems")
    row: dict[str, float] = {
        "T_ev": t_ev[-1],
        "ems_passed": not math.isnan(t_ev[-1]),
    }
    cav_t = {c: passage_times(rec, c) for c in cavs}
    row["T_cav"] = cav_t[cavs[0]][-1] if cavs else math.nan
    row["cav_passed"] = not math.isnan(row["T_cav"])
    # Censored at the window's end: a vehicle that never passed counts as passing at the end
    # (a lower bound), so averages cannot improve by leaving vehicles stuck.
    end = rec.time[-1] if rec.time else math.nan
    row["T_ev_c"] = end if math.isnan(row["T_ev"]) else row["T_ev"]
    row["T_cav_c"] = end if math.isnan(row["T_cav"]) else row["T_cav"]
    for k in range(n):
        row[f"T_ev_{k + 1}"] = t_ev[k]
        row[f"T_cav_{k + 1}"] = cav_t[cavs[0]][k] if cavs else math.nan
        q, count = throughput(rec, k)
        row[f"q_{k + 1}"] = q
        row[f"N_{k + 1}"] = count
    # Headline throughput: at the corridor's last intersection, where the CAV's followers meet
    # the disruption in both of the paper's named settings.
    row["q"] = row[f"q_{n}"]
    row.update(human_travel(rec, speed_limit))
    row["ems_stops"] = stops(rec.tracks["ems"])
    row["ems_lane_changes"] = lane_changes(rec.tracks["ems"])
    row["collisions"] = collision_pairs(rec)
    row["hard_brakes"] = hard_brakes(rec)
    row["teleports"] = rec.teleports
    return row


# What a sweep row reports of the signals (the episode summary's sums and counts, all signals
# added up): cross-street stopped delay (veh s) and halting (veh steps), halting on every
# approach (veh steps), preemptions (early greens + green extensions with the EMS vehicle in
# range), advances refused during a minimum green and greens ended at the maximum.
SIGNAL_COLUMNS = ("cross_delay", "cross_queue", "queue", "preemptions", "early_greens",
                  "green_extensions", "advances", "refused_advances", "forced_advances")  # fmt: skip


def signal_metrics(summary: dict[str, float]) -> dict[str, float]:
    """A row's signal columns from an episode summary's signal keys (0 where absent)."""
    return {k: float(summary.get(k, 0.0)) for k in SIGNAL_COLUMNS}

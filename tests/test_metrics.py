"""Metrics on hand-built records: known crossings give known throughput, and so on."""

from __future__ import annotations

import math

import pytest

from marl_ems.metrics import (
    collision_pairs,
    episode_metrics,
    green_end,
    green_start,
    hard_brakes,
    human_travel,
    passage_time,
    passage_times,
    stops,
    throughput,
)
from marl_ems.records import EpisodeRecord, Track


def record(**kw) -> EpisodeRecord:
    rec = EpisodeRecord(step_length=0.5, stop_line_x=[0.0], exit_x=[-20.8])
    rec.time = [0.5 * k for k in range(1, 81)]  # 0.5 .. 40 s
    rec.signals = ["G" if t <= 31.0 else "y" for t in rec.time]
    for k, v in kw.items():
        setattr(rec, k, v)
    return rec


def test_passage_time_interpolates_between_steps():
    time = [1.0, 1.5, 2.0]
    assert passage_time(time, Track(x=[5.0, -1.0, -7.0]), 0.0) == pytest.approx(1.0 + 5 / 6 * 0.5)
    assert math.isnan(passage_time(time, Track(x=[5.0, 4.0, 3.0]), 0.0))  # never
    assert math.isnan(passage_time(time, Track(x=[-5.0, -6.0, -7.0]), 0.0))  # already past
    assert passage_time(time, Track(x=[5.0, math.nan, math.nan]), 0.0) == 1.5  # left the network


def test_passage_times_per_intersection():
    rec = record()
    rec.tracks = {"ems": Track(x=[10.0 - 2.0 * k for k in range(80)])}
    # x = -20.8 first reached between k = 15 (x=-20) and k = 16 (x=-22): t = 8.0 + 0.4 * 0.5
    assert passage_times(rec, "ems") == [pytest.approx(8.2)]


def test_green_end_and_start():
    rec = record()
    assert green_end(rec, 0, 10.0) == 31.5
    assert green_start(rec, 0, 10.0) == 0.0
    assert math.isinf(green_end(record(signals=["G"] * 80), 0, 1.0))


def test_throughput_known_crossings():
    # EMS crosses at 10 s in lane 0; lane 0 before it: a vehicle at 8 s.
    crossings = [
        (0, 0, "a", 8.0), (0, 0, "ems", 10.0),
        (0, 0, "b", 12.0), (0, 0, "c", 14.0),   # headways 2, 2 (b after the EMS)
        (0, 1, "d", 9.0), (0, 1, "e", 11.0),    # e: headway 2 to d
        (0, 1, "late", 33.0),                   # after the green: not counted
    ]  # fmt: skip
    q, n = throughput(record(crossings=crossings), 0)
    assert n == 3
    assert q == pytest.approx(3600 * 3 / (2 + 2 + 2))  # 1800 veh/h per lane


def test_throughput_first_in_lane_measured_from_green_start_and_missing_ems():
    crossings = [(0, 0, "ems", 10.0), (0, 1, "x", 12.0)]
    q, n = throughput(record(crossings=crossings), 0)
    assert n == 1 and q == pytest.approx(3600 / 12.0)  # lane 1 had nobody since t0
    q, n = throughput(record(crossings=[(0, 0, "a", 3.0)]), 0)
    assert math.isnan(q) and n == 0


def test_human_travel_and_delay():
    trips = [("a", 0.0, 40.0, 300.0), ("b", 5.0, 35.0, 300.0), ("c", 10.0, math.nan, 300.0)]
    m = human_travel(record(trips=trips), speed_limit=15.0)
    assert m["human_tt"] == 35.0 and m["human_delay"] == 15.0  # 300 m at 15 m/s = 20 s
    assert m["humans_done"] == 2 and m["humans_open"] == 1


def test_lane_changes():
    from marl_ems.metrics import lane_changes

    assert lane_changes(Track(lane=[0, 0, 1, 1, -1, -1])) == 1
    assert lane_changes(Track(lane=[0, 1, 0, -1])) == 2


def test_stops_hard_brakes_and_collision_pairs():
    assert stops(Track(speed=[0.0, 2.0, 5.0, 0.05, 0.0, 3.0, 0.0])) == 2
    rec = record()
    rec.tracks = {"ems": Track(speed=[10.0, 8.5, 5.0, 5.0])}  # -3 m/s^2 ok, -7 m/s^2 hard
    assert hard_brakes(rec) == 1
    rec.collisions = [
        ("a", "b", "collision", 1.0),
        ("b", "a", "collision", 1.5),
        ("c", "d", "x", 2.0),
    ]
    assert collision_pairs(rec) == 2


def test_episode_row_records_an_ems_that_never_passes():
    rec = record()
    rec.tracks = {
        "ems": Track(x=[50.0] * 80, speed=[0.0] * 80),
        "cav_0": Track(x=[30.0] * 80, speed=[0.0] * 80),
    }
    row = episode_metrics(rec, ("cav_0",), 15.0)
    assert row["ems_passed"] is False and math.isnan(row["T_ev"]) and math.isnan(row["q"])


def test_target_check_on_hand_rows():
    from marl_ems.summary import target_check

    def row(c, ev, cav, q, coll=0):
        return {"controller": c, "T_ev_c": ev, "T_cav_c": cav, "q": q, "collisions": coll}

    rows = [row("shockwave", 20.0, 30.0, 1500.0), row("shockwave", 22.0, 30.0, 1500.0),
            row("rl", 21.1, 27.0, 1600.0), row("rl", 21.1, 27.4, 1500.0)]  # fmt: skip
    t = target_check(rows, "rl")
    # positive = better: EMS 21.1 vs 21.0: -0.476 % (within 1 %: kept); CAV 27.2 vs 30:
    # +9.33 % (cut); q 1550 vs 1500: +3.33 %
    assert t["T_ev_pct"] == pytest.approx(-0.47619, abs=1e-4) and t["ems_kept"]
    assert t["T_cav_pct"] == pytest.approx(9.3333, abs=1e-4) and t["cav_cut"]
    assert t["q_pct"] == pytest.approx(3.3333, abs=1e-4) and t["q_raised"] and t["met"]
    rows[2] = row("rl", 21.4, 27.0, 1600.0)  # EMS 21.25: +1.19 %: not kept
    assert not target_check(rows, "rl")["ems_kept"] and not target_check(rows, "rl")["met"]
    rows[2] = row("rl", 21.1, 27.0, 1600.0, coll=1)
    assert target_check(rows, "rl")["cav_cut"] and not target_check(rows, "rl")["met"]


def test_same_rows_on_hand_rows():
    from marl_ems.summary import same_rows

    def row(c, setting, seed, ev, cav=10.0, q=float("nan")):
        return {
            "controller": c,
            "setting": setting,
            "seed": seed,
            "T_ev_c": ev,
            "T_cav_c": cav,
            "q": q,
        }

    rows = [
        row("idle", 0, 0, 14.2),
        row("idle", 1, 0, 15.0),
        row("rl", 0, 0, 14.2),
        row("rl", 1, 0, 15.0),
    ]
    assert same_rows(rows, "rl", "idle")  # q nan in both counts as equal
    rows[3] = row("rl", 1, 0, 15.1)
    assert not same_rows(rows, "rl", "idle")
    assert not same_rows(rows, "rl", "shockwave")  # nothing shared

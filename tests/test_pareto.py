"""The search's Pareto front and figure from hand-made trials.csv / references.csv files."""

from __future__ import annotations

import math

import pytest

from marl_ems.analysis.pareto import (
    pareto_data,
    pareto_front,
    plot_pareto,
    read_references,
    read_trials,
)

TRIALS = """trial,status,T_ev,T_cav,q,collisions,score,steps,param:reward.nu1,param:ppo.lr
t0,TERMINATED,20.0,30.0,1800,0,3.0,4000,1.0,0.0003
t1,TERMINATED,22.0,25.0,1750,0,2.0,4000,0.5,0.0003
t2,EARLY_STOPPED,21.0,31.0,1700,0,5.0,2000,0.1,0.001
t3,TERMINATED,25.0,25.0,1790,1,4.0,4000,0.9,0.0003
t4,TERMINATED,19.0,40.0,1600,0,6.0,4000,2,0.0003
t5,ERROR,nan,nan,nan,0,nan,0,0.3,0.0003
"""
REFS = """controller,T_ev,T_cav,q
idle,24.0,20.0,1900
shockwave,21.0,33.0,1500
oracle,18.0,22.0,nan
"""


def test_front_on_hand_points():
    # (21, 31) is dominated by (20, 30); (25, 25) by (22, 25) (same CAV time, more EMS time);
    # the two (22, 25) are equal, so neither dominates the other: both stay.
    pts = [(20, 30), (22, 25), (21, 31), (25, 25), (19, 40), (22, 25)]
    assert pareto_front(pts) == [4, 0, 1, 5]
    assert pareto_front([]) == []
    assert pareto_front([(1.0, 1.0)]) == [0]


def test_pareto_data_from_files(tmp_path):
    (tmp_path / "trials.csv").write_text(TRIALS)
    (tmp_path / "references.csv").write_text(REFS)
    trials = read_trials(tmp_path / "trials.csv")
    assert trials[0]["trial"] == "t0" and trials[0]["status"] == "TERMINATED"
    assert trials[0]["param:ppo.lr"] == pytest.approx(3e-4) and trials[4]["param:reward.nu1"] == 2
    assert math.isnan(trials[5]["T_ev"]) and trials[5]["steps"] == 0
    data = pareto_data(trials, read_references(tmp_path / "references.csv"))
    assert data["n_trials"] == 6 and len(data["points"]) == 5  # the ERROR trial has no times
    assert [p["trial"] for p in data["front"]] == ["t4", "t0", "t1"]
    assert data["best"]["trial"] == "t1"  # lowest score 2.0
    assert data["by_status"] == {"TERMINATED": 4, "EARLY_STOPPED": 1, "ERROR": 1}
    sw = data["references"]["shockwave"]
    assert {k: sw[k] for k in ("T_ev", "T_cav", "q")} == {"T_ev": 21.0, "T_cav": 33.0, "q": 1500.0}
    assert math.isnan(sw["human_tt"])  # a references.csv without the column
    paths = plot_pareto(data, "t", tmp_path / "pareto")
    assert [p.suffix for p in paths] == [".png", ".svg"] and paths[0].stat().st_size > 1000


def test_bad_files_are_named(tmp_path):
    (tmp_path / "trials.csv").write_text("trial,status,T_ev\nt0,TERMINATED,20\n")
    with pytest.raises(ValueError, match="missing column.*T_cav"):
        read_trials(tmp_path / "trials.csv")
    (tmp_path / "t2.csv").write_text(TRIALS.replace("20.0,30.0", "fast,30.0"))
    with pytest.raises(ValueError, match="t2.csv, line 2"):
        read_trials(tmp_path / "t2.csv")
    with pytest.raises(ValueError, match="no such file"):
        read_references(tmp_path / "none.csv")


def test_front_over_humans_travel_time_for_several_cavs():
    trials = [
        {"trial": "a", "status": "TERMINATED", "T_ev": 30.0, "T_cav": 9.0, "human_tt": 63.0,
         "q": 1800.0, "score": 30.0, "collisions": 0},
        {"trial": "b", "status": "TERMINATED", "T_ev": 32.0, "T_cav": 8.0, "human_tt": 64.0,
         "q": 1800.0, "score": 32.0, "collisions": 0},
        {"trial": "c", "status": "TERMINATED", "T_ev": 34.0, "T_cav": 9.0, "human_tt": 62.0,
         "q": 1800.0, "score": 34.0, "collisions": 0},
    ]  # fmt: skip
    data = pareto_data(trials, [], y="human_tt")
    # b (32, 64) is dominated by a (30, 63); a and c trade EMS time for the humans' time
    assert [p["trial"] for p in data["front"]] == ["a", "c"] and data["y"] == "human_tt"
    # over the CAV's time b is on the front instead of c
    assert [p["trial"] for p in pareto_data(trials, [])["front"]] == ["a", "b"]


EPISODES = """controller,setting,seed,T_ev_c,T_cav_c,q,human_tt,collisions,ems_passed
shockwave,0,0,21.0,33.0,1500,30.0,0,True
shockwave,1,0,21.0,33.0,1500,30.0,0,True
hold:4,0,0,24.0,21.0,1800,29.0,0,True
hold:4,1,0,23.0,20.0,1800,29.0,0,True
hold:30,0,0,20.0,40.0,1400,31.0,0,True
hold:30,1,0,21.0,38.0,1400,31.0,0,True
"""


def test_the_hold_family_joins_the_figure_only_on_the_references_settings(tmp_path):
    """report.search_holds: hold:T means (by hand: hold:4 23.5 s / 20.5 s, hold:30 20.5 s /
    39 s) in T's order, drawn as one line; left out with a note where the sweep's shockwave
    means are not references.csv's (other settings or seeds)."""
    from marl_ems.analysis.report import search_holds

    csv_path = tmp_path / "episodes.csv"
    csv_path.write_text(EPISODES)
    (tmp_path / "references.csv").write_text(REFS)
    refs = read_references(tmp_path / "references.csv")
    holds, note = search_holds(csv_path, refs)
    assert [h["controller"] for h in holds] == ["hold:4", "hold:30"]
    assert (holds[0]["T_ev"], holds[0]["T_cav"]) == (23.5, 20.5)
    assert (holds[1]["T_ev"], holds[1]["T_cav"]) == (20.5, 39.0)
    assert "T = 4, 30 s" in note
    (tmp_path / "trials.csv").write_text(TRIALS)
    data = pareto_data(read_trials(tmp_path / "trials.csv"), refs, holds=holds)
    assert data["holds"] == holds
    plot_pareto(data, "t", tmp_path / "pareto")
    other = REFS.replace("shockwave,21.0,33.0", "shockwave,21.5,33.0")
    (tmp_path / "references.csv").write_text(other)
    holds, note = search_holds(csv_path, read_references(tmp_path / "references.csv"))
    assert holds == [] and "left out" in note
    assert search_holds(None, refs) == ([], "")

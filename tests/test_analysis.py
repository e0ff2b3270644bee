"""Figures and tables from small hand-made result files: cells, signs, significance marks."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from marl_ems.analysis.figures import heatmap_data, plot_heatmap
from marl_ems.results import read_rows, rows_to_csv
from marl_ems.summary import compare, mean_ci, pct_better, summary_table


def row(controller, setting, x_a, d, seed, T_cav, T_ev=20.0, q=1800.0, **kw):
    r = dict(scenario="s", controller=controller, setting=setting, x_a_req=x_a, d_req=d, seed=seed,
             x_a=x_a, d=d, sumo_seed=seed, steps=240, T_cav=T_cav, T_ev=T_ev, T_cav_c=T_cav,
             T_ev_c=T_ev, q=q, collisions=0, ems_passed=True, cav_passed=True)  # fmt: skip
    r.update(kw)
    return r


@pytest.fixture
def rows(tmp_path):
    rs = []
    for seed, noise in enumerate((-0.5, 0.0, 0.5)):
        # setting 0: DRL clearly better on CAV time (20 vs 30 s); setting 1: a tie within noise;
        # setting 2: DRL worse on throughput.
        rs += [
            row("rl:p", 0, 1.0, 16.0, seed, 20.0 + noise),
            row("shockwave", 0, 1.0, 16.0, seed, 30.0),
        ]
        rs += [
            row("rl:p", 1, 16.0, 16.0, seed, 30.0 + 3 * noise),
            row("shockwave", 1, 16.0, 16.0, seed, 30.0),
        ]
        rs += [
            row("rl:p", 2, 1.0, 31.0, seed, 40.0, q=1500.0),
            row("shockwave", 2, 1.0, 31.0, seed, 40.0, q=2000.0),
        ]
    path = tmp_path / "episodes.csv"
    cols = list(rs[0])
    path.write_text(rows_to_csv(rs, cols))
    return read_rows(path)  # through the same reader the report uses


def test_sign_convention_and_cells(rows):
    data = heatmap_data(rows, "rl:p", "shockwave", "T_cav")
    assert data.x_a == [1.0, 16.0] and data.d == [16.0, 31.0]
    # (d=16, x_a=1): (30 - 20) / 30 = +33.3 %, DRL better -> positive
    assert data.pct[0, 0] == pytest.approx(100 / 3)
    assert data.pct[0, 1] == pytest.approx(0.0)
    assert data.pct[1, 0] == pytest.approx(0.0)
    assert math.isnan(data.pct[1, 1])  # no such setting
    q = heatmap_data(rows, "rl:p", "shockwave", "q")
    assert q.pct[1, 0] == pytest.approx(-25.0)  # less throughput is worse: negative


def test_significance_marks(rows):
    data = heatmap_data(rows, "rl:p", "shockwave", "T_cav")
    assert data.significant[0, 0]  # 33 % +- 5 % excludes 0
    assert not data.significant[0, 1]  # the tie is within the seed-to-seed interval
    cells = {c.setting: c for c in compare(rows, "rl:p", "shockwave", "T_cav_c")}
    assert cells[0].ci == pytest.approx(
        4.303 * np.std([100 * 10.5 / 30, 100 * 10 / 30, 100 * 9.5 / 30], ddof=1) / math.sqrt(3)
    )


def test_summary_table(rows):
    s = summary_table(rows, "rl:p", "shockwave")
    assert s["settings"] == 3
    assert s["T_cav_pct_mean"] == pytest.approx((100 / 3 + 0 + 0) / 3)
    assert s["T_cav_25pct_settings"] == 1
    assert s["q_pct_mean"] == pytest.approx(-25 / 3)
    assert s["collisions"] == 0


def test_stats_helpers():
    m, ci, n = mean_ci([1.0, 2.0, 3.0])
    assert (m, n) == (2.0, 3) and ci == pytest.approx(4.303 * 1.0 / math.sqrt(3))
    assert pct_better(20.0, 25.0, "T_cav") == pytest.approx(20.0)
    assert pct_better(2000.0, 1600.0, "q") == pytest.approx(25.0)
    assert math.isnan(pct_better(math.nan, 1.0, "T_cav"))


def test_heatmap_files_written(rows, tmp_path):
    paths = plot_heatmap(heatmap_data(rows, "rl:p", "shockwave", "T_cav"), "t", tmp_path / "h")
    assert [p.suffix for p in paths] == [".png", ".svg"] and all(
        p.stat().st_size > 1000 for p in paths
    )


def test_reproduce_quick_end_to_end(tmp_path):
    from marl_ems.reproduce import reproduce

    md = reproduce(quick=True, out=tmp_path / "report", results=tmp_path / "results")
    text = md.read_text()
    links = re.findall(r"!\[[^\]]*\]\((figures/[^)]+)\)", text)
    assert links and all((md.parent / link).exists() for link in links)
    assert any("timespace" in link for link in links) and any("heatmap" in link for link in links)
    assert "## The paper's claims: verdicts" in text and "- paper_1x2: " in text
    assert text.count("### The paper vs the project") == 2
    assert text.count("### Search") == 3  # both scenarios and the penetration config
    assert "x_a = -191 m" in text  # the failure case's row, named by the paper's value
    html = (md.parent / "index.html").read_text()
    assert html.count("data:image/png;base64,") == len(links)
    for scen in ("paper_1x1", "paper_1x2"):
        assert (tmp_path / "results" / "quick" / scen / "episodes.csv").exists()


def test_timespace_for_a_chosen_setting(tmp_path):
    from marl_ems.analysis.figures import time_space_data
    from marl_ems.timespace import timespace

    paths = timespace("paper_1x1", 16.0, 46.0, ["shockwave", "idle"], tmp_path, workers=1)
    assert [p.suffix for p in paths] == [".png", ".svg"]
    npz = tmp_path / "results" / "16_46" / "paper_1x1" / "trajectories" / "shockwave_set0_seed0.npz"
    data = time_space_data(npz, [0.0])
    assert "ems" in data.tracks and "cav_0" in data.tracks
    t, dist, lane = data.tracks["cav_0"]
    assert dist[0] == pytest.approx(175.0 - 16.0) and set(lane) == {1}
    # the shockwave CAV (x_a = 16 <= x_L = 37.4) holds until the EMS vehicle has changed lanes
    t_ev, _, ems_lane = data.tracks["ems"]
    change = t_ev[np.argmax(ems_lane == 1)]
    assert np.all(np.diff(dist[t < change - 0.5]) == 0)


def test_setting_labels_name_requested_and_placed():
    from marl_ems.analysis.figures import setting_label, value_label

    assert value_label(-191.0, [-187.3]) == "-191 m (placed -187.3 m)"
    assert value_label(1.0, [1.0000001, 1.0]) == "1 m"  # closer than 0.05 m reads as asked
    assert value_label(-191.0, [-187.3, -186.0], "") == "-191 (placed -187.3 / -186)"
    rows = [row("idle", 0, -187.3, 8.5, 0, 5.0, x_a_req=-191.0),
            row("idle", 1, 16.0, 31.0, 0, 5.0)]  # fmt: skip
    assert setting_label(rows, -191.0, 8.5) == "x_a = -191 m (placed -187.3 m), d = 8.5 m"
    assert setting_label(rows, 16.0, 31.0) == "x_a = 16 m, d = 31 m"


def test_heatmap_cells_sit_at_the_requested_setting():
    # -191 was placed at -187.3 (a queue slot), where another setting asked for -187.3: the
    # heatmap keeps two columns, named by the paper's value and the placed one.
    rows = []
    for c, t in (("rl:p", 10.0), ("shockwave", 20.0)):
        rows += [row(c, 0, -187.3, 8.5, 0, t, x_a_req=-191.0),
                 row(c, 1, -187.3, 31.0, 0, t)]  # fmt: skip
    data = heatmap_data(rows, "rl:p", "shockwave", "T_cav")
    assert data.x_a == [-191.0, -187.3] and data.d == [8.5, 31.0]
    assert data.x_labels == ["-191 (placed -187.3)", "-187.3"] and data.d_labels == ["8.5", "31"]
    assert data.pct[0, 0] == pytest.approx(50.0) and math.isnan(data.pct[0, 1])


def test_report_tables_and_search_without_sumo(tmp_path):
    """write_report on hand-made results: the claims table heads the section, the Search
    subsection draws a shipped search and says when none is shipped."""
    from marl_ems.analysis.report import write_report
    from marl_ems.config import load_scenario

    rs = []
    grid = [(1.0, 16.0), (-191.0, 8.5)]
    for c, t in (("rl:p", 15.0), ("shockwave", 20.0), ("idle", 18.0), ("oracle", 12.0)):
        for s, (x_a, d) in enumerate(grid):
            for seed in range(2):
                placed = -187.3 if x_a == -191.0 else x_a
                rs.append(row(c, s, placed, d, seed, t + seed, x_a_req=x_a, human_delay=5.0))
    sweeps = {}
    for scen in ("paper_1x1", "paper_1x2"):
        res = tmp_path / "results" / scen
        res.mkdir(parents=True)
        (res / "episodes.csv").write_text(rows_to_csv(rs, list(rs[0])))
        sweeps[scen] = {"csv": res / "episodes.csv", "grid": grid, "cfg": load_scenario(scen),
                        "controllers": ["rl:p", "shockwave", "idle", "oracle"]}  # fmt: skip
    search = tmp_path / "search" / "paper_1x2"
    search.mkdir(parents=True)
    (search / "trials.csv").write_text(
        "trial,status,T_ev,T_cav,q,collisions,score,steps,param:reward.nu1\n"
        "a_00000,TERMINATED,20,30,1800,0,2.5,4000,0.5\n"
        "a_00001,ERROR,nan,nan,nan,0,nan,0,1.0\n"
    )
    (search / "references.csv").write_text("controller,T_ev,T_cav,q\nshockwave,21,33,1500\n")
    md = write_report(sweeps, tmp_path / "report", "test", 1.0, search_root=tmp_path / "search")
    text = md.read_text()
    sec = text.split("## paper_1x2", 1)[1]
    assert sec.index("### The paper vs the project") < sec.index("### Means over the grid")
    assert "2 trials (1 ERROR, 1 TERMINATED)" in sec and "`reward.nu1` = 0.5" in sec
    assert (
        "figures/paper_1x2_pareto.png" in sec
        and (md.parent / "figures/paper_1x2_pareto.png").exists()
    )
    assert "No search shipped" in text.split("## paper_1x2", 1)[0]
    # the claims table names the failure case by the paper's value and the placed one
    assert "x_a = -191 m (placed -187.3 m), d = 8.5 m" in sec
    top = text.split("## paper_1x1", 1)[0]
    assert "- paper_1x1: " in top and "- paper_1x2: " in top

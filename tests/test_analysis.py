"""Figures and tables from small hand-made result files: cells, signs, significance marks."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from marl_ems.analysis.figures import heatmap_data, plot_heatmap
from marl_ems.evaluate import read_rows, rows_to_csv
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
    from marl_ems.analysis.report import reproduce

    md = reproduce(quick=True, out=tmp_path / "report", results=tmp_path / "results")
    text = md.read_text()
    links = re.findall(r"!\[[^\]]*\]\((figures/[^)]+)\)", text)
    assert links and all((md.parent / link).exists() for link in links)
    assert any("timespace" in link for link in links) and any("heatmap" in link for link in links)
    assert "Paper (reported" in text
    html = (md.parent / "index.html").read_text()
    assert html.count("data:image/png;base64,") == len(links)
    for scen in ("paper_1x1", "paper_1x2"):
        assert (tmp_path / "results" / "quick" / scen / "episodes.csv").exists()


def test_timespace_for_a_chosen_setting(tmp_path):
    from marl_ems.analysis.figures import time_space_data
    from marl_ems.analysis.report import timespace

    paths = timespace("paper_1x1", 16.0, 46.0, ["shockwave", "idle"], tmp_path, workers=1)
    assert [p.suffix for p in paths] == [".png", ".svg"]
    npz = tmp_path / "results" / "paper_1x1" / "trajectories" / "shockwave_set0_seed0.npz"
    data = time_space_data(npz, [0.0])
    assert "ems" in data.tracks and "cav_0" in data.tracks
    t, dist, lane = data.tracks["cav_0"]
    assert dist[0] == pytest.approx(175.0 - 16.0) and set(lane) == {1}
    # the shockwave CAV (x_a = 16 <= x_L = 37.4) holds until the EMS vehicle has changed lanes
    t_ev, _, ems_lane = data.tracks["ems"]
    change = t_ev[np.argmax(ems_lane == 1)]
    assert np.all(np.diff(dist[t < change - 0.5]) == 0)

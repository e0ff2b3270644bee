"""The paper-vs-project table on hand-made rows whose numbers are computed by hand below."""

from __future__ import annotations

import math

import pytest

from marl_ems.analysis.paper_claims import claims_overview, paper_claims_table, verdict
from marl_ems.results import read_rows, rows_to_csv

RL = "rl:train/policies/paper_1x2"

# (setting, requested x_a, d, placed x_a): the two named settings and one more.
SETTINGS = ((0, 1.0, 16.0, 1.0), (1, -191.0, 8.5, -187.3), (2, 16.0, 31.0, 16.0))
# controller -> setting -> per seed (T_cav_c, T_ev_c, q)
VALUES = {
    "shockwave": {0: [(20, 20, 2000)] * 2, 1: [(5, 20, 2000)] * 2, 2: [(20, 20, 2000)] * 2},
    "idle": {0: [(20, 25, 2000)] * 2, 1: [(5, 25, 2000)] * 2, 2: [(20, 25, 2000)] * 2},
    RL: {
        0: [(18, 20, 2100), (17, 20, 2100)],
        1: [(15, 19.8, 1400), (16, 19.8, 1400)],
        2: [(14, 20.4, 2000), (15, 20.4, 2000)],
    },
}


def make_rows(tmp_path, values=VALUES, scenario="paper_1x2"):
    rs = []
    for c, per in values.items():
        for s, x_req, d_req, x_placed in SETTINGS:
            for seed, (t_cav, t_ev, q) in enumerate(per[s]):
                rs.append(dict(scenario=scenario, controller=c, setting=s, x_a_req=x_req,
                               d_req=d_req, seed=seed, x_a=x_placed, d=d_req, T_cav_c=float(t_cav),
                               T_ev_c=float(t_ev), q=float(q), collisions=0))  # fmt: skip
    path = tmp_path / "episodes.csv"
    path.write_text(rows_to_csv(rs, list(rs[0])))
    return read_rows(path)  # through the reader the report uses


def by_short(claims):
    return {c["short"]: c for c in claims}


def test_grid_claims_by_hand(tmp_path):
    c = by_short(paper_claims_table(make_rows(tmp_path), "paper_1x2", RL))
    # CAV % vs shockwave, per seed: seed 0: (20-18)/20 = +10, (5-15)/5 = -200, (20-14)/20 = +30
    # -> mean -53.33; seed 1: +15, (5-16)/5 = -220, +25 -> mean -60. Over seeds: -56.67, sd
    # 6.667/sqrt(2) = 4.714, half-width 12.706 * 4.714 / sqrt(2) = 42.35.
    cav = c["CAV average"]
    assert cav["value"] == pytest.approx(-170 / 3)
    assert cav["project"] == "-56.7 %" and cav["interval"] == "[-99.0 %, -14.3 %] (2 seeds)"
    assert cav["verdict"] == "opposite (-56.7 % vs >= +9 %)" and cav["reproduced"] is False
    # EMS: 0, (20-19.8)/20 = +1, (20-20.4)/20 = -2 -> -0.33 on both seeds: kept (>= -1 %)
    ems = c["EMS kept"]
    assert ems["value"] == pytest.approx(-1 / 3) and ems["verdict"] == "reproduced"
    # Settings >= 25 % of the per-setting means: 17.5 vs 20 (12.5 %), 15.5 vs 5 (-210 %),
    # 14.5 vs 20 (27.5 %) -> 1 of 3; per seed 30 and 25 -> 1 each.
    c25 = c["CAV >= 25 % settings"]
    assert c25["project"] == "1 of 3" and c25["interval"] == "1 per seed (2 seeds)"
    assert c25["verdict"] == "not reproduced (1 of 3 vs >= 6)"
    # Throughput per setting: +5, -30, 0 -> 1 better, 1 lower of 3 (not a majority, nor the
    # opposite majority); mean over the grid (5 - 30 + 0) / 3 = -8.3 %.
    q = c["throughput majority"]
    assert q["project"] == "1 of 3 (1 lower); mean -8.3 %"
    assert q["verdict"] == "not reproduced (1 of 3 (1 lower) vs > 1.5)"


def test_named_settings_by_hand(tmp_path):
    c = by_short(paper_claims_table(make_rows(tmp_path), "paper_1x2", RL))
    # (1, 16): +10 and +15 % -> 12.5 %, half-width 12.706 * 3.536 / sqrt(2) = 31.8
    cav = c["CAV at (1, 16)"]
    assert cav["value"] == pytest.approx(12.5) and cav["verdict"] == "reproduced"
    assert cav["interval"] == "[-19.3 %, +44.3 %] (2 seeds)"
    assert c["EMS at (1, 16)"]["value"] == pytest.approx(0.0)
    # (-191, 8.5): shockwave 5 / idle 5 = 1.00x (drives on); DRL 15/5 = 3, 16/5 = 3.2 -> 3.1x
    sw, drl = c["shockwave CAV drives on at (-191, 8.5)"], c["DRL CAV waits at (-191, 8.5)"]
    assert sw["project"] == "does not wait (1.00x idle)" and sw["verdict"] == "reproduced"
    assert drl["value"] == pytest.approx(3.1) and drl["verdict"] == "reproduced"
    assert c["EMS at (-191, 8.5)"]["value"] == pytest.approx(1.0)  # (20 - 19.8) / 20
    thr = c["throughput at (-191, 8.5)"]
    assert thr["value"] == pytest.approx(-30.0) and thr["verdict"] == "reproduced"
    # the setting is named by the paper's value and the placed one
    assert "x_a = -191 m (placed -187.3 m), d = 8.5 m" in drl["claim"]
    assert "x_a = 1 m, d = 16 m" in cav["claim"] and "placed" not in cav["claim"]


def test_failure_case_reads_opposite(tmp_path):
    vals = {k: {s: list(v) for s, v in per.items()} for k, per in VALUES.items()}
    vals["shockwave"][1] = [(14, 20, 2000), (16, 20, 2000)]  # 2.8x and 3.2x idle: it waits
    vals[RL][1] = [(5, 19.8, 2100), (5, 19.8, 2100)]  # drives on, more throughput
    c = by_short(paper_claims_table(make_rows(tmp_path, vals), "paper_1x2", RL))
    assert c["shockwave CAV drives on at (-191, 8.5)"]["verdict"] == (
        "opposite (waits, 3.00x idle, vs does not wait: < 1.5x)"
    )
    assert c["DRL CAV waits at (-191, 8.5)"]["verdict"].startswith("opposite (does not wait")
    assert c["throughput at (-191, 8.5)"]["verdict"] == "opposite (+5.0 % vs <= -27 %)"


def test_absent_policy_says_so(tmp_path):
    rows = [r for r in make_rows(tmp_path) if r["controller"] != RL]
    claims = paper_claims_table(rows, "paper_1x2", None)
    c = by_short(claims)
    assert c["CAV average"]["project"] == "no DRL results (no shipped policy for paper_1x2)"
    assert c["CAV average"]["verdict"] == "not measured" and math.isnan(c["CAV average"]["value"])
    # the model-based half of the failure case needs no policy
    assert c["shockwave CAV drives on at (-191, 8.5)"]["verdict"] == "reproduced"
    named = paper_claims_table(rows, "paper_1x2", RL)  # named, but not in the sweep
    assert by_short(named)["CAV average"]["project"] == "no DRL results in the sweep"
    line = claims_overview("paper_1x2", claims)
    assert line.startswith("paper_1x2: 1 of 1 measured claims reproduced")
    assert "not measured: EMS kept" in line


def test_1x1_has_grid_claims_only_with_their_scope(tmp_path):
    claims = paper_claims_table(make_rows(tmp_path, scenario="paper_1x1"), "paper_1x1", RL)
    assert [c["short"] for c in claims] == ["EMS kept", "CAV average", "CAV >= 25 % settings",
                                            "throughput majority"]  # fmt: skip
    c = by_short(claims)
    assert c["CAV average"]["scope"].startswith("1x2 only")
    assert c["throughput majority"]["scope"] == "1x1 and 1x2"
    with pytest.raises(ValueError, match="no claims for scenario 'paper_1x3'"):
        paper_claims_table([], "paper_1x3", RL)


def test_verdict_texts():
    assert verdict(9.5, ">=", 9.0, ">= +9 %", "+9.5 %", 0.0) == ("reproduced", True)
    assert verdict(2.1, ">=", 9.0, ">= +9 %", "+2.1 %", 0.0) == (
        "not reproduced (+2.1 % vs >= +9 %)", False)  # fmt: skip
    text, _ = verdict(7.0, ">=", 9.0, ">= +9 %", "+7.0 %", 0.0, lo=5.0, hi=10.0)
    assert text == "not reproduced (+7.0 % vs >= +9 %; its 95 % interval reaches it)"
    assert verdict(-3.1, ">=", 9.0, ">= +9 %", "-3.1 %", 0.0)[0] == "opposite (-3.1 % vs >= +9 %)"
    assert verdict(-12.0, "<=", -27.0, "<= -27 %", "-12.0 %", 0.0)[0].startswith("not reproduced")
    assert verdict(math.nan, ">=", 9.0, "", "")[1] is None


def test_a_policy_equal_to_idle_counts_as_idle_not_as_drl(tmp_path):
    claims = paper_claims_table(make_rows(tmp_path, scenario="paper_1x1"), "paper_1x1", RL)
    line = claims_overview("paper_1x1", claims, baseline="idle")
    assert "rows equal idle's" in line and "no claim is measured for DRL" in line
    assert "reproduced" not in line

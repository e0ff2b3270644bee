"""The objectives table's rows (marl_ems.analysis.objectives), hand-computed."""

from __future__ import annotations

from marl_ems.analysis.objectives import objective_row, objectives_markdown, verdict


def _r(ctrl, setting, seed, t_ev, t_cav, q):
    return {"controller": ctrl, "setting": setting, "seed": seed, "T_ev_c": t_ev, "T_ev": t_ev,
            "T_cav_c": t_cav, "T_cav": t_cav, "q": q, "collisions": 0}  # fmt: skip


ROWS = [
    # shockwave: EMS 10 everywhere, CAV 20, q 1000
    *[_r("shockwave", s, k, 10.0, 20.0, 1000.0) for s in (0, 1) for k in (0, 1)],
    # rl: seed 0: EMS 10, CAV 16 / 18 (mean 17: -15 %), q 1100 / 1000; seed 1: EMS 10.1 (+1 %),
    # CAV 18 (-10 %), q 1050
    _r("rl:p", 0, 0, 10.0, 16.0, 1100.0), _r("rl:p", 1, 0, 10.0, 18.0, 1000.0),
    _r("rl:p", 0, 1, 10.1, 18.0, 1050.0), _r("rl:p", 1, 1, 10.1, 18.0, 1050.0),
    *[_r("idle", s, k, 11.0, 8.0, 1200.0) for s in (0, 1) for k in (0, 1)],
]  # fmt: skip


def test_objective_row_pools_means_for_the_bar_and_gives_per_seed_intervals():
    r = objective_row(ROWS, "rl:p")
    # pooled: EMS 40.2 / 4 = 10.05 <= 10 * 1.01; CAV 70 / 4 = 17.5 <= 20 * 0.91 = 18.2;
    # q 1050 > 1000
    assert r["ems_kept"] and r["cav_cut"] and r["q_raised"] and r["met"]
    # per seed CAV: -15 %, -10 % -> mean -12.5 % (interval over 2 seeds)
    assert r["cav"].startswith("-12.5 %")
    assert r["ems"].startswith("+0.5 %")  # 0 % and +1 %
    # q higher at setting 0 (1075 > 1000), not at setting 1 (1025 > 1000: also higher)
    assert r["q_higher"] == 2 and r["settings"] == 2
    assert not r["equals_idle"]
    assert verdict(r).startswith("**meets the bar**")


def test_a_policy_whose_rows_equal_idle_s_is_labelled_a_baseline():
    rows = [*ROWS, *[{**x, "controller": "rl:same"} for x in ROWS if x["controller"] == "idle"]]
    r = objective_row(rows, "rl:same")
    assert r["equals_idle"]
    assert verdict(r).startswith("= idle")
    md = "\n".join(objectives_markdown("s", {"default": rows}, [
        {"key": "x", "label": "X", "path": "same", "what": "w"}], {}))  # fmt: skip
    assert "| X | default, 2 x 2 seeds |" in md

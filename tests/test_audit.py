"""marl-ems audit: scoring on hand-made rows (hand-computed choices and points), the recorded
components against the env's own rewards in real SUMO, and a small real audit that resumes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from marl_ems.audit import (
    component_column,
    criterion_choice,
    discounted,
    point,
    search_weights,
    step_components,
    summarize,
    table,
)
from marl_ems.rewards import COMPONENTS, reward_weights

G = 1.0


def _row(ctrl: str, x_a: float, d: float, t_ev: float, t_cav: float, q: float,
         human_tt: float = 60.0, **comp) -> dict:  # fmt: skip
    row = {"controller": ctrl, "x_a_req": x_a, "d_req": d, "seed": 0, "T_ev": t_ev,
           "T_cav": t_cav, "q": q, "human_tt": human_tt, "collisions": 0}  # fmt: skip
    for kind, names in COMPONENTS.items():
        for n in names:
            row[component_column(kind, n, G)] = 0.0
    for k, v in comp.items():
        row[component_column("travel_time", k, G)] = v
    return row


def _rows() -> list[dict]:
    # two settings; travel-time components equal the travel times (gamma 1)
    return [
        _row("shockwave", 1, 16, 10.0, 20.0, 1000, ems_s=10.0, cav_s=20.0),
        _row("idle", 1, 16, 11.0, 10.0, 1200, ems_s=11.0, cav_s=10.0),
        _row("hold:5", 1, 16, 10.0, 14.0, 1100, ems_s=10.0, cav_s=14.0),
        _row("shockwave", 31, 46, 20.0, 30.0, 1000, ems_s=20.0, cav_s=30.0),
        _row("idle", 31, 46, 20.0, 25.0, 1000, ems_s=20.0, cav_s=25.0),
        _row("hold:5", 31, 46, 19.0, 29.0, 1050, ems_s=19.0, cav_s=29.0),
    ]


def test_discounted_sums_with_the_first_step_undiscounted():
    comp = np.array([[1.0, 2.0], [1.0, 0.0], [1.0, 4.0]])
    # 1 + 0.5 + 0.25 = 1.75; 2 + 0 + 4 * 0.25 = 3
    assert discounted(comp, 0.5) == pytest.approx([1.75, 3.0])


def test_criterion_picks_the_least_cav_time_within_the_ems_tolerance():
    tab = table(_rows(), window_s=120.0)
    # setting (1, 16): idle's EMS 11 > 10 * 1.01, out; hold:5 (CAV 14) beats shockwave (20).
    # setting (31, 46): idle's EMS 20 is within; its CAV 25 is the least.
    picks = [tab.controllers[i] for i in criterion_choice(tab, 0.01)]
    assert tab.settings == [(1.0, 16.0), (31.0, 46.0)]
    assert picks == ["hold:5", "idle"]
    p = point(tab, criterion_choice(tab, 0.01))
    # EMS (10 + 20) / (10 + 20) - 1 = 0; CAV (14 + 25) / (20 + 30) - 1 = -0.22;
    # q (1100 + 1000) / 2000 - 1 = 0.05; CAV 25 % better: 14 <= 15 yes, 25 <= 22.5 no
    assert p["T_ev"] == pytest.approx(0.0)
    assert p["T_cav"] == pytest.approx(-0.22)
    assert p["q"] == pytest.approx(0.05)
    assert p["cav25"] == 1 and p["q_higher"] == 1


def test_penetration_criterion_keeps_the_humans_no_slower_than_under_shockwave():
    rows = [
        _row("shockwave", 1, 16, 10.0, 20.0, 1000, human_tt=60.0),
        _row("idle", 1, 16, 11.0, 10.0, 1200, human_tt=55.0),
        _row("hold:5", 1, 16, 9.0, 14.0, 1100, human_tt=61.0),  # fastest EMS, humans slower
        _row("shockwave", 31, 46, 20.0, 30.0, 1000, human_tt=70.0),
        _row("idle", 31, 46, 20.0, 25.0, 1000, human_tt=66.0),
        _row("hold:5", 31, 46, 19.0, 29.0, 1050, human_tt=69.0),
    ]
    tab = table(rows, window_s=120.0)
    picks = [tab.controllers[i] for i in criterion_choice(tab, 0.01, "penetration")]
    # (1, 16): hold:5's humans 61 > 60: out; shockwave's EMS 10 < idle's 11. (31, 46): hold:5
    assert picks == ["shockwave", "hold:5"]
    p = point(tab, criterion_choice(tab, 0.01, "penetration"))
    # EMS (10 + 19) / (11 + 20) - 1 vs idle; humans (60 + 69) / (60 + 70) - 1 vs shockwave
    assert p["T_ev_vs_idle"] == pytest.approx(29 / 31 - 1)
    assert p["human_tt"] == pytest.approx(129 / 130 - 1)
    from marl_ems.audit import meets

    assert meets(p, 0.01, 0.09, "penetration")


def test_summarize_finds_the_reward_s_choice_and_the_agreement():
    tab = table(_rows(), window_s=120.0)
    # w_ev 1, w_cav 1: return -(T_ev + T_cav): (1,16) idle -21 best; (31,46) idle -45 best
    s = summarize(tab, "travel_time", (-1.0, -1.0, 0.0), G, 0.01)
    assert [p["reward_choice"] for p in s["per_setting"]] == ["idle", "idle"]
    assert s["agree"] == 1  # only (31, 46)
    # optimum: EMS (11 + 20) / 30 - 1, CAV (10 + 25) / 50 - 1 = -0.3
    assert s["optimum"]["T_ev"] == pytest.approx(31 / 30 - 1)
    assert s["optimum"]["T_cav"] == pytest.approx(-0.3)
    # w_ev 10: (1,16): shockwave -120, idle -120, hold:5 -114 best; (31,46): hold:5 -219 vs
    # idle -225: hold:5
    s10 = summarize(tab, "travel_time", (-10.0, -1.0, 0.0), G, 0.01)
    assert [p["reward_choice"] for p in s10["per_setting"]] == ["hold:5", "hold:5"]
    assert s10["agree"] == 1


def test_search_weights_lists_the_vectors_whose_optimum_meets_the_claim():
    tab = table(_rows(), window_s=120.0)
    levels = ((1.0, 10.0), (1.0,), (0.0,))
    found = search_weights(tab, "travel_time", [G], 0.01, 0.09, levels)
    by_w = {r["w_ev"]: r for r in found}
    # w_ev 1: EMS +3.3 % > 1 %: fails; w_ev 10: EMS (10 + 19) / 30 - 1 = -3.3 %, CAV
    # (14 + 29) / 50 - 1 = -14 %, q (1100 + 1050) / 2000 - 1 = +7.5 %: meets
    assert not by_w[1.0]["meets"]
    assert by_w[10.0]["meets"]
    assert by_w[10.0]["T_cav"] == pytest.approx(-0.14)
    assert found[0]["w_ev"] == 10.0  # best first


@pytest.mark.parametrize("kind", ["paper", "fork", "travel_time"])
def test_recorded_components_give_the_env_s_own_rewards(make_env, kind):
    over = {"reward.kind": kind, "reward.after_exit": "ems_only", "reward.w_humans": 0.2}
    env = make_env("paper_1x1", record=True, record_corridor=True, end_on_clear=False,
                   horizon=160, **over)  # fmt: skip
    env.reset(seed=5, options={"x_a": 1.0, "d": 23.5})
    brake = np.array([-1.0], np.float32)
    got = []
    while env.agents:
        act = brake if env.snapshot.time < 8.0 else None
        got.append(env.step({"cav_0": act})[1]["cav_0"])
    g = env.files.geometry
    comp = step_components(env.episode_snapshots, "cav_0", env.cfg.reward, 15.0,
                           g.lane_x0[f"{g.last_exit_edge}_0"], env.cfg.sim.step_length)  # fmt: skip
    want = comp[kind] @ np.array(reward_weights(env.cfg.reward))
    assert len(want) == len(got) == 160
    assert np.allclose(want, got, rtol=1e-9, atol=1e-9)
    assert np.abs(want).sum() > 0


def test_a_small_real_audit_writes_its_files_and_resumes(tmp_path):
    out = tmp_path / "aud"
    cmd = [sys.executable, "-m", "marl_ems.cli", "audit", "--config",
           "train/configs/paper_1x1.yaml", "--grid", "1,16;31,46", "--holds", "10",
           "--seeds", "1", "--gammas", "0.99,0.999", "--out", str(out), "--search-weights"]  # fmt: skip
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert "first choice is the criterion's in" in first.stdout
    for f in (
        "audit.csv",
        "manifest.json",
        "summary.json",
        "choices.csv",
        "weights_paper.csv",
        "audit.png",
    ):
        assert (out / f).is_file(), f
    text = (out / "audit.csv").read_text()
    assert text.count("\n") == 1 + 2 * 3  # header + settings x (idle, shockwave, hold:10)
    summary = json.loads((out / "summary.json").read_text())
    assert [s["gamma"] for s in summary["summaries"]] == [0.99, 0.999]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "audit:" not in again.stdout  # nothing to run
    assert (out / "audit.csv").read_text() == text
    other = subprocess.run([*cmd[:-1], "--gammas", "0.9"], capture_output=True, text=True)
    assert other.returncode == 2 and "marl-ems: error:" in other.stderr
    assert "gammas" in other.stderr


DIES = '''
import os
from pathlib import Path

from marl_ems.controllers import IdleController

HERE = Path(__file__).parent


class Dies(IdleController):
    """idle, but os._exit(3) at the setting d = 46 while the file 'exit' is there; the first
    episode to find the file 'once' takes it away and exits (a worker lost once)."""

    name = "dies"

    def reset(self, context):
        self.die = context.d == 46 and (HERE / "exit").exists()
        try:
            (HERE / "once").unlink()
            self.die = True
        except FileNotFoundError:
            pass

    def act(self, observations):
        if self.die:
            os._exit(3)
        return super().act(observations)
'''


def test_an_audit_worker_that_dies_is_replaced_or_named_in_one_line(tmp_path):
    """The audit runs on evaluate's pool (a multiprocessing.Pool hung on a killed worker): an
    episode whose worker dies runs again once (a warning); one that kills two workers ends the
    audit in one line naming it, the rows done are kept and a rerun resumes."""
    (tmp_path / "mine.py").write_text(DIES)
    dies = f"py:{tmp_path / 'mine.py'}:Dies"
    out = tmp_path / "aud"
    cmd = [sys.executable, "-m", "marl_ems.cli", "audit", "--config",
           "train/configs/paper_1x1.yaml", "--grid", "1,16;31,46", "--holds", "10",
           "--controllers", dies, "--seeds", "1", "--gammas", "0.99", "--out", str(out)]  # fmt: skip
    (tmp_path / "once").touch()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("marl-ems: warning: audit worker (pid ") == 1, r.stderr
    assert "exited with code 3 running controller " + dies in r.stderr
    assert "; running it again in a new worker" in r.stderr
    assert (out / "audit.csv").read_text().count("\n") == 1 + 2 * 4

    out2 = tmp_path / "aud2"
    (tmp_path / "exit").touch()
    cmd2 = [*cmd[:-1], str(out2)]
    r = subprocess.run(cmd2, capture_output=True, text=True, timeout=300)  # a hang fails
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    line = [ln for ln in r.stderr.splitlines() if "marl-ems: error:" in ln]
    assert len(line) == 1, r.stderr
    assert line[0].count("audit worker (pid ") == 2, line
    assert f"controller {dies}, paper_1x1 x_a 31 m, d 46 m, seed 0" in line[0], line
    kept = (out2 / "audit.csv").read_text().count("\n") - 1
    assert 0 < kept < 8
    (tmp_path / "exit").unlink()
    r = subprocess.run(cmd2, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (out2 / "audit.csv").read_text().count("\n") == 1 + 2 * 4

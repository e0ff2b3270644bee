"""The controllers and metrics against real SUMO."""

from __future__ import annotations

import re

import numpy as np
import pytest

from marl_ems.controllers import ShockwaveController, make_controller
from marl_ems.controllers.shockwave import splitting_point
from marl_ems.metrics import passage_times
from marl_ems.rollout import run_episode


def test_shockwave_holds_when_x_a_below_x_l_and_ems_changes_in_front(make_env):
    env = make_env("paper_1x1", record=True, end_on_clear=False, horizon=120)
    ctrl = ShockwaveController()
    res = run_episode(env, ctrl, seed=0, x_a=16.0, d=46.0)
    assert ctrl.mode == "hold" and splitting_point(46.0, 15, 35, 10) >= 16.0
    ems, cav = res.record.tracks["ems"], res.record.tracks["cav_0"]
    change = next(k for k in range(1, len(ems.lane)) if ems.lane[k - 1] == 0 and ems.lane[k] == 1)
    assert ems.x[change] < cav.x[change]  # the EMS vehicle moved into the CAV's lane ahead of it
    assert all(v == 0.0 for v in cav.speed[:change])  # the CAV stood still until then
    assert max(cav.speed[change:]) > 5.0  # and drove on afterwards
    assert not res.record.collisions


def test_shockwave_beats_idle_on_ems_time_in_a_default_setting(make_env):
    env = make_env("paper_1x2", record=True, end_on_clear=False, horizon=160)
    t = {}
    for name in ("idle", "shockwave"):
        res = run_episode(env, make_controller(name), seed=0, x_a=1.0, d=46.0, sumo_seed=11)
        t[name] = passage_times(res.record, "ems")[-1]
    assert t["shockwave"] < t["idle"] - 1.0  # the paper's premise: holding the CAV helps the EMS


def test_t_ev_agrees_with_sumos_own_record(make_env, tmp_path):
    vr = tmp_path / "vehroutes.xml"
    args = ("--vehroute-output", str(vr), "--vehroute-output.exit-times", "true",
            "--vehroute-output.internal", "true")  # fmt: skip
    env = make_env("paper_1x2", record=True, end_on_clear=False, horizon=120, sumo_args=args)
    res = run_episode(env, make_controller("shockwave"), seed=0, x_a=1.0, d=46.0, sumo_seed=3)
    env.close()  # SUMO writes the file on close
    m = re.search(r'<vehicle id="ems".*?edges="([^"]+)" exitTimes="([^"]+)"', vr.read_text(), re.S)
    edges, exits = m.group(1).split(), [float(x) for x in m.group(2).split()]
    for k, t_ours in enumerate(passage_times(res.record, "ems")):
        # leaving the k-th junction's internal edge = entering the road after intersection k
        junction = [i for i, e in enumerate(edges) if e.startswith(":")][k]
        assert abs(t_ours - exits[junction]) <= env.cfg.sim.step_length


def test_idle_controller_sends_no_commands(make_env):
    env = make_env("paper_1x1")
    obs, _ = env.reset(seed=0)
    assert make_controller("idle").act(obs) == {"cav_0": None}


def test_shockwave_slows_a_cav_behind_the_split(make_env):
    # d = 61, x_a = 61: x_L = 49.65 < x_a and t_s = 6.1 + 0.76 = 6.86 > t_a = 6.1, so the CAV
    # may move but must not reach x_L before the EMS vehicle: its speed is bounded
    env = make_env("paper_1x1", record=True, end_on_clear=False, horizon=80)
    ctrl = ShockwaveController()
    res = run_episode(env, ctrl, seed=0, x_a=61.0, d=61.0)
    assert ctrl.mode == "slow" and np.isfinite(ctrl._v_cap)
    cav = res.record.tracks["cav_0"]
    moving = [v for v, x in zip(cav.speed, cav.x, strict=True) if x > ctrl.x_L]
    assert max(moving) <= ctrl._v_cap + 0.3
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("jordan")

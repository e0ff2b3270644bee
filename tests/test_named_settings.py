"""The paper's two named settings keep the paper's conditions once placed: (x_a, d) = (1, 16)
(Fig. 11, both vehicles stopped at intersection 1, the CAV holds) and (-191, 8.5) (Fig. 12, the
CAV at intersection 2 where Eq. 8 holds, so the model-based CAV drives on)."""

from __future__ import annotations

import numpy as np
import pytest

from marl_ems.config import load_scenario
from marl_ems.controllers import EpisodeContext
from marl_ems.controllers.shockwave import (
    ShockwaveController,
    downstream_cav_need_not_wait,
    splitting_point,
)
from marl_ems.start_state import plan_start

FIG_11 = (1.0, 16.0)
FIG_12 = (-191.0, 8.5)


def _cav_x(plan) -> float:
    return next(s.x for s in plan.spawns if s.veh_id == "cav_0")


def test_named_settings_are_in_the_default_grids_at_the_paper_values():
    grid_1x2 = [tuple(s) for s in load_scenario("paper_1x2").evaluation.grid]
    assert FIG_11 in grid_1x2 and FIG_12 in grid_1x2
    assert FIG_11 in [tuple(s) for s in load_scenario("paper_1x1").evaluation.grid]


def test_fig_12_placed_state_satisfies_eq_8():
    cfg = load_scenario("paper_1x2")
    sw = cfg.shockwave
    plan = plan_start(cfg, *FIG_12)
    s = cfg.stop_line_gap - abs(_cav_x(plan))  # the CAV's distance to stop line 2
    # z = 195.8: s = 4.8 m; 4.8/10 + 4.8/15 = 0.80 s <= 8.5/10 + 8.5/35 = 1.09 s
    assert s == pytest.approx(4.8, abs=1e-9) and plan.d == 8.5
    assert downstream_cav_need_not_wait(s, plan.d, sw.U, sw.V, sw.w)
    # the nearest slot (8.5 m before stop line 2, x = -187.3) would break the paper's premise:
    # 8.5/10 + 8.5/15 = 1.42 s > 1.09 s
    assert not downstream_cav_need_not_wait(8.5, plan.d, sw.U, sw.V, sw.w)


@pytest.mark.parametrize("scenario", ["paper_1x1", "paper_1x2"])
def test_fig_11_placed_state_is_upstream_before_the_splitting_point(scenario):
    cfg = load_scenario(scenario)
    sw = cfg.shockwave
    plan = plan_start(cfg, *FIG_11)
    x_a = _cav_x(plan)
    # x_L(16) = 16 (1/10 + 1/15) / (1/10 + 2/15 - 1/35) = 13.02 m: x_a = 1 <= x_L, the CAV holds
    x_L = splitting_point(plan.d, sw.U, sw.V, sw.w)
    assert x_a == 1.0 and plan.d == 16.0 and x_L == pytest.approx(13.023, abs=1e-3)
    assert 0 <= x_a <= x_L


@pytest.mark.parametrize(("setting", "mode"), [(FIG_11, "hold"), (FIG_12, "drive")])
def test_named_settings_in_sumo(make_env, setting, mode):
    """Real SUMO: the CAV stands where the paper puts it, and the shockwave controller there
    holds (Fig. 11) or drives on (Fig. 12)."""
    env = make_env("paper_1x2")
    obs, infos = env.reset(seed=0, options={"x_a": setting[0], "d": setting[1]})
    cav = env.snapshot.vehicles["cav_0"]
    z = env.files.geometry.stop_line_gap
    if setting == FIG_12:
        assert z + cav.x == pytest.approx(4.8, abs=0.1)  # m before stop line 2
        assert cav.lane_id == "A0B0_1"
    else:
        assert cav.x == pytest.approx(1.0, abs=0.1)
    assert infos["cav_0"]["x_a"] == pytest.approx(setting[0])
    assert infos["cav_0"]["d"] == pytest.approx(setting[1])
    plan = env.start_plan
    ctrl = ShockwaveController()
    ctrl.reset(EpisodeContext(env.cfg, tuple(env.possible_agents), plan.x_a, plan.d, z))
    assert ctrl.mode == mode
    # 4 s under the controller (both signals green at t0): a held CAV stands, a driving one goes
    for _ in range(8):
        act = ctrl.act(obs)
        if mode == "hold":
            assert act["cav_0"] is not None and np.all(act["cav_0"] == -1.0)
        obs, *_ = env.step(act)
    moved = cav.x - env.snapshot.vehicles["cav_0"].x
    assert (moved > 1.0) if mode == "drive" else (moved == pytest.approx(0.0, abs=1e-6))

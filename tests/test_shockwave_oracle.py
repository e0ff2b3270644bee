"""The appendix's formulas and the oracle, against hand-computed values (U=15, V=35, w=10)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_ems.config import load_scenario
from marl_ems.controllers.shockwave import (
    cav_start_time,
    downstream_cav_need_not_wait,
    max_cav_speed,
    shockwave_times,
    splitting_point,
)
from marl_ems.oracle import oracle_times

U, V, W = 15.0, 35.0, 10.0


def test_splitting_point_eq_3f():
    # (1/10 + 1/15) / (1/10 + 2/15 - 1/35) = 0.166667 / 0.204762 = 0.813953
    assert splitting_point(60.0, U, V, W) == pytest.approx(48.837209, rel=1e-6)
    assert splitting_point(0.0, U, V, W) == 0.0


def test_times_eq_3a_to_3e():
    t = shockwave_times(60.0, U, V, W)
    assert t.t_1 == pytest.approx(4.8837209)  # x_L / w
    assert t.t_2 == pytest.approx(6.0)  # d / w
    assert t.t_s == pytest.approx(6.0 + 11.162791 / 15)  # t_2 + (d - x_L)/U = 6.744186
    assert t.t_ev == pytest.approx(6.744186 + 48.837209 / 35, rel=1e-6)  # 8.139535
    assert t.t_pre == pytest.approx(4.8837209 + 48.837209 / 15, rel=1e-6)  # 8.139535
    # x_L is where the EMS vehicle and the vehicle ahead of the split arrive together
    assert t.t_ev == pytest.approx(t.t_pre)


def test_cav_speed_bound_eq_6_and_7():
    assert cav_start_time(55.0, W) == 5.5
    # (55 - 48.837209) / (6.744186 - 5.5) = 6.162791 / 1.244186 = 4.953271
    assert max_cav_speed(55.0, 60.0, U, V, W) == pytest.approx(4.953271, rel=1e-5)
    # the EMS vehicle reaches x_L before the CAV may move: no bound
    assert max_cav_speed(80.0, 60.0, U, V, W) == math.inf


def test_two_intersection_special_case():
    # s = 4: 0.4 + 0.2667 = 0.667 <= d/w + d/V = 0.85 + 0.2429 = 1.093 -> drive on
    assert downstream_cav_need_not_wait(4.0, 8.5, U, V, W)
    # s = 8.5: 0.85 + 0.5667 = 1.4167 > 1.093 -> wait
    assert not downstream_cav_need_not_wait(8.5, 8.5, U, V, W)


def test_oracle_single_intersection():
    cfg = load_scenario("paper_1x1")
    c = 20.8  # junction crossing
    # x_a = 40 <= x_L = 48.84 (d = 60): EMS changes at x_a
    r = oracle_times(cfg, 40.0, 60.0)
    assert r["T_ev"] == pytest.approx(6.0 + 20 / 15 + 40 / 35 + c / 35)
    assert r["T_cav"] == pytest.approx(6.0 + 20 / 10 + 40 / 15 + c / 15)  # Eq. 4 as printed
    # x_a = 55 > x_L: EMS at t_ev, CAV by Eq. 5
    r = oracle_times(cfg, 55.0, 60.0)
    assert r["T_ev"] == pytest.approx(8.139535 + c / 35, rel=1e-6)
    assert r["T_cav"] == pytest.approx(5.5 + 55 / 15 + c / 15)


def test_oracle_two_intersections():
    cfg = load_scenario("paper_1x2")
    z, c = 195.8, 20.8
    r = oracle_times(cfg, 40.0, 60.0)
    assert r["T_ev_2"] == pytest.approx(6.0 + 20 / 15 + 40 / 35 + (z + c) / 35)
    assert r["T_cav_2"] == pytest.approx(6.0 + 20 / 10 + 40 / 15 + (z + c) / 15)
    # downstream CAV, s = z + x_a = 8.5 m to stop line 2, d = 8.5: it waits for the EMS
    r = oracle_times(cfg, -187.3, 8.5)
    ev1 = 0.85 + 8.5 / 15
    t_pass = ev1 + (z - 8.5) / 35
    assert r["T_ev"] == pytest.approx(ev1 + (z + c) / 35)
    assert r["T_cav"] == pytest.approx(t_pass + 8.5 / 15 + c / 15)
    assert math.isnan(r["T_cav_1"])
    # s = 1 m: it drives on (special case)
    r = oracle_times(cfg, -194.8, 8.5)
    assert r["T_cav"] == pytest.approx(0.1 + 1 / 15 + c / 15)


def test_ems_went_by_from_an_observation():
    from marl_ems.controllers.shockwave import ems_went_by

    def obs(p_cav_m, p_ev_m, l_ev, in_range=1.0):
        o = np.zeros(10, dtype=np.float32)
        o[8], o[6], o[5], o[9] = p_cav_m / 200.0, p_ev_m / 200.0, l_ev, in_range
        return o

    assert ems_went_by(obs(40.0, 20.0, 1.0), 0.0)  # ahead in the CAV's (left) lane
    assert not ems_went_by(obs(40.0, 20.0, 0.0), 0.0)  # ahead, still in the right lane
    assert ems_went_by(obs(40.0, -2.0, 0.0), 0.0)  # past stop line 1 in its own lane
    assert not ems_went_by(obs(-100.0, -150.0, 0.0), -180.0)  # not yet past stop line 2
    assert not ems_went_by(obs(20.0, 40.0, 1.0), 0.0)  # still behind the CAV
    assert not ems_went_by(obs(40.0, 20.0, 1.0, in_range=0.0), 0.0)  # out of V2V range

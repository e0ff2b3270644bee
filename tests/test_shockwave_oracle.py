"""The appendix's formulas and the oracle, against hand-computed values (U=15, V=35, w=10)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_ems.config import load_scenario
from marl_ems.controllers.shockwave import (
    adjusted_splitting_point,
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


def test_two_intersection_special_case_eq_8():
    # s = 4: 0.4 + 0.2667 = 0.667 <= d/w + d/V = 0.85 + 0.2429 = 1.093 -> drive on
    assert downstream_cav_need_not_wait(4.0, 8.5, U, V, W)
    # s = 8.5: 0.85 + 0.5667 = 1.4167 > 1.093 -> wait
    assert not downstream_cav_need_not_wait(8.5, 8.5, U, V, W)


def test_adjusted_splitting_point_two_intersections():
    # x_o: Eq. 3d = 3e at stop line 2 (z = 195.8): d/w + (d - x)/U + (x + z)/V = x/w + (x + z)/U
    # d = 60: (60 (1/10 + 1/15) - 195.8 (1/15 - 1/35)) / (1/10 + 2/15 - 1/35)
    #       = (10 - 7.459048) / 0.204762 = 2.540952 * 210 / 43 = 12.409302
    x_o = adjusted_splitting_point(60.0, 195.8, U, V, W)
    assert x_o == pytest.approx(12.409302, rel=1e-6)
    # x_L - z (1/U - 1/V) / (1/w + 2/U - 1/V) = 48.837209 - 36.427907
    assert x_o == pytest.approx(splitting_point(60.0, U, V, W) - 36.427907, rel=1e-6)
    # the EMS vehicle and the vehicle from x_o reach stop line 2 together
    assert 6.0 + (60 - x_o) / U + (x_o + 195.8) / V == pytest.approx(x_o / W + (x_o + 195.8) / U)
    # d = 16: (2.666667 - 7.459048) / 0.204762 = -23.404651: no split before stop line 1 lets
    # the EMS vehicle reach stop line 2 ahead of the vehicle in front of the split
    assert adjusted_splitting_point(16.0, 195.8, U, V, W) == pytest.approx(-23.404651, rel=1e-6)
    assert adjusted_splitting_point(60.0, 0.0, U, V, W) == pytest.approx(48.837209, rel=1e-6)


C = 20.8  # junction crossing


def test_oracle_single_intersection_hold_before_x_L():
    cfg = load_scenario("paper_1x1")
    # x_a = 40 <= x_L = 48.84 (d = 60). Placed: the left lane shifts back 1.5 m (b, the CAV's
    # leader, at 32.5), the right lane 6.5 m. The CAV holds until the EMS vehicle arrives at
    # t_c = 6 + 20/15 = 7.333333; EMS at V: 7.333333 + 60.8/35 = 9.070476; b at the end
    # 3.25 + 53.3/15 = 6.803333, long gone.
    r = oracle_times(cfg, 40.0, 60.0)
    assert r["T_ev"] == pytest.approx(9.070476, rel=1e-6)
    # Eq. 4 with (d - x_a)/U: 6 + 20/15 + 40/15 + 20.8/15 = 6 + 80.8/15 = 11.386667
    # (as printed, (d - x_a)/w: 6 + 2 + 2.666667 + 1.386667 = 12.053333)
    assert r["T_cav"] == pytest.approx(11.386667, rel=1e-6)
    assert r["T_ev_1"] == r["T_ev"] and r["T_cav_c"] == r["T_cav"]


def test_oracle_single_intersection_past_x_L():
    cfg = load_scenario("paper_1x1")
    # x_a = 55 > x_L (d = 60): b at 47.5 >= x_L reaches the end at 4.75 + 68.3/15 = 9.303333;
    # the EMS vehicle, changing at 55 at 6.333333, would get there at 6.333333 + 75.8/35 =
    # 8.499048: it rides behind b. (The old row, x_L split and V through the crossing, said
    # 8.139535 + 20.8/35 = 8.733821: through b.)
    r = oracle_times(cfg, 55.0, 60.0)
    assert r["T_ev"] == pytest.approx(9.303333, rel=1e-6)
    # the CAV lets it in and ends behind it: 6 + 80.8/15 = 11.386667 (Eq. 5's unslowed CAV,
    # 5.5 + 55/15 + 20.8/15 = 10.553333, would have left no gap)
    assert r["T_cav"] == pytest.approx(11.386667, rel=1e-6)
    # x_a = 50 > x_L = 49.651163 (d = 61; b at 42.5): holding at 50 beats the split at x_L
    # hold: 6.1 + 11/15 + 70.8/35 = 8.856190; b: 4.25 + 63.3/15 = 8.47
    # x_L split: t_ev = 6.1 + 11.348837/15 + 49.651163/35 = 8.275194, + 20.8/35 = 8.869480
    r = oracle_times(cfg, 50.0, 61.0)
    assert r["T_ev"] == pytest.approx(8.856190, rel=1e-6)
    assert r["T_cav"] == pytest.approx(6.1 + 81.8 / 15)  # 11.553333


def test_oracle_single_intersection_cav_behind_the_ems_vehicle():
    cfg = load_scenario("paper_1x1")
    # x_a = 31 > d = 16: b (23.5) is behind the EMS vehicle too, no gap: both drive as the
    # queue. EMS 1.6 + 36.8/15 = 4.053333; CAV (Eq. 5 + crossing) 3.1 + 51.8/15 = 6.553333
    r = oracle_times(cfg, 31.0, 16.0)
    assert r["T_ev"] == pytest.approx(4.053333, rel=1e-6)
    assert r["T_cav"] == pytest.approx(6.553333, rel=1e-6)
    # x_a = 61, d = 60 (right lane shifted 6.5 m): nobody stands between them in the left lane
    # (b at 53.5), so the EMS vehicle changes at its start (60 at 6 s) and rides behind b:
    # 5.35 + 74.3/15 = 10.303333 (not 6 + 80.8/15 = 11.386667); the CAV is not held:
    # 6.1 + 81.8/15 = 11.553333
    r = oracle_times(cfg, 61.0, 60.0)
    assert r["T_ev"] == pytest.approx(10.303333, rel=1e-6)
    assert r["T_cav"] == pytest.approx(11.553333, rel=1e-6)


def test_oracle_two_intersections_cav_upstream():
    cfg = load_scenario("paper_1x2")
    # x_a = 40, d = 60 as in 1x1 to stop line 1: T_ev_1 = 9.070476, T_cav_1 = 11.386667
    r = oracle_times(cfg, 40.0, 60.0)
    assert r["T_ev_1"] == pytest.approx(9.070476, rel=1e-6)
    assert r["T_cav_1"] == pytest.approx(11.386667, rel=1e-6)
    # over the link the EMS vehicle (7.333333 + 256.6/35 = 14.664762) catches b, which
    # gets to the end at 3.25 + 249.1/15 = 19.856667 (the old row: 14.66)
    assert r["T_ev"] == pytest.approx(19.856667, rel=1e-6)
    # the CAV: 6 + (60 + 216.6)/15 = 24.44
    assert r["T_cav"] == pytest.approx(24.44, rel=1e-6)
    # x_a = 1 (no left-lane vehicle ahead in queue 1, queue 2's long gone), d = 16:
    # t_c = 1.6 + 15/15 = 2.6, then V: 2.6 + 217.6/35 = 8.817143; CAV 1.6 + 232.6/15
    r = oracle_times(cfg, 1.0, 16.0)
    assert r["T_ev"] == pytest.approx(8.817143, rel=1e-6)
    assert r["T_cav"] == pytest.approx(1.6 + 232.6 / 15)  # 17.106667


def test_oracle_two_intersections_cav_downstream():
    cfg = load_scenario("paper_1x2")
    # x_a = -191 (4.8 m before stop line 2, the front of its lane there), d = 8.5: the EMS
    # vehicle stays in its platoon at U past stop line 1 (T_ev_1 = 0.85 + 29.3/15 = 2.803333)
    # and reaches the CAV at t_c = 0.85 + 199.5/15 = 14.15; then V: 14.15 + 25.6/35 = 14.881429
    r = oracle_times(cfg, -191.0, 8.5)
    assert r["T_ev_1"] == pytest.approx(2.803333, rel=1e-6)
    assert r["T_ev"] == pytest.approx(14.881429, rel=1e-6)
    # the CAV holds although Eq. 8 holds there (0.80 <= 1.09 s): 14.15 + 25.6/15 = 15.856667
    assert downstream_cav_need_not_wait(4.8, 8.5, U, V, W)
    assert r["T_cav"] == pytest.approx(15.856667, rel=1e-6)
    assert math.isnan(r["T_cav_1"])
    # d = 1: nobody ahead of the EMS vehicle in queue 1, so it drives at V from 0.1 s and
    # nobody waits: EMS 0.1 + 217.6/35 = 6.317143, CAV (1 m before stop line 2) 0.1 + 21.8/15
    r = oracle_times(cfg, -194.8, 1.0)
    assert r["T_ev"] == pytest.approx(6.317143, rel=1e-6)
    assert r["T_cav"] == pytest.approx(1.553333, rel=1e-6)


def test_oracle_refuses_what_its_model_does_not_cover():
    from marl_ems.config import ConfigError, apply_overrides

    cfg = apply_overrides(load_scenario("paper_1x2"), {"signals.offset_2": 5.0})
    with pytest.raises(ConfigError, match="offset_2"):
        oracle_times(cfg, 40.0, 60.0)
    # a 20 s green: the CAV held for d = 83.5 reaches stop line 2 at 8.35 + 279.3/15 = 26.97 s
    cfg = apply_overrides(load_scenario("paper_1x2"), {"signals.green": 20.0})
    with pytest.raises(ConfigError, match="after the 20 s green"):
        oracle_times(cfg, 40.0, 83.5)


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

"""The paper's Eq. 7, hand-computed case by case."""

from __future__ import annotations

import pytest

from marl_ems.config import RewardConfig
from marl_ems.rewards import paper_reward

NU_1X2 = RewardConfig(nu1=1.0, nu2=0.6, nu3=1.0, nu4=1.0)
NU_1X1 = RewardConfig(nu1=0.1, nu2=0.9, nu3=0.0, nu4=1.0)


def test_cav_ahead_other_lane_weights_ems_speed():
    # p = 20 - 60 = -40 <= 0, lanes 1 vs 0: nu1 * 10 + nu2 * 5
    assert paper_reward(5.0, 20.0, 1, 10.0, 60.0, 0, NU_1X2) == pytest.approx(1.0 * 10 + 0.6 * 5)
    assert paper_reward(5.0, 20.0, 1, 10.0, 60.0, 0, NU_1X1) == pytest.approx(0.1 * 10 + 0.9 * 5)


def test_p_equal_zero_counts_as_cav_ahead():
    assert paper_reward(4.0, 30.0, 1, 8.0, 30.0, 0, NU_1X2) == pytest.approx(8.0 + 0.6 * 4.0)


def test_ems_ahead_either_lane():
    # p = 40 - 10 = 30 > 0: nu3 * 20 + nu4 * 2
    assert paper_reward(2.0, 40.0, 1, 20.0, 10.0, 1, NU_1X2) == pytest.approx(22.0)
    assert paper_reward(2.0, 40.0, 1, 20.0, 10.0, 0, NU_1X2) == pytest.approx(22.0)
    assert paper_reward(2.0, 40.0, 1, 20.0, 10.0, 1, NU_1X1) == pytest.approx(2.0)


def test_same_lane_cav_ahead_gives_cav_speed():
    assert paper_reward(7.0, 10.0, 1, 30.0, 50.0, 1, NU_1X2) == 7.0


def test_no_ems_vehicle_gives_cav_speed():
    assert paper_reward(7.5, 10.0, 1, None, None, None, NU_1X2) == 7.5


def test_after_exit_reward():
    from marl_ems.rewards import cav_reward
    from marl_ems.sim import Snapshot, VehicleState

    ems = VehicleState(-50.0, 20.0, 0, "e_0")
    snap = Snapshot(1.0, {"ems": ems}, ("G",), (), (), 0, (), ())
    assert cav_reward(snap, "cav_0", NU_1X2, 15.0) == 0.0  # the spec's default
    free = RewardConfig(nu1=1.0, nu2=0.6, nu3=1.0, nu4=1.0, after_exit="free_flow")
    # gone far ahead in the left lane, EMS in the right lane: nu1 * 20 + nu2 * 15
    assert cav_reward(snap, "cav_0", free, 15.0) == pytest.approx(20.0 + 9.0)
    gone = Snapshot(1.0, {}, ("G",), (), (), 0, (), ())
    assert cav_reward(gone, "cav_0", free, 15.0) == 15.0
    ems_only = RewardConfig(nu1=1.0, nu2=0.6, nu3=1.0, nu4=1.0, after_exit="ems_only")
    assert cav_reward(snap, "cav_0", ems_only, 15.0) == pytest.approx(20.0)  # nu1 * v_ev
    assert cav_reward(gone, "cav_0", ems_only, 15.0) == 0.0


def test_ems_range_credits_the_ems_speed_to_nearby_cavs_only():
    from marl_ems.rewards import cav_reward
    from marl_ems.sim import Snapshot, VehicleState

    ems = VehicleState(60.0, 20.0, 0, "e_0")
    near = VehicleState(20.0, 5.0, 1, "e_1")  # 40 m ahead of the EMS vehicle, other lane
    far = VehicleState(-150.0, 10.0, 1, "e_1")  # 210 m ahead
    snap = Snapshot(1.0, {"ems": ems, "cav_0": near, "cav_1": far}, ("G",), (), (), 0, (), ())
    local = RewardConfig(nu1=1.0, nu2=0.6, nu3=1.0, nu4=1.0, after_exit="ems_only",
                         ems_range=100.0)  # fmt: skip
    assert cav_reward(snap, "cav_0", local) == pytest.approx(20.0 + 0.6 * 5.0)  # nu1 v_ev + nu2 v
    assert cav_reward(snap, "cav_1", local) == pytest.approx(10.0)  # out of range: v_cav only
    assert cav_reward(snap, "cav_2", local) == 0.0  # gone: out of range, no EMS term
    paper = RewardConfig(nu1=1.0, nu2=0.6, nu3=1.0, nu4=1.0)
    assert cav_reward(snap, "cav_1", paper) == pytest.approx(20.0 + 0.6 * 10.0)  # paper: shared

from __future__ import annotations

import numpy as np
import pytest

from marl_ems.config import load_scenario
from marl_ems.observations import NO_FOLLOWER, NO_LEADER, OBS_HIGH, OBS_LOW, observe
from marl_ems.sim import Snapshot, VehicleState

CFG = load_scenario("paper_1x2")  # ems_speed 35, sensor_range 100, v2v_range 300


def snap(**vehicles: VehicleState) -> Snapshot:
    return Snapshot(1.0, vehicles, ("G", "G"), (), (), 0, (), 0)


def vs(x, speed, lane, lg=None, ls=None, fg=None, fs=None) -> VehicleState:
    return VehicleState(x, speed, lane, f"e_{lane}", lg, ls, fg, fs)


def test_hand_computed_observation():
    s = snap(cav_0=vs(40.0, 7.0, 1, 10.0, 3.5, 20.0, 14.0), ems=vs(60.0, 0.0, 0))
    obs = observe(s, "cav_0", CFG)
    expected = [3.5 / 35, 10 / 100, 14 / 35, 20 / 100, 0.0, 0.0, 60 / 200, 7 / 35, 40 / 200, 1.0]
    assert obs.dtype == np.float32
    np.testing.assert_allclose(obs, expected, rtol=1e-6)


def test_no_neighbours_use_documented_constants_not_sentinels():
    obs = observe(snap(cav_0=vs(40.0, 7.0, 1), ems=vs(60.0, 35.0, 1)), "cav_0", CFG)
    assert tuple(obs[0:2]) == NO_LEADER and tuple(obs[2:4]) == NO_FOLLOWER
    assert obs[4] == pytest.approx(1.0) and obs[5] == 1.0


def test_ems_out_of_v2v_range_is_zeroed():
    obs = observe(snap(cav_0=vs(-380.0, 7.0, 1), ems=vs(60.0, 20.0, 1)), "cav_0", CFG)
    assert obs[4] == obs[5] == obs[6] == obs[9] == 0.0
    assert obs[8] == pytest.approx(-1.9)


def test_absent_cav_gets_zeros_and_everything_lies_in_the_space():
    assert not observe(snap(ems=vs(60.0, 20.0, 0)), "cav_0", CFG).any()
    wild = snap(cav_0=vs(900.0, 99.0, 1, -3.0, 80.0, 500.0, 0.0), ems=vs(float("nan"), 50.0, 1))
    obs = observe(wild, "cav_0", CFG)
    assert np.all(obs >= OBS_LOW) and np.all(obs <= OBS_HIGH) and np.isfinite(obs).all()

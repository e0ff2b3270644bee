"""reward.kind: the authors' code reward (fork) and the travel-time reward, hand-valued and
in real SUMO (an episode's sum is -(w_ev T_ev + w_cav T_cav) to within one step)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_ems.config import RewardConfig
from marl_ems.rewards import (
    COMPONENTS,
    cav_reward,
    fork_components,
    fork_reward,
    paper_components,
    reward_weights,
    travel_time_reward,
)
from marl_ems.sim import Snapshot, VehicleState

FORK = RewardConfig(kind="fork")  # fork_ev 0.1, fork_cav 0.9


def test_fork_reward_pays_the_cav_for_being_slow_while_it_is_ahead():
    # CAV at x 10 ahead of the EMS vehicle at 30 (p = -20), EMS in its start lane 0, both stood:
    # (0.1 * 12 - 0.9 * 3) / 15 = (1.2 - 2.7) / 15 = -0.1
    assert fork_reward(3.0, 10.0, 12.0, 30.0, 0, 0, True, FORK, 15.0) == pytest.approx(-0.1)
    # the EMS vehicle has changed lanes: v_cav / v_max = 3 / 15
    assert fork_reward(3.0, 10.0, 12.0, 30.0, 1, 0, True, FORK, 15.0) == pytest.approx(0.2)
    # the EMS vehicle is ahead (p = 40 > 0): 0.2
    assert fork_reward(3.0, 50.0, 12.0, 10.0, 0, 0, True, FORK, 15.0) == pytest.approx(0.2)
    # not both stood still yet: 0.2
    assert fork_reward(3.0, 10.0, 12.0, 30.0, 0, 0, False, FORK, 15.0) == pytest.approx(0.2)
    # either vehicle absent: 0
    assert fork_reward(None, 0.0, 12.0, 30.0, 0, 0, True, FORK, 15.0) == 0.0
    assert fork_reward(3.0, 10.0, None, 0.0, 0, 0, True, FORK, 15.0) == 0.0


def test_travel_time_reward_charges_seconds_in_the_corridor():
    nu = RewardConfig(kind="travel_time", w_ev=10.0, w_cav=1.0, w_humans=0.5)
    # both in, 4 humans, dt 0.5: -(10 + 1 + 0.5 * 4) * 0.5 = -6.5
    assert travel_time_reward(True, True, 4, 0.5, nu) == pytest.approx(-6.5)
    assert travel_time_reward(False, True, 0, 0.5, nu) == pytest.approx(-0.5)
    assert travel_time_reward(False, False, 0, 0.5, nu) == 0.0


def _snap(vehicles: dict[str, VehicleState]) -> Snapshot:
    return Snapshot(1.0, vehicles, ("G",), (), (), 0, (), ())


@pytest.mark.parametrize("after_exit", ["zero", "ems_only", "free_flow"])
def test_paper_components_dotted_with_the_weights_are_eq7(after_exit):
    nu = RewardConfig(nu1=0.7, nu2=0.3, nu3=0.5, nu4=0.9, after_exit=after_exit)
    cases = [
        {"cav_0": VehicleState(10.0, 4.0, 1, "l_1"), "ems": VehicleState(30.0, 8.0, 0, "l_0")},
        {"cav_0": VehicleState(40.0, 4.0, 1, "l_1"), "ems": VehicleState(30.0, 8.0, 1, "l_1")},
        {"cav_0": VehicleState(10.0, 4.0, 1, "l_1"), "ems": VehicleState(30.0, 8.0, 1, "l_1")},
        {"cav_0": VehicleState(10.0, 4.0, 1, "l_1")},
        {"ems": VehicleState(-30.0, 20.0, 0, "l_0")},
        {},
    ]
    w = reward_weights(nu)
    assert len(w) == len(COMPONENTS["paper"])
    for vehicles in cases:
        snap = _snap(vehicles)
        comp = paper_components(snap, "cav_0", nu, 15.0)
        assert float(np.dot(w, comp)) == pytest.approx(cav_reward(snap, "cav_0", nu, 15.0))


def test_fork_components_dotted_with_the_weights_are_the_fork_reward():
    w = reward_weights(FORK)
    for args in [(3.0, 10.0, 12.0, 30.0, 0, 0, True), (3.0, 10.0, 12.0, 30.0, 1, 0, True),
                 (3.0, 50.0, 12.0, 10.0, 0, 0, True), (None, 0.0, 12.0, 30.0, 0, 0, True)]:  # fmt: skip
        comp = fork_components(*args, 15.0)
        assert float(np.dot(w, comp)) == pytest.approx(fork_reward(*args, FORK, 15.0))


def _episode(make_env, scenario: str, x_a: float, d: float, **overrides):
    env = make_env(scenario, record=True, record_corridor=True, end_on_clear=False,
                   horizon=240, **overrides)  # fmt: skip
    env.reset(seed=3, options={"x_a": x_a, "d": d})
    total = 0.0
    summary: dict = {}
    brake = np.array([-1.0], np.float32)
    while env.agents:  # hold for 10 s, then drive by the IDM
        act = brake if env.snapshot.time < 10.0 else None
        _, rewards, _, _, infos = env.step({"cav_0": act})
        total += rewards["cav_0"]
        summary = infos["cav_0"].get("episode_summary", summary)
    return env, total, summary


@pytest.mark.parametrize(
    ("scenario", "x_a", "d"), [("paper_1x1", 1.0, 16.0), ("paper_1x2", -191.0, 8.5)]
)
def test_travel_time_episode_sum_is_minus_the_weighted_travel_times(make_env, scenario, x_a, d):
    env, total, s = _episode(make_env, scenario, x_a, d, **{
        "reward.kind": "travel_time", "reward.w_ev": 3.0, "reward.w_cav": 2.0})  # fmt: skip
    assert math.isfinite(s["T_ev"]) and math.isfinite(s["T_cav"])
    expected = -(3.0 * s["T_ev"] + 2.0 * s["T_cav"])
    assert abs(total - expected) <= (3.0 + 2.0) * env.cfg.sim.step_length + 1e-9


def test_travel_time_humans_term_counts_the_humans_in_the_corridor(make_env):
    env, total, s = _episode(make_env, "paper_1x1", 8.5, 31.0, **{
        "reward.kind": "travel_time", "reward.w_ev": 0.0, "reward.w_cav": 0.0,
        "reward.w_humans": 1.0})  # fmt: skip
    exit_x = env.files.geometry.lane_x0[f"{env.files.geometry.last_exit_edge}_0"]
    dt = env.cfg.sim.step_length
    # the humans on corridor lanes before the exit road, from the recorded corridor vehicles
    # (junction lanes included in both), summed over the steps
    humans = sum(
        sum(1 for vid, x, _, _ in snap.corridor if x > exit_x and vid not in ("ems", "cav_0"))
        for snap in env.episode_snapshots[1:]
    )
    assert humans > 100  # the queues and the inflow: far from empty
    assert total == pytest.approx(-humans * dt, rel=0.02)


def test_fork_episode_rewards_follow_the_fork_reward_of_each_snapshot(make_env):
    # x_a 1 < d 16: the CAV starts ahead of the EMS vehicle and holds 10 s, then drives
    env = make_env("paper_1x1", record=True, end_on_clear=False, horizon=120,
                   **{"reward.kind": "fork"})  # fmt: skip
    env.reset(seed=3, options={"x_a": 1.0, "d": 16.0})
    brake = np.array([-1.0], np.float32)
    got, gated = [], 0
    while env.agents:
        act = brake if env.snapshot.time < 10.0 else None
        got.append(env.step({"cav_0": act})[1]["cav_0"])
    stood: set[str] = set()
    for snap, r in zip(env.episode_snapshots, [None, *got], strict=True):
        stood |= {v for v, st in snap.vehicles.items() if st.speed < 0.1}
        if r is None:
            continue
        me, ems = snap.vehicles.get("cav_0"), snap.vehicles.get("ems")
        if me is None or ems is None:
            assert r == 0.0
            continue
        both = {"cav_0", "ems"} <= stood
        gated += me.x <= ems.x and ems.lane == 0 and both
        assert r == pytest.approx(fork_reward(me.speed, me.x, ems.speed, ems.x, ems.lane, 0,
                                              both, FORK, 15.0))  # fmt: skip
    assert gated > 10  # the holding phase is in the gated case

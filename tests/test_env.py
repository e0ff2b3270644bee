"""ems_corridor_v0 on real SUMO: PettingZoo API, start state, slots, errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from marl_ems.ems_corridor_v0 import EmsCorridorEnv
from marl_ems.sim import BackendInUseError, SimulationError


def test_parallel_api_test(make_env):
    from pettingzoo.test import parallel_api_test

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(make_env("paper_1x2"), num_cycles=700)


def test_aec_api_test_checks_observations_in_space(make_env):
    from pettingzoo.test import api_test
    from pettingzoo.utils.conversions import parallel_to_aec

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        api_test(parallel_to_aec(make_env("paper_1x1")), num_cycles=700)


@pytest.mark.parametrize(
    ("scenario", "x_a", "d", "cav_lane_id"),
    [
        ("paper_1x1", 38.5, 61.0, "left0A0_1"),
        ("paper_1x2", 1.0, 16.0, "left0A0_1"),
        ("paper_1x2", -187.3, 8.5, "A0B0_1"),
    ],
)
def test_start_state_at_t0(make_env, scenario, x_a, d, cav_lane_id):
    env = make_env(scenario)
    obs, infos = env.reset(seed=3, options={"x_a": x_a, "d": d})
    s = env.snapshot
    ems, cav = s.vehicles["ems"], s.vehicles["cav_0"]
    assert ems.x == pytest.approx(d, abs=1e-6) and ems.lane == 0 and ems.speed == 0.0
    assert cav.x == pytest.approx(x_a, abs=1e-6) and cav.lane == 1 and cav.speed == 0.0
    assert cav.lane_id == cav_lane_id
    assert s.signals[0] == "G"  # t0 is the corridor green onset at intersection 1
    assert infos["cav_0"]["x_a"] == pytest.approx(x_a) and infos["cav_0"]["d"] == d
    assert obs["cav_0"][9] == 1.0  # EMS in V2V range


def test_slots_stay_until_the_episode_ends_and_actions_hold_the_cav(make_env):
    env = make_env("paper_1x2", num_cavs=2)
    env.reset(seed=0, options={"x_a": 1.0, "d": 16.0})
    hold = {a: np.array([-1.0], dtype=np.float32) for a in env.possible_agents}
    for _ in range(40):
        obs, rew, term, trunc, infos = env.step(hold)
        assert env.agents == env.possible_agents
        assert set(obs) == set(rew) == set(infos) == set(env.possible_agents)
    assert env.snapshot.vehicles["cav_0"].speed == 0.0  # held at the stop line through green
    assert infos["cav_0"]["active"]


def test_left_cav_is_inactive_with_zero_obs_and_reward(make_env):
    env = make_env("paper_1x1", end_on_clear=False, horizon=200)
    env.reset(seed=0, options={"x_a": 1.0, "d": 61.0})
    for _ in range(200):
        obs, rew, term, trunc, infos = env.step({})  # everyone by IDM
        if not infos["cav_0"]["active"]:
            break
    assert not infos["cav_0"]["active"]
    assert not obs["cav_0"].any() and rew["cav_0"] == 0.0


def test_infos_kept_from_earlier_steps_keep_their_facts(make_env):
    """Infos are reused between changes; one handed out is never changed afterwards."""
    env = make_env("paper_1x1", end_on_clear=False, horizon=200)
    _, first = env.reset(seed=0, options={"x_a": 1.0, "d": 16.0})
    kept = [first]
    while env.agents:
        kept.append(env.step({})[4])
    flags = [i["cav_0"]["active"] for i in kept]
    passed = [i["cav_0"]["ems_passed"] for i in kept]
    assert flags[0] and not flags[-1]  # the CAV left during the episode
    assert flags == sorted(flags, reverse=True)  # True until it left, then False
    assert not passed[0] and passed[-1] and passed == sorted(passed)
    assert "episode_summary" in kept[-1]["cav_0"]
    assert all("episode_summary" not in i["cav_0"] for i in kept[:-1])
    assert all(i["cav_0"]["sumo_seed"] == env.sumo_seed and i["cav_0"]["d"] == 16.0 for i in kept)


def test_episode_terminates_once_ems_and_cav_passed(make_env):
    env = make_env("paper_1x1")
    env.reset(seed=0, options={"x_a": 1.0, "d": 16.0})
    steps = 0
    while env.agents:
        _, _, term, trunc, infos = env.step({})
        steps += 1
    assert term["cav_0"] and not trunc["cav_0"] and infos["cav_0"]["ems_passed"]
    assert steps < 600


def test_truncation_at_horizon(make_env):
    env = make_env("paper_1x2", horizon=30)
    env.reset(seed=0)
    for _ in range(30):
        _, _, term, trunc, _ = env.step({"cav_0": np.array([-1.0], dtype=np.float32)})
    assert trunc["cav_0"] and not term["cav_0"] and env.agents == []


def test_sampled_start_uses_the_env_rng(make_env):
    env = make_env("paper_1x2", x_a=[1.0, 80.0], d=[8.5, 80.0])
    seen = set()
    for s in range(4):
        _, infos = env.reset(seed=s)
        seen.add((infos["cav_0"]["x_a"], infos["cav_0"]["d"]))
    assert len(seen) > 1
    _, a = env.reset(seed=1)
    _, b = env.reset(seed=1)
    assert a == b


def test_bad_reset_options(make_env):
    env = make_env("paper_1x1")
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(seed=0, options={"xa": 3})
    with pytest.raises(ValueError, match="downstream of intersection 1"):
        env.reset(seed=0, options={"x_a": -30.0, "d": 16.0})


def test_second_libsumo_env_in_one_process_is_refused(make_env):
    make_env("paper_1x1").reset(seed=0)
    with pytest.raises(BackendInUseError, match="one process per env"):
        make_env("paper_1x1").reset(seed=0)


def test_traci_backend_matches_libsumo(make_env):
    runs = []
    for backend in ("libsumo", "traci"):
        env = make_env("paper_1x2", backend=backend)
        obs, _ = env.reset(seed=5, options={"x_a": 23.5, "d": 46.0})
        trace = [obs["cav_0"]]
        while env.agents:
            obs, rew, *_ = env.step({"cav_0": np.array([0.2], dtype=np.float32)})
            trace.append(obs["cav_0"])
        env.close()
        runs.append(np.array(trace))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_sumo_start_error_carries_sumos_message(tmp_path):
    # (A malformed net file makes libsumo 1.28 itself segfault, so this uses a missing one.)
    from dataclasses import replace

    from marl_ems.config import load_scenario
    from marl_ems.network import build_scenario
    from marl_ems.sim import SumoSimulation
    from marl_ems.start_state import plan_start

    cfg = load_scenario("paper_1x1")
    files = build_scenario(cfg)
    missing = replace(files, net=tmp_path / "missing.net.xml")
    sim = SumoSimulation(cfg, missing)
    with pytest.raises(SimulationError) as e:
        sim.reset(0, plan_start(cfg, 1.0, 16.0))
    sim.close()
    assert "Process Error" not in str(e.value)
    assert "missing.net.xml" in str(e.value) and "not accessible" in str(e.value)
    ok = SumoSimulation(cfg, files)  # the process can still start a good one
    assert ok.reset(0, plan_start(cfg, 1.0, 16.0)).vehicles["cav_0"].x == 1.0
    ok.close()


def test_error_mid_episode_then_clean_reset(make_env):
    import libsumo

    env = make_env("paper_1x1")
    env.reset(seed=0)
    env.step({})
    libsumo.vehicle.remove("cav_0")  # pull the rug: the adapter's next command fails
    with pytest.raises(SimulationError, match="SUMO failed"):
        env.step({"cav_0": np.array([0.5], dtype=np.float32)})
    obs, infos = env.reset(seed=0)
    assert infos["cav_0"]["active"] and env.snapshot.time == 0.5
    env.step({})


def test_init_does_not_start_sumo():
    import marl_ems.sim.adapter as adapter

    EmsCorridorEnv("paper_1x2")  # SuperSuit builds one in the parent just for its spaces
    owner = adapter._LIBSUMO_OWNER() if adapter._LIBSUMO_OWNER else None
    assert owner is None or owner._conn is None


@pytest.mark.parametrize("scenario", ["paper_1x1", "paper_1x2"])
def test_lean_crossing_reads_give_the_recorded_throughput(make_env, scenario):
    """Without a record the env reads only the last intersection's stop-line loops, and only
    until the green in which the EMS vehicle crossed it ends: the episode summary's throughput
    must equal the one from a record with every crossing."""
    settings = [(1.0, 16.0), (38.5, 61.0), (20.0, 8.5)]
    if scenario == "paper_1x2":
        settings.append((-180.0, 31.0))
    summaries = {}
    for record in (False, True):
        env = make_env(scenario, record=record, end_on_clear=False, horizon=400)
        out = []
        for ep, (x_a, d) in enumerate(settings):
            env.reset(seed=ep, options={"x_a": x_a, "d": d})
            late = 0
            while env.agents:
                *_, infos = env.step({"cav_0": np.array([0.3], np.float32)})
                if env.snapshot.time > 148:  # the third corridor green (148-179 s)
                    late += len(env.snapshot.crossings)
            out.append(infos["cav_0"]["episode_summary"]["q"])
            # the EMS vehicle crossed in the first or second green: reading stopped by 105 s
            assert (late == 0) if not record else (late > 0)
        summaries[record] = out
        env.close()
    assert all(np.isfinite(summaries[True]))
    assert summaries[False] == summaries[True]

"""The single-agent Gymnasium view (ems_corridor_v0.gym_env) on real SUMO: gymnasium's env
checker, SB3's PPO on it directly, and cav_0's episode as in the PettingZoo env."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest

from marl_ems.ems_corridor_v0 import gym_env


@pytest.fixture
def make_gym():
    envs = []

    def _make(*args, **kwargs):
        env = gym_env(*args, **kwargs)
        envs.append(env)
        return env

    yield _make
    for env in envs:
        env.close()


def test_gymnasium_env_checker_passes(make_gym):
    from gymnasium.utils.env_checker import check_env

    env = make_gym("paper_1x1")
    assert isinstance(env, gymnasium.Env)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    # the one warning left: no spec (the env is not registered), so no other render mode made
    other = [str(w.message) for w in caught if "not having a spec" not in str(w.message)]
    assert other == []


def test_sb3_ppo_learns_on_it_directly(make_gym, tmp_path):
    from stable_baselines3 import PPO

    env = make_gym("paper_1x1", horizon=60)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, verbose=0,
                device="cpu")  # fmt: skip
    model.learn(256)
    assert model.num_timesteps >= 256
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)


def test_cav_0s_episode_as_in_the_pettingzoo_env(make_gym):
    """Same seed and options, same actions: the same observations, rewards and ends."""
    from marl_ems.ems_corridor_v0 import EmsCorridorEnv

    g = make_gym("paper_1x1", backend="traci")
    p = EmsCorridorEnv("paper_1x1", backend="traci")
    try:
        opts = {"x_a": 1.0, "d": 16.0}
        obs_g, info_g = g.reset(seed=5, options=opts)
        obs_p, info_p = p.reset(seed=5, options=opts)
        np.testing.assert_array_equal(obs_g, obs_p["cav_0"])
        assert info_g == info_p["cav_0"] and info_g is not info_p["cav_0"]
        total, steps = 0.0, 0
        while True:
            a = np.array([-1.0 if steps < 20 else 0.5], dtype=np.float32)
            obs_g, r_g, term, trunc, info_g = g.step(a)
            obs_p, r_p, terms, truncs, infos = p.step({"cav_0": a})
            np.testing.assert_array_equal(obs_g, obs_p["cav_0"])
            assert isinstance(r_g, float) and r_g == r_p["cav_0"]
            assert (term, trunc) == (terms["cav_0"], truncs["cav_0"])
            info_g["mine"] = 1  # a fresh dict: a wrapper may add keys
            assert "mine" not in infos["cav_0"]
            total += r_g
            steps += 1
            if term or trunc:
                break
        assert "episode_summary" in info_g and steps == info_g["episode_summary"]["steps"]
    finally:
        p.close()


@pytest.mark.parametrize(("scenario", "over", "what"), [
    ("paper_1x1", {"num_cavs": 2}, "agents.num_cavs 2"),
    ("paper_1x1_signals", {}, "signal agents"),
])  # fmt: skip
def test_several_agents_are_refused_with_the_way_out(scenario, over, what):
    with pytest.raises(ValueError, match=what) as e:
        gym_env(scenario, **over)
    assert "parallel_env" in str(e.value)

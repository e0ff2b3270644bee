"""Agent kinds behind one registry (marl_ems.agents): the built-in pair read from it, and a
trivial third kind (tests/kind_example.py) registered by a scenario, in an episode and in a
short real training."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from marl_ems import agents
from marl_ems.config import load_scenario

KIND = f"py:{Path(__file__).with_name('kind_example.py')}:ClockAgents"


@pytest.fixture
def clock_kind():
    yield KIND
    agents.unregister("clk")


def test_the_registry_holds_the_built_in_kinds():
    assert agents.KINDS["cav"].prefix == "cav_" and agents.KINDS["tls"].prefix == "tls_"
    assert agents.kind_of("cav_3") == "cav" and agents.kind_of("tls_0") == "tls"
    from marl_ems.controllers import scripted

    assert "shockwave" in scripted("cav")[0] and "preempt" in scripted("tls")[0]
    with pytest.raises(ValueError, match="no registered kind"):
        agents.kind_of("bus_0")
    with pytest.raises(ValueError, match="unknown agent kind 'bus'"):
        agents.spec("bus")


def test_the_built_in_kinds_bundles_say_their_action():
    from marl_ems.trainers.frozen import bundle_layout

    signals = load_scenario("paper_1x2_signals")
    assert bundle_layout(signals, "tls")[1] == (
        "argmax of a categorical over Discrete(2) (signals: 0 keep, 1 advance)"
    )
    assert bundle_layout(signals, "cav") == (None, None)
    hold_go = load_scenario("paper_1x1", {"agents.action": "hold_go"})
    assert "agents.action hold_go" in bundle_layout(hold_go, "cav")[1]


def test_a_kind_whose_prefix_overlaps_another_is_refused():
    with pytest.raises(ValueError, match="overlaps kind 'cav'"):
        agents.register(agents.KindSpec("cavalry", "cav"))
    assert "cavalry" not in agents.KINDS


def test_a_scenario_kind_that_cannot_load_is_one_line():
    from marl_ems.ems_corridor_v0 import parallel_env

    with pytest.raises(ValueError, match="agent kind 'py:nowhere_module:X': importing"):
        parallel_env(load_scenario("paper_1x1", {"agents.kinds": ["py:nowhere_module:X"]}))


def test_a_third_kind_runs_an_episode_beside_the_cav(clock_kind):
    from marl_ems.ems_corridor_v0 import ActionError, parallel_env

    env = parallel_env(load_scenario("paper_1x1", {"agents.kinds": [clock_kind]}), horizon=40)
    assert env.possible_agents == ["cav_0", "clk_0"]
    assert env.action_space("clk_0").n == 2 and env.observation_space("cav_0").shape == (10,)
    assert agents.kind_of("clk_0") == "clk"
    obs, infos = env.reset(seed=3)
    assert obs["clk_0"].tolist() == [pytest.approx(obs["clk_0"][0])] and infos["clk_0"]["active"]
    total = 0.0
    for t in range(40):
        obs, rew, term, trunc, infos = env.step({"cav_0": np.array([0.0], np.float32),
                                                 "clk_0": t % 2})  # fmt: skip
        total += rew["clk_0"]
        if not env.agents:
            break
    assert trunc["clk_0"] and trunc["cav_0"]
    assert total == 20.0 and infos["clk_0"]["ones_total"] == 20
    assert infos["cav_0"]["episode_summary"]["clk_ones"] == 20.0
    assert 0.0 < obs["clk_0"][0] <= 1.0
    env.reset(seed=3)
    with pytest.raises(ActionError, match="clk_0"):
        env.step({"clk_0": 5})
    env.close()


def test_a_third_kind_trains_beside_the_cav_and_gets_its_bundle(clock_kind, tmp_path):
    from marl_ems.policy import check_bundle_fits, load_bundle
    from marl_ems.trainers.config import default_train_config_path, load_train_config
    from marl_ems.trainers.sb3 import train

    tcfg = load_train_config(
        default_train_config_path("paper_1x1"),
        {"total_steps": 2048, "workers": 2, "eval_every": 0, "checkpoint_every": 1024,
         "ppo.n_steps": 256, "ppo.batch_size": 256, "ppo.n_epochs": 2,
         "scenario_overrides.agents.kinds": [clock_kind],
         "scenario_overrides.sim.horizon": 100},
    )  # fmt: skip
    bundle = train(tcfg, tmp_path / "run", progress=False)
    assert bundle == tmp_path / "run" / "policy"
    params, meta = load_bundle(tmp_path / "run" / "policy_clk")
    assert meta["kind"] == "clk" and meta["observation"]["features"] == ["t_frac"]
    assert "nothing happens" in meta["architecture"]["action"]
    check_bundle_fits(meta, load_scenario("paper_1x1", {"agents.kinds": [clock_kind]}),
                      tmp_path / "run" / "policy_clk")  # fmt: skip
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["status"] == "complete" and run["steps"] >= 2048
    # held fixed under its bundle, the kind plays its own Discrete(2) actions (not a CAV's hold)
    from marl_ems.policy import LearnedController

    acts = LearnedController(tmp_path / "run" / "policy_clk").act(
        {"clk_0": np.array([0.5], np.float32)}
    )
    assert acts["clk_0"] in (0, 1) and isinstance(acts["clk_0"], int)
    header = (tmp_path / "run" / "progress.csv").read_text().splitlines()[0].split(",")
    assert "ep_reward_clk" in header


def test_a_third_kind_can_be_held_fixed_under_its_own_controller(clock_kind, tmp_path):
    from marl_ems.config import ConfigError
    from marl_ems.trainers.config import default_train_config_path, load_train_config
    from marl_ems.trainers.sb3 import train

    base = {"total_steps": 1024, "workers": 2, "eval_every": 0, "checkpoint_every": 1024,
            "ppo.n_steps": 256, "ppo.batch_size": 256, "ppo.n_epochs": 1,
            "scenario_overrides.agents.kinds": [clock_kind],
            "scenario_overrides.sim.horizon": 100}  # fmt: skip
    path = default_train_config_path("paper_1x1")
    with pytest.raises(ConfigError, match="frozen.clk: unknown controller 'idle'; for clk: ones"):
        load_train_config(path, {**base, "frozen.clk": "idle"})
    train(load_train_config(path, {**base, "frozen.clk": "ones"}), tmp_path / "run",
          progress=False)  # fmt: skip
    assert (tmp_path / "run" / "policy").is_dir() and not (tmp_path / "run" / "policy_clk").exists()
    header = (tmp_path / "run" / "progress.csv").read_text().splitlines()[0].split(",")
    assert "ep_reward_clk" not in header


PLUGINS = Path(__file__).with_name("plugin_example.py")


def test_the_observation_and_reward_registries_hold_the_built_ins():
    from marl_ems.observations import OBSERVATIONS
    from marl_ems.rewards import REWARDS

    assert set(OBSERVATIONS) == {"paper"}
    assert set(REWARDS) == {"paper", "fork", "travel_time"}
    cfg = load_scenario("paper_1x1")
    assert cfg.agents.observation == "paper" and cfg.reward.kind == "paper"


def test_ones_own_observation_and_reward_run_in_an_episode():
    from marl_ems.ems_corridor_v0 import parallel_env

    cfg = load_scenario("paper_1x1", {"agents.observation": f"py:{PLUGINS}:speed_only",
                                      "reward.kind": f"py:{PLUGINS}:MinusOne",
                                      "agents.elapsed": True})  # fmt: skip
    env = parallel_env(cfg, horizon=10)
    assert env.observation_features == ("v_cav", "t_elapsed")
    assert env.observation_space("cav_0").shape == (2,)
    obs, _ = env.reset(seed=1)
    assert obs["cav_0"].shape == (2,)
    for _ in range(10):
        obs, rew, *_ = env.step({"cav_0": np.array([0.5], np.float32)})
        assert rew["cav_0"] == -1.0 and obs["cav_0"].shape == (2,)
    env.close()


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("agents.observation", f"py:{PLUGINS}:NOT_A_FUNCTION", "names no function"),
        ("agents.observation", f"py:{PLUGINS}:missing", "names no function"),
        ("reward.kind", "py:nowhere_module:R", "reward.kind 'py:nowhere_module:R': importing"),
    ],
)
def test_ones_own_observation_or_reward_that_cannot_load_is_one_line(key, value, match):
    from marl_ems.ems_corridor_v0 import parallel_env

    with pytest.raises(ValueError, match=match):
        parallel_env(load_scenario("paper_1x1", {key: value}))


def test_a_built_in_name_that_is_not_registered_is_refused_by_the_config():
    from marl_ems.config import ConfigError

    with pytest.raises(ConfigError, match="'reward.kind' must be one of 'paper', 'fork', "
                                          "'travel_time' or py:MODULE:NAME, got 'speed'"):  # fmt: skip
        load_scenario("paper_1x1", {"reward.kind": "speed"})

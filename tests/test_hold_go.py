"""agents.action hold_go (a Discrete(2) CAV action: 1 hold, 0 go): its space, its errors, that
it makes exactly the hold:T family's episodes, that a hold/go bundle acts the same in an env
with the continuous action, and a short training with it. Real SUMO."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from marl_ems.config import load_scenario
from marl_ems.controllers import HoldController
from marl_ems.ems_corridor_v0 import ActionError
from marl_ems.metrics import episode_metrics
from marl_ems.rollout import run_episode

# a setting where holding changes both travel times (paper_1x1: the EMS vehicle 31 m behind)
X_A, D, SEED = 16.0, 31.0, 3


class HoldAsDiscrete(HoldController):
    """hold:T with the hold/go action: 1 where hold:T brakes, 0 where it gives IDM the step."""

    def act(self, observations):
        return {a: (0 if u is None else 1) for a, u in super().act(observations).items()}


def times(ctrl, **overrides) -> tuple[float, float, float]:
    """(T_ev, T_cav censored, q) of one episode at the setting (libsumo: one env open at a time)."""
    from marl_ems.ems_corridor_v0 import EmsCorridorEnv

    env = EmsCorridorEnv("paper_1x1", record=True, **overrides)
    try:
        res = run_episode(env, ctrl, seed=SEED, x_a=X_A, d=D, sumo_seed=SEED)
        m = episode_metrics(res.record, tuple(env.cav_agents), env.cfg.network.speed_limit)
    finally:
        env.close()
    return m["T_ev_c"], m["T_cav_c"], m["q"]  # censored at the window: every one finite


HG = {"agents__action": "hold_go"}


def test_the_space_and_bad_actions(make_env):
    env = make_env("paper_1x1", record=True, **HG)
    assert env.action_space("cav_0") == gymnasium.spaces.Discrete(2)
    env.reset(seed=0, options={"x_a": X_A, "d": D})
    env.step({"cav_0": 1})
    env.step({"cav_0": np.array([0])})
    env.step({"cav_0": None})
    for bad in (2, 0.5, -1, np.array([1, 0]), "hold"):
        with pytest.raises(ActionError, match="cav_0"):
            env.step({"cav_0": bad})


@pytest.mark.parametrize("hold_s", [0.0, 6.0, 30.0])
def test_hold_go_makes_the_hold_family_exactly(hold_s):
    """hold:T in the continuous env and its 1/0 form in the hold/go env: the same episode."""
    want = times(HoldController(hold_s))
    assert times(HoldAsDiscrete(hold_s), **HG) == want
    if hold_s == 30.0:  # holding here does change the CAV's time
        assert want[1] > times(HoldController(0.0))[1]


def test_a_hold_go_bundle_acts_the_same_in_either_env(tmp_path):
    """A categorical CAV bundle whose hold logit wins: in the hold/go env it holds (1); in the
    continuous env its controller brakes (-1) for the same steps, so the episodes agree."""
    import torch

    from marl_ems.agents import HOLD_GO_ACTION
    from marl_ems.policy import BundleError, LearnedController, check_bundle_fits, export_bundle

    cfg = load_scenario("paper_1x1", {"agents.action": "hold_go"})
    torch.manual_seed(0)
    layers = {}
    for net in ("policy_net", "value_net"):
        dims = [10, 32, 32, 32]
        for i in range(3):
            layers[f"mlp_extractor.{net}.{2 * i}.weight"] = torch.zeros(dims[i + 1], dims[i])
            layers[f"mlp_extractor.{net}.{2 * i}.bias"] = torch.zeros(dims[i + 1])
    state = {**layers, "action_net.weight": torch.zeros(2, 32),
             "action_net.bias": torch.tensor([0.0, 1.0]),  # hold always
             "value_net.weight": torch.zeros(1, 32), "value_net.bias": torch.zeros(1)}  # fmt: skip
    meta = {"scenario": {"name": "paper_1x1"}, "training": {}}
    folder = export_bundle(state, tmp_path / "hg", meta, cfg, action=HOLD_GO_ACTION)
    got = times(LearnedController(folder), **HG)
    assert got == times(LearnedController(folder))
    assert got[1] > times(HoldController(0.0))[1]  # it holds: the CAV is slower than idle's
    plain = export_bundle({**state, "action_net.weight": torch.zeros(1, 32),
                           "action_net.bias": torch.zeros(1), "log_std": torch.zeros(1)},
                          tmp_path / "plain", meta, load_scenario("paper_1x1"))  # fmt: skip
    from marl_ems.policy import load_bundle

    with pytest.raises(BundleError, match="hold_go"):
        check_bundle_fits(load_bundle(plain)[1], cfg, plain)
    # its model card's sweep runs the scripted baselines (accelerations) beside it: in the
    # continuous env, where it acts the same
    from marl_ems.cards import card_sweep

    tr = {"train_config": {"scenario_overrides": {"agents.action": "hold_go"}}}
    sweep = card_sweep(folder, "paper_1x1", tr, seeds=1, workers=1, results=tmp_path / "card")
    from marl_ems.results import read_rows

    rows = [r for r in read_rows(sweep["csv"]) if r["setting"] == 0]
    assert {r["controller"] for r in rows} == {f"rl:{folder}", "shockwave", "idle", "oracle"}
    rl = next(r for r in rows if r["controller"] == f"rl:{folder}")
    # it holds all window: its CAV's censored time is the window's end, far above idle's
    assert rl["T_cav_c"] > next(r for r in rows if r["controller"] == "idle")["T_cav_c"] + 30


def test_a_short_training_with_the_hold_go_action(tmp_path):
    from marl_ems.policy import load_bundle
    from marl_ems.trainers.config import default_train_config_path, load_train_config
    from marl_ems.trainers.sb3 import train

    tcfg = load_train_config(default_train_config_path("paper_1x1"), {
        "total_steps": 2048, "workers": 2, "eval_every": 2048, "eval_seeds": 1, "ppo.n_steps": 512,
        "ppo.batch_size": 256, "ppo.init_hold_logit": 2.0,
        "scenario_overrides.agents.action": "hold_go"})  # fmt: skip
    bundle = train(tcfg, tmp_path / "run", progress=False)
    params, meta = load_bundle(bundle)
    assert params["action_net.bias"].shape == (2,) and "log_std" not in params
    assert "hold_go" in meta["architecture"]["action"]
    with pytest.raises(ValueError, match="init_hold_logit"):
        train(load_train_config(default_train_config_path("paper_1x1"), {
            "total_steps": 512, "ppo.n_steps": 256, "eval_every": 0,
            "ppo.init_action_mean": -1.0, "scenario_overrides.agents.action": "hold_go"}),
            tmp_path / "bad", progress=False)  # fmt: skip


@pytest.mark.parametrize(
    ("over", "says"),
    [
        ({"ppo.init_hold_logit": 2.0}, "ppo.init_hold_logit is for agents.action hold_go"),
        ({"ppo.init_action_mean": -1.0, "scenario_overrides.agents.action": "hold_go"},
         "ppo.init_action_mean sets a continuous CAV action's mean"),
    ],
)  # fmt: skip
def test_an_init_that_does_not_fit_the_cav_action_is_refused_when_the_config_loads(over, says):
    # before a run folder or a worker exists (it used to be found in the first model's set-up)
    from marl_ems.config import ConfigError
    from marl_ems.trainers.config import default_train_config_path, load_train_config

    with pytest.raises(ConfigError, match=says):
        load_train_config(default_train_config_path("paper_1x1"), over)

"""Frozen agent kinds (TrainConfig.frozen): a kind's agents driven by a controller inside the
env, on real SUMO, and the checks of the mapping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_ems.config import ConfigError
from marl_ems.trainers.config import load_train_config
from marl_ems.trainers.frozen import FrozenKinds, check_frozen, make_training_env
from marl_ems.trainers.sb3 import check_sb3_kinds


def test_check_frozen_names_kind_and_controller(tmp_path):
    assert check_frozen({"tls": "preempt", "cav": "shockwave"}) == {"tls": "preempt",
                                                                   "cav": "shockwave"}  # fmt: skip
    with pytest.raises(ConfigError, match="unknown agent kind 'bus'"):
        check_frozen({"bus": "idle"})
    with pytest.raises(ConfigError, match="frozen.tls: unknown controller 'shockwave'"):
        check_frozen({"tls": "shockwave"})  # a CAV controller for signals
    with pytest.raises(ConfigError, match="no policy bundle"):
        check_frozen({"cav": f"rl:{tmp_path / 'missing'}"})


def test_sb3_path_takes_signal_agents_and_refuses_freezing_absent_ones():
    from marl_ems.config import load_scenario

    scfg = load_scenario("paper_1x2_signals")
    check_sb3_kinds(load_train_config(None, {"scenario": "paper_1x2_signals"}), scfg)
    check_sb3_kinds(load_train_config(None, {"scenario": "paper_1x2_signals",
                                             "frozen": {"tls": "fixed"}}), scfg)  # fmt: skip
    plain = load_scenario("paper_1x2")
    check_sb3_kinds(load_train_config(None, {"scenario": "paper_1x2"}), plain)
    with pytest.raises(ConfigError, match="frozen.tls: scenario 'paper_1x2' has no signal"):
        check_sb3_kinds(load_train_config(None, {"scenario": "paper_1x2",
                                                 "frozen": {"tls": "fixed"}}), plain)  # fmt: skip


def test_frozen_signals_act_as_their_controller_in_evaluate():
    """The learner sees only cav_0; the signals do exactly what the same controller does when
    it drives them in run_episode (same seed, same CAV actions: the same episode)."""
    from marl_ems.controllers.base import Controller
    from marl_ems.controllers.signals import JointController, make_signal_controller
    from marl_ems.ems_corridor_v0 import EmsCorridorEnv
    from marl_ems.rollout import run_episode

    over = {"sim.horizon": 160}
    env = make_training_env({"scenario": "paper_1x2_signals", "frozen": {"tls": "preempt"},
                             "record": True, **over})  # fmt: skip
    assert isinstance(env, FrozenKinds) and env.possible_agents == ["cav_0"]
    obs, infos = env.reset(seed=7, options={"x_a": 40.0, "d": 38.5})
    assert list(obs) == ["cav_0"] and list(infos) == ["cav_0"]
    ev_frozen = []
    while env.agents:
        obs, rew, term, trunc, infos = env.step({"cav_0": np.array([0.2], np.float32)})
        assert list(rew) == ["cav_0"]
        ev_frozen.append(env.episode_snapshots[-1].vehicles.get("ems"))
    summary = infos["cav_0"]["episode_summary"]
    env.close()

    class Constant(Controller):
        name = "constant"

        def reset(self, context) -> None:
            self.agents = context.agents

        def act(self, observations):
            return {a: np.array([0.2], np.float32) for a in self.agents}

    ref = EmsCorridorEnv("paper_1x2_signals", record=True, **over)
    run_episode(ref, JointController(Constant(), make_signal_controller("preempt")), seed=7,
                x_a=40.0, d=38.5)  # fmt: skip
    ev_ref = [s.vehicles.get("ems") for s in ref.episode_snapshots[1:]]
    ref.close()
    assert len(ev_ref) == len(ev_frozen)
    assert [None if v is None else (v.x, v.speed) for v in ev_ref] == [
        None if v is None else (v.x, v.speed) for v in ev_frozen
    ]
    assert sum(v is not None for v in ev_frozen) > 20  # the EMS vehicle was there to compare
    assert math.isfinite(summary["T_ev"])  # and it got through


def test_eval_grid_expands_named_items_and_is_checked():
    from marl_ems.config import load_scenario
    from marl_ems.episodes import parse_grid

    cfg = load_scenario("paper_1x2_signals")
    held = [tuple(p) for p in cfg.evaluation.held_out]
    assert parse_grid(cfg, "held_out;1,61") == [*held, (1.0, 61.0)]
    assert parse_grid(cfg, "1,61;held_out") == [(1.0, 61.0), *held]
    tcfg = load_train_config("train/configs/paper_1x2_signals.yaml")
    assert len(parse_grid(cfg, tcfg.eval_grid)) == len(held) + 6
    with pytest.raises(ConfigError, match="eval_grid"):
        load_train_config(None, {"scenario": "paper_1x2_signals", "eval_grid": "held_out;1,x"})

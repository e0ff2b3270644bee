"""Several CAVs: placed lists, penetration rates with fixed slots, platoon_split, sweeps."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_python

from marl_ems.config import ConfigError, load_scenario
from marl_ems.controllers import make_controller
from marl_ems.controllers.shockwave import splitting_point
from marl_ems.rollout import run_episode
from marl_ems.start_state import plan_start


def test_placed_cavs():
    cfg = load_scenario("paper_1x2", {"placement": "placed", "num_cavs": 3,
                                      "placed": [[1, 1.0], [0, 23.5], [1, -187.3]]})  # fmt: skip
    plan = plan_start(cfg, 0.0, 16.0)
    assert plan.x_a == (1.0, 23.5, pytest.approx(-187.3)) and plan.cav_lanes == (1, 0, 1)
    with pytest.raises(ConfigError, match="occupied"):
        plan_start(
            load_scenario("paper_1x2", {"placement": "placed", "placed": [[0, 16.0]]}), 0, 16.0
        )


def test_penetration_draws_and_overflow():
    cfg = load_scenario(
        "paper_1x2", {"placement": "penetration", "penetration": 1.0, "num_cavs": 5}
    )
    plan = plan_start(cfg, 0.0, 16.0, np.random.default_rng(0))
    assert plan.overflow == 12 * 2 + 4 * 2 - 1 - 5  # every queued vehicle but the EMS vehicle
    # slots go to the front-most CAVs: the queue of intersection 2 first
    assert all(x < 0 for x in plan.x_a[:4])
    none = plan_start(load_scenario("paper_1x2", {"placement": "penetration", "num_cavs": 4}),
                      0.0, 16.0, np.random.default_rng(0))  # fmt: skip
    assert all(np.isnan(none.x_a)) and none.overflow == 0


def test_slot_semantics_at_half_penetration(make_env):
    env = make_env("paper_1x2", placement="penetration", penetration=0.5, num_cavs=20,
                   end_on_clear=False, horizon=240)  # fmt: skip
    _, infos = env.reset(seed=1, options={"d": 31.0})
    owner: dict[str, str] = {}
    left: set[str] = set()
    act = {a: np.array([0.4], dtype=np.float32) for a in env.possible_agents}
    appeared_later = False
    while env.agents:
        assert env.agents == env.possible_agents
        obs, rew, term, trunc, infos = env.step(act)
        for a, info in infos.items():
            vid = info["sumo_id"]
            if vid is None:
                assert not obs[a].any() and rew[a] == 0.0
                continue
            if a not in owner:
                owner[a] = vid
                appeared_later |= vid.startswith("inflow")
            assert owner[a] == vid  # a slot is never reused within the episode
            if not info["active"]:
                left.add(a)
                assert not obs[a].any() and rew[a] == 0.0
    assert appeared_later and left  # CAVs arrived with the inflow, some left the network
    assert len(set(owner.values())) == len(owner)


def test_same_seed_same_cav_draws_in_separate_processes():
    code = """
import json, numpy as np
from marl_ems.ems_corridor_v0 import EmsCorridorEnv
env = EmsCorridorEnv("paper_1x2", placement="penetration", penetration=0.5, num_cavs=20, end_on_clear=False, horizon=200)
env.reset(seed=4)
out = []
while env.agents:
    obs, rew, *_ , infos = env.step({a: np.array([0.2], np.float32) for a in env.agents})
    out.append([infos[a]["sumo_id"] for a in env.possible_agents] + [float(sum(rew.values()))])
print(json.dumps(out))
"""
    a, b = (json.loads(run_python(code).strip().splitlines()[-1]) for _ in range(2))
    assert a == b


def test_supersuit_vector_env_at_half_penetration():
    out = run_python("""
import numpy as np, supersuit as ss
from marl_ems.ems_corridor_v0 import EmsCorridorEnv
env = EmsCorridorEnv("paper_1x1", placement="penetration", penetration=0.5, num_cavs=8, horizon=120, end_on_clear=False)
vec = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 2, num_cpus=2)
obs, _ = vec.reset(seed=0)
ends = 0
for _ in range(130):
    obs, rew, term, trunc, infos = vec.step(np.zeros((vec.num_envs, 1), dtype=np.float32))
    ends += int(trunc.sum())
vec.close()
print("ENDS", ends, obs.shape)
""")
    assert "ENDS 16 (16, 10)" in out  # 2 envs x 8 slots, one whole 120-step episode each


def test_zero_penetration_is_the_unassisted_baseline(make_env):
    env = make_env("paper_1x2", record=True, placement="penetration", penetration=0.0,
                   num_cavs=8, end_on_clear=False, horizon=160)  # fmt: skip
    t = [run_episode(env, make_controller(c), seed=0, d=31.0, sumo_seed=5).record.tracks["ems"].x
         for c in ("idle", "shockwave", "platoon_split")]  # fmt: skip
    assert t[0] == t[1] == t[2]


def test_full_penetration_platoon_split_at_x_l(make_env):
    env = make_env("paper_1x2", record=True, placement="penetration", penetration=1.0,
                   num_cavs=64, end_on_clear=False, horizon=120)  # fmt: skip
    res = run_episode(env, make_controller("platoon_split"), seed=0, d=46.0, sumo_seed=2)
    ems = res.record.tracks["ems"]
    k = next(i for i in range(1, len(ems.lane)) if ems.lane[i - 1] == 0 and ems.lane[i] == 1)
    x_l = splitting_point(46.0, 15, 35, 10)
    # the EMS vehicle moves into the adjacent lane in the gap ahead of the split at x_L
    assert 0.0 < ems.x[k] <= x_l + 1.0
    assert not res.record.collisions


def test_penetration_with_sampled_start_ranges(make_env):
    env = make_env("paper_1x2", placement="penetration", penetration=0.25, num_cavs=8,
                   x_a=[-195.0, 50.0], d=[8.5, 61.0])  # fmt: skip
    _, infos = env.reset(seed=0)
    assert 8.5 <= infos["cav_0"]["d"] <= 61.0


def test_slot_indicator_appends_a_one_hot_of_the_slot(make_env):
    start = {"x_a": 23.5, "d": 16.0}
    plain = make_env("paper_1x2", num_cavs=2, end_on_clear=False, horizon=400)
    plain_obs, _ = plain.reset(seed=3, options=start)
    plain.close()  # one libsumo per process
    env = make_env("paper_1x2", num_cavs=2, slot_indicator=True, end_on_clear=False, horizon=400)
    assert env.observation_features[-2:] == ("slot_0", "slot_1")
    assert env.observation_space("cav_0").shape == (12,)
    obs, _ = env.reset(seed=3, options=start)
    assert obs["cav_0"][10:].tolist() == [1.0, 0.0] and obs["cav_1"][10:].tolist() == [0.0, 1.0]
    for a in env.possible_agents:  # the paper's ten features are unchanged
        assert np.array_equal(obs[a][:10], plain_obs[a])
        assert env.observation_space(a).contains(obs[a])
    gone = False
    while env.agents:
        obs, rew, _, _, infos = env.step(dict.fromkeys(env.agents))
        for a, info in infos.items():
            if not info["active"]:  # a CAV that has left: all twelve features zero
                gone = True
                assert obs[a].shape == (12,) and not obs[a].any() and rew[a] == 0.0
    assert gone


def test_infos_handed_out_at_half_penetration_are_never_changed(make_env):
    """Slots' infos are rebuilt piecewise as CAVs come and go; none returned earlier changes."""
    import copy

    env = make_env("paper_1x2", placement="penetration", penetration=0.5, num_cavs=20,
                   end_on_clear=False, horizon=240)  # fmt: skip
    _, infos = env.reset(seed=2)
    kept = [(infos, copy.deepcopy(infos))]
    act = {a: np.array([0.2], dtype=np.float32) for a in env.possible_agents}
    while env.agents:
        *_, infos = env.step(act)
        present = env.snapshot.vehicles
        for info in infos.values():  # each step's facts, whether rebuilt or handed out again
            assert info["active"] == (info["sumo_id"] in present)
        kept.append((infos, copy.deepcopy(infos)))
    assert len({id(i) for i, _ in kept}) > 10  # presence changed many times
    for given, as_given in kept:
        assert given.keys() == as_given.keys()
        for a in given:
            g, c = given[a], as_given[a]
            assert g.keys() == c.keys() and all(
                g[k] == c[k] or (g[k] != g[k] and c[k] != c[k]) for k in g
            )  # nan-safe equality (x_a of inflow CAVs)

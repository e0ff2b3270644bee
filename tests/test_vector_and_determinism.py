"""SuperSuit vector envs and whole-episode determinism, each run in its own process."""

from __future__ import annotations

import json

import pytest
from conftest import run_python

EPISODE = """
import hashlib, json, numpy as np
from marl_ems.ems_corridor_v0 import EmsCorridorEnv
env = EmsCorridorEnv("paper_1x2", end_on_clear=False, horizon=600)
obs, infos = env.reset(seed={seed}, options={{"x_a": 23.5, "d": 46.0}})
h = hashlib.sha256(obs["cav_0"].tobytes())
rng = np.random.default_rng(0)  # the same action sequence in every run
rewards = []
while env.agents:
    a = rng.uniform(-1, 1, size=1).astype(np.float32)
    obs, rew, term, trunc, infos = env.step({{"cav_0": a}})
    h.update(obs["cav_0"].tobytes())
    rewards.append(rew["cav_0"])
print(json.dumps({{"hash": h.hexdigest(), "rewards": rewards, "sumo_seed": infos["cav_0"]["sumo_seed"]}}))
env.close()
"""


def _episode(seed: int) -> dict:
    return json.loads(run_python(EPISODE.format(seed=seed)).strip().splitlines()[-1])


def test_same_seed_same_episode_in_separate_processes():
    a, b = _episode(7), _episode(7)
    assert len(a["rewards"]) == 600
    assert a == b


def test_different_seeds_give_different_traffic():
    a, b = _episode(7), _episode(8)
    assert a["sumo_seed"] != b["sumo_seed"]
    assert a["hash"] != b["hash"] and a["rewards"] != b["rewards"]


VEC = """
import numpy as np, supersuit as ss
from marl_ems.ems_corridor_v0 import EmsCorridorEnv
env = EmsCorridorEnv("paper_1x1")
vec = ss.pettingzoo_env_to_vec_env_v1(env)
vec = ss.concat_vec_envs_v1(vec, {n_envs}, num_cpus={n_cpus})
obs, _ = vec.reset(seed=0)
assert obs.shape == ({n_envs}, 10), obs.shape
ends = 0
for _ in range(400):
    obs, rew, term, trunc, infos = vec.step(np.full((vec.num_envs, 1), 0.5, dtype=np.float32))
    assert obs.shape == ({n_envs}, 10) and np.isfinite(obs).all()
    ends += int(term.sum() + trunc.sum())
vec.close()
print("ENDS", ends)
"""


def test_supersuit_vector_env_one_process_per_simulation():
    out = run_python(VEC.format(n_envs=2, n_cpus=2))
    ends = int(out.split("ENDS")[1])
    assert ends >= 2  # 1x1 episodes end in well under 400 steps and reset automatically


def test_supersuit_with_fewer_processes_than_envs_is_refused():
    with pytest.raises(AssertionError, match="one process per env"):
        run_python(VEC.format(n_envs=2, n_cpus=1))


FAST = """
import hashlib, json, numpy as np
from marl_ems.ems_corridor_v0 import EmsCorridorEnv
env = EmsCorridorEnv("paper_1x2", end_on_clear=False, horizon=120, fast_reset={fast})
out = []
for ep in range(3):
    obs, infos = env.reset(seed=7 if ep == 0 else None, options={{"x_a": 23.5, "d": 46.0}})
    t0 = env.snapshot
    start = {{v: (round(s.x, 6), s.lane) for v, s in t0.vehicles.items()}}
    h = hashlib.sha256(obs["cav_0"].tobytes())
    crossings = 0
    while env.agents:
        obs, rew, term, trunc, infos = env.step({{"cav_0": np.array([0.2], np.float32)}})
        h.update(obs["cav_0"].tobytes())
        crossings += len(env.snapshot.crossings)
    out.append({{"t0": t0.time, "signals": t0.signals, "start": start, "hash": h.hexdigest(),
                "crossings": crossings, "seed": infos["cav_0"]["sumo_seed"]}})
print(json.dumps(out))
env.close()
"""


def test_fast_reset_starts_like_a_restart_and_runs_deterministically():
    fast = json.loads(run_python(FAST.format(fast=True)).strip().splitlines()[-1])
    again = json.loads(run_python(FAST.format(fast=True)).strip().splitlines()[-1])
    slow = json.loads(run_python(FAST.format(fast=False)).strip().splitlines()[-1])
    assert fast == again  # the run as a whole repeats from its seed
    assert fast[0] == slow[0]  # the seeded first reset restarts SUMO in both modes
    for ep in fast[1:]:
        # a reloaded state: the same start state, clock and signals as a restart, nothing
        # left over from the previous episode (stop-line loops included) ...
        assert (ep["t0"], ep["signals"], ep["start"]) == (slow[0]["t0"], slow[0]["signals"],
                                                           slow[0]["start"])  # fmt: skip
        assert abs(ep["crossings"] - slow[0]["crossings"]) <= 5
        assert ep["seed"] == -1
    # ... but SUMO's random streams ran on: the traffic differs between episodes
    assert len({ep["hash"] for ep in fast}) == 3

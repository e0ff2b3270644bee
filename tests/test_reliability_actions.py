"""Bad actions raise errors naming the agent and the value (issue 13), on real SUMO."""

from __future__ import annotations

import numpy as np
import pytest

from marl_ems.ems_corridor_v0 import ActionError

F32 = np.float32


@pytest.fixture(scope="module")
def env():
    from marl_ems.ems_corridor_v0 import EmsCorridorEnv

    e = EmsCorridorEnv("paper_1x2", end_on_clear=False, horizon=50, max_accel=1.0)
    e.reset(seed=0)
    yield e
    e.close()


@pytest.mark.parametrize(
    ("actions", "needle"),
    [
        ({"cav_0": np.array([np.nan], F32)}, r"action for cav_0: array\(\[nan\].* is not finite"),
        ({"cav_0": np.array([-np.inf], F32)}, r"cav_0: array\(\[-inf\].* is not finite"),
        ({"cav_0": np.array([np.inf])}, r"cav_0: array\(\[inf\]\) is not finite"),
        ({"cav_0": float("nan")}, r"cav_0: nan is not finite"),
        ({"cav_0": np.array([0.5, 0.2], F32)}, r"cav_0: .* has shape \(2,\)"),
        ({"cav_0": np.zeros((1, 1), F32)}, r"cav_0: .* has shape \(1, 1\)"),
        ({"cav_0": np.array([], F32)}, r"cav_0: .* has shape \(0,\)"),
        ({"cav_0": "fast"}, r"cav_0: 'fast' is not a number"),
        ({"cav_0": [None]}, r"cav_0: \[None\] is not a number"),
        ({"cav_0": np.array([True])}, r"cav_0: array\(\[ True\]\) is not a number"),
        ({"cav_9": np.array([0.1], F32)}, r"unknown agent\(s\) \['cav_9'\]"),
        ({"cav_0": np.array([0.1], F32), "ems": None}, r"unknown agent\(s\) \['ems'\]"),
        ([0.1], r"must be a dict .* got list"),
        (None, r"must be a dict .* got NoneType"),
    ],
)
def test_bad_actions_raise_naming_the_agent_and_value(env, actions, needle):
    t = env.snapshot.time
    with pytest.raises(ActionError, match=needle):
        env.step(actions)
    assert env.snapshot.time == t  # nothing was applied: SUMO did not step
    assert issubclass(ActionError, ValueError)


def _speed_after(env, act, steps=4) -> float:
    env.reset(seed=3, options={"x_a": 1.0, "d": 46.0})  # cav_0 heads the left queue: no leader
    for _ in range(steps):
        env.step({"cav_0": act})
    return env.snapshot.vehicles["cav_0"].speed


def test_finite_out_of_bounds_actions_are_clipped(env):
    # max_accel 1 m/s^2 under the vType's accel 3: an unclipped 50 would reach SUMO's cap of
    # 3 m/s^2, a clipped one drives exactly as +1 (and differs from +0.5: the test can fail).
    one = _speed_after(env, np.array([1.0], F32))
    assert _speed_after(env, np.array([50.0], F32)) == one
    assert _speed_after(env, [50.0]) == one and _speed_after(env, 7) == one  # list, scalar
    assert _speed_after(env, np.array([0.5], F32)) < one
    assert one == pytest.approx(4 * 0.5 * 1.0, abs=1e-6)  # 4 steps of 0.5 s at 1 m/s^2


def test_step_after_close_names_the_fix(env):
    """Last in this file: it closes the shared env (and restarts it)."""
    from marl_ems.ems_corridor_v0 import EmsCorridorEnv

    fresh = EmsCorridorEnv("paper_1x1")  # SUMO starts at the first reset, not here
    with pytest.raises(RuntimeError, match=r"before reset\(\)"):
        fresh.step({})
    env.reset(seed=0)
    env.step({})
    env.close()
    with pytest.raises(RuntimeError, match=r"closed env .* call reset\(\)"):
        env.step({"cav_0": np.array([0.1], F32)})
    env.reset(seed=0)  # a reset starts SUMO again
    env.step({"cav_0": np.array([0.1], F32)})

"""The fast PPO update (marl_ems/ppo_update.py, ``ppo.update: fast``) against SB3's own
``PPO.train`` (``ppo.update: sb3``): losses and gradients on one batch, the weights after whole
updates (same minibatch order for a seed), the KL early stop, the fallback, and a real
training on SUMO with the same weights on both paths."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from marl_ems.trainers import ppo_update

OBS = 13


class _Spaces(gym.Env):
    """Only the spaces: the buffer is filled by hand."""

    def __init__(self, discrete: bool):
        self.observation_space = spaces.Box(-1, 1, (OBS,), np.float32)
        self.action_space = spaces.Discrete(2) if discrete else spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(OBS, np.float32), {}

    def step(self, action):
        return np.zeros(OBS, np.float32), 0.0, False, False, {}


def model(discrete: bool = False, activation=torch.nn.Tanh, **kw) -> PPO:
    """A PPO built as marl_ems.trainers.sb3.make_model builds it (3 x 32, SB3's Adam eps, foreach)."""
    torch.manual_seed(0)
    args = {"n_steps": 256, "batch_size": 128, "n_epochs": 10, "learning_rate": 3e-4, **kw}
    m = PPO("MlpPolicy", DummyVecEnv([lambda: _Spaces(discrete)] * 2), device="cpu",
            policy_kwargs={"net_arch": {"pi": [32] * 3, "vf": [32] * 3},
                           "activation_fn": activation,
                           "optimizer_kwargs": {"eps": 1e-5, "foreach": True}}, **args)  # fmt: skip
    m.set_logger(configure(None, []))
    return m


def fill(m: PPO, seed: int, discrete: bool = False) -> None:
    rng = np.random.default_rng(seed)
    b = m.rollout_buffer
    b.reset()
    b.observations[:] = rng.standard_normal(b.observations.shape)
    b.actions[:] = (rng.integers(0, 2, b.actions.shape) if discrete
                    else rng.standard_normal(b.actions.shape))  # fmt: skip
    b.values[:] = rng.standard_normal(b.values.shape)
    b.log_probs[:] = rng.standard_normal(b.log_probs.shape) * 0.1 - 1.0
    b.advantages[:] = rng.standard_normal(b.advantages.shape)
    b.returns[:] = b.advantages + b.values
    b.pos, b.full = b.buffer_size, True


def twins(discrete: bool = False, **kw) -> tuple[PPO, PPO]:
    a, b = model(discrete, **kw), model(discrete, **kw)
    b.policy.load_state_dict(a.policy.state_dict())
    b.policy.optimizer.load_state_dict(a.policy.optimizer.state_dict())
    return a, b


def run_both(a: PPO, b: PPO, seed: int = 5) -> tuple[dict, dict]:
    np.random.seed(seed)  # SB3 draws its minibatch permutations from numpy's global RNG
    a.train()
    la = dict(a.logger.name_to_value)
    np.random.seed(seed)
    ppo_update.train(b)
    return la, dict(b.logger.name_to_value)


SETTINGS = [{}, {"ent_coef": 0.01, "clip_range_vf": 0.2}, {"normalize_advantage": False}]


@pytest.mark.parametrize("discrete", [False, True], ids=["gaussian", "categorical"])
@pytest.mark.parametrize("kw", SETTINGS, ids=["default", "entropy+vf-clip", "raw-advantages"])
def test_one_batch_losses_and_gradients_are_sb3s(discrete, kw):
    """One epoch, one minibatch (the whole buffer), no gradient clipping: the gradients SB3's
    update leaves in .grad against ppo_update.minibatch_loss's on the same minibatch, and the
    logged losses of both updates, to 1e-6."""
    a, b = twins(discrete, n_epochs=1, batch_size=512, max_grad_norm=1e9, **kw)
    c = model(discrete, n_epochs=1, batch_size=512, max_grad_norm=1e9, **kw)
    c.policy.load_state_dict(a.policy.state_dict())
    for m in (a, b, c):
        fill(m, 1, discrete)
    assert ppo_update.supported(b)
    la, lb = run_both(a, b)
    np.random.seed(5)  # the minibatch SB3 drew in run_both
    perm = torch.from_numpy(np.random.permutation(512))
    batch = {k: v.index_select(0, perm) for k, v in ppo_update._buffer_tensors(c).items()}
    c.policy.set_training_mode(True)
    clip_vf = kw.get("clip_range_vf")
    terms = ppo_update.minibatch_loss(c, ppo_update._net(c), batch, 0.2, clip_vf)
    terms["loss"].backward()
    assert terms["loss"].item() == pytest.approx(la["train/loss"], rel=1e-6, abs=1e-6)
    for (name, pa), (_, pc) in zip(a.policy.named_parameters(), c.policy.named_parameters(),
                                   strict=True):  # fmt: skip
        assert pa.grad is not None and pa.grad.abs().sum() > 0 or name == "log_std", name
        torch.testing.assert_close(pc.grad, pa.grad, rtol=0, atol=1e-6, msg=name)
    for key in ("train/loss", "train/policy_gradient_loss", "train/value_loss",
                "train/entropy_loss", "train/approx_kl", "train/clip_fraction"):  # fmt: skip
        assert lb[key] == pytest.approx(la[key], rel=1e-6, abs=1e-6), key
    assert set(lb) == set(la)


@pytest.mark.parametrize("discrete", [False, True], ids=["gaussian", "categorical"])
@pytest.mark.parametrize("kw", SETTINGS, ids=["default", "entropy+vf-clip", "raw-advantages"])
def test_whole_updates_give_sb3s_weights_bit_for_bit(discrete, kw):
    """10 epochs x 4 minibatches, three updates in a row (Adam's state carried): the same
    weights and optimizer state, so the minibatch order for a seed is SB3's too."""
    a, b = twins(discrete, **kw)
    for seed in range(3):
        fill(a, seed, discrete)
        fill(b, seed, discrete)
        run_both(a, b, seed=10 + seed)
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    oa, ob = a.policy.optimizer.state_dict()["state"], b.policy.optimizer.state_dict()["state"]
    assert all(torch.equal(oa[i][k], ob[i][k]) for i in oa for k in oa[i])
    assert a._n_updates == b._n_updates == 30
    # another permutation is another update: the order matters, and is the seed's
    c = model(discrete, **kw)
    c.policy.load_state_dict(model(discrete, **kw).policy.state_dict())
    fill(c, 0, discrete)
    np.random.seed(999)
    ppo_update.train(c)
    d = model(discrete, **kw)
    fill(d, 0, discrete)
    np.random.seed(10)
    ppo_update.train(d)
    assert not all(torch.equal(c.policy.state_dict()[k], d.policy.state_dict()[k]) for k in sa)


def test_the_kl_early_stop_is_sb3s():
    a, b = twins(target_kl=0.001, learning_rate=1e-2)
    fill(a, 3)
    fill(b, 3)
    la, lb = run_both(a, b)
    assert a._n_updates == b._n_updates < 10  # it stopped early, in the same epoch
    assert all(
        torch.equal(x, y) for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True)
    )
    assert lb["train/approx_kl"] == pytest.approx(la["train/approx_kl"], rel=1e-6)


def test_an_unsupported_policy_runs_sb3s_update():
    a, b = twins(activation=torch.nn.ELU)
    assert not ppo_update.supported(b)
    fill(a, 4)
    fill(b, 4)
    run_both(a, b)
    assert all(
        torch.equal(x, y) for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True)
    )


def test_a_real_training_has_the_same_weights_on_both_updates(tmp_path):
    """paper_1x1 on real SUMO, two workers, 3 rollouts: ppo.update fast and sb3 give the same
    policy.pt bit for bit (and so the same held-out evaluations)."""
    from marl_ems.trainers.config import default_train_config_path, load_train_config
    from marl_ems.trainers.sb3 import train

    def cfg(update: str):
        return load_train_config(default_train_config_path("paper_1x1"), {
            "total_steps": 3072, "workers": 2, "eval_every": 0,
            "ppo.n_steps": 512, "ppo.batch_size": 256, "ppo.update": update})  # fmt: skip

    fast = train(cfg("fast"), tmp_path / "fast", progress=False)
    ref = train(cfg("sb3"), tmp_path / "sb3", progress=False)
    ta, tb = (torch.load(p / "policy.pt", weights_only=True) for p in (fast, ref))
    assert set(ta) == set(tb) and all(torch.equal(ta[k], tb[k]) for k in ta)
    meta = (tmp_path / "fast" / "run.json").read_text()
    assert '"update": "fast"' in meta


def test_a_model_card_names_the_update_that_trained_the_bundle():
    from marl_ems.analysis.model_card import update_words

    assert update_words({}) == "stable-baselines3 update"  # bundles from before ppo.update
    assert update_words({"ppo": {"update": "sb3"}}) == "stable-baselines3 update"
    assert update_words({"ppo": {"update": "fast"}}).startswith("marl-ems's PPO update")

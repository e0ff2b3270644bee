"""Training end to end on real SUMO: a short run, determinism, resume, Ctrl-C, bad files."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ROOT, sigint_default
from proctable import in_group

from marl_ems.policy import BundleError, LearnedController, export_bundle, load_bundle
from marl_ems.trainers.config import default_train_config_path, load_train_config
from marl_ems.trainers.run import CheckpointError
from marl_ems.trainers.sb3 import RunningReturnNorm, gae_advantages, train
from marl_ems.trainers.selection import beats_shockwave

SHORT = {
    "scenario": "paper_1x1",
    "total_steps": 4096,
    "workers": 2,
    "checkpoint_every": 2048,
    "eval_every": 0,
    "ppo.n_steps": 512,
    "ppo.batch_size": 512,
    "ppo.n_epochs": 2,
}


def short_cfg(**kw):
    return load_train_config(default_train_config_path("paper_1x1"), {**SHORT, **kw})


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "short"
    bundle = train(short_cfg(eval_every=2048, eval_seeds=1), run, progress=False)
    return run, bundle


def test_short_run_produces_checkpoints_bundle_and_logs(short_run):
    run, bundle = short_run
    assert [p.name for p in sorted((run / "checkpoints").glob("*.pt"))] == [
        "ckpt_000000002048.pt", "ckpt_000000004096.pt"]  # fmt: skip
    import csv

    with open(run / "progress.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["steps"]) for r in rows] == [1024, 2048, 3072, 4096]
    for col in ("ep_reward", "T_ev", "T_cav", "q", "collisions", "steps_per_s"):
        assert col in rows[0]
    for r in rows:  # where the workers' time went: SUMO and resets are parts of the rollout
        worker, sumo, reset = (float(r[k]) for k in ("worker_s", "worker_sumo_s", "worker_reset_s"))
        assert 0 < sumo < worker and 0 <= reset < worker and sumo + reset < worker
        assert worker <= float(r["collect_s"])
    with open(run / "evals.csv", newline="") as fh:
        evals = list(csv.DictReader(fh))
    assert [int(r["steps"]) for r in evals] == [2048, 4096]
    assert float(evals[0]["shockwave_T_ev"]) > 0 and (run / "best" / "policy.pt").exists()
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "complete" and meta["steps"] == 4096 and not meta["resumed"]
    assert (
        "git_commit" in meta and meta["versions"]["libsumo"] and meta["train_config"]["seed"] == 0
    )
    assert list((run / "tb").iterdir())  # TensorBoard events


def test_bundle_loads_and_evaluates(short_run, tmp_path):
    from marl_ems.evaluate import evaluate
    from marl_ems.results import read_rows

    _, bundle = short_run
    params, meta = load_bundle(bundle)
    assert meta["architecture"]["pi"] == [32, 32, 32] and meta["scenario"]["name"] == "paper_1x1"
    assert sum(p.size for p in params.values()) < 10_000  # a few KB
    path = evaluate("paper_1x1", [f"rl:{bundle}", "shockwave"], grid="1,16", seeds=1, workers=1,
                    out=tmp_path, progress=False)  # fmt: skip
    rows = read_rows(path)
    assert {r["controller"] for r in rows} == {f"rl:{bundle}", "shockwave"}
    assert all(np.isfinite(r["T_ev"]) for r in rows)


def test_bundle_on_an_env_with_other_features_is_a_clear_error(short_run):
    _, bundle = short_run
    ctrl = LearnedController(bundle)
    with pytest.raises(ValueError, match="takes 10 observation features"):
        ctrl.act({"cav_0": np.zeros(12, dtype=np.float32)})
    assert ctrl.act({"cav_0": np.zeros(10, dtype=np.float32)})["cav_0"].shape == (1,)


def test_same_seed_same_weights(tmp_path):
    a = train(short_cfg(total_steps=2048), tmp_path / "a", progress=False)
    b = train(short_cfg(total_steps=2048), tmp_path / "b", progress=False)
    c = train(short_cfg(total_steps=2048, seed=1), tmp_path / "c", progress=False)
    ta, tb, tc = (torch.load(p / "policy.pt", weights_only=True) for p in (a, b, c))
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    assert not all(torch.equal(ta[k], tc[k]) for k in ta)


def test_ctrl_c_saves_then_resume_finishes(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "marl_ems.cli", "train", "--scenario", "paper_1x1",
           "--total-steps", "200000", "--workers", "2", "--out", str(run),
           "--set", "eval_every=0", "--set", "checkpoint_every=100000", "--set", "ppo.n_steps=512"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True, text=True, preexec_fn=sigint_default)  # fmt: skip
    deadline = time.time() + 120
    while not (run / "progress.csv").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "resume with" in err
    deadline = time.time() + 10  # exiting children may take a moment to be reaped
    while in_group(proc.pid) and time.time() < deadline:
        time.sleep(0.2)
    assert in_group(proc.pid) == []  # no worker (and no SUMO) left behind
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "interrupted"
    saved = sorted((run / "checkpoints").glob("*.pt"))
    assert saved and meta["steps"] < 200000
    # Resume to a smaller total so the test stays short: the run config is the run's own.
    cfg = json.loads((run / "run.json").read_text())
    cfg["train_config"]["total_steps"] = meta["steps"] + 2048
    (run / "run.json").write_text(json.dumps(cfg))
    train(None, run, resume=True, progress=False)
    meta = json.loads((run / "run.json").read_text())
    assert (
        meta["resumed"]
        and meta["status"] == "complete"
        and meta["steps"] >= cfg["train_config"]["total_steps"]
    )
    assert meta["resumes"][0]["from_checkpoint"] == saved[-1].name


def test_corrupt_checkpoint_is_a_clear_error(short_run, tmp_path):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(short_run[0], run)
    meta = json.loads((run / "run.json").read_text())
    meta["status"] = "interrupted"  # a complete run is not resumed at all
    (run / "run.json").write_text(json.dumps(meta))
    last = sorted((run / "checkpoints").glob("*.pt"))[-1]
    last.write_bytes(last.read_bytes()[:1000])  # truncated
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        train(None, run, resume=True, progress=False)
    with pytest.raises(CheckpointError, match="no run.json"):
        train(None, tmp_path / "nothing", resume=True, progress=False)


def test_existing_run_folder_is_not_overwritten(short_run):
    with pytest.raises(ValueError, match="already holds a run"):
        train(short_cfg(), short_run[0], progress=False)


def test_bundle_hash_check_and_no_pickled_code(short_run, tmp_path):
    import shutil

    _, bundle = short_run
    bad = tmp_path / "bad"
    shutil.copytree(bundle, bad)
    meta = json.loads((bad / "policy.json").read_text())
    meta["scenario"]["name"] = "tampered"
    (bad / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match="policy.json does not match its SHA-256"):
        load_bundle(bad)

    class Evil:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    evil = tmp_path / "evil"
    params, meta = load_bundle(bundle)
    export_bundle(
        {k: torch.tensor(v) for k, v in params.items()}, evil, {"scenario": meta["scenario"]}
    )
    torch.save({"x": Evil()}, evil / "policy.pt")  # a malicious file with a correct hash:
    import hashlib

    sums = (evil / "SHA256SUMS").read_text().splitlines()
    digest = hashlib.sha256((evil / "policy.pt").read_bytes()).hexdigest()
    (evil / "SHA256SUMS").write_text("\n".join([f"{digest}  policy.pt", sums[1]]) + "\n")
    with pytest.raises(BundleError, match="could not be read safely"):
        LearnedController(evil)
    assert not (tmp_path / "pwned").exists()


def test_running_return_norm_hand_computed():
    # RunningMeanStd starts at mean 0, var 1, count 1e-4; gamma 0.5, rewards 2, 2.
    norm = RunningReturnNorm(n_envs=1, gamma=0.5)
    out = norm(np.array([[2.0], [2.0]]), np.array([[1.0], [0.0]]))
    # step 1: return 2 -> mean 2 / 1.0001, var (1e-4 + 4e-4 / 1.0001) / 1.0001 = 4.9995e-4
    # -> 2 / sqrt(4.9995e-4) = 89.4, clipped to 10
    assert out[0, 0] == pytest.approx(10.0)
    # step 2: return 2 * 0.5 + 2 = 3; Welford merge of one more sample
    mean1, var1, n1 = 2 / 1.0001, (1e-4 + 4e-4 / 1.0001) / 1.0001, 1.0001
    delta = 3.0 - mean1
    var2 = (var1 * n1 + delta**2 * n1 / (n1 + 1)) / (n1 + 1)
    assert norm.ret[0] == pytest.approx(3.0)
    assert out[1, 0] == pytest.approx(2.0 / math.sqrt(var2 + 1e-8))  # var2 = 0.2503
    assert out[1, 0] == pytest.approx(3.997, abs=1e-3)
    # a new episode restarts the return
    norm(np.array([[1.0]]), np.array([[1.0]]))
    assert norm.ret[0] == pytest.approx(1.0)


def test_beats_shockwave_rule():
    sw = {"T_ev": 20.0, "T_cav": 30.0, "collisions": 0.0, "ems_failed": 0.0}
    assert beats_shockwave({"T_ev": 20.3, "T_cav": 25.0, "collisions": 0.0, "ems_failed": 0.0}, sw)
    assert not beats_shockwave(
        {"T_ev": 21.0, "T_cav": 25.0, "collisions": 0.0, "ems_failed": 0.0}, sw
    )
    assert not beats_shockwave(
        {"T_ev": 19.0, "T_cav": 31.0, "collisions": 0.0, "ems_failed": 0.0}, sw
    )
    assert not beats_shockwave(
        {"T_ev": 19.0, "T_cav": 25.0, "collisions": 1.0, "ems_failed": 0.0}, sw
    )


def test_bad_training_config_is_named(tmp_path):
    from marl_ems.config import ConfigError

    bad = tmp_path / "t.yaml"
    bad.write_text("scenario: paper_1x1\nppo:\n  n_stepz: 5\n")
    with pytest.raises(ConfigError, match="unknown key 'ppo.n_stepz'"):
        load_train_config(bad)
    bad.write_text("scenario: paper_1x1\nworkers: 0\n")
    with pytest.raises(ConfigError, match="'workers' = 0 is outside"):
        load_train_config(bad)


def test_model_card_of_a_shipped_policy(tmp_path):
    import shutil

    from marl_ems.cards import write_model_card

    bundle = tmp_path / "paper_1x1"
    shutil.copytree(ROOT / "train" / "policies" / "paper_1x1", bundle,
                    ignore=shutil.ignore_patterns("evaluation", "MODEL_CARD.md"))  # fmt: skip
    card = write_model_card(bundle, seeds=1, workers=2).read_text()
    for needle in ("## Training", "total steps", "| DRL (this policy", "| shockwave |",
                   "| oracle |", "25 % or more better in", "collisions: 0"):  # fmt: skip
        assert needle in card, needle
    # the shipped 1x1 policy drives as a human (its search found nothing better): the card says so
    assert "every row equals idle's: it drives as a human" in card
    for other in ("paper_1x2", "paper_1x2_p025", "paper_1x2_2cav"):  # every shipped bundle
        load_bundle(ROOT / "train" / "policies" / other)


def test_reward_normalization_equals_sb3s_step_by_step_running_std():
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    rng = np.random.default_rng(0)
    norm = RunningReturnNorm(n_envs=3, gamma=0.99)
    rms, ret = RunningMeanStd(shape=()), np.zeros(3)
    for _ in range(3):  # several rollouts: the state carries over
        rewards = rng.uniform(0.0, 15.0, size=(200, 3)).astype(np.float32)
        starts = (rng.random((200, 3)) < 0.02).astype(np.float32)
        out = norm(rewards, starts)
        for t in range(200):
            ret = np.where(starts[t] > 0, 0.0, ret) * 0.99 + rewards[t]
            rms.update(ret)
            expected = np.clip(rewards[t] / np.sqrt(rms.var + 1e-8), -10, 10)
            np.testing.assert_allclose(out[t], expected, rtol=1e-5)
        assert norm.rms.var == pytest.approx(float(rms.var), rel=1e-9)
        assert norm.rms.mean == pytest.approx(float(rms.mean), rel=1e-9)
        assert norm.rms.count == pytest.approx(float(rms.count))
        np.testing.assert_array_equal(norm.ret, ret)  # the running returns, bit for bit


def test_gae_hand_computed():
    # gamma = lambda = 0.5; step 2 starts a new episode, so step 1 does not look past it.
    adv = gae_advantages(
        np.array([[1.0], [2.0], [3.0]], np.float32), np.ones((3, 1), np.float32),
        np.array([[1.0], [0.0], [1.0]], np.float32), np.array([2.0], np.float32),
        np.array([0.0], np.float32), 0.5, 0.5,
    )  # fmt: skip
    # t=2: 3 + 0.5 * 2 - 1 = 3; t=1: 2 - 1 = 1 (episode ends); t=0: 1 + 0.5 * 1 - 1 + 0.25 * 1
    np.testing.assert_array_equal(adv, np.array([[0.75], [1.0], [3.0]], np.float32))
    assert adv.dtype == np.float32


def test_gae_equals_sb3s_rollout_buffer_bit_for_bit():
    import gymnasium as gym
    from stable_baselines3.common.buffers import RolloutBuffer

    rng = np.random.default_rng(1)
    for last_start in ([0.0, 1.0], [1.0, 0.0]):
        buf = RolloutBuffer(300, gym.spaces.Box(-1, 1, (9,)), gym.spaces.Box(-1, 1, (1,)),
                            "cpu", gae_lambda=0.95, gamma=0.99, n_envs=2)  # fmt: skip
        buf.rewards[:] = rng.normal(0.0, 3.0, (300, 2))
        buf.values[:] = rng.normal(0.0, 5.0, (300, 2))
        buf.episode_starts[:] = rng.random((300, 2)) < 0.02
        last_v = torch.tensor(rng.normal(size=(2, 1)), dtype=torch.float32)
        done = np.array(last_start, np.float32)
        ours = gae_advantages(buf.rewards, buf.values, buf.episode_starts,
                              last_v.numpy().ravel(), done, 0.99, 0.95)  # fmt: skip
        buf.compute_returns_and_advantage(last_values=last_v, dones=done)
        np.testing.assert_array_equal(ours, buf.advantages)


def test_mask_inactive_zeroes_the_advantage_of_empty_slots():
    """Penetration slots without a CAV carry no decision: with ppo.mask_inactive their
    advantages are 0 and the active ones are normalized among themselves."""
    from marl_ems.config import load_scenario
    from marl_ems.trainers.rollout_workers import RolloutWorkers
    from marl_ems.trainers.sb3 import collect, make_model

    tcfg = load_train_config(
        default_train_config_path("paper_1x2"),
        {"ppo.n_steps": 64, "ppo.mask_inactive": True, "workers": 1,
         "scenario_overrides": {"sim.horizon": 40, "sim.end_on_clear": False,
                                "agents.placement": "penetration", "agents.penetration": 0.5,
                                "agents.num_cavs": 16}},
    )  # fmt: skip
    scfg = load_scenario(tcfg.scenario, tcfg.scenario_overrides)
    workers = RolloutWorkers({"scenario": scfg}, 1, seed=0)
    try:
        model = make_model(tcfg, workers)
        assert not model.normalize_advantage
        collect(model, workers, None, mask_inactive=True)
    finally:
        workers.close()
    buf = model.rollout_buffer
    empty = ~buf.observations.any(axis=2)  # an inactive slot sees the zero observation
    assert empty.any() and (~empty).any()
    assert (buf.advantages[empty] == 0).all()
    on = buf.advantages[~empty]
    assert abs(on.mean()) < 1e-5 and on.std() == pytest.approx(1.0, abs=1e-3)


def test_overlapped_update_is_deterministic_and_trains_on_one_update_old_rollouts(tmp_path):
    over = short_cfg(total_steps=2048, **{"ppo.overlap_update": True})
    a = train(over, tmp_path / "a", progress=False)
    b = train(over, tmp_path / "b", progress=False)
    sync = train(short_cfg(total_steps=2048), tmp_path / "sync", progress=False)
    ta, tb, ts = (torch.load(p / "policy.pt", weights_only=True) for p in (a, b, sync))
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    # Two rollouts: the first update is the same; the second trains on a rollout of the
    # starting policy (overlapped) instead of the once-updated one (sync).
    assert not all(torch.equal(ta[k], ts[k]) for k in ta)
    meta = json.loads((tmp_path / "a" / "run.json").read_text())
    assert meta["train_config"]["ppo"]["overlap_update"] is True and meta["steps"] == 2048


def test_rollout_workers_start_finish_and_close_with_a_rollout_in_flight():
    from marl_ems.config import load_scenario
    from marl_ems.trainers.rollout_workers import RolloutWorkers
    from marl_ems.trainers.sb3 import make_model, policy_params

    tcfg = short_cfg()
    workers = RolloutWorkers({"scenario": load_scenario("paper_1x1")}, 1, seed=0)
    try:
        params = policy_params(make_model(tcfg, workers))
        with pytest.raises(RuntimeError, match="no rollout is being collected"):
            workers.finish()
        workers.start(params, 16)
        assert workers.in_flight
        with pytest.raises(RuntimeError, match="already being collected"):
            workers.start(params, 16)
        (roll,) = workers.finish()
        assert roll.obs.shape[0] == 16 and not workers.in_flight
        workers.start(params, 16)  # left in flight: close() must take it, then close
    finally:
        workers.close()
    assert [p.exitcode for p in workers._procs] == [0]  # exited on "close", not terminated


def test_init_policy_starts_from_a_bundle(tmp_path):
    from marl_ems.policy import load_bundle

    shipped = str(Path(__file__).resolve().parents[1] / "train" / "policies" / "paper_1x2")
    cfg = short_cfg(scenario="paper_1x2", total_steps=1024, checkpoint_every=10**6,
                    init_policy=shipped, **{"ppo.learning_rate": 1e-12, "ppo.n_epochs": 1})  # fmt: skip
    bundle = train(cfg, tmp_path / "init", progress=False)
    start, _ = load_bundle(shipped)
    end, _ = load_bundle(bundle)
    for k, v in start.items():  # a learning rate of 1e-12 leaves the start weights in place
        np.testing.assert_allclose(end[k], v, atol=1e-6)
    wrong = short_cfg(init_policy=shipped, **{"ppo.net_arch": [16, 16]})
    with pytest.raises(ValueError, match="do not fit"):
        train(wrong, tmp_path / "wrong", progress=False)


def test_numpy_policy_matches_sb3s_torch_policy():
    """Rollout workers act, and values and log-probs are computed, with the numpy copy: it must
    give what SB3's own policy gives for the same weights."""
    import gymnasium
    from stable_baselines3.common.policies import ActorCriticPolicy

    from marl_ems.policy import NumpyActorCritic

    torch.manual_seed(0)
    box = gymnasium.spaces.Box(-3.0, 3.0, (10,), np.float32)
    act = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    pol = ActorCriticPolicy(box, act, lambda _: 3e-4, net_arch={"pi": [32, 32, 32], "vf": [32, 32, 32]},
                            activation_fn=torch.nn.Tanh, log_std_init=-0.3)  # fmt: skip
    net = NumpyActorCritic({k: v.detach().numpy() for k, v in pol.state_dict().items()})
    obs = np.random.default_rng(1).uniform(-1, 1, (64, 10)).astype(np.float32)
    noise = np.random.default_rng(2).standard_normal((64, 1)).astype(np.float32)
    actions = net.mean(obs) + np.exp(net.log_std) * noise
    with torch.no_grad():
        values, log_prob, _ = pol.evaluate_actions(torch.as_tensor(obs), torch.as_tensor(actions))
        mean = pol.get_distribution(torch.as_tensor(obs)).distribution.mean
    np.testing.assert_allclose(net.mean(obs), mean.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(net.value(obs), values.numpy()[:, 0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(net.log_prob(noise), log_prob.numpy(), rtol=1e-5, atol=1e-5)

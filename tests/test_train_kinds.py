"""The SB3 path with two agent kinds (CAVs and signals, paper_1x2_signals): one PPO update per
kind over the same rollout workers (one SUMO each), on real SUMO."""

from __future__ import annotations

import csv
import json
import math
import shutil

import numpy as np
import pytest
import torch

from marl_ems.config import load_scenario
from marl_ems.policy import load_bundle
from marl_ems.trainers.config import load_train_config
from marl_ems.trainers.run import RunComplete
from marl_ems.trainers.sb3 import train

HORIZON = {"sim.horizon": 200}
SHORT = {
    "scenario": "paper_1x2_signals",
    "scenario_overrides": HORIZON,
    "total_steps": 3072,  # two rollouts of 256 steps x (1 CAV + 2 signals) x 2 workers
    "workers": 2,
    "checkpoint_every": 1536,
    "eval_every": 3072,
    "eval_seeds": 1,
    "ppo.n_steps": 256,
    "ppo.batch_size": 256,
    "ppo.n_epochs": 2,
}


def joint_cfg(**kw):
    return load_train_config(None, {**SHORT, **kw})


@pytest.fixture(scope="module")
def joint(tmp_path_factory):
    run = tmp_path_factory.mktemp("kinds") / "joint"
    return run, train(joint_cfg(), run, progress=False)


def test_joint_run_exports_a_bundle_per_kind_that_evaluate_takes(joint, tmp_path):
    from marl_ems.evaluate import evaluate
    from marl_ems.results import read_rows

    run, bundle = joint
    assert bundle == run / "policy" and (run / "policy_tls" / "SHA256SUMS").exists()
    assert (run / "best" / "policy.pt").exists() and (run / "best_tls" / "policy.pt").exists()
    cav, cav_meta = load_bundle(bundle)
    tls, tls_meta = load_bundle(run / "policy_tls")
    assert (cav_meta["kind"], tls_meta["kind"]) == ("cav", "tls")
    assert cav["action_net.weight"].shape == (1, 32) and "log_std" in cav
    assert tls["action_net.weight"].shape == (2, 32) and "log_std" not in tls  # categorical
    assert tls_meta["observation"]["features"][0].startswith("phase_")
    with open(run / "progress.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["steps"]) for r in rows] == [1536, 3072]
    assert all(math.isfinite(float(r["ep_reward_tls"])) for r in rows if int(r["episodes"]))
    state = torch.load(run / "checkpoints" / "ckpt_000000003072.pt", weights_only=True)
    assert set(state["kinds"]) == {"tls"} and state["steps"] == 3072
    assert state["num_timesteps"] + state["kinds"]["tls"]["num_timesteps"] == 3072
    assert (run / "tb" / "tls").is_dir()  # the signal model's own TensorBoard scalars
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "complete" and meta["steps"] == 3072
    scfg = load_scenario("paper_1x2_signals", HORIZON)
    path = evaluate(scfg, [f"rl:{bundle}"], grid="1,16", seeds=1, workers=1, out=tmp_path / "ev",
                    progress=False, signal_controllers=[f"rl:{run / 'policy_tls'}"])  # fmt: skip
    (row,) = read_rows(path)
    assert row["signal_controller"] == f"rl:{run / 'policy_tls'}"
    assert row["controller"] == f"rl:{bundle}" and math.isfinite(row["T_ev_c"])


def test_joint_run_is_bit_identical_for_a_seed_and_not_for_another(joint, tmp_path):
    run, _ = joint
    again = train(joint_cfg(eval_every=0), tmp_path / "again", progress=False)
    other = train(joint_cfg(eval_every=0, seed=1), tmp_path / "other", progress=False)
    for folder in ("policy", "policy_tls"):
        a, b, c = (torch.load(p.parent / folder / "policy.pt", weights_only=True)
                   for p in (run / "policy", again, other))  # fmt: skip
        assert all(torch.equal(a[k], b[k]) for k in a), folder
        assert not all(torch.equal(a[k], c[k]) for k in a), folder


def test_signal_samples_count_at_decision_steps_only_and_match_sb3s_policy():
    """The workers' categorical samples: actions in {0, 1}, log-probabilities and values as
    SB3's torch policy computes them; samples between a signal's decisions get no advantage
    (the others are normalized among themselves)."""
    from marl_ems.trainers.rollout_workers import RolloutWorkers
    from marl_ems.trainers.sb3 import _fill_buffer, all_params, make_model

    tcfg = joint_cfg()
    workers = RolloutWorkers({"scenario": load_scenario("paper_1x2_signals", HORIZON)}, 1, seed=0)
    try:
        assert list(workers.kinds) == ["cav", "tls"] and workers.primary == "cav"
        view = workers.view("tls")
        assert view.num_envs == 2 and view.action_space.n == 2
        cav = make_model(tcfg, workers, "cav")
        tls = make_model(tcfg, view, "tls")
        assert cav.normalize_advantage and not tls.normalize_advantage
        workers.start(all_params(workers, cav, {"tls": (tls, None)}), 256)
        with pytest.raises(RuntimeError, match="use finish_kinds"):
            workers.finish()  # takes nothing: the rollout is still there to collect
        (rolls,) = workers.finish_kinds()
    finally:
        workers.close()
    roll = rolls["tls"]
    assert roll.obs.shape == (256, 2, view.observation_space.shape[0])
    assert set(np.unique(roll.actions)) <= {0.0, 1.0} and len(np.unique(roll.actions)) == 2
    active = roll.active
    assert active.any() and (~active).any()  # decisions at some steps, none at others
    obs = torch.as_tensor(roll.obs.reshape(-1, roll.obs.shape[-1]))
    with torch.no_grad():
        values, log_prob, _ = tls.policy.evaluate_actions(obs, torch.as_tensor(
            roll.actions.reshape(-1)))  # fmt: skip
    np.testing.assert_allclose(roll.log_probs.ravel(), log_prob.numpy(), atol=1e-5)
    np.testing.assert_allclose(roll.values.ravel(), values.numpy().ravel(), atol=1e-5)
    _fill_buffer(tls, [roll], None, True)
    adv = tls.rollout_buffer.advantages
    assert (adv[~active] == 0).all()
    assert abs(adv[active].mean()) < 1e-5 and adv[active].std() == pytest.approx(1.0, abs=1e-3)
    assert tls.num_timesteps == 256 * 2


def test_signals_alone_learn_with_the_cavs_frozen(tmp_path):
    run = tmp_path / "tls"
    bundle = train(joint_cfg(total_steps=1024, eval_every=0, frozen={"cav": "idle"}), run,
                   progress=False)  # fmt: skip
    assert bundle == run / "policy_tls" and not (run / "policy").exists()
    params, meta = load_bundle(bundle)
    assert meta["kind"] == "tls" and params["action_net.weight"].shape == (2, 32)
    assert json.loads((run / "run.json").read_text())["steps"] == 1024  # 256 x 2 signals x 2
    with pytest.raises(RunComplete):  # complete with its policy_tls/: nothing to resume
        train(None, run, resume=True, progress=False)


def test_a_joint_run_resumes_both_kinds(joint, tmp_path):
    run = tmp_path / "resumed"
    shutil.copytree(joint[0], run)
    (run / "checkpoints" / "ckpt_000000003072.pt").unlink()  # as if stopped after the first
    meta = json.loads((run / "run.json").read_text())
    meta["status"] = "interrupted"
    (run / "run.json").write_text(json.dumps(meta))
    shutil.rmtree(run / "policy")
    shutil.rmtree(run / "policy_tls")
    train(None, run, resume=True, progress=False)
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "complete" and meta["steps"] == 3072
    assert meta["resumes"][0] == {**meta["resumes"][0], "from_checkpoint": "ckpt_000000001536.pt",
                                  "at_steps": 1536}  # fmt: skip
    assert (run / "policy" / "policy.pt").exists() and (run / "policy_tls" / "policy.pt").exists()

"""``marl-ems train --backend rllib``: the config translation and pure parts by hand-computed
values, then real RLlib (a local Ray) on real SUMO: a few iterations, the exported bundle
evaluated like an SB3 one, Ctrl-C and --resume, checkpoint checks."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

if os.environ.get("CI"):
    import ray.rllib  # noqa: F401 - CI installs the [ray] extra: these tests must run there
else:
    pytest.importorskip("ray.rllib")

from marl_ems.config import ConfigError  # noqa: E402
from marl_ems.trainers.config import PPOConfig, RllibConfig, TrainConfig, load_train_config  # noqa: E402
from marl_ems.trainers.rllib import (
    _ReturnScale,
    check_checkpoint,
    check_rllib_config,
    policy_for,
    ppo_settings,
    sb3_state_dict,
)

REPO = Path(__file__).resolve().parents[1]


# --- pure parts ----------------------------------------------------------------------------


def test_ppo_settings_translate_key_by_key():
    tcfg = TrainConfig(
        ppo=PPOConfig(
            n_steps=100,
            batch_size=50,
            n_epochs=7,
            learning_rate=3e-4,
            gamma=0.98,
            gae_lambda=0.9,
            clip_range=0.1,
            ent_coef=0.01,
            vf_coef=0.7,
            max_grad_norm=0.4,
        ),  # fmt: skip
        rllib=RllibConfig(num_env_runners=3),
    )
    s = ppo_settings(tcfg, num_agents=2)
    # 100 steps per agent row x 2 agents x 3 env runners
    assert s["train_batch_size_per_learner"] == 600
    assert (s["lr"], s["gamma"], s["lambda_"], s["clip_param"]) == (3e-4, 0.98, 0.9, 0.1)
    assert (s["entropy_coeff"], s["vf_loss_coeff"], s["grad_clip"]) == (0.01, 0.7, 0.4)
    assert (s["num_epochs"], s["minibatch_size"]) == (7, 50)
    assert s["vf_clip_param"] == math.inf  # 0 in the config: no clipping, as SB3
    assert s["use_kl_loss"] is False
    # 0 env runners sample in the driver: one sampler
    zero = replace(tcfg, rllib=RllibConfig(num_env_runners=0))
    assert ppo_settings(zero, num_agents=2)["train_batch_size_per_learner"] == 200


@pytest.mark.parametrize(
    "ppo",
    [PPOConfig(mask_inactive=True), PPOConfig(overlap_update=True), PPOConfig(target_kl=0.02)],
)
def test_settings_without_rllib_equivalent_are_refused(ppo):
    with pytest.raises(ConfigError, match="no RLlib equivalent"):
        ppo_settings(TrainConfig(ppo=ppo), num_agents=1)


def test_policy_mapping_by_longest_prefix():
    mapping = {"cav_": "cav", "tls_": "tls", "cav_1": "special"}
    assert policy_for("cav_0", mapping) == "cav"
    assert policy_for("cav_12", mapping) == "special"
    assert policy_for("tls_3", mapping) == "tls"
    with pytest.raises(ConfigError, match="matches no prefix"):
        policy_for("bus_0", mapping)
    assert policy_for("bus_0", {"": "all"}) == "all"
    tcfg = TrainConfig()
    assert check_rllib_config(tcfg, ["cav_0", "cav_1"]) == {"cav_0": "cav", "cav_1": "cav"}


def test_several_sub_envs_need_traci():
    tcfg = TrainConfig(rllib=RllibConfig(envs_per_env_runner=2))
    with pytest.raises(ConfigError, match="traci"):
        check_rllib_config(tcfg, ["cav_0"])
    ok = TrainConfig(rllib=RllibConfig(envs_per_env_runner=2, env_backend="traci"))
    assert check_rllib_config(ok, ["cav_0"]) == {"cav_0": "cav"}


def test_rllib_section_in_yaml_is_checked(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text("scenario: paper_1x1\nrllib:\n  num_env_runner: 2\n")
    with pytest.raises(ConfigError, match="num_env_runner"):
        load_train_config(path)
    path.write_text("scenario: paper_1x1\nrllib:\n  num_env_runners: 2\n  env_backend: gui\n")
    with pytest.raises(ConfigError, match="env_backend"):
        load_train_config(path)


def test_sb3_names_of_the_module_weights():
    state = {
        "encoder.actor_encoder.net.mlp.0.weight": 1,
        "encoder.actor_encoder.net.mlp.4.bias": 2,
        "encoder.critic_encoder.net.mlp.2.weight": 3,
        "pi.net.mlp.0.weight": 4,
        "pi.net.mlp.0.bias": 5,
        "vf.net.mlp.0.weight": 6,
        "pi.log_std": 7,
        "pi.log_std_clip_param_const": 8,  # a constant of RLlib's head: not a weight
        "vf.log_std_clip_param_const": 9,
    }
    assert sb3_state_dict(state) == {
        "mlp_extractor.policy_net.0.weight": 1,
        "mlp_extractor.policy_net.4.bias": 2,
        "mlp_extractor.value_net.2.weight": 3,
        "action_net.weight": 4,
        "action_net.bias": 5,
        "value_net.weight": 6,
        "log_std": 7,
    }


def test_return_scale_by_hand():
    # gamma 0.5; returns of one agent: 2, 0.5*2 + 4 = 5. Start (count, mean, M2) = (1e-4, 0,
    # 1e-4). After g=2: count 1.0001, mean 2/1.0001, M2 1e-4 + 2 * (2 - mean).
    sc = _ReturnScale(gamma=0.5, clip=1e9, eps=0.0)
    out1 = sc({"a": 2.0})
    c1 = 1.0001
    m1 = 2.0 / c1
    m2_1 = 1e-4 + 2.0 * (2.0 - m1)
    assert out1["a"] == pytest.approx(2.0 / math.sqrt(m2_1 / c1))
    out2 = sc({"a": 4.0})
    c2 = c1 + 1.0
    m2 = m1 + (5.0 - m1) / c2
    m2_2 = m2_1 + (5.0 - m1) * (5.0 - m2)
    assert out2["a"] == pytest.approx(4.0 / math.sqrt(m2_2 / c2))
    sc.new_episode()  # the return restarts: g = 1 again
    g_before = sc.mean
    sc({"a": 1.0})
    assert sc.ret["a"] == 1.0 and sc.mean < g_before
    assert _ReturnScale(gamma=0.0, clip=10.0)({"a": 1e9})["a"] == 10.0  # clipped


# --- real RLlib on real SUMO -----------------------------------------------------------------

SMALL = [
    "--scenario", "paper_1x1", "--total-steps", "1024",
    "--set", "ppo.n_steps=256", "--set", "ppo.batch_size=128", "--set", "ppo.n_epochs=2",
    "--set", "eval_every=512", "--set", "eval_seeds=1", "--set", "eval_workers=1",
    "--set", "rllib.num_env_runners=1",
]  # fmt: skip


def _cli(*args: str, hash_seed: str | None = None, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    if hash_seed is not None:
        env["PYTHONHASHSEED"] = hash_seed
    return subprocess.run([sys.executable, "-m", "marl_ems.cli", *args], capture_output=True,
                          text=True, env=env, cwd=REPO, timeout=600, **kw)  # fmt: skip


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("rllib") / "run"
    # a relative --out, as users write it (RLlib's checkpoint writer refuses relative paths)
    p = _cli("train", "--backend", "rllib", "--out", os.path.relpath(run, REPO), *SMALL)
    assert p.returncode == 0, p.stderr[-3000:]
    (run.parent / "console.txt").write_text(p.stdout + p.stderr)
    return run


def test_the_console_has_none_of_rays_notices(trained):
    """RLlib's new-API-stack banner, its internal RLModuleConfig deprecation and Tune's gputil
    hint are dropped (evaluate_ray.RAY_NOTICES); the project's own lines stay."""
    from marl_ems.evaluate_ray import RAY_NOTICES

    text = (trained.parent / "console.txt").read_text()
    assert "policy bundle:" in text
    for notice in RAY_NOTICES.values():
        assert notice not in text


def test_run_folder_like_the_sb3_path(trained):
    meta = json.loads((trained / "run.json").read_text())
    assert meta["status"] == "complete" and meta["backend"] == "rllib"
    assert meta["steps"] >= 1024
    assert meta["policy_mapping"] == {"cav_0": "cav"}
    assert meta["seeds"]["rllib_seed"] == 0 and meta["resume_exact"] is False
    assert meta["seeds"]["env_runners"] == {"1": 1}  # seed + env runner index
    assert meta["seeds"]["python_hash_seed"] == "0"  # marl-ems train re-executed itself
    assert sum(meta["ray"]["env_runner_nodes"].values()) == 1
    rows = (trained / "progress.csv").read_text().splitlines()
    assert len(rows) == 1 + 4  # a header and 4 iterations of 256 steps
    header = rows[0].split(",")
    for col in ("steps", "steps_per_s", "sample_steps_per_s", "T_ev", "T_cav", "q"):
        assert col in header
    evals = (trained / "evals.csv").read_text().splitlines()
    assert len(evals) == 1 + 2  # held-out evaluations at 512 and 1024 steps
    for folder in ("policy", "best"):
        assert (trained / folder / "SHA256SUMS").exists()
    assert list((trained / "tb").glob("events.out.tfevents.*"))  # TensorBoard, as the SB3 path
    ckpts = sorted((trained / "checkpoints").glob("iter_*"))
    assert ckpts and check_checkpoint(ckpts[-1])["steps"] == meta["steps"]


def test_bundle_acts_as_the_rllib_module(trained):
    """The exported bundle's deterministic action is the RLlib module's mean (restored from
    the run's last checkpoint), through the project's LearnedController."""
    import torch
    from ray.rllib.core.rl_module.rl_module import RLModule

    from marl_ems.policy import LearnedController, load_bundle

    params, meta = load_bundle(trained / "policy")
    assert meta["training"]["backend"] == "rllib" and meta["policy_id"] == "cav"
    ckpt = sorted((trained / "checkpoints").glob("iter_*"))[-1]
    module_dir = ckpt / "learner_group" / "learner" / "rl_module" / "cav"
    module = RLModule.from_checkpoint(module_dir)
    rng = np.random.default_rng(0)
    obs = rng.uniform(0, 1, (16, 10)).astype(np.float32)
    with torch.no_grad():
        h = module.encoder.actor_encoder.net.mlp(torch.from_numpy(obs))
        mean = module.pi.net.mlp(h).numpy()
    ctl = LearnedController(trained / "policy", (params, meta))
    acts = ctl.act({f"cav_{i}": obs[i] for i in range(16)})
    got = np.array([acts[f"cav_{i}"][0] for i in range(16)])
    np.testing.assert_allclose(got, np.clip(mean[:, 0], -1, 1), atol=1e-6)
    assert float(module.pi.log_std.detach()) == pytest.approx(float(params["log_std"][0]))


def test_bundle_evaluates_like_an_sb3_one(trained, tmp_path):
    from marl_ems.evaluate import evaluate
    from marl_ems.results import read_rows

    name = f"rl:{trained / 'policy'}"
    path = evaluate("paper_1x1", [name, "idle"], grid="1,16", seeds=1, workers=1,
                    out=tmp_path, progress=False)  # fmt: skip
    rows = {r["controller"]: r for r in read_rows(path)}
    assert set(rows) == {name, "idle"}
    assert rows[name]["ems_passed"] and rows[name]["collisions"] == 0


def test_resume_of_a_complete_run_changes_nothing(trained):
    before = {p: p.stat().st_mtime_ns for p in trained.rglob("*") if p.is_file()}
    p = _cli("train", "--resume", str(trained))
    assert p.returncode == 0 and "nothing to resume" in p.stdout
    after = {p: p.stat().st_mtime_ns for p in trained.rglob("*") if p.is_file()}
    assert before == after


def test_a_flipped_checkpoint_is_refused(trained, tmp_path):
    import shutil

    from marl_ems.trainers.run import CheckpointError

    ckpt = sorted((trained / "checkpoints").glob("iter_*"))[-1]
    copy = tmp_path / ckpt.name
    shutil.copytree(ckpt, copy)
    victim = copy / "learner_group" / "learner" / "rl_module" / "cav" / "module_state.pkl"
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256"):
        check_checkpoint(copy)
    (copy / "SHA256SUMS").unlink()
    with pytest.raises(CheckpointError, match="no SHA256SUMS"):
        check_checkpoint(copy)


def test_ctrl_c_then_resume(tmp_path):
    """Ctrl-C after the first iterations: a checkpoint, status interrupted, exit 130; --resume
    continues from that checkpoint to a complete run with a policy."""
    run = tmp_path / "run"
    args = [sys.executable, "-m", "marl_ems.cli", "train", "--backend", "rllib", "--out", str(run),
            *SMALL[:3], "200000", *SMALL[4:], "--set", "eval_every=0"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        progress = run / "progress.csv"
        if progress.exists() and len(progress.read_text().splitlines()) >= 3:
            break
        time.sleep(0.5)
    else:
        proc.kill()
        pytest.fail("no training progress within 300 s")
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "interrupted"
    at = meta["steps"]
    assert (run / "checkpoints" / f"iter_{at:012d}").is_dir()
    assert not (run / "policy").exists()
    # finish it quickly: the run's own config says 200k steps; shorten it in run.json
    meta["train_config"]["total_steps"] = at + 256
    (run / "run.json").write_text(json.dumps(meta))
    p = _cli("train", "--resume", str(run))
    assert p.returncode == 0, p.stderr[-3000:]
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "complete" and meta["steps"] >= at + 256
    assert meta["resumes"][0]["from_checkpoint"] == f"iter_{at:012d}"
    assert (run / "policy" / "SHA256SUMS").exists()


def test_lean_sampling_log_probs_are_the_distributions():
    """The env runners' numpy sampling: log-probabilities as torch's Normal and Categorical
    give them for the sampled actions (PPO's ratio is taken against these)."""
    import torch

    from marl_ems.trainers.rllib import _categorical, _gaussian

    np.random.seed(3)
    inputs = np.array([[0.2, -1.0], [-0.5, 0.3], [1.5, -2.0]], dtype=np.float32)
    act, logp = _gaussian(inputs, explore=True)
    want = torch.distributions.Normal(
        torch.tensor(inputs[:, :1]), torch.tensor(inputs[:, 1:]).exp()
    )
    # float32 arithmetic: an absolute floor for log-probabilities near zero
    np.testing.assert_allclose(
        logp, want.log_prob(torch.tensor(act)).sum(-1).numpy(), rtol=1e-5, atol=1e-6
    )
    mean, _ = _gaussian(inputs, explore=False)
    np.testing.assert_array_equal(mean, inputs[:, :1])
    logits = np.array([[0.0, 2.0], [1.0, -1.0], [0.3, 0.3]], dtype=np.float32)
    best, logp = _categorical(logits, explore=False)
    assert best.tolist() == [1, 0, 0]
    # log softmax by hand: row 0, action 1: 2 - log(e^0 + e^2)
    assert logp[0] == pytest.approx(2.0 - math.log(1.0 + math.exp(2.0)), rel=1e-6)
    draws, logp = _categorical(np.repeat(logits[:1], 4000, axis=0), explore=True)
    assert set(draws.tolist()) == {0, 1}
    assert draws.mean() == pytest.approx(math.exp(2) / (1 + math.exp(2)), abs=0.03)
    cat = torch.distributions.Categorical(logits=torch.tensor(logits[:1]))
    np.testing.assert_allclose(
        logp, cat.log_prob(torch.tensor(draws)).numpy(), rtol=1e-5, atol=1e-6
    )


def test_signals_observe_only_at_their_decision_steps():
    from marl_ems.trainers.rllib import _env_class

    deciding = _env_class()._deciding
    obs = {"cav_0": 1, "tls_0": 2, "tls_1": 3}
    infos = {"cav_0": {"active": True}, "tls_0": {"decides": False}, "tls_1": {"decides": True}}
    o, i = deciding(obs, infos)
    assert list(o) == ["cav_0", "tls_1"] and list(i) == ["cav_0", "tls_1"]
    assert deciding({"cav_0": 1}, {"cav_0": {}}) == ({"cav_0": 1}, {"cav_0": {}})


def test_joint_training_of_cav_and_signal_policies(tmp_path):
    """paper_1x1_signals: one policy per kind trained together; both bundles load, the signal
    one as a categorical with the signal observation."""
    from marl_ems.policy import load_bundle

    run = tmp_path / "joint"
    p = _cli("train", "--backend", "rllib", "--out", str(run), "--scenario", "paper_1x1_signals",
             "--total-steps", "1500", "--set", "ppo.n_steps=256", "--set", "ppo.batch_size=128",
             "--set", "ppo.n_epochs=1", "--set", "eval_every=0")  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    meta = json.loads((run / "run.json").read_text())
    assert meta["policy_mapping"] == {"cav_0": "cav", "tls_0": "tls"}
    cav_params, cav_meta = load_bundle(run / "policy")
    tls_params, tls_meta = load_bundle(run / "policy_tls")
    assert cav_meta["kind"] == "cav" and "log_std" in cav_params
    assert tls_meta["kind"] == "tls" and "log_std" not in tls_params
    assert tls_params["action_net.weight"].shape[0] == 2  # logits of keep / advance
    assert tls_meta["observation"]["features"][0] == "phase_0"


def test_same_seed_same_weights_with_both_kinds(tmp_path):
    """Two runs with one seed, in separate processes (one env runner each) started with
    different string hash seeds (RLlib iterates sets of module ids; marl-ems train fixes the
    hash seed): bit-identical cav and tls weights."""
    from marl_ems.policy import load_bundle

    args = ["--scenario", "paper_1x1_signals", "--total-steps", "768", "--set", "ppo.n_steps=256",
            "--set", "ppo.batch_size=128", "--set", "ppo.n_epochs=2", "--set", "eval_every=0"]  # fmt: skip
    for name, hash_seed in (("a", "1"), ("b", "2")):
        p = _cli("train", "--backend", "rllib", "--out", str(tmp_path / name), *args,
                 hash_seed=hash_seed)  # fmt: skip
        assert p.returncode == 0, p.stderr[-3000:]
    for bundle in ("policy", "policy_tls"):
        pa, _ = load_bundle(tmp_path / "a" / bundle)
        pb, _ = load_bundle(tmp_path / "b" / bundle)
        assert pa.keys() == pb.keys()
        for k in pa:
            np.testing.assert_array_equal(pa[k], pb[k], err_msg=f"{bundle} {k}")


def test_user_errors_are_one_line_and_write_nothing(tmp_path):
    """A batch RLlib would refuse and a dead cluster address: one line each, no run folder."""
    run = tmp_path / "r"
    p = _cli("train", "--backend", "rllib", "--scenario", "paper_1x1", "--total-steps", "100",
             "--set", "ppo.n_steps=64", "--out", str(run))  # fmt: skip
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1].startswith("marl-ems: error: ppo.batch_size: 512")
    p = _cli("train", "--backend", "rllib", "--scenario", "paper_1x1", "--total-steps", "100",
             "--address", "127.0.0.1:1", "--out", str(run))  # fmt: skip
    assert p.returncode == 2 and "no Ray head answers at 127.0.0.1:1" in p.stderr
    assert not run.exists()

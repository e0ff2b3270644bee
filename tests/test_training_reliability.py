"""Training fails loudly and safely (real SUMO, real worker processes): checksummed
checkpoints, non-finite values refused, a killed worker marks the run failed (no policy/),
a complete run is not resumed, wall-time checkpoints, and the step functions of train() give
the weights of the single function they replaced."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from proctable import children

from marl_ems.trainers.config import default_train_config_path, load_train_config
from marl_ems.trainers.run import CheckpointError, RunComplete, non_finite_tensors
from marl_ems.trainers.sb3 import train

ROOT = Path(__file__).resolve().parents[1]


def short_cfg(**kw):
    over = {"total_steps": 4096, "workers": 2, "eval_every": 0, "checkpoint_every": 2048,
            "ppo.n_steps": 512}  # fmt: skip
    over.update(kw)
    return load_train_config(default_train_config_path("paper_1x1"), over)


@pytest.fixture(scope="module")
def done_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("rel") / "run"
    train(short_cfg(), run, progress=False)
    return run


def _interrupted_copy(done: Path, tmp_path: Path) -> Path:
    """A copy of a complete run marked interrupted, so that --resume tries its checkpoint."""
    run = tmp_path / "copy"
    shutil.copytree(done, run)
    meta = json.loads((run / "run.json").read_text())
    meta["status"] = "interrupted"
    (run / "run.json").write_text(json.dumps(meta))
    return run


def test_step_functions_give_the_weights_of_the_single_train_function(tmp_path):
    # At commit 7ee2f4a (train() one function) the weights of
    #   marl-ems train --scenario paper_1x2 --seed 3 --total-steps 8192 --set eval_every=4096
    #     --set checkpoint_every=4096 --set eval_seeds=1 --out RUN
    # were the same in two runs; this is that command and the same run in-process (the step
    # functions train() was split into), compared here: float results of training differ
    # across CPUs (a retrain elsewhere within 2.3e-6), so never against a digest printed on
    # another machine (issue 22).
    over = {"seed": 3, "total_steps": 8192, "eval_every": 4096, "checkpoint_every": 4096,
            "eval_seeds": 1,
            # train/configs/paper_1x2.yaml's values at that commit (the search changed them)
            "ppo.n_epochs": 5, "ppo.learning_rate": 0.0003, "ppo.gae_lambda": 0.95,
            "ppo.ent_coef": 0.0, "scenario_overrides.reward.nu1": 1.0,
            "scenario_overrides.reward.nu2": 0.6, "scenario_overrides.reward.nu3": 1.0}  # fmt: skip
    tcfg = load_train_config(default_train_config_path("paper_1x2"), over)
    bundle = train(tcfg, tmp_path / "run", progress=False)
    sets = [a for k, v in over.items() if k not in ("seed", "total_steps")
            for a in ("--set", f"{k}={v}")]  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-m", "marl_ems.cli", "train", "--scenario", "paper_1x2", "--seed",
         "3", "--total-steps", "8192", *sets, "--out", str(tmp_path / "cli")],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    got = torch.load(bundle / "policy.pt", weights_only=True)
    want = torch.load(tmp_path / "cli" / "policy" / "policy.pt", weights_only=True)
    assert sorted(got) == sorted(want)
    for k in want:  # the same on one machine; a tolerance all the same (threads, BLAS)
        torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-5, msg=k)
    meta = [json.loads((r / "run.json").read_text()) for r in (tmp_path / "run", tmp_path / "cli")]
    assert meta[0]["train_config"] == meta[1]["train_config"]


def test_checkpoints_carry_a_checksum_and_flipped_bytes_are_refused(done_run, tmp_path):
    run = _interrupted_copy(done_run, tmp_path)  # so that --resume tries the checkpoint
    last = sorted((run / "checkpoints").glob("ckpt_*.pt"))[-1]
    assert (last.parent / (last.name + ".sha256")).exists()
    data = bytearray(last.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit in the middle
    last.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=f"{last.name}.*does not match its checksum"):
        train(None, run, resume=True, progress=False)
    (last.parent / (last.name + ".sha256")).unlink()
    with pytest.raises(CheckpointError, match="has no checksum file"):
        train(None, run, resume=True, progress=False)


def test_a_checkpoint_with_a_nan_weight_is_refused_even_with_a_valid_checksum(done_run, tmp_path):
    run = _interrupted_copy(done_run, tmp_path)
    last = sorted((run / "checkpoints").glob("ckpt_*.pt"))[-1]
    state = torch.load(last, weights_only=True)
    name = next(k for k in state["policy"] if k.endswith("weight"))
    state["policy"][name][0, 0] = float("nan")
    torch.save(state, last)
    sha = hashlib.sha256(last.read_bytes()).hexdigest()
    (last.parent / (last.name + ".sha256")).write_text(f"{sha}  {last.name}\n")
    with pytest.raises(
        CheckpointError, match=f"{last.name} holds non-finite values in policy.{name}"
    ):
        train(None, run, resume=True, progress=False)


@pytest.mark.parametrize("key, value", [("var", float("nan")), ("mean", float("inf")),
                                        ("ret", [0.0, float("nan")])])  # fmt: skip
def test_a_checkpoint_with_a_nan_in_its_reward_normalization_is_refused_at_load(
    done_run, tmp_path, key, value
):
    """Not at the first update after the resume, with advice to resume again (issue 22)."""
    run = _interrupted_copy(done_run, tmp_path)
    last = sorted((run / "checkpoints").glob("ckpt_*.pt"))[-1]
    state = torch.load(last, weights_only=True)
    assert isinstance(state["reward_norm"], dict)  # the config normalizes rewards
    if key == "ret":
        value = [float("nan")] * len(state["reward_norm"]["ret"])
    state["reward_norm"][key] = value
    torch.save(state, last)
    sha = hashlib.sha256(last.read_bytes()).hexdigest()
    (last.parent / (last.name + ".sha256")).write_text(f"{sha}  {last.name}\n")
    with pytest.raises(
        CheckpointError, match=f"checkpoint {last}.* holds non-finite values in reward_norm.{key}"
    ):
        train(None, run, resume=True, progress=False)


def test_non_finite_tensors_names_every_bad_one():
    good, bad = torch.zeros(2), torch.tensor([1.0, float("inf")])
    state = {"a": good, "b": {"c": bad, "d": [np.array([np.nan]), np.arange(3)]}}
    assert non_finite_tensors(state) == ["b.c", "b.d[0]"]
    assert non_finite_tensors({"w": torch.ones(3, 3), "n": torch.tensor(5)}) == []
    assert non_finite_tensors({"norm": {"var": math.nan, "count": 3.0, "ret": [1.0, math.inf]}}) == [
        "norm.var", "norm.ret[1]"]  # fmt: skip


def test_resuming_a_complete_run_changes_nothing(done_run):
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in done_run.rglob("*") if p.is_file()}
    with pytest.raises(RunComplete, match="is complete"):
        train(None, done_run, resume=True, progress=False)
    r = subprocess.run([sys.executable, "-m", "marl_ems.cli", "train", "--resume", str(done_run)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0 and "is complete" in r.stdout, r.stderr
    after = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in done_run.rglob("*") if p.is_file()}
    assert after == before


def test_resume_restores_the_trainer_exactly_and_says_what_it_does_not(done_run, tmp_path):
    run = _interrupted_copy(done_run, tmp_path)
    last = sorted((run / "checkpoints").glob("ckpt_*.pt"))[-1]
    saved = torch.load(last, weights_only=True)["policy"]
    # total_steps reached: the resumed run restores, trains nothing, exports the restored weights
    bundle = train(None, run, resume=True, progress=False)
    got = torch.load(bundle / "policy.pt", weights_only=True)
    assert all(torch.equal(got[k], saved[k]) for k in saved)
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "complete" and meta["resume_exact"] is False
    assert "rollout workers' environments" in meta["resume_note"]


def test_wall_time_checkpoints(tmp_path):
    run = tmp_path / "run"
    train(short_cfg(checkpoint_every=10**9, checkpoint_every_s=0.001, keep_checkpoints=10),
          run, progress=False)  # fmt: skip
    steps = sorted(int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("ckpt_*.pt"))
    assert steps == [1024, 2048, 3072, 4096]  # every rollout (2 workers x 512), and the last


def test_a_killed_worker_fails_the_run_without_a_final_policy_and_resume_continues(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "marl_ems.cli", "train", "--scenario", "paper_1x1",
           "--total-steps", "400000", "--workers", "2", "--out", str(run),
           "--set", "eval_every=0", "--set", "checkpoint_every=2048", "--set", "ppo.n_steps=512"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)  # fmt: skip
    deadline = time.time() + 120
    while not list((run / "checkpoints").glob("*.sha256")) and time.time() < deadline:
        time.sleep(0.2)
    workers = [
        c for c in children(proc.pid) if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()
    ]
    assert len(workers) >= 2, workers
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    last = err.strip().splitlines()[-1]  # above it: the progress bar
    assert last.startswith("marl-ems: error: training") and "worker" in last, err
    assert "Traceback" not in err
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "failed" and meta["failure"]["reason"]
    assert not (run / "policy").exists()
    meta["train_config"]["total_steps"] = meta["steps"] + 1024
    (run / "run.json").write_text(json.dumps(meta))
    bundle = train(None, run, resume=True, progress=False)
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "complete" and (bundle / "SHA256SUMS").exists()
    assert "failure" not in meta


def test_penetration_selection_on_hand_values():
    from marl_ems.trainers.selection import selection_beats, selection_score

    tcfg = short_cfg(selection="penetration")
    refs = {"shockwave": {"T_ev": 28.5, "human_tt": 64.0}, "idle": {"T_ev": 35.2, "human_tt": 61.8}}
    rl = {"T_ev": 30.0, "T_cav": 9.0, "human_tt": 63.0, "collisions": 0.0, "ems_failed": 0.0}
    assert selection_score(tcfg, rl, refs) == 30.0  # humans within shockwave's: EMS time only
    assert selection_beats(tcfg, rl, refs)  # 30.0 < idle's 35.2, 63.0 <= 64.0
    rl["human_tt"] = 64.5  # 0.5 s over shockwave's: + 10 x 0.5
    assert selection_score(tcfg, rl, refs) == pytest.approx(35.0) and not selection_beats(
        tcfg, rl, refs
    )
    paper = short_cfg(selection_ems_tolerance=0.01)
    refs["shockwave"].update(T_cav=30.0)
    rl.update(T_ev=28.9, T_cav=25.0)  # 28.9 > 28.5 x 1.01 = 28.785 by 0.115: + 1.15
    assert selection_score(paper, rl, refs) == pytest.approx(26.15)
    assert not selection_beats(paper, rl, refs)


def test_scenario_overrides_take_either_separator():
    a = short_cfg(**{"scenario_overrides.reward.nu1": 0.5})
    b = short_cfg(**{"scenario_overrides__reward__nu1": 0.5})
    assert a.scenario_overrides["reward.nu1"] == b.scenario_overrides["reward.nu1"] == 0.5

"""``train --resume RUN`` honours what it is asked (issue 22, point 4): ``--total-steps N``
extends the run to N steps, recorded in run.json (a complete run too); a budget it has
passed, and every flag that would change the run's config, are one line, as ``tune
--resume`` refuses --config and --set. Real CLI processes on real SUMO, a few thousand steps."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

SHORT = ("--scenario", "paper_1x1", "--workers", "1", "--set", "eval_every=0",
         "--set", "checkpoint_every=1024", "--set", "ppo.n_steps=512",
         "--set", "ppo.batch_size=512", "--set", "ppo.n_epochs=1")  # fmt: skip


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "marl_ems.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("resume") / "run"
    r = _cli("train", *SHORT, "--total-steps", "1024", "--out", str(run))
    assert r.returncode == 0, r.stderr[-3000:]
    return run


def _meta(run: Path) -> dict:
    return json.loads((run / "run.json").read_text())


@pytest.mark.parametrize(
    "flags, named",
    [
        (("--workers", "2"), "--workers 2"),
        (("--seed", "3"), "--seed 3"),
        (("--config", "train/configs/paper_1x1.yaml"), "--config train/configs/paper_1x1.yaml"),
        (("--scenario", "paper_1x2"), "--scenario paper_1x2"),
        (("--set", "ppo.gamma=0.9"), "--set ppo.gamma=0.9"),
        (("--backend", "rllib"), "drop --backend rllib"),
        (("--out", "runs/elsewhere"), "--out runs/elsewhere"),
    ],
)
def test_a_flag_that_would_change_the_config_is_refused_in_one_line(complete_run, flags, named):
    before = (complete_run / "run.json").read_text()
    r = _cli("train", "--resume", str(complete_run), *flags)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], r.stderr
    assert (complete_run / "run.json").read_text() == before


def test_total_steps_at_or_below_what_was_trained_is_refused(complete_run):
    r = _cli("train", "--resume", str(complete_run), "--total-steps", "512")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"marl-ems: error: {complete_run} has trained 1,024 steps (of 1,024): --total-steps 512 "
        "does not extend it; give more than 1024"
    ]
    assert _meta(complete_run)["status"] == "complete"
    r = _cli("train", "--resume", str(complete_run), "--total-steps", "1024")  # as it is
    assert r.returncode == 0 and "nothing to resume" in r.stdout, r.stderr


def test_total_steps_extends_a_complete_run_and_run_json_says_so(complete_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(complete_run, run)
    r = _cli("train", "--resume", str(run), "--total-steps", "2048")
    assert r.returncode == 0, r.stderr[-3000:]
    meta = _meta(run)
    assert meta["status"] == "complete" and meta["steps"] >= 2048
    assert meta["train_config"]["total_steps"] == 2048
    change = meta["total_steps_changes"][-1]
    assert (change["from"], change["to"], change["at_steps"]) == (1024, 2048, 1024)
    assert change["status_before"] == "complete"
    assert meta["resumes"][-1]["at_steps"] == 1024
    bundle = json.loads((run / "policy" / "policy.json").read_text())
    assert bundle["training"]["total_steps"] >= 2048
    r = _cli("train", "--resume", str(run))  # complete at its new budget
    assert r.returncode == 0 and "nothing to resume" in r.stdout

"""A tune trial's provenance (issue 22, point 6): a search run in a copy of the source tree
(as on the machine that ran the shipped searches) records, in trials.csv, the trial's
run.json and its bundles' policy.json alike, the ``marl-ems train`` command that reruns it
from a checkout: that command, run as written in another tree, gives the same weights.
Bundles carry no absolute path and no node address."""

from __future__ import annotations

import csv
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

pytest.importorskip("ray", reason="the [ray] extra is not installed")

import torch  # noqa: E402

IP = re.compile(r"\b\d{1,3}\.\d{1,3}\.\d{1,3}\.\d{1,3}\b")


def _copy_tree(dest: Path) -> Path:
    """The parts of the source tree a search needs, as a temporary copy elsewhere."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for part in ("marl_ems", "scenarios", "train/configs", "train/tune"):
        shutil.copytree(ROOT / part, dest / part, ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", dest / "pyproject.toml")
    return dest


@pytest.mark.slow
def test_a_trial_reruns_in_another_tree_from_its_row_and_records_it_everywhere(tmp_path):
    tree = _copy_tree(tmp_path / "copy")
    out = tmp_path / "search"
    env = {**os.environ, "PYTHONPATH": str(tree)}
    r = subprocess.run([sys.executable, "-m", "marl_ems.cli", "tune", "--config",
                        "train/tune/smoke.yaml", "--out", str(out),
                        "--set", 'space={"reward.nu1": {"grid": [0.5]}}',
                        "--set", "trial.total_steps=2048", "--set", "trial.eval_every=2048",
                        "--set", "scheduler.grace_steps=2048"],
                       cwd=tree, env=env, capture_output=True, text=True, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    with open(out / "trials.csv", newline="") as fh:
        (row,) = list(csv.DictReader(fh))
    command = row["command"]
    args = shlex.split(command)
    assert args[:5] == ["OMP_NUM_THREADS=1", "marl-ems", "train", "--config",
                        "train/configs/paper_1x2.yaml"], command  # fmt: skip
    run = out / row["run"]
    assert json.loads((run / "run.json").read_text())["command"] == command
    for bundle in ("policy", "best"):
        text = (run / bundle / "policy.json").read_text()
        training = json.loads(text)["training"]
        assert training["command"] == command
        assert training["run"] == ".."  # the run, relative to the bundle in it
        assert str(tmp_path) not in text and "default_worker" not in text
        assert not IP.search(text), IP.search(text)
    # as written, from the root of another tree (this checkout), into a folder of its own;
    # OMP_NUM_THREADS=1 as Ray gives its workers: with the BLAS's default threads (the
    # machine's cores) the weights differ (a gap of its own, in the report of issue 22)
    rerun = tmp_path / "rerun"
    args[args.index("--out") + 1] = str(rerun)
    r = subprocess.run([sys.executable, "-m", "marl_ems.cli", *args[2:]], cwd=ROOT,
                       env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True,
                       text=True, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    a = torch.load(run / "policy" / "policy.pt", weights_only=True)
    b = torch.load(rerun / "policy" / "policy.pt", weights_only=True)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_ray_sweeps_manifest_holds_no_node_address(tmp_path):
    from marl_ems.evaluate import evaluate

    path = evaluate("paper_1x1", ["idle"], grid="1,16", seeds=1, workers=1, out=tmp_path,
                    progress=False, backend="ray")  # fmt: skip
    text = (path.parent / "manifest.json").read_text()
    ray_info = json.loads(text)["ray"]
    assert ray_info["address"] == "local" and ray_info["nodes"]
    assert all(set(n) == {"head", "cpus", "tasks"} for n in ray_info["nodes"].values())
    assert not IP.search(json.dumps(ray_info)), ray_info

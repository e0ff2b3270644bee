"""marl-ems tune on a real local Ray and real SUMO: a two-trial search of a few thousand steps,
its tidy rows, a trial rerun from its row (identical weights), resume, and config errors."""

from __future__ import annotations

import csv
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="the [ray] extra is not installed")

import torch  # noqa: E402

from marl_ems.config import ConfigError  # noqa: E402
from marl_ems.trainers.tune import load_search, train_key, trial_overrides  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "train" / "tune" / "smoke.yaml"


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "marl_ems.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=600, **kw)  # fmt: skip


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _weights(bundle: Path) -> dict[str, torch.Tensor]:
    return torch.load(bundle / "policy.pt", weights_only=True)


@pytest.fixture(scope="module")
def search(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tune") / "smoke"
    r = _cli("tune", "--config", str(SMOKE), "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    (out.parent / "console.txt").write_text(r.stdout + r.stderr)
    return out


def test_the_console_carries_the_projects_lines_not_tunes_tables(search: Path):
    text = (search.parent / "console.txt").read_text()
    lines = text.splitlines()
    assert sum(ln.startswith("trial ") and " started: reward.nu1=" in ln for ln in lines) == 2
    ended = [ln for ln in lines if ln.startswith("trial ") and " ended: " in ln]
    assert len(ended) == 2 and all("4,096 steps, best score" in ln for ln in ended)
    for tune_line in ("Configuration for experiment", "View detailed results", "tensorboard",
                      "Trial status", "Logical resource usage", "Install gputil"):  # fmt: skip
        assert tune_line not in text


def test_a_trial_line_by_hand():
    from marl_ems.trainers.tune import trial_line

    assert trial_line("ab_00001", "started", {"reward.nu1": 0.5, "ppo.n_steps": 256}) == (
        "trial ab_00001 started: ppo.n_steps=256, reward.nu1=0.5"
    )
    result = {"steps": 4096, "best_score": 24.3125, "T_ev": 22.06, "T_cav": 24.31,
              "beats_shockwave": True}  # fmt: skip
    assert trial_line("ab_00001", "ended", {}, result) == (
        "trial ab_00001 ended; 4,096 steps, best score 24.31 (T_ev 22.1 s, T_cav 24.3 s, "
        "beats shockwave: yes)"
    )


def test_two_trial_search_writes_tidy_rows(search: Path):
    rows = _rows(search / "trials.csv")
    assert len(rows) == 2
    assert sorted(r["param:reward.nu1"] for r in rows) == ["0.5", "1.0"]
    for r in rows:  # ASHA ended both at its max_t: by sys.exit in tune.report, yet complete
        assert r["status"] == "TERMINATED" and r["run_status"] == "complete"
        assert int(r["steps"]) >= 4096 and int(r["best_steps"]) in (2048, 4096)
        assert float(r["T_ev"]) > 0 and float(r["T_cav"]) > 0
        assert (search / r["run"] / "policy" / "SHA256SUMS").exists()
    # sorted by the selection score, best first
    assert float(rows[0]["score"]) <= float(rows[1]["score"])
    refs = {r["controller"]: r for r in _rows(search / "references.csv")}
    assert set(refs) == {"idle", "shockwave", "oracle"}
    # the trials' shockwave reference is the same held-out evaluation as references.csv's
    assert float(rows[0]["shockwave_T_ev"]) == pytest.approx(float(refs["shockwave"]["T_ev"]))
    meta = json.loads((search / "search.json").read_text())
    assert meta["git_commit"] and meta["search"]["held_out"]


def test_a_trial_reruns_from_its_row_with_identical_weights(search: Path, tmp_path: Path):
    row = _rows(search / "trials.csv")[0]
    rerun = tmp_path / "rerun"
    args = shlex.split(row["command"])
    # as written in a shell: the env assignment first (Ray's one BLAS thread), then the command
    assert args[:3] == ["OMP_NUM_THREADS=1", "marl-ems", "train"], row["command"]
    assert args[args.index("--out") + 1].startswith("runs/rerun/")
    args[args.index("--out") + 1] = str(rerun)
    r = _cli(*args[2:], env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = _weights(search / row["run"] / "policy"), _weights(rerun / "policy")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_finished_search_refuses_a_new_start_and_resumes_unchanged(search: Path):
    r = _cli("tune", "--config", str(SMOKE), "--out", str(search))
    assert r.returncode == 2 and "already holds a search" in r.stderr
    before = {r["trial"]: r["score"] for r in _rows(search / "trials.csv")}
    mtimes = {p: p.stat().st_mtime for p in search.glob("trials/*/run.json")}
    r = _cli("tune", "--out", str(search), "--resume", "--set", "num_samples=3")
    assert r.returncode == 2 and "drop --set" in r.stderr
    r = _cli("tune", "--config", str(SMOKE), "--out", str(search), "--resume")
    assert r.returncode == 2 and f"drop --config {SMOKE}" in r.stderr
    r = _cli("tune", "--out", str(search), "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    assert {r["trial"]: r["score"] for r in _rows(search / "trials.csv")} == before
    assert {p: p.stat().st_mtime for p in search.glob("trials/*/run.json")} == mtimes


@pytest.mark.slow
def test_ctrl_c_then_resume_finishes_every_trial(tmp_path: Path):
    out = tmp_path / "cut"
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "marl_ems.cli", "tune", "--config", str(SMOKE), "--out", str(out),
           "--set", "max_concurrent=1", "--set", "trial.total_steps=8192"]  # fmt: skip
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and not list(out.glob("trials/*/evals.csv")):
        time.sleep(0.5)
    assert list(out.glob("trials/*/evals.csv")), "no trial reached its first evaluation"
    p.send_signal(signal.SIGINT)
    p.wait(timeout=120)
    assert not (out / "trials.csv").exists() or len(_rows(out / "trials.csv")) <= 2
    r = _cli("tune", "--out", str(out), "--collect")  # what the stopped search holds, no run
    assert r.returncode == 0, r.stderr[-3000:]
    assert 1 <= len(_rows(out / "trials.csv")) <= 2
    r = _cli("tune", "--out", str(out), "--resume")  # the config of its search.json
    assert r.returncode == 0, r.stderr[-3000:]
    rows = _rows(out / "trials.csv")
    assert len(rows) == 2 and all(r["status"] == "TERMINATED" for r in rows)
    assert all(int(r["steps"]) >= 8192 for r in rows)


def test_search_keys_map_to_training_or_scenario_keys():
    assert train_key("ppo.gamma") == "ppo.gamma"
    assert train_key("seed") == "seed"
    assert train_key("reward.nu1") == "scenario_overrides.reward.nu1"
    cfg = load_search(SMOKE)
    over = trial_overrides(cfg, {"reward.nu1": 0.5, "ppo.gamma": 0.99}, seed=3)
    assert over["scenario_overrides.reward.nu1"] == 0.5 and over["ppo.gamma"] == 0.99
    assert over["seed"] == 3 and over["total_steps"] == 4096
    assert over["scenario_overrides.evaluation.held_out"] == [list(p) for p in cfg.held_out]


@pytest.mark.parametrize(
    "text, needle",
    [
        ("space: {reward.nu9: {grid: [1.0]}}", "reward.nu9"),
        ("space: {ppo.gamma: {grid: [1.5]}}", "ppo.gamma"),
        ("space: {ppo.gamma: {sample: [0.9]}}", "KIND one of"),
        ("space: {ppo.learning_rate: {loguniform: [0.001, 0.0001]}}", "low < high"),
        ("space: {}", "nothing to search"),
        ("space: {ppo.gamma: {grid: [0.9]}}\nbogus: 1", "bogus"),
    ],
)
def test_bad_search_configs_are_refused_with_the_file_and_key(tmp_path: Path, text, needle):
    path = tmp_path / "s.yaml"
    path.write_text(f"name: t\ntrain_config: {REPO / 'train/configs/paper_1x2.yaml'}\n{text}\n")
    with pytest.raises(ConfigError) as e:
        load_search(path)
    assert needle in str(e.value) and str(path) in str(e.value)


def test_search_and_seed_sections_of_a_model_card(search: Path, tmp_path: Path):
    from marl_ems.analysis.model_card import search_lines
    from marl_ems.analysis.seeds import seed_lines
    from marl_ems.cards import seed_table

    text = "\n".join(search_lines(search))
    assert "2 trials (2 TERMINATED)" in text and "Best trial" in text
    table = seed_table(search, "paper_1x2", seeds=1, workers=1, out=tmp_path / "grid")
    assert [r["seed"] for r in table] == [0, 0] and {r["trial"] for r in table} == {
        r["trial"] for r in _rows(search / "trials.csv")}  # fmt: skip
    for r in table:  # 4k steps: a policy that cannot have learned to beat shockwave on the grid
        assert r["T_ev_ref"] > 0 and r["met"] == (r["ems_kept"] and r["cav_cut"] and r["q_raised"])
    lines = seed_lines(table)
    assert lines[-1].startswith(f"{sum(r['met'] for r in table)} of 2 training seeds")


def test_rerank_scores_every_trials_policy_on_the_held_out_settings_of_now(search: Path):
    from marl_ems.trainers.tune import rerank

    rows = _rows(rerank(search, workers=1))
    assert {r["trial"] for r in rows} == {r["trial"] for r in _rows(search / "trials.csv")}
    # the pinned held-out settings are the scenario's own here, so the scores are the same
    first = {r["trial"]: float(r["score"]) for r in _rows(search / "trials.csv")}
    assert all(float(r["score"]) == pytest.approx(first[r["trial"]]) for r in rows)
    assert float(rows[0]["score"]) <= float(rows[1]["score"])


def test_a_search_json_from_another_machine_finds_the_shipped_training_config():
    """search.json records the absolute train_config path where the search ran; on another
    machine the shipped config of that name is used (reproduce, --rerank)."""
    from marl_ems.trainers.tune import search_from_dict

    meta = json.loads((REPO / "train" / "search" / "paper_1x2" / "search.json").read_text())
    d = {**meta["search"], "train_config": "/nowhere/train/configs/paper_1x2.yaml"}
    shipped = str(REPO / "train" / "configs" / "paper_1x2.yaml")
    assert search_from_dict(d, shipped_config=True).train_config == shipped
    # a search's own resume, collect and trials never swap in the shipped config
    assert search_from_dict(d).train_config == "/nowhere/train/configs/paper_1x2.yaml"
    d["train_config"] = "/nowhere/no_such_config.yaml"  # none shipped: kept, and refused later
    assert search_from_dict(d, shipped_config=True).train_config == "/nowhere/no_such_config.yaml"

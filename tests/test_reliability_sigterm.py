"""SIGTERM (what ``timeout``, Slurm and ``docker stop`` send) is Ctrl-C in every verb: a real
signal to a real marl-ems process, then what it leaves: a checkpoint or the rows kept, status
``interrupted``, one line, exit 143, no traceback from it or its workers, no process left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest
from conftest import start_cli, wait_for
from proctable import alive, descendants

from marl_ems.results import read_rows

EXIT_SIGTERM = 128 + signal.SIGTERM


def term(p: subprocess.Popen, how: str) -> None:
    """SIGTERM to the process (docker stop, kill PID) or to its whole group (timeout, a
    Slurm job step's processes)."""
    if how == "group":
        os.killpg(p.pid, signal.SIGTERM)
    else:
        p.send_signal(signal.SIGTERM)


def one_line(err: str, start: str) -> str:
    assert "Traceback" not in err and "BrokenPipe" not in err and "KeyboardInterrupt" not in err, (
        err
    )
    lines = [ln for ln in err.splitlines() if ln.startswith(start)]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("how", ["process", "group"])
def test_sigterm_on_evaluate_keeps_the_rows_and_says_so(tmp_path, how):
    log = tmp_path / "err"
    args = ("evaluate", "--scenario", "paper_1x1", "--controllers", "idle", "--seeds", "40",
            "--workers", "2", "--out", str(tmp_path))  # fmt: skip
    p = start_cli(*args, log=log)
    folder = tmp_path / "paper_1x1"
    wait_for(lambda: (folder / "episodes.csv").exists() and len(descendants(p.pid)) >= 3, 120,
             "the workers")  # fmt: skip
    time.sleep(2)  # some episodes done
    left = descendants(p.pid)
    term(p, how)
    p.communicate(timeout=60)
    err = log.read_text()
    assert p.returncode == EXIT_SIGTERM, err
    line = one_line(err, "marl-ems: interrupted by SIGTERM: ")
    assert "run the same command again to resume" in line
    kept = int(line.split("SIGTERM: ")[1].split()[0])
    m = json.loads((folder / "manifest.json").read_text())
    assert m["status"] == "incomplete" and m["rows_done"] == kept
    assert kept == len(read_rows(folder / "episodes.csv")) and 0 < kept < m["rows_total"]
    wait_for(lambda: not any(alive(c) for c in left), 10, f"processes {left} to end")


SHORT_RUN = ("--scenario", "paper_1x1", "--workers", "2", "--set", "eval_every=0",
             "--set", "ppo.n_steps=512", "--set", "ppo.batch_size=512",
             "--set", "ppo.n_epochs=1")  # fmt: skip


def test_sigterm_on_train_checkpoints_and_says_interrupted(tmp_path):
    run = tmp_path / "run"
    log = tmp_path / "err"
    p = start_cli("train", *SHORT_RUN, "--total-steps", "200000", "--set",
                  "checkpoint_every=100000", "--out", str(run), log=log)  # fmt: skip
    wait_for(lambda: (run / "progress.csv").exists(), 180, "the first rollout")
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)  # docker stop, kill PID
    p.communicate(timeout=120)
    err = log.read_text()
    assert p.returncode == EXIT_SIGTERM, err
    line = one_line(err, "interrupted by SIGTERM: ")
    assert f"resume with marl-ems train --resume {run}" in line
    wait_for(lambda: descendants(p.pid) == [], 10, "no worker left")
    meta = json.loads((run / "run.json").read_text())
    assert meta["status"] == "interrupted"
    saved = sorted((run / "checkpoints").glob("ckpt_*.pt"))
    assert saved and meta["steps"] == int(saved[-1].stem.split("_")[1]) < 200000


def test_sigterm_during_train_set_up_is_not_left_running(tmp_path):
    """A SIGTERM before the first rollout (the workers starting): run.json is not left
    'running' with a stale step count."""
    run = tmp_path / "run"
    log = tmp_path / "err"
    p = start_cli("train", *SHORT_RUN, "--total-steps", "4096", "--out", str(run), log=log)
    wait_for(lambda: (run / "run.json").exists(), 120, "run.json")
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=120)
    err = log.read_text()
    assert p.returncode == EXIT_SIGTERM, err
    one_line(err, "interrupted by SIGTERM: ")
    assert json.loads((run / "run.json").read_text())["status"] == "interrupted"


def test_sigterm_on_reproduce_is_one_line_and_exit_143(tmp_path):
    log = tmp_path / "err"
    results = tmp_path / "results"
    p = start_cli("reproduce", "--quick", "--out", str(tmp_path / "report"), "--results",
                  str(results), "--workers", "2", log=log)  # fmt: skip
    wait_for(lambda: any(results.glob("**/episodes.csv")), 180, "the first sweep's rows")
    time.sleep(1.0)
    left = descendants(p.pid)
    term(p, "group")
    p.communicate(timeout=120)
    err = log.read_text()
    assert p.returncode == EXIT_SIGTERM, err
    line = one_line(err, "marl-ems: interrupted by SIGTERM")
    assert "rows are kept" in line
    manifests = [json.loads(m.read_text()) for m in results.glob("**/manifest.json")]
    assert manifests and any(m["status"] == "incomplete" for m in manifests)
    wait_for(lambda: not any(alive(c) for c in left), 10, f"processes {left} to end")

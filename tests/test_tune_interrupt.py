"""An interrupted marl-ems tune says so (issue 22, points 2 and 3): Ctrl-C or SIGTERM on a real
two-trial search of a few thousand steps on a local Ray: exit 130 or 143 and one line,
search.json ``interrupted``, the cut trial ``INTERRUPTED`` in trials.csv (no score, ranked
last, not ``EARLY_STOPPED`` as if ASHA had stopped it); ``--resume`` completes it."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, sigint_default

pytest.importorskip("ray", reason="the [ray] extra is not installed")

SMOKE = ROOT / "train" / "tune" / "smoke.yaml"


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _cut_search(out: Path, sig: int, group: bool = False) -> tuple[int, str]:
    """A search of one trial at a time, signalled once its first trial has evaluated."""
    log = out.parent / f"{out.name}.err"
    cmd = [sys.executable, "-m", "marl_ems.cli", "tune", "--config", str(SMOKE), "--out",
           str(out), "--set", "max_concurrent=1", "--set", "trial.total_steps=8192"]  # fmt: skip
    with open(log, "w") as err:
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err,
                             start_new_session=True, preexec_fn=sigint_default)  # fmt: skip
        deadline = time.time() + 300
        while time.time() < deadline and not list(out.glob("trials/*/evals.csv")):
            time.sleep(0.5)
        assert list(out.glob("trials/*/evals.csv")), "no trial reached its first evaluation"
        if group:
            os.killpg(p.pid, sig)
        else:
            p.send_signal(sig)
        p.wait(timeout=180)
    return p.returncode, log.read_text()


def _assert_interrupted(out: Path, rc: int, err: str, expect_rc: int) -> None:
    assert rc == expect_rc, err[-3000:]
    assert "Traceback" not in err and "Tuner.restore" not in err, err[-3000:]
    lines = [ln for ln in err.splitlines() if ln.startswith("marl-ems:")]
    assert len(lines) == 1, err[-3000:]
    assert f"resume with marl-ems tune --out {out} --resume" in lines[0]
    assert json.loads((out / "search.json").read_text())["status"] == "interrupted"
    rows = _rows(out / "trials.csv")
    assert [r["status"] for r in rows] == ["INTERRUPTED"], rows  # not EARLY_STOPPED
    assert math.isnan(float(rows[0]["score"])) and rows[0]["beats_shockwave"] == "False"
    assert "1 INTERRUPTED" in lines[0]


@pytest.mark.slow
def test_ctrl_c_on_tune_is_interrupted_and_resume_completes_it(tmp_path):
    out = tmp_path / "cut"
    rc, err = _cut_search(out, signal.SIGINT)
    _assert_interrupted(out, rc, err, 130)
    r = subprocess.run([sys.executable, "-m", "marl_ems.cli", "tune", "--out", str(out),
                        "--resume"], cwd=ROOT, capture_output=True, text=True, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    rows = _rows(out / "trials.csv")
    assert len(rows) == 2 and all(r["status"] == "TERMINATED" for r in rows)
    assert all(int(r["steps"]) >= 8192 and not math.isnan(float(r["score"])) for r in rows)
    meta = json.loads((out / "search.json").read_text())
    assert meta["status"] == "complete" and meta["trials"] == 2


@pytest.mark.slow
@pytest.mark.parametrize("group", [False, True], ids=["process", "group"])
def test_sigterm_on_tune_is_interrupted_with_exit_143(tmp_path, group):
    out = tmp_path / "cut"
    rc, err = _cut_search(out, signal.SIGTERM, group=group)
    _assert_interrupted(out, rc, err, 143)
    assert "by SIGTERM" in err

"""What a user meets running the real ``marl-ems`` program: rollout's messages, a closed pipe,
the temp folder after a run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from conftest import ROOT

_SCRIPT = Path(sys.executable).with_name("marl-ems")
MARL_EMS = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "marl_ems.cli"]


def marl_ems(*args: str, **kwargs) -> subprocess.CompletedProcess:
    kwargs.setdefault("cwd", ROOT)
    return subprocess.run([*MARL_EMS, *args], capture_output=True, text=True, timeout=300,
                          **kwargs)  # fmt: skip


def test_rollout_says_the_start_is_the_scenarios_default():
    r = marl_ems("rollout", "--scenario", "paper_1x1")
    assert r.returncode == 0, r.stderr
    line = r.stdout.splitlines()[1]
    assert line.startswith("x_a = 40 m   d = 60 m   "), line
    assert "placed as asked" not in line
    assert "defaults: start.x_a = 40, start.d = 60; choose with --x-a and --d" in line, line


def test_rollout_takes_controllers_as_controller_and_places_as_asked():
    r = marl_ems("rollout", "--scenario", "paper_1x1", "--x-a", "1", "--d", "16",
                 "--controllers", "shockwave")  # fmt: skip
    assert r.returncode == 0, r.stderr
    head = r.stdout.splitlines()
    assert "controller shockwave " in head[0], head[0]
    assert head[1] == "x_a = 1 m   d = 16 m   (placed as asked)", head[1]


def test_rollout_of_the_oracle_says_what_rollout_runs():
    r = marl_ems("rollout", "--controller", "oracle")
    assert r.returncode == 2 and r.stdout == ""
    err = r.stderr.strip()
    assert err.count("\n") == 0, err
    assert err.startswith("marl-ems: error: rollout runs one controller in SUMO: idle, shockwave")
    assert "'oracle' is analytic" in err and "marl-ems evaluate --controllers oracle" in err

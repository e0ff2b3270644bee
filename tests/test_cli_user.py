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


def _with_reader_gone(*args: str, tmp: Path, read_lines: int = 0) -> tuple[int, str]:
    """Run marl-ems with stdout a real pipe whose reader reads ``read_lines`` lines (0: none)
    and closes it, as `marl-ems ... | head -N` does; (exit code, stderr)."""
    err = tmp / "stderr.txt"
    with err.open("w") as fh:
        p = subprocess.Popen([*MARL_EMS, *args], stdout=subprocess.PIPE, stderr=fh, cwd=tmp)
        for _ in range(read_lines):
            p.stdout.readline()
        p.stdout.close()
        rc = p.wait(timeout=300)
    return rc, err.read_text()


def _quiet(stderr: str) -> bool:
    return not any(s in stderr for s in ("Broken pipe", "Errno 32", "Exception ignored",
                                         "Traceback", "marl-ems: error"))  # fmt: skip


def test_help_into_a_closed_pipe_stops_quietly(tmp_path):
    rc, err = _with_reader_gone("--help", tmp=tmp_path)
    assert rc in (0, 141) and _quiet(err), (rc, err)  # 0: argparse ignores a failed write


def test_evaluate_into_a_closed_pipe_stops_quietly_and_keeps_its_rows(tmp_path):
    rc, err = _with_reader_gone("evaluate", "--scenario", "paper_1x1", "--controllers",
                                "idle,oracle", "--grid", "40,60", "--seeds", "1", "--workers",
                                "1", "--out", "res", tmp=tmp_path)  # fmt: skip
    assert rc == 141 and _quiet(err), (rc, err)
    assert (tmp_path / "res" / "paper_1x1" / "episodes.csv").exists()


def test_rollout_after_its_first_line_is_read_stops_quietly(tmp_path):
    rc, err = _with_reader_gone("rollout", "--scenario", "paper_1x1", tmp=tmp_path, read_lines=1)
    assert rc in (0, 141) and _quiet(err), (rc, err)  # 0: all of it fit in the pipe's buffer

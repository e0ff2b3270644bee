"""A local evaluate pool whose worker dies, and controllers that fail (issue 22, points 1
and 7): no hang, no traceback; one line naming the worker or the controller, the setting and
the seed; the rows done kept and a rerun resuming. Real SUMO, processes and signals."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT

from marl_ems.evaluate import evaluate
from marl_ems.results import read_rows
from marl_ems.rollout import ControllerError

USER = '''
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from marl_ems.controllers import Controller, IdleController

HERE = Path(__file__).parent


class Stall(IdleController):
    """idle, except that the first episode to find the file 'stall' takes it away, writes
    its worker's pid to 'stalled' and never ends (until the test kills that worker)."""

    name = "stall"

    def reset(self, context):
        try:
            (HERE / "stall").unlink()
        except FileNotFoundError:
            return
        (HERE / "stalled").write_text(str(os.getpid()))
        while True:
            time.sleep(1)


class Exits(IdleController):
    """idle, but os._exit(3) in act() at the setting d = 60 while the file 'exit' is there."""

    name = "exits"

    def reset(self, context):
        self.die = context.d == 60 and (HERE / "exit").exists()

    def act(self, observations):
        if self.die:
            os._exit(3)
        return super().act(observations)


class Quits(IdleController):
    def reset(self, context):
        self.d = context.d

    def act(self, observations):
        if self.d == 60:
            sys.exit(4)
        return super().act(observations)


class Raises(Controller):
    def act(self, observations):
        return {"cav_0": np.array([1 / 0])}


class ResetRaises(IdleController):
    def reset(self, context):
        raise KeyError("no such lane")


class NaN(Controller):
    def act(self, observations):
        return {a: np.array([math.nan], np.float32) for a in observations}


class Stranger(Controller):
    def act(self, observations):
        return {"cav_99": np.array([0.0], np.float32)}
'''

GRID = "1,16;40,60"


@pytest.fixture
def user(tmp_path):
    path = tmp_path / "mine.py"
    path.write_text(USER)
    return path


def cli(*args: str, timeout: float = 180, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "marl_ems.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, **kw)  # fmt: skip


def start_cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "marl_ems.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip


def error_line(err: str) -> str:
    """The one error line of a failed command (and no traceback)."""
    assert "Traceback" not in err, err
    lines = re.findall(r"marl-ems: error: [^\n]*", err)  # (after a progress bar's \\r)
    assert len(lines) == 1, err
    return lines[0]


def manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def by_key(rows: list[dict]) -> dict:
    return {(r["setting"], r["seed"]): r for r in rows}


def test_a_sigkilled_worker_is_replaced_and_its_task_run_again(user, tmp_path):
    (user.parent / "stall").touch()
    stall = f"py:{user}:Stall"
    p = start_cli("evaluate", "--scenario", "paper_1x1", "--controllers", f"idle,{stall}",
                  "--grid", GRID, "--seeds", "3", "--workers", "2", "--out", str(tmp_path / "E"))  # fmt: skip
    try:
        stalled = user.parent / "stalled"
        end = time.monotonic() + 120
        while not (stalled.exists() and stalled.read_text()):
            assert p.poll() is None and time.monotonic() < end, p.communicate()
            time.sleep(0.1)
        pid = int(stalled.read_text())
        os.kill(pid, signal.SIGKILL)
        out, err = p.communicate(timeout=120)  # before the fix: 11/12 for ever
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 0, err
    assert "Traceback" not in err, err
    warning = re.findall(r"marl-ems: warning: [^\n]*", err)
    assert len(warning) == 1, err
    assert (
        f"evaluate worker (pid {pid}) was killed by SIGKILL (out of memory?) running "
        f"controller {stall}, scenario paper_1x1, setting "
    ) in warning[0]
    assert warning[0].endswith("; running it again in a new worker"), warning
    folder = tmp_path / "E" / "paper_1x1"
    m = manifest(folder)
    assert m["status"] == "complete" and m["rows_done"] == m["rows_total"] == 12
    rows = read_rows(folder / "episodes.csv")
    idle = by_key([r for r in rows if r["controller"] == "idle"])
    mine = by_key([r for r in rows if r["controller"] == stall])
    assert sorted(mine) == sorted(idle) == [(s, k) for s in (0, 1) for k in range(3)]
    for k, r in mine.items():  # the episode run again is idle's, as every other one
        assert (r["sumo_seed"], r["T_ev"], r["T_cav"], r["q"]) == (
            idle[k]["sumo_seed"], idle[k]["T_ev"], idle[k]["T_cav"], idle[k]["q"])  # fmt: skip


def test_a_task_that_kills_two_workers_ends_in_one_line_and_a_rerun_resumes(user, tmp_path):
    exits = f"py:{user}:Exits"
    flag = user.parent / "exit"
    flag.touch()
    args = ("evaluate", "--scenario", "paper_1x1", "--controllers", f"idle,{exits}",
            "--grid", GRID, "--seeds", "2", "--workers", "2", "--out", str(tmp_path / "E"))  # fmt: skip
    r = cli(*args)  # before the fix: a hang (the timeout fails the test)
    assert r.returncode == 2, r.stderr
    line = error_line(r.stderr)
    assert "exited with code 3 running controller " + exits in line, line
    assert ", scenario paper_1x1, setting 1 (x_a 40 m, d 60 m), seed " in line, line
    assert line.count("evaluate worker (pid ") == 2, line  # the first one and its rerun's
    folder = tmp_path / "E" / "paper_1x1"
    m, rows = manifest(folder), read_rows(folder / "episodes.csv")
    assert m["status"] == "incomplete" and m["rows_done"] == len(rows) < 8
    assert f"{len(rows)} of 8 rows are kept in {folder / 'episodes.csv'}" in line, line
    assert all(not (r["controller"] == exits and r["setting"] == 1) for r in rows)
    flag.unlink()
    r = cli(*args)
    assert r.returncode == 0, r.stderr
    m = manifest(folder)
    assert m["status"] == "complete" and m["rows_run"] == 8 - len(rows)
    done = read_rows(folder / "episodes.csv")
    assert [x for x in done if (x["controller"], x["setting"], x["seed"]) in
            {(y["controller"], y["setting"], y["seed"]) for y in rows}] == rows  # fmt: skip
    idle = by_key([x for x in done if x["controller"] == "idle"])
    mine = by_key([x for x in done if x["controller"] == exits])
    assert {k: x["T_cav"] for k, x in mine.items()} == {k: x["T_cav"] for k, x in idle.items()}


def test_sys_exit_in_act_is_one_line_naming_the_controller_setting_and_seed(user, tmp_path):
    quits = f"py:{user}:Quits"
    r = cli("evaluate", "--scenario", "paper_1x1", "--controllers", f"idle,{quits}",
            "--grid", GRID, "--seeds", "1", "--workers", "2", "--out", str(tmp_path / "E"))  # fmt: skip
    assert r.returncode == 2, r.stderr
    line = error_line(r.stderr)
    assert f"controller {quits}: act() called sys.exit(4) at step 0 of the episode " in line
    assert "(scenario paper_1x1, setting 1 (x_a 40 m, d 60 m), seed 0 (SUMO --seed " in line
    folder = tmp_path / "E" / "paper_1x1"
    rows = read_rows(folder / "episodes.csv")
    assert manifest(folder)["rows_done"] == len(rows) and f"{len(rows)} of 4 rows are kept" in line


@pytest.mark.parametrize("cls, says", [
    ("Raises", r"act\(\) raised ZeroDivisionError: division by zero at step 0"),
    ("ResetRaises", r"reset\(\) raised KeyError: 'no such lane' at step 0"),
    ("NaN", r"its actions were refused: action for cav_0: .* is not finite at step 0"),
    ("Stranger", r"its actions were refused: actions for unknown agent\(s\) \['cav_99'\]"),
])  # fmt: skip
def test_a_failing_controller_in_evaluate_names_itself_the_setting_and_the_seed(
    user, tmp_path, cls, says
):
    spec = f"py:{user}:{cls}"
    with pytest.raises(ControllerError) as e:
        evaluate("paper_1x1", ["idle", spec], grid="40,60", seeds=1, workers=1,
                 out=tmp_path, progress=False)  # fmt: skip
    msg = str(e.value)
    assert "\n" not in msg and "Traceback" not in msg, msg
    assert msg.startswith(f"controller {spec}: ")
    assert re.search(says, msg), msg
    assert "(scenario paper_1x1, setting 0 (x_a 40 m, d 60 m), seed 0 (SUMO --seed " in msg
    assert "rows are kept in" in msg and "run the same command again to resume" in msg


@pytest.mark.parametrize("cls, says", [
    ("Raises", "act() raised ZeroDivisionError: division by zero at step 0"),
    ("ResetRaises", "reset() raised KeyError: 'no such lane' at step 0"),
    ("NaN", "is not finite at step 0"),
])  # fmt: skip
def test_a_failing_controller_in_rollout_is_one_line(user, cls, says):
    r = cli("rollout", "--scenario", "paper_1x1", "--controller", f"py:{user}:{cls}",
            "--seed", "3", "--x-a", "40", "--d", "60")  # fmt: skip
    assert r.returncode == 2, r.stderr
    line = error_line(r.stderr)
    assert says in line, line
    assert "scenario paper_1x1, x_a 40 m, d 60 m, seed 3 (SUMO --seed " in line, line


def test_a_failing_controller_on_ray_is_the_same_one_line(user, tmp_path):
    pytest.importorskip("ray")
    quits = f"py:{user}:Quits"
    r = cli("evaluate", "--scenario", "paper_1x1", "--controllers", f"idle,{quits}",
            "--grid", "40,60", "--seeds", "1", "--workers", "1", "--backend", "ray",
            "--out", str(tmp_path / "E"))  # fmt: skip
    assert r.returncode == 2, r.stderr
    line = error_line(r.stderr)
    assert f"controller {quits}: act() called sys.exit(4) at step 0 of the episode " in line
    assert "(scenario paper_1x1, setting 0 (x_a 40 m, d 60 m), seed 0 (SUMO --seed " in line
    assert "rows are kept in" in line, line

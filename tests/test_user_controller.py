"""Your own controller by name (``py:MODULE:CLASS``, ``py:FILE.py:CLASS``) in evaluate and
rollout, on real SUMO: the same rows as the built-in controller it copies; loud errors."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import ROOT

from marl_ems.controllers import load_controller_class, make_controller
from marl_ems.episodes import validate_controllers
from marl_ems.evaluate import evaluate
from marl_ems.results import read_rows

HOLD = '''
import numpy as np
from marl_ems.controllers import Controller, ShockwaveController
from marl_ems.controllers.signals import FixedSignalController


class Copy(ShockwaveController):
    """The shockwave controller under another name: its rows must be shockwave's."""


class Hold(Controller):
    def reset(self, context):
        self.agents = context.agents

    def act(self, observations):
        return {a: np.array([-1.0], np.float32) for a in self.agents if a in observations}


class NotAController:
    pass


class NeedsArgs(Controller):
    def __init__(self, gain):
        self.gain = gain

    def act(self, observations):
        return {}


class KeepPlan(FixedSignalController):
    """The plan under another name: its rows must be fixed's."""
'''


@pytest.fixture
def user_file(tmp_path):
    path = tmp_path / "my_controllers.py"
    path.write_text(HOLD)
    return path


def test_a_file_controller_sweeps_in_worker_processes_like_the_built_in(user_file, tmp_path):
    mine = f"py:{user_file}:Copy"
    path = evaluate("paper_1x1", ["shockwave", mine, f"py:{user_file}:Hold"], grid="1,16;40,60",
                    seeds=2, workers=2, out=tmp_path / "ev", progress=False)  # fmt: skip
    rows = read_rows(path)
    by = {c: [r for r in rows if r["controller"] == c] for c in ("shockwave", mine)}
    assert len(by[mine]) == 4
    key = ("setting", "seed", "T_ev_c", "T_cav_c", "q")
    assert [tuple(r[k] for k in key) for r in by[mine]] == [
        tuple(r[k] for k in key) for r in by["shockwave"]
    ]
    held = [r for r in rows if r["controller"] == f"py:{user_file}:Hold"]
    # a CAV that brakes for ever is the last to pass (its time censored at the window's end)
    assert len(held) == 4
    assert min(r["T_cav_c"] for r in held) > max(r["T_cav_c"] for r in by[mine])


def test_a_module_controller_is_imported_by_name(user_file, monkeypatch):
    monkeypatch.syspath_prepend(str(user_file.parent))
    assert load_controller_class("py:my_controllers:Hold").__name__ == "Hold"
    assert type(make_controller("py:my_controllers:Copy")).__name__ == "Copy"


@pytest.mark.parametrize("spec, says", [
    ("py:Hold", "write py:MODULE:CLASS"),
    ("py:{dir}/missing.py:Hold", "no file"),
    ("py:{file}:Nope", "has no Controller subclass Nope"),
    ("py:{file}:NotAController", "has no Controller subclass NotAController"),
    ("py:no_such_module_here:Hold", "importing no_such_module_here failed: ModuleNotFoundError"),
    ("py:{file}:NeedsArgs", r"NeedsArgs\(\) failed: TypeError"),
])  # fmt: skip
def test_bad_specs_are_one_line_errors(user_file, spec, says):
    spec = spec.format(dir=user_file.parent, file=user_file)
    with pytest.raises(ValueError, match=says):
        validate_controllers([spec])


def test_rollout_cli_takes_it_and_a_bad_one_is_one_line(user_file):
    ok = subprocess.run([sys.executable, "-m", "marl_ems.cli", "rollout", "--scenario",
                         "paper_1x1", "--x-a", "40", "--d", "60", "--controller",
                         f"py:{user_file}:Hold", "--seed", "0"], cwd=ROOT, capture_output=True,
                        text=True, timeout=300)  # fmt: skip
    assert ok.returncode == 0, ok.stderr[-2000:]
    bad = subprocess.run([sys.executable, "-m", "marl_ems.cli", "evaluate", "--scenario",
                          "paper_1x1", "--controllers", f"py:{user_file}:Nope"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        f"marl-ems: error: controller 'py:{user_file}:Nope': {user_file} has no Controller "
        "subclass Nope"
    ]


def test_a_frozen_kind_takes_it(user_file):
    from marl_ems.config import ConfigError
    from marl_ems.trainers.frozen import check_frozen, make_frozen_controller

    assert check_frozen({"cav": f"py:{user_file}:Hold"}) == {"cav": f"py:{user_file}:Hold"}
    assert type(make_frozen_controller("cav", f"py:{user_file}:Hold")).__name__ == "Hold"
    with pytest.raises(ConfigError, match="frozen.cav: controller .* has no Controller subclass"):
        check_frozen({"cav": f"py:{user_file}:Nope"})


def test_a_file_signal_controller_sweeps_like_the_built_in(user_file, tmp_path):
    mine = f"py:{user_file}:KeepPlan"
    path = evaluate("paper_1x2_signals", ["idle"], grid="1,61", seeds=2, workers=2,
                    out=tmp_path / "ev", progress=False, signal_controllers=["fixed", mine],
                    overrides={"evaluation.episode_steps": 120})  # fmt: skip
    rows = read_rows(path)
    by = {s: [r for r in rows if r["signal_controller"] == s] for s in ("fixed", mine)}
    key = ("setting", "seed", "T_ev_c", "T_cav_c", "cross_delay")
    assert len(by[mine]) == 2
    assert [tuple(r[k] for k in key) for r in by[mine]] == [
        tuple(r[k] for k in key) for r in by["fixed"]
    ]
    from marl_ems.trainers.frozen import check_frozen

    assert check_frozen({"tls": mine}) == {"tls": mine}

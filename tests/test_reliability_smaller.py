"""Issue 22's smaller points, each through the command line a user types: a duplicate grid
entry, a quoted number in a config, bench --episodes 0 on a signal scenario, rollout's name
of a failing controller."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import ROOT

from marl_ems.config import ConfigError, load_scenario


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "marl_ems.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def test_a_grid_naming_a_setting_twice_is_one_line_naming_it(tmp_path):
    r = _cli("evaluate", "--scenario", "paper_1x1", "--controllers", "idle", "--grid",
             "40,60;1,16;40,60", "--seeds", "1", "--out", str(tmp_path / "ev"))  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "marl-ems: error: grid '40,60;1,16;40,60' names the setting x_a=40, d=60 twice: give "
        "each setting once"
    ]
    assert not (tmp_path / "ev" / "paper_1x1" / "episodes.csv").exists()


def test_a_named_grid_and_one_of_its_settings_is_a_duplicate_too():
    from marl_ems.episodes import parse_grid

    cfg = load_scenario("paper_1x1")
    a, d = cfg.evaluation.held_out[0]
    with pytest.raises(ValueError, match=f"x_a={a:g}, d={d:g} twice"):
        parse_grid(cfg, f"held_out;{a:g},{d:g}")
    assert len(parse_grid(cfg, "held_out")) == len(cfg.evaluation.held_out)


def test_a_quoted_number_is_told_to_lose_its_quotes(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text('name: mine\nnetwork:\n  approach_length: "175"\n')
    with pytest.raises(ConfigError) as e:
        load_scenario(path)
    msg = str(e.value)
    assert "write 175 without quotes" in msg and "1.0e+3" not in msg
    path.write_text("name: mine\ndemand:\n  corridor_inflow: 1e3\n")  # YAML 1.1's string
    with pytest.raises(ConfigError, match=r"YAML reads 1e3 as a string: write 1.0e\+3 or 1000"):
        load_scenario(path)


def test_bench_episodes_0_on_a_signal_scenario_is_one_line_before_sumo():
    r = _cli("bench", "--scenario", "paper_1x2_signals", "--episodes", "0")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--episodes must be at least 1" in lines[0], r.stderr
    assert "median" not in lines[0].split("(")[0]


BOOM = """
from marl_ems.controllers import Controller


class Boom(Controller):
    def act(self, observations):
        raise RuntimeError("kaboom")
"""


def test_rollout_names_a_failing_controller_as_given(tmp_path):
    path = tmp_path / "boom.py"
    path.write_text(BOOM)
    spec = f"py:{path}:Boom"
    r = _cli("rollout", "--scenario", "paper_1x1", "--x-a", "40", "--d", "60", "--controller",
             spec, "--seed", "0")  # fmt: skip
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"controller {spec}:" in lines[0], r.stderr


def test_timespace_out_help_names_the_results_folders():
    r = _cli("timespace", "--help")
    assert "OUT/results/X_A_D" in " ".join(r.stdout.split())


def test_timespace_of_the_oracle_alone_is_one_line_before_any_sweep(tmp_path):
    p = _cli("timespace", "--scenario", "paper_1x1", "--x-a", "1", "--d", "16",
             "--controllers", "oracle", "--out", str(tmp_path / "ts"))  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [
        "marl-ems: error: timespace draws simulated controllers' trajectories; the oracle has "
        "none: name at least one other, e.g. --controllers shockwave,oracle"
    ]
    assert not (tmp_path / "ts").exists()  # nothing ran, nothing written


def test_an_installed_package_inside_another_git_tree_records_no_commit(tmp_path):
    # a venv under some project's git tree (the usual .venv/) must not write that project's
    # commit into bundles, manifests and cards
    import shutil

    proj = tmp_path / "proj"
    site = proj / ".venv" / "site-packages"
    shutil.copytree(ROOT / "marl_ems", site / "marl_ems",
                    ignore=shutil.ignore_patterns("__pycache__", "_data"))  # fmt: skip
    subprocess.run(["git", "init", "-q", str(proj)], check=True)
    code = "from marl_ems.versions import git_commit; print(git_commit())"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"})  # fmt: skip
    assert out.stdout.strip() == "installed", out.stderr

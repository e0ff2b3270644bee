from __future__ import annotations

import subprocess
import sys

from conftest import ROOT


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "marl_ems.cli", *args], capture_output=True, text=True, cwd=ROOT,
        timeout=300,
    )  # fmt: skip


def test_rollout_prints_a_summary():
    p = cli(
        "rollout",
        "--scenario",
        "paper_1x2",
        "--x-a",
        "40",
        "--d",
        "60",
        "--controller",
        "idle",
        "--seed",
        "0",
    )
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert "x_a = 40 m   d = 60 m" in out  # placed as asked
    assert "ems    enters the road after  int 1:" in out and "int 2:" in out
    assert "steps" in out and "wall" in out


def test_rollout_bad_arguments_are_clear():
    p = cli("rollout", "--scenario", "paper_1x1", "--x-a", "-40")
    assert p.returncode == 2 and "downstream of intersection 1" in p.stderr
    p = cli("rollout", "--controller", "nope")
    assert p.returncode == 2 and "unknown controller 'nope'" in p.stderr
    p = cli("rollout", "--scenario", "paper_7x7")
    assert p.returncode == 2 and "unknown scenario 'paper_7x7'" in p.stderr
    p = cli("rollout", "--set", "sim.horizon=-1")
    assert p.returncode == 2 and "'sim.horizon' = -1 is outside" in p.stderr
    p = cli("rollout", "--x-a", "abc")
    assert p.returncode == 2 and "invalid float value" in p.stderr


def test_a_grid_that_starts_with_a_negative_x_a_needs_no_equals_sign():
    from marl_ems.cli import _join_negative_values, build_parser

    argv = ["evaluate", "--scenario", "paper_1x2", "--grid", "-191,8.5;1,16", "--seeds", "1"]
    joined = _join_negative_values(argv)
    assert joined == ["evaluate", "--scenario", "paper_1x2", "--grid=-191,8.5;1,16", "--seeds", "1"]
    assert build_parser().parse_args(joined).grid == "-191,8.5;1,16"
    assert _join_negative_values(["--grid", "default", "--x-a", "-5"]) == [
        "--grid", "default", "--x-a=-5"]  # fmt: skip
    assert _join_negative_values(["--grid", "-.5,8.5"]) == ["--grid=-.5,8.5"]
    assert _join_negative_values(["--grid"]) == ["--grid"]  # argparse then says what is missing
    assert _join_negative_values(["--grid", "--seeds", "2"]) == ["--grid", "--seeds", "2"]

"""Smaller items of issue 22, point 10: bench with no rounds, timespace --out naming a file,
figure names with a decimal point. Real processes (the command line), no mocks."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import ROOT


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "marl_ems.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


@pytest.mark.parametrize("extra", [(), ("--penetration", "0.5")])
@pytest.mark.parametrize("n", ["0", "-2"])
def test_bench_with_no_rounds_is_one_clear_line(n, extra):
    r = cli("bench", "--scenario", "paper_1x1", "--episodes", n, *extra)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == (
        f"marl-ems: error: --episodes must be at least 1 (the benchmark reports medians over "
        f"its rounds), got {n}"
    ), r.stderr  # before: "no median for empty data", after the SUMO runs


@pytest.mark.parametrize("name", ["x.png", "fig.SVG"])
def test_timespace_out_naming_a_figure_file_is_refused_and_makes_no_folder(tmp_path, name):
    out = tmp_path / name
    r = cli("timespace", "--scenario", "paper_1x1", "--x-a", "16", "--d", "46",
            "--controllers", "idle", "--out", str(out))  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"marl-ems: error: --out {out}: timespace "
                                                   "writes a folder"), r.stderr  # fmt: skip
    assert f"give a folder, e.g. --out {out.with_suffix('')}" in lines[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_timespace_out_that_is_a_file_is_refused_and_left_alone(tmp_path):
    out = tmp_path / "notes"
    out.write_text("mine")
    r = cli("timespace", "--scenario", "paper_1x1", "--x-a", "16", "--d", "46",
            "--controllers", "idle", "--out", str(out))  # fmt: skip
    assert r.returncode == 2 and "timespace writes a folder" in r.stderr, r.stderr
    assert out.read_text() == "mine"


def test_a_figure_stem_with_a_decimal_point_keeps_its_whole_name(tmp_path):
    from marl_ems.analysis.figures import _plt, save

    fig = _plt().figure()
    paths = save(fig, tmp_path / "paper_1x1_timespace_16.5_46")
    assert [p.name for p in paths] == ["paper_1x1_timespace_16.5_46.png",
                                       "paper_1x1_timespace_16.5_46.svg"]  # fmt: skip
    assert all(p.is_file() for p in paths)  # before: paper_1x1_timespace_16.png and .svg


def test_two_timespace_settings_into_one_out_keep_their_own_episodes(tmp_path):
    """Rows are keyed by a setting's index (0 for each timespace): each setting gets its own
    results folder, so the second is neither refused nor drawn from the first's episode."""
    import numpy as np

    from marl_ems.timespace import timespace

    for x_a, d in ((16.0, 46.0), (40.0, 60.0)):
        paths = timespace("paper_1x1", x_a, d, ["idle"], tmp_path, workers=1)
        assert paths[0].name == f"paper_1x1_timespace_{x_a:g}_{d:g}.png"
        npz = tmp_path / "results" / f"{x_a:g}_{d:g}" / "paper_1x1" / "trajectories"
        with np.load(npz / "idle_set0_seed0.npz") as f:
            assert (float(f["x_a"]), float(f["d"])) == (x_a, d)

"""The soak benchmark's helpers and a tiny run of it (a functional check: it prints its
figures and leaves no process; its memory target is a figure, never a test)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from conftest import ROOT

from marl_ems.bench import growth, process_counts, rss_mb


def test_growth_is_relative_to_the_start():
    assert growth(100.0, 104.0) == 0.04  # 100 MB -> 104 MB: +4 %
    assert growth(200.0, 190.0) == -0.05


def test_rss_of_this_process_and_of_a_process_that_is_gone():
    mine = rss_mb()
    assert mine is not None and 10 < mine < 100_000  # an interpreter with numpy: tens of MB
    assert rss_mb(os.getpid()) is not None
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert rss_mb(child.pid) is None  # reaped: no /proc entry


def test_process_counts_see_a_child_come_and_go():
    before = process_counts()
    child = subprocess.Popen(["sleep", "30"])
    try:
        assert process_counts()["children"] == before["children"] + 1
    finally:
        child.kill()
        child.wait()
    assert process_counts()["children"] == before["children"]


def test_a_tiny_soak_prints_its_figures_and_leaks_nothing():
    proc = subprocess.run(
        [sys.executable, "-m", "marl_ems.cli", "bench", "--soak", "12", "--scenario",
         "paper_1x1", "--workers", "2"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert out.startswith("soak paper_1x1: 12 episodes of ")
    for part in ("one env in this process", "evaluate pool (2 workers, 12 rows"):
        assert part in out, out
    assert out.count("RSS of worker pid") == 2, out
    counts = re.findall(r"sumo/sumo-gui of this session (\d+) before, (\d+) after", out)
    assert len(counts) == 2 and all(a == b for a, b in counts), out
    assert "verdict: memory flat within 5 %" in out
    assert "verdict: zero leaked processes: +0" in out and out.rstrip().endswith("PASS"), out

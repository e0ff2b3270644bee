"""The viewing path as a person uses it: ``parallel_env("paper_1x2", render_mode="human")``
opens a real sumo-gui (here under Xvfb), steps, and the screen shows the network.

Before the fix sumo-gui accepted traci's connection but answered nothing until someone
pressed Play (no ``--start``), so the env hung in ``reset()``; the script's timeout turns such
a hang into a failure."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

needs_xvfb = pytest.mark.skipif(
    shutil.which("xvfb-run") is None or shutil.which("import") is None,
    reason="needs xvfb-run and ImageMagick's import (apt-get install xvfb imagemagick)",
)

SCRIPT = r"""
import os, subprocess, sys, time
from pathlib import Path
from marl_ems.ems_corridor_v0 import parallel_env

env = parallel_env("paper_1x2", render_mode="human")
env.reset(seed=0)
for _ in range(20):
    env.step({a: None for a in env.agents})
    time.sleep(0.02)  # as a person watches: the window redraws between steps
time.sleep(1.0)
subprocess.run(["import", "-window", "root", sys.argv[1]], check=True)
env.close()

def children():
    me = str(os.getpid())
    out = []
    for d in Path("/proc").iterdir():
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if d.name.isdigit() and stat.rsplit(")", 1)[1].split()[1] == me:
            out.append((d / "comm").read_text().strip())
    return out

print("children after close:", [c for c in children() if c.startswith("sumo")])
"""


def two_road_rows(img: np.ndarray) -> int:
    """Rows of the screen that cross at least two dark road strips (2-40 px wide, white on
    both sides): the 1x2 grid's two cross streets drawn on sumo-gui's white canvas. Text and
    the black time display are far fewer rows high or sit on grey."""
    black = (img < 40).all(-1)
    white = (img > 245).all(-1)
    rows = 0
    for b, w in zip(black, white, strict=True):
        edges = np.diff(np.r_[0, b.astype(np.int8), 0])
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        strips = sum(
            1
            for s, e in zip(starts, ends, strict=True)
            if 2 <= e - s <= 40 and s > 0 and e < len(b) and w[s - 1] and w[e]
        )
        rows += strips >= 2
    return rows


def test_two_road_rows_on_hand_images():
    img = np.full((100, 100, 3), 255, np.uint8)  # white canvas
    assert two_road_rows(img) == 0
    img[10:70, 20:26] = 0  # one vertical road: 60 rows with one strip each
    assert two_road_rows(img) == 0
    img[30:90, 60:66] = 0  # a second one: rows 30..69 cross both
    assert two_road_rows(img) == 40
    assert two_road_rows(np.zeros((100, 100, 3), np.uint8)) == 0  # a blank (black) screen


def test_without_a_display_the_error_says_how_to_get_one(monkeypatch, make_env):
    from marl_ems.sim.adapter import SimulationError

    monkeypatch.delenv("DISPLAY", raising=False)
    env = make_env("paper_1x2", render_mode="human")
    with pytest.raises(SimulationError, match="DISPLAY is not set.*xvfb-run"):
        env.reset(seed=0)


@pytest.mark.gui
@needs_xvfb
def test_sumo_gui_shows_the_network_under_xvfb(tmp_path):
    from PIL import Image

    shot = tmp_path / "shot.png"
    proc = subprocess.run(
        ["xvfb-run", "-a", "-s", "-screen 0 1280x1024x24", sys.executable, "-c", SCRIPT, shot],
        capture_output=True, text=True, timeout=180, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "children after close: []" in proc.stdout, proc.stdout  # the window closed with env
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape == (1024, 1280, 3)
    # Not a blank screen: sumo-gui's window, toolbars and canvas (measured: ~870 colours).
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    # The network: both cross streets over ~150 rows (measured 147 in a 1280x1024 screen).
    assert two_road_rows(img) >= 50
    # Vehicles: sumo-gui's default yellow (the human vType has no colour of its own).
    yellow = (img[..., 0] > 240) & (img[..., 1] > 240) & (img[..., 2] < 30)
    assert yellow.sum() >= 10

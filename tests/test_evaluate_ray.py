"""``evaluate --backend ray`` on a real local Ray (2 CPUs) and real SUMO: the same rows as the
local pool, resume, trajectories written by the driver, Ctrl-C, a bad address."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import ROOT, sigint_default
from sweeps import assert_interrupted_sweep

if os.environ.get("CI"):
    import ray  # CI installs the [ray] extra: these tests must run there, not skip
else:
    ray = pytest.importorskip("ray", reason="the [ray] extra is not installed")

from marl_ems.episodes import Task, sumo_seed_for  # noqa: E402
from marl_ems.evaluate import evaluate
from marl_ems.results import read_rows, trajectory_path

GRID = "1,16;16,46"  # 2 settings of paper_1x1
POLICY = f"rl:{ROOT / 'train' / 'policies' / 'paper_1x1'}"  # the shipped bundle: via ray.put
SWEEP = dict(controllers=[POLICY, "idle", "shockwave", "oracle"], grid=GRID, seeds=2, workers=2,
             progress=False)  # fmt: skip


def test_an_address_where_no_head_answers_is_one_line(tmp_path):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ValueError, match=rf"^no Ray head answers at 127.0.0.1:{port}: ") as e:
        evaluate("paper_1x1", ["idle"], grid="1,16", seeds=1, out=tmp_path, progress=False,
                 backend="ray", address=f"127.0.0.1:{port}")  # fmt: skip
    assert "\n" not in str(e.value) and not ray.is_initialized()
    with pytest.raises(ValueError, match="needs --backend ray"):
        evaluate("paper_1x1", ["idle"], out=tmp_path, address="auto")
    with pytest.raises(ValueError, match="write auto or HOST:PORT"):
        evaluate("paper_1x1", ["idle"], out=tmp_path, backend="ray", address="head")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def both(tmp_path_factory, local_ray):
    """The same sweep (trajectories of setting 0) on the local pool and on Ray."""
    out = tmp_path_factory.mktemp("sweeps")
    local = evaluate("paper_1x1", out=out / "local", record=[0], **SWEEP)
    on_ray = evaluate("paper_1x1", out=out / "ray", record=[0], backend="ray", **SWEEP)
    return local, on_ray


def test_rows_are_those_of_the_local_pool(both):
    local, on_ray = both
    rows = read_rows(on_ray)
    assert len(rows) == 4 * 2 * 2
    assert {r["controller"] for r in rows} == {POLICY, "idle", "shockwave", "oracle"}
    # no column differs (rows hold no wall times): the same text, every digit
    assert on_ray.read_text() == local.read_text()
    m = json.loads((on_ray.parent / "manifest.json").read_text())
    assert m["backend"] == "ray" and m["status"] == "complete" and m["rows_run"] == 16
    assert m["ray"]["address"] == "local" and m["ray"]["cluster_resources"]["CPU"] == 2
    assert sum(n["tasks"] for n in m["ray"]["nodes"].values()) == 12  # oracle rows: no task
    assert json.loads((local.parent / "manifest.json").read_text())["backend"] == "local"


def test_trajectories_are_those_of_the_local_pool(both):
    local, on_ray = both
    names = sorted(p.name for p in (on_ray.parent / "trajectories").iterdir())
    assert names == sorted(trajectory_path(on_ray.parent, c, 0, 0).name
                           for c in (POLICY, "idle", "shockwave"))  # fmt: skip
    for name in names:
        a = np.load(local.parent / "trajectories" / name)
        b = np.load(on_ray.parent / "trajectories" / name)
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}: {k}")


def test_the_tasks_return_trajectories_for_the_driver_to_write(local_ray):
    """run_ray is given no results folder: a recorded task's arrays come back with its row
    (on a cluster the workers' disks are not the driver's); the others bring none."""
    from marl_ems.config import load_scenario
    from marl_ems.evaluate_ray import run_ray

    cfg = load_scenario("paper_1x1")
    seeds = [sumo_seed_for(cfg.evaluation.base_seed, 0, s) for s in (0, 1)]
    tasks = [Task(0, 1.0, 16.0, "idle", s, seeds[s], s == 0) for s in (0, 1)]
    info: dict = {}
    got = {row["seed"]: (row, traj) for row, traj in run_ray(cfg, tasks, 2, {}, None, info)}
    assert got[1][1] is None
    traj = got[0][1]
    assert set(traj) >= {"time", "step", "vehicle", "x", "lane", "speed", "vehicle_ids"}
    assert traj["time"].shape == (241,) and traj["x"].shape == traj["step"].shape
    assert sum(n["tasks"] for n in info["nodes"].values()) == 2


def test_resume_runs_only_missing_rows(local_ray, tmp_path):
    kw = dict(controllers=["idle", "oracle"], grid=GRID, workers=2, out=tmp_path, progress=False,
              backend="ray")  # fmt: skip
    first = evaluate("paper_1x1", seeds=1, **kw).read_text()
    path = evaluate("paper_1x1", seeds=2, **kw)
    m = json.loads((path.parent / "manifest.json").read_text())
    assert m["rows_run"] == 4 and m["rows_done"] == 8 and m["status"] == "complete"
    assert sum(n["tasks"] for n in m["ray"]["nodes"].values()) == 2  # the 2 idle rows of seed 1
    text = path.read_text()
    assert all(line in text for line in first.splitlines()[1:])  # seed 0's rows untouched
    # and the local pool agrees with the resumed folder
    local = evaluate("paper_1x1", seeds=2, controllers=["idle", "oracle"], grid=GRID, workers=2,
                     out=tmp_path / "local", progress=False)  # fmt: skip
    assert local.read_text() == text


def test_ctrl_c_keeps_the_rows_and_ends_the_tasks(tmp_path):
    """A terminal's Ctrl-C (SIGINT to the group) on a Ray sweep: rows kept, exit 130, no
    traceback, no Ray process left."""
    log = tmp_path / "err"
    p = subprocess.Popen(
        [sys.executable, "-m", "marl_ems.cli", "evaluate", "--scenario", "paper_1x1",
         "--controllers", "idle", "--seeds", "40", "--out", str(tmp_path), "--backend", "ray"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=open(log, "w"), text=True,  # noqa: SIM115
        start_new_session=True, preexec_fn=sigint_default,
    )  # fmt: skip
    csv_path = tmp_path / "paper_1x1" / "episodes.csv"
    end = time.monotonic() + 120
    while not (csv_path.exists() and len(read_rows(csv_path)) > 0):  # rows are flushed every 2 s
        assert time.monotonic() < end and p.poll() is None, log.read_text()
        time.sleep(0.1)
    os.killpg(p.pid, signal.SIGINT)
    p.communicate(timeout=60)
    err = log.read_text()
    assert_interrupted_sweep(p.returncode, err, tmp_path / "paper_1x1", 800)
    end = time.monotonic() + 15  # its session: raylet, gcs, workers (with their SUMOs) gone
    while left := [ln for ln in subprocess.run(["ps", "-o", "pid=,comm=", "-s", str(p.pid)],
                   capture_output=True, text=True).stdout.splitlines() if ln.strip()]:  # fmt: skip
        assert time.monotonic() < end, left
        time.sleep(0.2)

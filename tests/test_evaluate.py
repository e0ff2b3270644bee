"""Evaluation sweeps on real SUMO: tidy results, reproducibility, resume, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from marl_ems.evaluate import evaluate
from marl_ems.results import read_rows

GRID = "1,16;16,46;-187.3,8.5"


def run(out, **kw):
    args = dict(controllers=["idle", "shockwave", "oracle"], grid=GRID, seeds=2, workers=2,
                out=out, progress=False)  # fmt: skip
    args.update(kw)
    return evaluate("paper_1x2", **args)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    return run(out, record=[0])


def test_rows_and_manifest(sweep):
    rows = read_rows(sweep)
    assert len(rows) == 3 * 3 * 2
    assert {r["controller"] for r in rows} == {"idle", "shockwave", "oracle"}
    sim = [r for r in rows if r["controller"] != "oracle"]
    assert all(r["ems_passed"] and r["collisions"] == 0 and r["teleports"] == 0 for r in sim)
    assert all(np.isfinite(r["T_ev"]) and np.isfinite(r["q_1"]) for r in sim)
    # paired comparisons: every controller met the same SUMO seed in a (setting, seed)
    seeds = {(r["setting"], r["seed"], r["sumo_seed"]) for r in sim}
    assert len(seeds) == 3 * 2
    m = json.loads((sweep.parent / "manifest.json").read_text())
    assert m["status"] == "complete" and m["rows_done"] == m["rows_total"] == 18
    assert m["config"]["reward"]["nu1"] == 1.0 and "git_commit" in m and "libsumo" in m["versions"]
    assert [tuple(p) for p in m["grid"]] == [(1.0, 16.0), (16.0, 46.0), (-187.3, 8.5)]


def test_trajectories_recorded(sweep):
    traj = sweep.parent / "trajectories"
    files = sorted(p.name for p in traj.iterdir())
    assert files == ["idle_set0_seed0.npz", "shockwave_set0_seed0.npz"]
    z = np.load(traj / "idle_set0_seed0.npz")
    ids = list(z["vehicle_ids"])
    assert "ems" in ids and "cav_0" in ids
    assert z["time"].shape[0] == 241 and z["x"].shape == z["lane"].shape == z["step"].shape


def test_same_results_with_one_worker_and_on_rerun(sweep, tmp_path):
    again = run(tmp_path / "one", workers=1, record="none")
    assert again.read_text() == sweep.read_text()


def test_resume_runs_only_missing_rows(tmp_path):
    path = run(tmp_path, seeds=1, controllers=["idle", "oracle"])
    first = path.read_text()
    path2 = run(tmp_path, seeds=2, controllers=["idle", "oracle"])
    m = json.loads((path2.parent / "manifest.json").read_text())
    assert m["rows_run"] == 6 and m["rows_done"] == 12
    # the rows of seed 0 are untouched
    old = {(r["controller"], r["setting"]): r for r in read_rows(path2) if r["seed"] == 0}
    assert len(old) == 6 and all(line in path2.read_text() for line in first.splitlines()[1:])


def test_changed_config_refuses_to_mix(tmp_path):
    run(tmp_path, seeds=1, controllers=["oracle"])
    with pytest.raises(ValueError, match="different configuration"):
        run(tmp_path, seeds=1, controllers=["oracle"], overrides={"nu1": 0.5})


def test_bad_input_fails_before_simulating(tmp_path):
    with pytest.raises(ValueError, match="unknown controller 'jordan'"):
        run(tmp_path, controllers=["idle", "jordan"])
    with pytest.raises(Exception, match="not at one of the right-lane queue slots"):
        run(tmp_path, grid="1,500")
    with pytest.raises(ValueError, match="no policy bundle"):
        run(tmp_path, controllers=["rl:/nonexistent/policy"])
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match="not writable"):
        run(blocker / "sub")
    assert not (tmp_path / "paper_1x2").exists()

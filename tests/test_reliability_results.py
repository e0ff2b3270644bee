"""Results folders survive cut files, concurrent writers, Ctrl-C and a killed parent (issue 13).
Real SUMO and real processes throughout."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, start_cli, wait_for
from proctable import alive, descendants
from sweeps import assert_interrupted_sweep

from marl_ems.errors import MarlEmsWarning
from marl_ems.evaluate import evaluate
from marl_ems.results import ResultsError, read_rows

ORACLE = dict(
    controllers=["oracle"], grid="1,16;16,46;-187.3,8.5", seeds=2, workers=1, progress=False
)  # fmt: skip  (analytic rows: no SUMO, fast)


def test_a_csv_cut_mid_line_drops_that_row_and_recomputes_it(tmp_path):
    path = evaluate("paper_1x2", out=tmp_path, **ORACLE)
    whole = path.read_text()
    path.write_text(whole[: len(whole) - 25])  # a crash during the write of the last row
    with pytest.warns(MarlEmsWarning, match=r"episodes\.csv: line 7 is incomplete"):
        assert len(read_rows(path)) == 5
    with pytest.warns(MarlEmsWarning, match="incomplete"):
        evaluate("paper_1x2", out=tmp_path, **ORACLE)
    m = json.loads((path.parent / "manifest.json").read_text())
    assert m["rows_run"] == 1 and m["status"] == "complete"
    assert path.read_text() == whole


def test_a_corrupt_row_elsewhere_or_manifest_is_an_error_naming_the_file(tmp_path):
    path = evaluate("paper_1x2", out=tmp_path, **ORACLE)
    lines = path.read_text().splitlines(keepends=True)
    good = "".join(lines)
    path.write_text("".join(lines[:2] + [lines[2].replace(",", ",,", 1)] + lines[3:]))
    with pytest.raises(ResultsError, match=rf"{path}, line 3: \d+ fields where the header"):
        evaluate("paper_1x2", out=tmp_path, **ORACLE)
    path.write_text("".join(lines[:3] + [lines[3].replace("oracle,", "oracle,x", 1)] + lines[4:]))
    with pytest.raises(ResultsError, match=rf"{path}, line 4: column setting holds 'x\d'"):
        read_rows(path)
    path.write_text(good)
    manifest = path.parent / "manifest.json"
    manifest.write_text(manifest.read_text()[:40])
    with pytest.raises(ResultsError, match=rf"{manifest} is corrupt"):
        evaluate("paper_1x2", out=tmp_path, **ORACLE)


def test_result_files_get_the_umasks_modes(tmp_path):
    old = os.umask(0o022)
    try:
        path = evaluate("paper_1x2", controllers=["idle", "oracle"], grid="1,16", seeds=1,
                        workers=1, out=tmp_path, record=[0], progress=False)  # fmt: skip
    finally:
        os.umask(old)
    traj = path.parent / "trajectories" / "idle_set0_seed0.npz"
    for p in (path, path.parent / "manifest.json", traj):
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, p  # mkstemp's 0600 before


def test_two_concurrent_evaluates_keep_every_row(tmp_path):
    """Two terminals, two controllers, one --out: the second waits, then adds its rows."""
    folder = tmp_path / "paper_1x2"
    folder.mkdir()
    args = ("evaluate", "--grid", "1,16;16,46", "--seeds", "1", "--workers", "1",
            "--out", str(tmp_path))  # fmt: skip
    # Hold the folder's lock first, so both runs are sure to find it taken.
    with open(folder / ".lock", "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        logs = [tmp_path / "a.err", tmp_path / "b.err"]
        procs = [start_cli(*args, "--controllers", c, log=log)
                 for c, log in zip(("idle", "shockwave"), logs, strict=True)]  # fmt: skip
        wait_for(lambda: all("waiting" in log.read_text() for log in logs), 120, "both to wait")
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [log.read_text() for log in logs]
    rows = read_rows(folder / "episodes.csv")
    assert sorted((r["controller"], r["setting"]) for r in rows) == [
        ("idle", 0), ("idle", 1), ("shockwave", 0), ("shockwave", 1)]  # fmt: skip
    m = json.loads((folder / "manifest.json").read_text())
    assert m["status"] == "complete" and m["rows_done"] == m["rows_total"] == 4
    assert sorted(m["controllers"]) == ["idle", "shockwave"]
    assert any("shockwave" in o and "idle" in o for o in outs)  # the later one shows both


def _sweep_args(out: Path) -> tuple[str, ...]:
    # long enough to interrupt on an idle machine too (20 settings x 40 seeds: about 30 s)
    return ("evaluate", "--controllers", "idle", "--seeds", "40", "--workers", "2",
            "--out", str(out))  # fmt: skip


def test_ctrl_c_keeps_the_rows_and_says_so(tmp_path):
    log = tmp_path / "err"
    p = start_cli(*_sweep_args(tmp_path), log=log)
    csv_path = tmp_path / "paper_1x2" / "episodes.csv"
    wait_for(lambda: csv_path.exists() and len(descendants(p.pid)) >= 3, 120, "the workers")
    time.sleep(2)  # some episodes done (the first rows land within a second or two)
    left = descendants(p.pid)  # two workers and multiprocessing's resource tracker
    os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C sends: the whole group
    p.communicate(timeout=60)
    err = log.read_text()
    assert_interrupted_sweep(p.returncode, err, tmp_path / "paper_1x2", 800)
    wait_for(lambda: not any(alive(c) for c in left), 10, f"processes {left} to end")


def test_a_killed_evaluate_leaves_no_worker_or_sumo(tmp_path):
    p = start_cli(*_sweep_args(tmp_path), log=tmp_path / "err")
    wait_for(lambda: len(descendants(p.pid)) >= 3, 120, "the workers")
    time.sleep(2)  # the workers are stepping SUMO
    left = descendants(p.pid)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    wait_for(lambda: not any(alive(c) for c in left), 10, f"processes {left} to end")


def test_a_second_grid_into_a_folder_must_number_its_settings_as_the_folder_does(tmp_path):
    """Rows and SUMO seeds are keyed by a setting's index: another grid into the same folder
    is refused where it would renumber settings (issue 22, point 5); an extension adds rows."""
    kw = dict(controllers=["idle", "oracle"], seeds=1, workers=1, progress=False, out=tmp_path)
    path = evaluate("paper_1x1", grid="1,16;16,46", **kw)
    before = path.read_text()
    for grid, why in (
        ("16,46", r"16,46 is setting 1 there, 0 here"),
        ("16,46;1,16", r"16,46 is setting 1 there, 0 here"),
        ("40,60", r"setting 0 is 1,16 there, 40,60 here"),
    ):
        with pytest.raises(ResultsError, match=rf"holds rows of the grid '1,16;16,46'; --grid "
                           rf"'{grid}' numbers its settings otherwise \({why}\)"):  # fmt: skip
            evaluate("paper_1x1", grid=grid, **kw)
        assert path.read_text() == before  # nothing run, nothing written
    # a grid that starts with the folder's adds its settings; the shared rows are not rerun
    evaluate("paper_1x1", grid="1,16;16,46;40,60", **kw)
    m = json.loads((path.parent / "manifest.json").read_text())
    assert m["rows_run"] == 2 and m["grid"] == [[1.0, 16.0], [16.0, 46.0], [40.0, 60.0]]
    rows = read_rows(path)
    old = {(r["controller"], r["setting"]): r["sumo_seed"] for r in read_rows_text(before)}
    assert {
        (r["controller"], r["setting"]): r["sumo_seed"] for r in rows if r["setting"] < 2
    } == old
    # a start of it: nothing to run, and the manifest still lists every setting of the folder
    evaluate("paper_1x1", grid="1,16", **kw)
    m = json.loads((path.parent / "manifest.json").read_text())
    assert m["rows_run"] == 0 and len(m["grid"]) == 3 and m["rows_done"] == 6
    # on the command line: one line naming both grids, exit 2
    r = subprocess.run([sys.executable, "-m", "marl_ems.cli", "evaluate", "--scenario",
                        "paper_1x1", "--controllers", "oracle", "--grid", "40,60", "--seeds", "1",
                        "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "grid '1,16;16,46;40,60'; --grid '40,60' numbers its settings otherwise" in r.stderr


def read_rows_text(text: str) -> list[dict]:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "episodes.csv"
        p.write_text(text)
        return read_rows(p)

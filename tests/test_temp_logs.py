"""SUMO's error log lives in the system temp folder only while SUMO opens it: nothing is left
there by a sweep (whose pool workers are killed), a failed start or an unclosed simulation,
and SUMO's messages still reach the errors."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import pytest
from conftest import ROOT

from marl_ems.config import load_scenario
from marl_ems.network import build_scenario
from marl_ems.sim import SimulationError, SumoSimulation
from marl_ems.start_state import plan_start

_SCRIPT = Path(sys.executable).with_name("marl-ems")
MARL_EMS = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "marl_ems.cli"]


def _left(tmp: Path) -> list[str]:
    return sorted(p.name for p in tmp.glob("marl_ems_sumo_*"))


@pytest.fixture
def temp_folder(tmp_path, monkeypatch) -> Path:
    """This process's temp folder, a fresh one (others' runs share the system's)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    return tmp


def test_an_evaluate_run_leaves_no_sumo_logs_in_the_temp_folder(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp)}
    r = subprocess.run([*MARL_EMS, "evaluate", "--scenario", "paper_1x1", "--controllers",
                        "idle,shockwave", "--grid", "40,60;1,16", "--seeds", "1", "--workers",
                        "2", "--out", str(tmp_path / "res")], capture_output=True, text=True,
                       env=env, cwd=ROOT, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "res" / "paper_1x1" / "episodes.csv").exists()
    assert _left(tmp) == []


def test_a_running_simulation_has_no_log_by_name_and_still_reads_sumos_messages(temp_folder):
    cfg = load_scenario("paper_1x1")
    sim = SumoSimulation(cfg, build_scenario(cfg))
    try:
        sim.reset(0, plan_start(cfg, 1.0, 16.0))
        assert _left(temp_folder) == []
        proc_fd = Path("/proc/self/fd")
        if not proc_fd.is_dir():
            pytest.skip("needs /proc to find SUMO's own descriptor of its log")
        sumo_fds = []  # libsumo's handle of the (unlinked) log: write as SUMO would
        for fd in proc_fd.iterdir():
            try:
                link = os.readlink(fd)
            except OSError:
                continue
            if link.startswith(str(sim._log)) and int(fd.name) not in sim._errlog._fds:
                sumo_fds.append(int(fd.name))
        assert sumo_fds, "SUMO holds no descriptor of its error log"
        os.write(sumo_fds[0], b"Error: the words SUMO wrote\n")
        assert sim._explain("SUMO failed at t = 1.0 s", RuntimeError("x")) == (
            "SUMO failed at t = 1.0 s: Error: the words SUMO wrote"
        )
        sim.reset(0, plan_start(cfg, 1.0, 16.0))  # a new episode: its own messages only
        assert sim._explain("SUMO failed", RuntimeError("x")) == "SUMO failed: x"
    finally:
        sim.close()
    assert _left(temp_folder) == []


def test_a_failed_start_keeps_sumos_message_and_leaves_no_log(temp_folder, tmp_path):
    cfg = load_scenario("paper_1x1")
    missing = replace(build_scenario(cfg), net=tmp_path / "missing.net.xml")
    sim = SumoSimulation(cfg, missing)
    with pytest.raises(SimulationError, match="missing.net.xml.*not accessible"):
        sim.reset(0, plan_start(cfg, 1.0, 16.0))
    assert _left(temp_folder) == []  # before close
    sim.close()


@pytest.mark.parametrize("backend", ["libsumo", "traci"])
def test_an_unclosed_simulation_leaves_nothing_when_collected(temp_folder, backend):
    cfg = load_scenario("paper_1x1", {"sim.fast_reset": True})  # its state file as well
    sim = SumoSimulation(cfg, build_scenario(cfg), backend=backend)
    sim.reset(0, plan_start(cfg, 1.0, 16.0))
    sim.reset(0, plan_start(cfg, 1.0, 16.0))  # a fast reset, from the state file
    assert [p.endswith(".state.xml") for p in _left(temp_folder)] == [True]
    del sim
    gc.collect()
    assert _left(temp_folder) == []


def test_a_killed_process_leaves_no_log_of_its_open_simulation(tmp_path):
    """A sweep's pool workers are terminated (SIGTERM) with their simulation open, and no
    cleanup code runs in a killed process: the log must have no name by then."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    code = (
        "import sys, time\n"
        "from marl_ems.config import load_scenario\n"
        "from marl_ems.network import build_scenario\n"
        "from marl_ems.sim import SumoSimulation\n"
        "from marl_ems.start_state import plan_start\n"
        "cfg = load_scenario('paper_1x1')\n"
        "sim = SumoSimulation(cfg, build_scenario(cfg))\n"
        "sim.reset(0, plan_start(cfg, 1.0, 16.0))\n"
        "print('running', flush=True)\n"
        "time.sleep(300)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                         env={**os.environ, "TMPDIR": str(tmp)}, cwd=ROOT)  # fmt: skip
    try:
        assert p.stdout.readline() == "running\n"
    finally:
        p.kill()
        p.wait(timeout=60)
    assert _left(tmp) == []

"""Hangs and a killed trainer leave no process behind (issue 13). Real worker processes on
real SUMO; the process table (/proc) is the judge.

A hang is made for real and without a hook in the code: SIGSTOP stops a worker, which then
sends nothing, exactly as a worker stuck in SUMO would look to the trainer."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT
from proctable import alive, children, in_session

from marl_ems.config import load_scenario
from marl_ems.policy import load_bundle
from marl_ems.trainers.rollout_workers import RolloutWorkers, WorkerError

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


@pytest.fixture(scope="module")
def params():
    return load_bundle(ROOT / "train" / "policies" / "paper_1x1")[0]


def traci_workers(n: int, timeout_s: float) -> RolloutWorkers:
    # traci: every worker has a SUMO process of its own, which must go with it
    cfg = load_scenario("paper_1x1", {"sim.horizon": 200, "sim.end_on_clear": False})
    return RolloutWorkers({"scenario": cfg, "backend": "traci"}, n, seed=0,
                          rollout_timeout_s=timeout_s)  # fmt: skip


def test_a_hung_worker_is_reported_and_every_worker_and_its_sumo_are_killed(params):
    workers = traci_workers(2, timeout_s=3)
    try:
        pids = [p.pid for p in workers._procs]
        sumos = [c for pid in pids for c in children(pid)
                 if b"sumo" in Path(f"/proc/{c}/cmdline").read_bytes()]  # fmt: skip
        assert len(sumos) == 2, sumos
        os.kill(pids[1], signal.SIGSTOP)  # worker 1 hangs; worker 0 answers at once
        workers.start(params, 64)
        t = time.monotonic()
        with pytest.raises(WorkerError) as e:
            workers.finish()
        waited = time.monotonic() - t
    finally:
        workers.close()
    assert str(e.value) == (
        f"rollout worker 1 (pid {pids[1]}) sent nothing for 3 s during a rollout "
        "(rollout_timeout_s = 3): it hangs; all 2 workers were killed"
    )
    assert 2.5 < waited < 10, waited  # the timeout, not the test's patience, ended the wait
    assert [p.exitcode for p in workers._procs] == [-signal.SIGKILL] * 2
    deadline = time.monotonic() + 5  # SUMO reparented to init is reaped by it
    while any(alive(p) for p in pids + sumos) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in pids + sumos if alive(p)]
    with pytest.raises(WorkerError, match="closed"):
        workers.start(params, 64)


def test_close_does_not_wait_for_ever_for_a_hung_worker(params):
    workers = traci_workers(1, timeout_s=2)
    pid = workers._procs[0].pid
    os.kill(pid, signal.SIGSTOP)
    workers.start(params, 64)  # in flight: close() would take the rollout first
    t = time.monotonic()
    workers.close()
    assert time.monotonic() - t < 8
    assert not alive(pid)


@pytest.mark.parametrize("bad", [0, -1.0, math.nan, math.inf, "5"])
def test_a_bad_timeout_is_refused_before_any_worker_starts(bad):
    with pytest.raises(ValueError, match="rollout_timeout_s must be a number of seconds > 0"):
        RolloutWorkers({}, 1, seed=0, rollout_timeout_s=bad)


def test_a_sigkilled_trainer_leaves_no_worker_or_sumo_even_with_a_hung_worker(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "marl_ems.cli", "train", "--scenario", "paper_1x1",
           "--total-steps", "400000", "--workers", "2", "--out", str(run),
           "--set", "eval_every=0", "--set", "checkpoint_every=2048", "--set", "ppo.n_steps=512"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)  # fmt: skip
    try:
        progress = run / "progress.csv"
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            if progress.exists() and len(progress.read_text().splitlines()) >= 2:
                break  # header and the first rollout's row
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read().decode()
        assert len(progress.read_text().splitlines()) >= 2
        # the rollout workers (multiprocessing's resource tracker is a child too)
        workers = [c for c in children(proc.pid) if alive(c)
                   and b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]  # fmt: skip
        assert len(workers) == 2, in_session(proc.pid)
        # One worker hangs as well (stopped): it will never read the closed pipe. (The kernel
        # ends it: its process group is orphaned with a stopped member, and parent death.)
        os.kill(workers[0], signal.SIGSTOP)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 15
        while in_session(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert in_session(proc.pid) == []
    finally:
        for line in in_session(proc.pid):  # whatever a failure left behind
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(int(line.split()[0]), signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stderr.close()


PARENT = r"""
import sys
from marl_ems.config import load_scenario
from marl_ems.policy import load_bundle
from marl_ems.trainers.rollout_workers import RolloutWorkers

params = load_bundle(sys.argv[1])[0]
cfg = load_scenario("paper_1x1", {"sim.horizon": 200, "sim.end_on_clear": False})
workers = RolloutWorkers({"scenario": cfg}, 2, seed=0)
workers.start(params, 200_000)  # a minute or more of stepping
print(*[p.pid for p in workers._procs], flush=True)
sys.stdin.read()  # until killed
"""


def test_workers_of_a_parent_killed_mid_rollout_stop_at_once_not_at_the_rollouts_end():
    # Without the parent-death signal the workers step on to the rollout's end (they notice
    # the dead parent only when they send it): a minute of CPU for nobody, or for ever if hung.
    proc = subprocess.Popen(
        [sys.executable, "-c", PARENT, str(ROOT / "train" / "policies" / "paper_1x1")],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    pids: list[int] = []
    try:
        pids = [int(x) for x in proc.stdout.readline().split()]
        assert len(pids) == 2 and all(alive(p) for p in pids)
        time.sleep(1.0)  # the rollout is well under way
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5
        while any(alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [p for p in pids if alive(p)]
    finally:
        for p in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
        proc.kill()
        proc.wait(timeout=10)

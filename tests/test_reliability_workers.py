"""A rollout worker killed outright (no output of its own) is reported by index, pid and
signal (issue 13). Real worker processes on real SUMO."""

from __future__ import annotations

import os
import signal
import time

import pytest
from conftest import ROOT

from marl_ems.config import load_scenario
from marl_ems.policy import load_bundle
from marl_ems.trainers.rollout_workers import RolloutWorkers, WorkerError


@pytest.fixture
def params():
    return load_bundle(ROOT / "train" / "policies" / "paper_1x1")[0]


def make_workers(n: int) -> RolloutWorkers:
    cfg = load_scenario("paper_1x1", {"sim.horizon": 200, "sim.end_on_clear": False})
    return RolloutWorkers({"scenario": cfg}, n, seed=0)


def test_a_worker_killed_between_rollouts(params):
    workers = make_workers(1)
    try:
        pid = workers._procs[0].pid
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(
            WorkerError, match=rf"^rollout worker 0 \(pid {pid}\) was killed by SIGKILL"
        ):
            workers.start(params, 16)  # the pipe may still take the message: then finish()
            workers.finish()
    finally:
        workers.close()


def test_a_worker_killed_during_a_rollout(params):
    workers = make_workers(2)
    try:
        pid = workers._procs[1].pid
        workers.start(params, 20_000)  # several seconds of stepping
        time.sleep(0.5)
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(WorkerError) as e:
            workers.finish()
        assert (
            str(e.value) == f"rollout worker 1 (pid {pid}) was killed by SIGKILL (out of memory?)"
        )
        assert "see its output above" not in str(e.value)
    finally:
        workers.close()
    assert not any(p.is_alive() for p in workers._procs)

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def sigint_default() -> None:
    """Popen's preexec_fn for a child the test Ctrl-Cs: Ctrl-C restored. A shell ignores
    SIGINT in what it starts in the background (`pytest &`), the ignore is inherited, and
    Python then installs no KeyboardInterrupt handler: the child would never see the Ctrl-C."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_python(code: str, timeout: float = 300) -> str:
    """Run code in a fresh interpreter (libsumo allows one simulation per process)."""
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )
    if proc.returncode != 0:
        raise AssertionError(f"subprocess failed:\n{proc.stdout}\n{proc.stderr}")
    return proc.stdout


@pytest.fixture
def make_env():
    """Build ems_corridor_v0 envs that are closed after the test, pass or fail."""
    from marl_ems.ems_corridor_v0 import EmsCorridorEnv

    envs = []

    def _make(*args, **kwargs):
        env = EmsCorridorEnv(*args, **kwargs)
        envs.append(env)
        return env

    yield _make
    for env in envs:
        env.close()


def start_cli(*args: str, log: Path) -> subprocess.Popen:
    """marl-ems in its own session (a terminal's process group, or a job a scheduler
    starts), Ctrl-C restored, stderr to ``log``."""
    return subprocess.Popen(
        [sys.executable, "-m", "marl_ems.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
        stderr=open(log, "w"), text=True, start_new_session=True,  # noqa: SIM115
        preexec_fn=sigint_default,
    )  # fmt: skip


def wait_for(cond, timeout: float, what: str) -> None:
    import time

    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)

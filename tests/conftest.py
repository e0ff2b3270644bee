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

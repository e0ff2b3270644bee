"""The CLI's version and help as a user meets them: the real ``marl-ems`` program."""

from __future__ import annotations

import subprocess
import sys
from importlib import metadata
from pathlib import Path

import marl_ems

# The installed console script (what a user types), else the module.
_SCRIPT = Path(sys.executable).with_name("marl-ems")
MARL_EMS = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "marl_ems.cli"]


def _marl_ems(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*MARL_EMS, *args], capture_output=True, text=True, timeout=120)


def test_version_is_the_installed_package_version():
    assert marl_ems.__version__ == metadata.version("marl-ems")
    r = _marl_ems("--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"marl-ems {marl_ems.__version__} (SUMO "), r.stdout

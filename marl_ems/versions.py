"""Versions and provenance recorded beside every result."""

from __future__ import annotations

import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

# The SUMO wheels are pinned in pyproject.toml; results move between SUMO versions.
SUMO_VERSION = "1.28.0"

_PACKAGES = (
    "marl-ems", "eclipse-sumo", "libsumo", "sumolib", "pettingzoo", "supersuit",
    "stable-baselines3", "torch", "gymnasium", "numpy", "ray",
)  # fmt: skip


def package_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_commit() -> str:
    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root, capture_output=True, text=True, timeout=5,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (sha + ("-dirty" if dirty else "")) if sha else "unknown"


def provenance() -> dict[str, object]:
    return {"versions": package_versions(), "git_commit": git_commit()}


def command_line() -> str:
    """The command that is running, as a user would type it (``marl-ems ...``)."""
    import os
    import shlex

    prog = os.path.basename(sys.argv[0]) if sys.argv else "python"
    if prog in ("cli.py", "__main__.py"):
        prog = "marl-ems"
    return " ".join([prog, *map(shlex.quote, sys.argv[1:])])

"""Versions and provenance recorded beside every result."""

from __future__ import annotations

import contextlib
import os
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
    """The commit (``-dirty`` with uncommitted changes) of the checkout the package runs from;
    "installed" for an installed package (a wheel in a venv that lies inside some other git
    tree must not record that tree's commit)."""
    here = Path(__file__).resolve().parent
    root = checkout_root(here)
    if root is None or root != here.parent:
        return "installed"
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


def checkout_root(path: str | os.PathLike) -> Path | None:
    """The marl-ems source tree (a checkout, or a copy of one) that holds ``path``: the
    nearest folder above it with pyproject.toml and marl_ems/; None outside any."""
    p = Path(path).resolve()
    for root in p.parents:
        if (root / "pyproject.toml").is_file() and (root / "marl_ems").is_dir():
            return root
    return None


def portable_path(path: str | os.PathLike) -> str:
    """``path`` as it holds on another machine: relative to the source tree it lies in
    (train/configs/x.yaml, runs/NAME), else its absolute form."""
    p = Path(path).resolve()
    root = checkout_root(p)
    return p.relative_to(root).as_posix() if root is not None else str(p)


def provenance() -> dict[str, object]:
    return {"versions": package_versions(), "git_commit": git_commit()}


_RECORDED: list[str] = []  # the command to record instead of this process's (recorded_command)


@contextlib.contextmanager
def recorded_command(command: str):
    """``command_line()`` is ``command`` in the block: a run made by another program (a Ray
    Tune trial, whose process is Ray's ``default_worker.py``) records the ``marl-ems``
    command that reruns it, not that program's command line."""
    _RECORDED.append(command)
    try:
        yield
    finally:
        _RECORDED.pop()


def command_line() -> str:
    """The command that is running, as a user would type it (``marl-ems ...``), or the one
    ``recorded_command`` names."""
    import os
    import shlex

    if _RECORDED:
        return _RECORDED[-1]

    prog = os.path.basename(sys.argv[0]) if sys.argv else "python"
    if prog == "__main__.py":  # python -m marl_ems.cli
        prog = "marl-ems"
    return " ".join([prog, *map(shlex.quote, sys.argv[1:])])

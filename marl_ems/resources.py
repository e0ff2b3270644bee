"""Where the project's shipped files are: the scenarios, the training and search configs, and
the shipped policies, audits and searches.

In a checkout (or an editable install of one) they are the repository's own folders
(``scenarios/``, ``train/``). In an installed wheel they are the copies that the build puts
inside the package (``marl_ems/_data/``, setup.py's build step), found through
``importlib.resources``. Everything that reads a shipped file asks this module, so ``pip install
marl-ems`` runs every verb from any folder.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

CHECKOUT = Path(__file__).resolve().parent.parent
# The folders a wheel carries, relative to the data root (setup.py copies exactly these).
SHIPPED = ("scenarios", "train/configs", "train/policies", "train/audit", "train/search",
           "train/tune")  # fmt: skip


def in_checkout() -> bool:
    """Whether the package runs from a source checkout (its pyproject and folders beside it)."""
    return all((CHECKOUT / p).exists() for p in ("pyproject.toml", "scenarios", "train"))


def data_root() -> Path:
    """The folder that holds ``scenarios/`` and ``train/``: the checkout's root, or the wheel's
    packaged copy."""
    if in_checkout():
        return CHECKOUT
    return Path(os.fspath(resources.files("marl_ems") / "_data"))


def scenarios_dir() -> Path:
    """The scenario YAML files (``MARL_EMS_SCENARIOS`` overrides, e.g. for one's own set)."""
    env = os.environ.get("MARL_EMS_SCENARIOS")
    return Path(env) if env else data_root() / "scenarios"


def train_dir() -> Path:
    return data_root() / "train"


def policies_dir() -> Path:
    return train_dir() / "policies"


def resolve_policy(spec: str | os.PathLike) -> Path:
    """A policy bundle's folder from what a user wrote after ``rl:``: the path itself when it
    exists (from the working folder); else, for a relative path, the same path under the data
    root (``train/policies/paper_1x2`` outside the checkout) or a shipped policy's name
    (``paper_1x2``). A path found nowhere comes back as written, so the caller's message names
    what the user typed."""
    p = Path(spec).expanduser()
    if p.exists() or p.is_absolute():
        return p
    for cand in (data_root() / p, policies_dir() / p):
        if cand.exists():
            return cand
    return p


def shown_path(path: str | os.PathLike) -> str:
    """A path as reports and cards print it: relative to the data root (the checkout) when
    inside it, else as given."""
    try:
        return str(Path(path).resolve().relative_to(data_root()))
    except ValueError:
        return str(path)

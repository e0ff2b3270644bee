"""Agent kinds of ``ems_corridor_v0``: the CAVs (``cav_*``) and the signal agents (``tls_*``)."""

from __future__ import annotations

from pathlib import Path


def kind_folder(folder: Path, kind: str) -> Path:
    """Where a kind's bundle goes: ``folder`` for the CAVs', ``folder_<kind>`` for another's
    (both backends)."""
    return folder if kind == "cav" else folder.with_name(f"{folder.name}_{kind}")

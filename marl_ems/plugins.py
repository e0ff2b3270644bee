"""One loader for what a user names as ``py:MODULE:NAME`` or ``py:FILE.py:NAME``: controllers,
agent kinds, CAV observations and rewards. A file is loaded by its path, so that every worker
process finds it wherever it runs."""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path
from typing import Any


def load_object(spec: str, what: str) -> Any:
    """The object ``spec`` names (None if its module has no such name); ValueError naming
    ``what`` (e.g. "controller") and ``spec`` when it cannot be loaded."""
    where, sep, name = spec.removeprefix("py:").rpartition(":")
    if not spec.startswith("py:") or not sep or not where or not name:
        raise ValueError(f"{what} '{spec}': write py:MODULE:CLASS or py:FILE.py:CLASS")
    try:
        if where.endswith(".py"):
            path = Path(where).resolve()
            if not path.is_file():
                raise ValueError(f"{what} '{spec}': no file {where}")
            mod_spec = importlib.util.spec_from_file_location(f"_marl_ems_user_{path.stem}", path)
            assert mod_spec is not None and mod_spec.loader is not None
            module = importlib.util.module_from_spec(mod_spec)
            mod_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001 - the user's module: any error of it is theirs
        raise ValueError(f"{what} '{spec}': importing {where} failed: "
                         f"{type(e).__name__}: {e}") from None  # fmt: skip
    return getattr(module, name, None)  # None: the module has no such name (callers say so)

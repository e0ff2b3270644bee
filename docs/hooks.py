"""MkDocs hooks (mkdocs.yml ``hooks:``): the reference pages hold placeholders such as
``<!-- marl-ems-reference: cli -->`` that are replaced at build time by text generated from the
code (marl_ems.reference), so the CLI, key and column tables cannot drift from it."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

# The repository's package, also when mkdocs runs from a checkout that is not installed.
ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from marl_ems.reference import fill_placeholders  # noqa: E402


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    return fill_placeholders(markdown)

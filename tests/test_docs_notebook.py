"""The notebooks' pages on the docs site: docs/hooks.py turns each docs/notebooks/*.ipynb into a
Markdown page at build time (no notebook plugin); the page holds every cell of the notebook."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "docs" / "notebooks").glob("*.ipynb"))


def load_hooks():
    spec = importlib.util.spec_from_file_location("marl_ems_docs_hooks", ROOT / "docs" / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


hooks = load_hooks()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_the_page_holds_every_cell_of_the_notebook(path: Path):
    nb = json.loads(path.read_text(encoding="utf-8"))
    md = hooks.notebook_markdown(nb, path.name)
    code = [hooks.cell_source(c) for c in nb["cells"] if c["cell_type"] == "code"]
    assert code
    for src in code:
        assert f"```python\n{src.rstrip()}\n```" in md, src[:80]
    for c in nb["cells"]:
        if c["cell_type"] == "markdown":
            for line in hooks.cell_source(c).splitlines():
                assert line in md, line
    assert md.startswith("# ") and f"]({path.name})" in md  # a title and the download link
    # the cells in the notebook's order
    pos = [md.index(src.rstrip()) for src in code]
    assert pos == sorted(pos)


def test_notebook_markdown_of_a_small_notebook():
    nb = {
        "nbformat": 4,
        "cells": [
            {"cell_type": "markdown", "source": ["## Part one\n", "Some *text*."]},
            {"cell_type": "code", "source": "s = '''\n```\n'''\nprint(s)", "outputs": []},
            {"cell_type": "code", "source": ["  \n"]},
            {"cell_type": "raw", "source": "raw text"},
        ],
    }
    md = hooks.notebook_markdown(nb, "small.ipynb")
    assert md.startswith("# small\n\n!!! note")  # no title cell: the notebook's name
    assert "[`small.ipynb`](small.ipynb)" in md
    assert "## Part one\nSome *text*." in md
    assert "````python\ns = '''\n```\n'''\nprint(s)\n````" in md  # a fence longer than ```
    assert "```text\nraw text\n```" in md
    assert md.count("```python") == 1  # the blank cell is left out
    titled = hooks.notebook_markdown(
        {"nbformat": 4, "cells": [{"cell_type": "markdown", "source": "# Title\n\nIntro."}]},
        "t.ipynb",
    )
    assert titled.startswith("# Title\n\n!!! note") and titled.endswith("\n\nIntro.\n")
    with pytest.raises(ValueError, match="nbformat 4"):
        hooks.notebook_markdown({"nbformat": 3, "cells": []}, "old.ipynb")

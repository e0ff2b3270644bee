"""The notebooks in docs/notebooks/ run as written: their code cells, in order, in one fresh
interpreter (as a kernel would run them), in a temporary working folder, on real SUMO."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "docs" / "notebooks").glob("*.ipynb"))


def code_cells(path: Path) -> list[str]:
    nb = json.loads(path.read_text(encoding="utf-8"))
    assert nb.get("nbformat") == 4, f"{path.name}: not an nbformat 4 notebook"
    return ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code"]


def test_there_is_a_notebook():
    assert NOTEBOOKS, "docs/notebooks/ holds no notebook"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path: Path, tmp_path: Path):
    cells = code_cells(path)
    assert cells, f"{path.name} has no code cell"
    nb = json.loads(path.read_text(encoding="utf-8"))
    outputs = [c for c in nb["cells"] if c["cell_type"] == "code" and c.get("outputs")]
    assert not outputs, f"{path.name}: outputs are committed (clear them)"
    code = "\n\n".join(cells)
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, f"{path.name}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert (tmp_path / "figures" / "heatmap_shockwave_vs_idle.png").exists()

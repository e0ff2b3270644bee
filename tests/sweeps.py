"""What the tests check of a sweep interrupted by Ctrl-C, for either backend."""

from __future__ import annotations

import json
from pathlib import Path

from marl_ems.results import read_rows


def assert_interrupted_sweep(returncode: int, err: str, out_dir: Path, max_rows: int) -> int:
    """Exit 130, one 'marl-ems: interrupted: N rows ...' line and no traceback, and the
    folder's manifest 'incomplete' with exactly the N rows kept (0 < N < max_rows); N."""
    assert returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    line = [ln for ln in err.splitlines() if ln.startswith("marl-ems: interrupted: ")]
    assert line and "run the same command again to resume" in line[0], err
    kept = int(line[0].split("interrupted: ")[1].split()[0])
    m = json.loads((out_dir / "manifest.json").read_text())
    assert m["status"] == "incomplete"
    assert m["rows_done"] == kept == len(read_rows(out_dir / "episodes.csv"))
    assert 0 < kept < max_rows
    return kept

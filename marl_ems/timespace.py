"""``marl-ems timespace``: the time-space diagram of one chosen setting. Records the episodes
with the sweep evaluator (``evaluate``, resumable results under ``OUT/results/X_A_D``), then
``marl_ems.analysis.report.timespace_figure`` draws the figure from those files."""

from __future__ import annotations

import os
from pathlib import Path

from marl_ems.analysis.report import timespace_figure
from marl_ems.config import load_scenario
from marl_ems.evaluate import evaluate

FIGURE_SUFFIXES = (".png", ".svg", ".pdf", ".jpg", ".jpeg", ".eps")


def timespace(scenario: str, x_a: float, d: float, controllers: list[str], out: str | os.PathLike,
              workers: int = 2) -> list[Path]:  # fmt: skip
    """Time-space diagram of one setting (seed 0), one panel per controller: records the
    episodes with the sweep evaluator (files under ``out``), then draws from those files.
    ``out`` is a folder: a name like ``x.png`` (or an existing file) is refused before anything
    runs, rather than made a folder of that name."""
    out = Path(out)
    a_file = out.exists() and not out.is_dir()
    if a_file or (not out.exists() and out.suffix.lower() in FIGURE_SUFFIXES):
        raise ValueError(
            f"--out {out}: timespace writes a folder (the figure as NAME.png and NAME.svg, the "
            f"recorded episodes under OUT/results/X_A_D), not one file; give a folder, e.g. --out "
            f"{out.with_suffix('') if out.suffix else 'report/timespace'}"
        )
    if not [c for c in controllers if c != "oracle"]:  # the oracle is analytic: no trajectory
        raise ValueError("timespace draws simulated controllers' trajectories; the oracle has "
                         "none: name at least one other, e.g. --controllers shockwave,oracle")  # fmt: skip
    cfg = load_scenario(scenario)
    # a results folder per setting: rows are keyed by the setting's index (0 in each)
    csv_path = evaluate(scenario, controllers, grid=[(x_a, d)], seeds=1, workers=workers,
                        out=out / "results" / f"{x_a:g}_{d:g}", record=[0])  # fmt: skip
    return timespace_figure(scenario, cfg, csv_path, x_a, d, controllers, out)


__all__ = ["timespace"]

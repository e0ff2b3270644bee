"""The signal-CAV study's sweeps (issue 15): every CAV controller x signal controller pair on
paper_1x2_signals, one resumable results folder per grid (through ``evaluate``), and the notes
on learned policies whose training selected on the study's settings.

``marl_ems.analysis.signals`` reads what these sweeps leave (its table, figure, answers and
the report's section); ``marl-ems reproduce`` (marl_ems.reproduce) runs ``run_signal_study``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from marl_ems.analysis.signals import CAVS, LATE_GRID, SCENARIO, SIGNALS, label, shipped_bundles
from marl_ems.config import load_scenario
from marl_ems.episodes import parse_grid
from marl_ems.evaluate import evaluate
from marl_ems.resources import resolve_policy


def study_grids(quick: bool) -> dict[str, list[tuple[float, float]]]:
    """The settings of each part: the held-out grid (quick: its first and last), the late
    arrivals (quick: the first) and the test set, which no selection saw (quick: its first
    and last)."""
    ev = load_scenario(SCENARIO).evaluation
    held = [tuple(map(float, p)) for p in ev.held_out]
    test = [tuple(map(float, p)) for p in ev.test]
    late = list(LATE_GRID)
    return {"held_out": [held[0], held[-1]] if quick else held,
            "late": late[:1] if quick else late,
            "test": [test[0], test[-1]] if quick else test}  # fmt: skip


def run_signal_study(results: str | os.PathLike, quick: bool = False, workers: int = 2,
                     backend: str = "local", address: str | None = None,
                     cavs: list[str] | None = None, signals: list[str] | None = None,
                     grids: dict[str, list[tuple[float, float]]] | None = None,
                     seeds: int | None = None,
                     policies: Path | None = None) -> dict[str, Any]:  # fmt: skip
    """Every (CAV controller, signal controller) pair on each grid of ``study_grids`` (or
    ``grids``): one resumable results folder per grid, ``results/{quick,full}/signals/GRID``.
    Defaults: idle, shockwave and the shipped CAV bundles; fixed, preempt, max_pressure and the
    shipped signal bundles; 5 seeds (quick: 1). Returns what
    ``marl_ems.analysis.signals.signals_section`` takes."""
    b_cav, b_tls, notes = shipped_bundles(policies)
    cavs = list(cavs) if cavs is not None else [*CAVS, *b_cav]
    signals = list(signals) if signals is not None else [*SIGNALS, *b_tls]
    grids = grids if grids is not None else study_grids(quick)
    seeds = seeds if seeds is not None else (1 if quick else 5)
    sub = Path(results) / ("quick" if quick else "full") / "signals"
    csvs = {}
    for name, grid in grids.items():
        csvs[name] = evaluate(SCENARIO, cavs, grid=grid, seeds=seeds, workers=workers,
                              out=sub / name, backend=backend, address=address,
                              signal_controllers=signals)  # fmt: skip
    notes += selection_notes([c for c in [*cavs, *signals] if c.startswith("rl:")], grids)
    return {"csv": csvs, "cavs": cavs, "signals": signals, "grids": grids, "seeds": seeds,
            "notes": notes}  # fmt: skip


def selection_settings(train_config: dict[str, Any]) -> set[tuple[float, float]] | None:
    """The (x_a, d) settings a training's held-out selection evaluated (its ``eval_grid`` on
    this scenario); None when that grid does not parse here."""
    try:
        grid = parse_grid(load_scenario(SCENARIO), train_config.get("eval_grid", "held_out"))
    except ValueError:
        return None
    return {tuple(map(float, p)) for p in grid}


def selection_notes(bundles: list[str], grids: dict[str, list[tuple[float, float]]]) -> list[str]:
    """A note per learned policy whose training selected (``eval_grid``) on settings of the
    study's grids: its rows there are not independent of its selection."""
    cfg = load_scenario(SCENARIO)
    study = {name: {tuple(map(float, p)) for p in parse_grid(cfg, g)} for name, g in grids.items()}
    out = []
    for name in bundles:
        tc = json.loads((resolve_policy(name[3:]) / "policy.json").read_text())["training"].get(
            "train_config", {})  # fmt: skip
        seen = selection_settings(tc) or set()
        parts = [f"{len(seen & pts)} of {len(pts)} {g}" for g, pts in study.items() if seen & pts]
        if parts:
            out.append(f"{label(name)} was selected during training on {' and '.join(parts)} "
                       f"settings (its first {tc.get('eval_seeds', '?')} seeds): its rows there "
                       "are not independent of its selection.")  # fmt: skip
    return out


__all__ = ["run_signal_study", "selection_notes", "selection_settings", "study_grids"]

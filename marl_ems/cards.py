"""``marl-ems card``: the sweeps a model card needs, then the card.

The bundle and its references on the scenario's default grid (``card_sweep``), every training
seed of its config (``seed_table``, with ``--seed-search``), or, for a bundle of a scenario
with signal agents, the CAV controller x signal controller pairs on each of the card's grids
(``signal_card``). Sweeps go through ``evaluate`` (resumable results folders; a folder already
holding every row is reused). ``marl_ems.analysis.model_card`` writes the card from the
bundle's metadata and the rows these sweeps leave.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from marl_ems.analysis.model_card import (
    late_selection_text,
    partner_bundle,
    write_card,
    write_signal_card,
)
from marl_ems.analysis.seeds import seed_bundles, seed_row
from marl_ems.analysis.signals import LATE_GRID, SCENARIO
from marl_ems.config import load_scenario
from marl_ems.evaluate import evaluate
from marl_ems.policy import continuous_action, load_bundle


def write_model_card(policy: str | os.PathLike, seeds: int = 5, workers: int = 2,
                     results: str | os.PathLike | None = None, notes: str = "",
                     search: str | os.PathLike | None = None,
                     seed_search: str | os.PathLike | None = None,
                     grids: dict[str, Any] | None = None) -> Path:  # fmt: skip
    """The card of ``policy``; with ``search`` the ``marl-ems tune`` search that chose its
    config, with ``seed_search`` every training seed of that config on the default grid.
    ``grids`` (name -> settings, signal scenarios only): where ``signal_card`` evaluates."""
    policy = Path(policy)
    _, meta = load_bundle(policy)
    scen = meta["scenario"]["name"]
    if meta.get("kind") == "tls" or load_scenario(scen).signals.agents:
        if search or seed_search:
            raise ValueError("--search and --seed-search: cards of signal-scenario bundles do "
                             "not take them")  # fmt: skip
        return signal_card(policy, seeds=seeds, workers=workers, results=results, notes=notes,
                           grids=grids)  # fmt: skip
    sweep = card_sweep(policy, scen, meta["training"], seeds, workers, results)
    tables = seed_tables(seed_search, scen, seeds, workers) if seed_search else None
    return write_card(policy, meta, sweep, seeds, search=search, seed_search=seed_search,
                      seed_tables=tables, notes=notes)  # fmt: skip


def _took(csv_path: Path, wall_s: float) -> str:
    """How long a card's sweep took, or that its folder already held every row."""
    manifest = json.loads((Path(csv_path).parent / "manifest.json").read_text())
    return f"{wall_s:.0f} s" if manifest.get("rows_run", 1) else "rows reused from an earlier run"


def card_sweep(policy: Path, scen: str, tr: dict[str, Any], seeds: int, workers: int,
               results: str | os.PathLike | None) -> dict[str, Any]:  # fmt: skip
    """The bundle and its references on the default grid, where it was trained: the
    training's agent settings (several CAVs, penetration) under the scenario's own evaluation
    protocol. A folder already holding every row is reused (``took`` says so)."""
    out_dir = Path(results) if results else policy / "evaluation"
    rl = f"rl:{policy}"
    agents_over = {k: v for k, v in tr["train_config"].get("scenario_overrides", {}).items()
                   if k.startswith("agents.")}  # fmt: skip
    several = agents_over.get("agents.placement") == "penetration"
    others = ["shockwave", "idle", "platoon_split"] if several else ["shockwave", "idle", "oracle"]
    # the baselines give accelerations: the continuous action, where a hold/go bundle acts too
    scfg = continuous_action(load_scenario(scen, agents_over or None))
    t = time.perf_counter()
    csv_path = evaluate(scfg, [rl, *others], seeds=seeds, workers=workers, out=out_dir,
                        progress=False)  # fmt: skip
    took = _took(csv_path, time.perf_counter() - t)
    return {"csv": csv_path, "rl": rl, "others": others, "agents_over": agents_over,
            "took": took}  # fmt: skip


def seed_table(search: str | os.PathLike, scenario: str, seeds: int = 5, workers: int = 2,
               out: str | os.PathLike | None = None, grid: str = "default"
               ) -> list[dict[str, Any]]:  # fmt: skip
    """One row per training seed (``analysis.seeds.seed_bundles``): its held-out score and the
    target check on ``grid`` (the default grid, or ``test``: settings no selection saw),
    evaluated into ``out`` (default ``SEARCH/grid`` or ``SEARCH/test``; reruns reuse rows)."""
    search = Path(search)
    out_dir = Path(out) if out else search / ("grid" if grid == "default" else grid)
    table = []
    for t in sorted(seed_bundles(search), key=lambda r: r["seed"]):
        csv_path = evaluate(scenario, [f"rl:{t['bundle']}", "shockwave"], grid=grid, seeds=seeds,
                            workers=workers, out=out_dir / t["trial"], progress=False)  # fmt: skip
        table.append(seed_row(t, csv_path))
    return table


def seed_tables(seed_search: str | os.PathLike, scen: str, seeds: int,
                workers: int) -> dict[str, list[dict[str, Any]]]:  # fmt: skip
    """The seed tables a card shows: on the default grid, and on the scenario's test set
    (3 seeds) where it has one."""
    tables = {"default": seed_table(seed_search, scen, seeds=seeds, workers=workers)}
    if load_scenario(scen).evaluation.test:
        tables["test"] = seed_table(seed_search, scen, seeds=3, workers=workers, grid="test")
    return tables


# --- bundles of scenarios with signal agents ------------------------------------------------


def card_grids(scen: str) -> dict[str, Any]:
    """Where a signal-scenario card evaluates: the held-out settings, and on paper_1x2_signals
    also the study's arrivals after the green (where preemption fires)."""
    grids: dict[str, Any] = {"held_out": "held_out"}
    if scen == SCENARIO:
        grids["late"] = list(LATE_GRID)
    return grids


def _late_selection(meta: dict[str, Any]) -> str:
    """Whether the training's selection (its ``eval_grid``) saw the late settings."""
    from marl_ems.signal_study import selection_settings

    tc = meta["training"].get("train_config", {})
    return late_selection_text(tc, selection_settings(tc))


def signal_card(policy: str | os.PathLike, seeds: int = 5, workers: int = 2,
                results: str | os.PathLike | None = None, notes: str = "",
                grids: dict[str, Any] | None = None) -> Path:  # fmt: skip
    """The card of a bundle of a scenario with signal agents. A signal policy runs as the
    signal controller next to fixed and preempt, with idle and shockwave CAVs (and its jointly
    trained CAV partner); a CAV policy runs next to shockwave and idle under fixed and preempt
    (and its signal partner). One sweep per grid (``card_grids``, or ``grids``), into
    ``results/GRID`` (default ``POLICY/evaluation/GRID``)."""
    policy = Path(policy)
    _, meta = load_bundle(policy)
    scen = meta["scenario"]["name"]
    kind = meta.get("kind", "cav")
    rl = f"rl:{policy}"
    partner = partner_bundle(policy, kind)
    if kind == "tls":
        cavs = ["idle", "shockwave", *([f"rl:{partner}"] if partner else [])]
        signals = [rl, "fixed", "preempt"]
    else:
        cavs = [rl, "shockwave", "idle"]
        signals = ["fixed", "preempt", *([f"rl:{partner}"] if partner else [])]
    grids = grids if grids is not None else card_grids(scen)
    out_dir = Path(results) if results else policy / "evaluation"
    evaluations = []
    for name, grid in grids.items():
        t = time.perf_counter()
        csv_path = evaluate(scen, cavs, grid=grid, seeds=seeds, workers=workers,
                            out=out_dir / name, progress=False, signal_controllers=signals)  # fmt: skip
        evaluations.append({"name": name, "csv": csv_path,
                            "took": _took(csv_path, time.perf_counter() - t)})  # fmt: skip
    late_note = _late_selection(meta) if "late" in grids else ""
    return write_signal_card(policy, meta, evaluations, seeds, cavs, signals, partner,
                             notes=notes, late_note=late_note)  # fmt: skip


__all__ = ["card_grids", "card_sweep", "seed_table", "signal_card", "write_model_card"]

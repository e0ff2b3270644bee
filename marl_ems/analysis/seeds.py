"""Training seeds of one config on the default grid: each seed's selected policy (its best
held-out evaluation, ``best/``) against the shockwave controller, and whether it meets the
shipped-policy bar (``summary.target_check``). The seeds are the trials of a ``marl-ems tune``
search over ``seed`` only (e.g. train/tune/paper_1x2_seeds.yaml); selection stays on the
held-out settings, the default grid only reports. The sweeps of the bundles are run by
``marl_ems.cards.seed_table``; this module reads the search and the rows they leave."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from marl_ems.analysis.pareto import read_trials
from marl_ems.results import read_rows
from marl_ems.summary import TARGET_CAV_CUT, TARGET_EMS_TOLERANCE, target_check


def seed_bundles(search: Path) -> list[dict[str, Any]]:
    """(seed, name, held-out score, bundle) of every training seed: the trials of a
    ``marl-ems tune`` search (``trials.csv``), or a folder of bundles ``seed_K/`` (each a run's
    ``best/``, its score read from its policy.json)."""
    if (search / "trials.csv").exists():
        return [{"seed": int(float(t["seed"])), "trial": t["trial"], "score": t["score"],
                 "bundle": search / t["run"] / "best"} for t in read_trials(search / "trials.csv")]  # fmt: skip
    out = []
    for b in sorted(search.glob("seed_*")):
        if not (b / "SHA256SUMS").exists():
            continue
        import json

        sel = json.loads((b / "policy.json").read_text()).get("training", {}).get("selected_by", "")
        score = float(sel.split("score ")[1].split()[0]) if "score " in sel else float("nan")
        out.append(
            {"seed": int(b.name.split("_")[1]), "trial": b.name, "score": score, "bundle": b}
        )
    if not out:
        raise ValueError(f"{search}: neither a search (trials.csv) nor seed_K/ bundles")
    return out


def seed_row(trial: dict[str, Any], csv_path: str | os.PathLike) -> dict[str, Any]:
    """A training seed's row of the table: the trial (``seed_bundles``) with the target check
    of its bundle against shockwave, from the sweep's rows at ``csv_path``."""
    check = target_check(read_rows(Path(csv_path)), f"rl:{trial['bundle']}")
    return {**trial, "bundle": str(trial["bundle"]), **check}


def seed_lines(table: list[dict[str, Any]], where: str = "default grid") -> list[str]:
    """Markdown: the per-seed table and how many seeds meet the bar."""
    met = sum(1 for r in table if r["met"])
    lines = [
        "| seed | held-out score | EMS vs shockwave | CAV vs shockwave | throughput | collisions | meets the bar |",
        "|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in table:
        lines.append(
            f"| {r['seed']} | {r['score']:.2f} | {r['T_ev_pct']:+.1f} % | {r['T_cav_pct']:+.1f} % | "
            f"{r['q_pct']:+.1f} % | {r['collisions']} | {'yes' if r['met'] else 'no'} |"
        )
    lines += ["", f"{met} of {len(table)} training seeds meet the bar (EMS mean travel time within "
              f"{100 * TARGET_EMS_TOLERANCE:g} % of the shockwave controller's, CAV mean at least "
              f"{100 * TARGET_CAV_CUT:g} % lower, throughput higher, zero collisions; means over the "
              f"{where} and its evaluation seeds; % positive = better)."]  # fmt: skip
    return lines

"""Training seeds of one config on the default grid: each seed's selected policy (its best
held-out evaluation, ``best/``) against the shockwave controller, and whether it meets the
shipped-policy bar (``summary.target_check``). The seeds are the trials of a ``marl-ems tune``
search over ``seed`` only (e.g. train/tune/paper_1x2_seeds.yaml); selection stays on the
held-out settings, the default grid only reports."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from marl_ems.analysis.pareto import read_trials
from marl_ems.evaluate import evaluate, read_rows
from marl_ems.summary import TARGET_CAV_CUT, TARGET_EMS_TOLERANCE, target_check


def seed_table(search: str | os.PathLike, scenario: str, seeds: int = 5, workers: int = 2,
               out: str | os.PathLike | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """One row per training seed (trial of ``search``): its held-out score and the default
    grid's target check, evaluated into ``out`` (default ``SEARCH/grid``; reruns reuse rows)."""
    search = Path(search)
    out_dir = Path(out) if out else search / "grid"
    table = []
    for t in sorted(read_trials(search / "trials.csv"), key=lambda r: int(float(r["seed"]))):
        bundle = search / t["run"] / "best"
        rl = f"rl:{bundle}"
        csv_path = evaluate(scenario, [rl, "shockwave"], seeds=seeds, workers=workers,
                            out=out_dir / t["trial"], progress=False)  # fmt: skip
        check = target_check(read_rows(csv_path), rl)
        table.append({"seed": int(float(t["seed"])), "trial": t["trial"], "score": t["score"],
                      "bundle": str(bundle), **check})  # fmt: skip
    return table


def seed_lines(table: list[dict[str, Any]]) -> list[str]:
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
              "default grid and its evaluation seeds; % positive = better)."]  # fmt: skip
    return lines

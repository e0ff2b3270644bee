"""One row per scenario and training objective: each shipped policy against the shockwave
controller, with 95 % intervals over seeds and the shipped-policy bar's verdicts (pure
functions of episodes.csv rows), and the shipped reward audits (``marl-ems audit``; read from
their summary.json).

Signs: relative differences of means to shockwave's, so a negative time is faster and a
positive throughput is more.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.summary import TARGET_CAV_CUT, TARGET_EMS_TOLERANCE, mean_ci, same_rows, target_check

# (key, label, bundle folder under train/policies, what it is): the report's rows, in order.
OBJECTIVES: tuple[tuple[str, str, str, str], ...] = (
    ("eq7", "Eq. 7, shipped before (paper's observation)", "{scen}",
     "the paper's reward; PPO from SB3's start, no t_elapsed"),
    ("eq7_audit", "Eq. 7 at the audit's best weights", "{scen}_eq7_audit",
     "the paper's method with the weights marl-ems audit ranks first"),
    ("fork", "the authors' code reward", "{scen}_fork",
     "reward.kind fork (Flow's rl_forEV_env.py)"),
    ("travel_time", "travel time", "{scen}_travel_time",
     "-w_ev per s of EMS time, -w_cav per s of CAV time"),
)  # fmt: skip
# Shipped audits (train/audit/NAME, marl-ems audit --out train/audit/NAME) and their configs.
AUDITS: tuple[tuple[str, str], ...] = (
    ("paper_1x1", "train/configs/paper_1x1.yaml"),
    ("paper_1x2", "train/configs/paper_1x2.yaml"),
    ("paper_1x1_travel_time", "train/configs/paper_1x1_travel_time.yaml"),
    ("paper_1x2_p025", "train/configs/paper_1x2_p025_travel_time.yaml"),
)


def trained_with(path: Path) -> str:
    """The reward and the labelled options a bundle was trained with (from its policy.json)."""
    try:
        tc = json.loads((path / "policy.json").read_text())["training"]["train_config"]
    except (OSError, KeyError, ValueError):
        return ""
    over, ppo = tc.get("scenario_overrides", {}), tc.get("ppo", {})
    kind = over.get("reward.kind", "paper")
    keys = {"paper": ("nu1", "nu2", "nu3", "nu4"), "fork": ("fork_ev", "fork_cav"),
            "travel_time": ("w_ev", "w_cav", "w_humans")}[kind]  # fmt: skip
    weights = ", ".join(f"{k} {over[f'reward.{k}']:g}" for k in keys if f"reward.{k}" in over)
    parts = [f"reward.kind {kind}" + (f" ({weights})" if weights else ""),
             f"gamma {ppo.get('gamma', 0):g}"]  # fmt: skip
    if over.get("agents.elapsed"):
        parts.append("t_elapsed in the observation")
    if ppo.get("init_action_mean"):
        parts.append(f"PPO started at action mean {ppo['init_action_mean']:g}")
    if tc.get("init_policy"):
        parts.append(f"warm start {tc['init_policy']}")
    return "; ".join(parts)


def shipped_objectives(scen: str, policies: Path) -> list[dict[str, str]]:
    """The objectives of ``OBJECTIVES`` with a shipped bundle for ``scen``, in order."""
    out = []
    for key, label, folder, what in OBJECTIVES:
        path = policies / folder.format(scen=scen)
        if (path / "SHA256SUMS").exists():
            how = trained_with(path)
            out.append({"key": key, "label": label, "path": str(path),
                        "what": f"{what}; trained with {how}" if how else what})  # fmt: skip
    return out


def _per_seed_pct(rows: list[dict[str, Any]], controller: str, reference: str,
                  metric: str) -> list[float]:  # fmt: skip
    """Per seed index: the controller's mean over the settings relative to the reference's."""
    sums: dict[tuple[str, int], list[float]] = defaultdict(list)
    for r in rows:
        if r["controller"] in (controller, reference):
            v = r.get(metric, math.nan)
            if not (isinstance(v, float) and math.isnan(v)):
                sums[(r["controller"], int(r["seed"]))].append(float(v))
    seeds = sorted({s for c, s in sums if c == controller} & {s for c, s in sums if c == reference})
    return [
        100 * (np.mean(sums[(controller, s)]) / np.mean(sums[(reference, s)]) - 1) for s in seeds
    ]


def _ci(values: list[float]) -> str:
    m, hw, n = mean_ci(values)
    if math.isnan(m):
        return "n/a"
    return f"{m:+.1f} %" + (f" [{m - hw:+.1f}, {m + hw:+.1f}]" if n > 1 else "")


def objective_row(rows: list[dict[str, Any]], controller: str,
                  reference: str = "shockwave") -> dict[str, Any]:  # fmt: skip
    """The bar's check (pooled means) and the per-seed 95 % intervals of EMS, CAV, throughput."""
    check = target_check(rows, controller, reference)
    by_setting: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r["controller"] in (controller, reference):
            by_setting[int(r["setting"])][r["controller"]].append(float(r["q"]))
    higher = sum(1 for v in by_setting.values()
                 if controller in v and reference in v and np.mean(v[controller]) > np.mean(v[reference]))  # fmt: skip
    idle = any(r["controller"] == "idle" for r in rows) and same_rows(rows, controller, "idle")
    return {
        **check,
        "ems": _ci(_per_seed_pct(rows, controller, reference, "T_ev_c")),
        "cav": _ci(_per_seed_pct(rows, controller, reference, "T_cav_c")),
        "thr": _ci(_per_seed_pct(rows, controller, reference, "q")),
        "q_higher": higher,
        "settings": len(by_setting),
        "equals_idle": idle,
    }


def verdict(row: dict[str, Any]) -> str:
    if row["equals_idle"]:
        return "= idle (drives as a human): a baseline, not a result"
    parts = [
        ("EMS kept" if row["ems_kept"] else "EMS not kept"),
        (
            f"CAV >= {100 * TARGET_CAV_CUT:g} % faster"
            if row["cav_cut"]
            else "CAV cut short of the bar"
        ),
        ("throughput higher" if row["q_raised"] else "throughput not higher"),
    ]
    return ("**meets the bar**: " if row["met"] else "misses: ") + ", ".join(parts)


def objectives_markdown(scen: str, grids: dict[str, list[dict[str, Any]]],
                        objectives: list[dict[str, str]], notes: dict[str, str]) -> list[str]:  # fmt: skip
    """The table of one scenario: a row per objective and grid (``grids``: name -> rows)."""
    lines = [
        "| objective | settings | EMS vs shockwave | CAV vs shockwave | throughput vs shockwave "
        "| throughput higher | collisions | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for o in objectives:
        c = f"rl:{o['path']}"
        for gname, rows in grids.items():
            if not any(r["controller"] == c for r in rows):
                continue
            r = objective_row(rows, c)
            n_seeds = len({int(x["seed"]) for x in rows if x["controller"] == c})
            lines.append(f"| {o['label']} | {gname}, {r['settings']} x {n_seeds} seeds | {r['ems']} | {r['cav']} | {r['thr']} | "
                         f"{r['q_higher']} of {r['settings']} | {r['collisions']} | {verdict(r)} |")  # fmt: skip
    lines += ["", f"{scen}: means over the settings and seeds of each grid, relative to the "
              "shockwave controller's (times: negative is faster; throughput: positive is more); "
              "[95 % interval over the evaluation seeds]. The bar: EMS mean within "
              f"{100 * TARGET_EMS_TOLERANCE:g} % of shockwave's, CAV mean at least "
              f"{100 * TARGET_CAV_CUT:g} % lower, throughput higher, zero collisions. default: the "
              "scenario's grid; test: its evaluation.test settings, which no selection saw, with "
              "their own SUMO seeds."]  # fmt: skip
    for o in objectives:
        note = notes.get(o["key"])
        lines += ["", f"- **{o['label']}** (`{Path(o['path']).name}`): {o['what']}."
                  + (f" {note}" if note else "")]  # fmt: skip
    return lines


def read_audit(folder: Path) -> dict[str, Any] | None:
    path = Path(folder) / "summary.json"
    if not path.exists():
        return None
    return json.loads(path.read_text(encoding="utf-8"))


def audit_lines(name: str, config: str, summary: dict[str, Any]) -> list[str]:
    """What an audit says, a line per gamma."""
    pen = summary["summaries"][0].get("criterion") == "penetration"

    def pt(p: dict[str, float]) -> str:
        if pen:
            return (f"EMS {100 * p.get('T_ev_vs_idle', math.nan):+.1f} % vs idle, humans "
                    f"{100 * p['human_tt']:+.1f} % vs shockwave")  # fmt: skip
        return (
            f"EMS {100 * p['T_ev']:+.1f} %, CAV {100 * p['T_cav']:+.1f} %, q {100 * p['q']:+.1f} %"
        )

    lines = [f"**{name}** (`marl-ems audit --config {config}`, reward {summary['summaries'][0]['kind']} "
             f"{summary['summaries'][0]['weights']}):", ""]  # fmt: skip
    for s in summary["summaries"]:
        lines.append(f"- gamma {s['gamma']:g}: the reward's first choice is the criterion's in "
                     f"{s['agree']} of {s['settings']} settings; its per-setting optimum lands at "
                     f"{pt(s['optimum'])}; the best per-setting choice reaches {pt(s['envelope'])}.")  # fmt: skip
    return lines

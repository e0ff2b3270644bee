"""Summaries of sweep results (pure functions of rows read from episodes.csv).

Conventions: travel-time % differences are "positive = better", i.e. (ref - x) / ref * 100
for T_ev and T_cav (less time is better) and (x - ref) / ref * 100 for throughput q (more is
better), matching the paper's heatmaps. Intervals are 95 % Student-t intervals over seeds.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

LOWER_IS_BETTER = {"T_ev": True, "T_cav": True, "T_ev_c": True, "T_cav_c": True, "q": False,
                   "human_tt": True, "human_delay": True}  # fmt: skip
# Travel times are compared censored at the window's end (T_*_c): a vehicle that never passed
# counts as passing at the end, so a controller cannot look better by leaving a CAV stuck.
TIME_METRICS = {"T_cav": "T_cav_c", "T_ev": "T_ev_c"}

# Student-t 97.5 % quantiles for n - 1 degrees of freedom (n = number of seeds).
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
         9: 2.262, 10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042}  # fmt: skip


def fmt(v: float, spec: str = ".2f") -> str:
    """A number for a table; "n/a" for a missing one."""
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def t975(dof: int) -> float:
    if dof <= 0:
        return math.nan
    keys = sorted(_T975)
    for k in keys:
        if dof <= k:
            return _T975[k]
    return 1.96


def nanmean(values: Iterable[float]) -> float:
    """The mean ignoring nan (nan if none is left)."""
    return mean_ci(values)[0]


def mean_ci(values: Iterable[float]) -> tuple[float, float, int]:
    """(mean, half-width of the 95 % interval, n) ignoring nan."""
    v = np.array([x for x in values if x is not None and not math.isnan(x)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan, 0
    if v.size == 1:
        return float(v[0]), math.nan, 1
    return float(v.mean()), float(t975(v.size - 1) * v.std(ddof=1) / math.sqrt(v.size)), int(v.size)


def pct_better(x: float, ref: float, metric: str) -> float:
    if math.isnan(x) or math.isnan(ref) or ref == 0:
        return math.nan
    d = (ref - x) if LOWER_IS_BETTER.get(metric, True) else (x - ref)
    return 100.0 * d / abs(ref)


@dataclass(frozen=True)
class Cell:
    """One (setting) comparison of a controller against a reference on one metric."""

    setting: int
    x_a: float
    d: float
    pct: float  # % better than the reference, of the means over seeds
    ci: float  # 95 % half-width of the per-seed paired % differences
    significant: bool  # the interval excludes 0
    # The setting as asked (the paper's values); x_a and d above are where the start state
    # placed the vehicles, which can differ (queue slots).
    x_a_req: float = math.nan
    d_req: float = math.nan


def by_setting(rows: list[dict[str, Any]], controller: str) -> dict[int, list[dict[str, Any]]]:
    out: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if r["controller"] == controller:
            out[int(r["setting"])].append(r)
    return dict(out)


def compare(rows: list[dict[str, Any]], controller: str, reference: str, metric: str) -> list[Cell]:
    """Per setting: % better than ``reference`` (means over seeds) and whether the seed-paired
    differences' 95 % interval excludes zero. A reference with no seed variation (the oracle)
    is compared with the controller's own seed-to-seed interval."""
    mine, ref = by_setting(rows, controller), by_setting(rows, reference)
    cells = []
    for s in sorted(set(mine) & set(ref)):
        a = {int(r["seed"]): r[metric] for r in mine[s]}
        b = {int(r["seed"]): r[metric] for r in ref[s]}
        ma, _, _ = mean_ci(a.values())
        mb, _, _ = mean_ci(b.values())
        pct = pct_better(ma, mb, metric)
        paired = [pct_better(a[k], b[k], metric) for k in sorted(set(a) & set(b))]
        _, ci, n = mean_ci(paired)
        sig = n >= 2 and not math.isnan(ci) and abs(np.nanmean(paired)) > ci
        first = mine[s][0]
        x_a, d = first["x_a"], first["d"]
        req = (first.get("x_a_req", x_a), first.get("d_req", d))
        cells.append(Cell(s, x_a, d, pct, ci, bool(sig), *req))
    return cells


def controller_means(
    rows: list[dict[str, Any]], controller: str, metric: str
) -> tuple[float, float]:
    """Mean over the grid and its 95 % interval over seeds (each seed's grid mean)."""
    per_seed: dict[int, list[float]] = defaultdict(list)
    for r in rows:
        if r["controller"] == controller and not math.isnan(r.get(metric, math.nan)):
            per_seed[int(r["seed"])].append(r[metric])
    m, ci, _ = mean_ci([float(np.mean(v)) for v in per_seed.values()])
    return m, ci


def evaluation_means(
    rows: list[dict[str, Any]], controller: str, signal_controller: str = ""
) -> dict[str, float]:
    """The means over every row of ``controller`` (with ``signal_controller``, of that pair
    only) of an evaluation: censored times (a vehicle that never passed counts at the window's
    end), throughput, the humans' travel time and the cross street's delay; collisions and EMS
    vehicles not passed summed. What a held-out evaluation scores a policy on
    (``trainers.selection.held_out_means`` of a file's rows)."""
    rows = [r for r in rows if r["controller"] == controller
            and (not signal_controller or r.get("signal_controller") == signal_controller)]  # fmt: skip

    return {
        "T_ev": nanmean([r["T_ev_c"] for r in rows]),
        "T_cav": nanmean([r["T_cav_c"] for r in rows]),
        "q": nanmean([r.get("q", math.nan) for r in rows]),
        # mean travel time of the humans that entered and left within the window
        "human_tt": nanmean([r.get("human_tt", math.nan) for r in rows]),
        "collisions": float(sum(r.get("collisions", 0) for r in rows)),
        "ems_failed": float(sum(1 for r in rows if not r["ems_passed"])),
        # scenarios with signal agents: the cross street's stopped delay (veh s per episode)
        "cross_delay": nanmean([r.get("cross_delay", math.nan) for r in rows]),
    }


def summary_table(
    rows: list[dict[str, Any]], controller: str, reference: str = "shockwave"
) -> dict[str, Any]:
    """The paper's headline numbers for ``controller`` vs ``reference`` over the grid."""
    out: dict[str, Any] = {"controller": controller, "reference": reference}
    for metric in ("T_cav", "T_ev", "q"):
        cells = compare(rows, controller, reference, TIME_METRICS.get(metric, metric))
        vals = [c.pct for c in cells if not math.isnan(c.pct)]
        out[f"{metric}_pct_mean"] = float(np.mean(vals)) if vals else math.nan
        out[f"{metric}_better_settings"] = sum(1 for c in cells if c.pct > 0)
        out["settings"] = len(cells)
    cav = compare(rows, controller, reference, "T_cav_c")
    out["T_cav_25pct_settings"] = sum(1 for c in cav if c.pct >= 25.0)
    mine = [r for r in rows if r["controller"] == controller]
    out["collisions"] = int(
        sum(
            r.get("collisions", 0) or 0 for r in mine if not math.isnan(r.get("collisions", 0) or 0)
        )
    )
    out["ems_failed"] = sum(1 for r in mine if not r.get("ems_passed", True))
    out["cav_failed"] = sum(1 for r in mine if not r.get("cav_passed", True))
    return out


# The issue-12 bar for a shipped policy, on means over the whole grid (all settings and seeds):
TARGET_EMS_TOLERANCE = 0.01  # EMS mean travel time at most 1 % above the reference's
TARGET_CAV_CUT = 0.09  # CAV mean travel time at least 9 % below the reference's


def target_check(
    rows: list[dict[str, Any]], controller: str, reference: str = "shockwave"
) -> dict[str, Any]:
    """Does ``controller`` keep the reference's mean EMS travel time (within 1 %), cut the mean
    CAV travel time by >= 9 %, raise mean throughput, with zero collisions? Means of the
    censored times (T_*_c) and of q over every row of each controller."""

    def mean(c: str, m: str) -> float:
        v = [r[m] for r in rows if r["controller"] == c and not math.isnan(r.get(m, math.nan))]
        return float(np.mean(v)) if v else math.nan

    ev, ev_ref = mean(controller, "T_ev_c"), mean(reference, "T_ev_c")
    cav, cav_ref = mean(controller, "T_cav_c"), mean(reference, "T_cav_c")
    q, q_ref = mean(controller, "q"), mean(reference, "q")
    coll = int(sum(r.get("collisions", 0) or 0 for r in rows if r["controller"] == controller))
    # % better than the reference (positive = better), as in every table of the project
    out = {
        "T_ev": ev, "T_ev_ref": ev_ref, "T_ev_pct": pct_better(ev, ev_ref, "T_ev"),
        "T_cav": cav, "T_cav_ref": cav_ref, "T_cav_pct": pct_better(cav, cav_ref, "T_cav"),
        "q": q, "q_ref": q_ref, "q_pct": pct_better(q, q_ref, "q"), "collisions": coll,
        "ems_kept": ev <= ev_ref * (1 + TARGET_EMS_TOLERANCE),
        "cav_cut": cav <= cav_ref * (1 - TARGET_CAV_CUT),
        "q_raised": q > q_ref,
    }  # fmt: skip
    out["met"] = bool(out["ems_kept"] and out["cav_cut"] and out["q_raised"] and coll == 0)
    return out


def same_rows(rows: list[dict[str, Any]], a: str, b: str,
              metrics: tuple[str, ...] = ("T_ev_c", "T_cav_c", "q")) -> bool:  # fmt: skip
    """Controllers ``a`` and ``b`` gave the same numbers in every (setting, seed) they share
    (to a relative 1e-6; nan equal to nan): e.g. a learned policy that drives as the idle one
    (its commands can differ from SUMO's own by rounding: q then differs by about 1e-8)."""

    def key(r: dict[str, Any]) -> tuple:
        return int(r["setting"]), int(r["seed"])

    ra = {key(r): r for r in rows if r["controller"] == a}
    rb = {key(r): r for r in rows if r["controller"] == b}
    shared = set(ra) & set(rb)
    if not shared:
        return False
    for k in shared:
        for m in metrics:
            x, y = float(ra[k].get(m, math.nan)), float(rb[k].get(m, math.nan))
            if not ((math.isnan(x) and math.isnan(y)) or abs(x - y) <= 1e-6 * max(1.0, abs(y))):
                return False
    return True

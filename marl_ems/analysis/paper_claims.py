"""The paper's quantitative claims beside the project's numbers (pure functions of
episodes.csv rows).

Every claim is the DRL controller against the model-based (shockwave) one. Its project value
is the mean over seeds of a per-seed number (the per-setting % differences averaged over the
grid, or the % at one setting) with a 95 % Student-t interval over seeds; counts of settings
are over the per-setting means over seeds, as ``summary_table`` counts them, with their range
over seeds. The paper's numbers are quoted from Suo, Jayawardana & Wu (corridor clearance).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from marl_ems.analysis.figures import setting_label, short_name
from marl_ems.summary import TARGET_EMS_TOLERANCE, by_setting, compare, mean_ci, pct_better

# The operational test of "keeping the EMS vehicle travel time as same as the model-based
# controller": the grid mean of the per-setting EMS % differences (as the paper's heatmaps
# show them) is -1 % or better, the tolerance of the shipped-policy bar (summary.target_check,
# which compares the grid's mean travel times instead).
EMS_KEPT_PCT = -100.0 * TARGET_EMS_TOLERANCE
# A CAV "waits" when its travel time is at least this many times its time driving as a human
# (the idle controller, same seed). In the shipped 1x2 sweep a CAV that holds downstream takes
# 2.3-3.7x idle's time and one that drives on 1.00x: 1.5 sits well between.
WAIT_RATIO = 1.5
NAMED_1 = (1.0, 16.0)  # the paper's Fig. ts2 (green region)
NAMED_2 = (-191.0, 8.5)  # the paper's Fig. ts3 (purple region, its failure case)
# Which scenarios each claim is made for: the paper's CAV and EMS heatmaps (Fig. performacne)
# and both named settings are of the two-intersection corridor; throughput has a figure each.
SCOPE_BOTH = "1x1 and 1x2"
SCOPE_1X2_HERE = "1x2 only (the paper shows no 1x1 CAV/EMS figure; its 1x2 number applied here)"
SCOPE_1X2 = "1x2 only"
SCENARIOS = ("paper_1x1", "paper_1x2")


def _pct(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:+.1f} %"


def _ratio(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:.2f}x idle"


def _interval(m: float, hw: float, n: int, show: Callable[[float], str]) -> str:
    if n == 0 or math.isnan(m):
        return "n/a"
    if n == 1 or math.isnan(hw):
        return f"n/a ({n} seed)"
    return f"[{show(m - hw)}, {show(m + hw)}] ({n} seeds)"


def verdict(value: float, op: str, target: float, want: str, got: str,
            opposite_beyond: float | None = None, lo: float = math.nan,
            hi: float = math.nan) -> tuple[str, bool | None]:  # fmt: skip
    """("reproduced" | "not reproduced (got vs want)" | "opposite (got vs want)", ok).

    ``op`` is ">=", ">", "<=" or "<" (value op target reproduces the claim). ``opposite_beyond``:
    a value on the wrong side of it (below it for ">=" / ">", above for "<=" / "<") reads as the
    opposite of the claim. When the interval [lo, hi] still reaches the target, the text says so.
    """
    if math.isnan(value):
        return "not measured", None
    ok = {">=": value >= target, ">": value > target, "<=": value <= target,
          "<": value < target}[op]  # fmt: skip
    if ok:
        return "reproduced", True
    upward = op in (">=", ">")
    opposite = opposite_beyond is not None and (
        value < opposite_beyond if upward else value > opposite_beyond
    )
    reach = (hi >= target) if upward else (lo <= target)
    note = "; its 95 % interval reaches it" if reach and not math.isnan(lo) else ""
    return f"{'opposite' if opposite else 'not reproduced'} ({got} vs {want}{note})", False


def seed_pcts(
    rows: list[dict[str, Any]], controller: str, reference: str, metric: str
) -> dict[int, dict[int, float]]:
    """seed -> setting -> % better than ``reference`` on that seed (paired: same SUMO seed)."""
    mine, ref = by_setting(rows, controller), by_setting(rows, reference)
    out: dict[int, dict[int, float]] = defaultdict(dict)
    for s in sorted(set(mine) & set(ref)):
        b = {int(r["seed"]): r[metric] for r in ref[s]}
        for r in mine[s]:
            k = int(r["seed"])
            if k in b:
                out[k][s] = pct_better(r[metric], b[k], metric)
    return dict(out)


def grid_mean_ci(per_seed: dict[int, dict[int, float]]) -> tuple[float, float, int]:
    """Per seed, the mean over settings; then mean and 95 % half-width over seeds."""
    means = []
    for vals in per_seed.values():
        v = [x for x in vals.values() if not math.isnan(x)]
        if v:
            means.append(float(np.mean(v)))
    return mean_ci(means)


def count_range(per_seed: dict[int, dict[int, float]], test: Callable[[float], bool]) -> str:
    counts = [sum(1 for x in vals.values() if test(x)) for vals in per_seed.values()]
    if not counts:
        return "n/a"
    lo, hi = min(counts), max(counts)
    span = f"{lo}" if lo == hi else f"{lo}-{hi}"
    return f"{span} per seed ({len(counts)} seed{'s' if len(counts) != 1 else ''})"


def setting_index(rows: list[dict[str, Any]], x_a_req: float, d_req: float) -> int | None:
    """The sweep's setting index for a requested (x_a, d), or None if it was not run."""
    for r in rows:
        if (
            abs(r.get("x_a_req", r["x_a"]) - x_a_req) < 0.05
            and abs(r.get("d_req", r["d"]) - d_req) < 0.05
        ):
            return int(r["setting"])
    return None


def wait_ratio(
    rows: list[dict[str, Any]], controller: str, setting: int
) -> tuple[float, float, int]:
    """The CAV's censored travel time over idle's (same seed) at one setting: mean, 95 %, n."""
    mine, idle = by_setting(rows, controller).get(setting, []), by_setting(rows, "idle")
    base = {int(r["seed"]): r["T_cav_c"] for r in idle.get(setting, [])}
    return mean_ci(
        [r["T_cav_c"] / base[int(r["seed"])] for r in mine if base.get(int(r["seed"]), 0) > 0]
    )


def _row(claim: str, short: str, source: str, scope: str, paper: str) -> dict[str, Any]:
    return {"claim": claim, "short": short, "source": source, "scope": scope, "paper": paper,
            "project": "", "interval": "", "verdict": "not measured", "reproduced": None,
            "value": math.nan}  # fmt: skip


def _absent(row: dict[str, Any], what: str) -> dict[str, Any]:
    row.update(project=what, interval="", verdict="not measured", reproduced=None)
    return row


@dataclass(frozen=True)
class _Sweep:
    """What the claims of one sweep are measured on: its rows, the DRL controller's name in them
    (None when absent), the reference's, the controllers present, and why a claim is not
    measured without DRL or reference rows."""

    rows: list[dict[str, Any]]
    drl: str | None
    reference: str
    have: set[str]
    why_drl: str
    why_ref: str

    def missing(self) -> str | None:
        """Why DRL-vs-reference claims cannot be measured here (None: they can)."""
        if self.drl is None:
            return self.why_drl
        if self.reference not in self.have:
            return self.why_ref
        return None


def paper_claims_table(
    rows: list[dict[str, Any]], scenario: str, learned: str | None, reference: str = "shockwave"
) -> list[dict[str, Any]]:
    """One dict per claim of the paper for ``scenario`` (keys: claim, short, source, scope,
    paper, project, interval, verdict, reproduced (True/False/None), value). ``learned``: the
    DRL controller's name in ``rows`` (``rl:PATH``), or None when no policy is shipped."""
    if scenario not in SCENARIOS:
        raise ValueError(
            f"the paper makes no claims for scenario '{scenario}'; known: {', '.join(SCENARIOS)}"
        )
    have = {r["controller"] for r in rows}
    drl = learned if learned is not None and learned in have else None
    why_drl = (
        f"no {short_name(learned)} results in the sweep" if learned is not None
        else f"no DRL results (no shipped policy for {scenario})"
    )  # fmt: skip
    why_ref = f"no {reference} results in the sweep"
    sweep = _Sweep(rows, drl, reference, have, why_drl, why_ref)
    two = scenario == "paper_1x2"
    out = _grid_claims(sweep, SCOPE_1X2 if two else SCOPE_1X2_HERE)
    if not two:
        return out
    return out + _named_setting_claims(sweep)


def _grid_row(sweep: _Sweep, row: dict[str, Any], metric: str, op: str, target: float, want: str,
              opposite: float | None) -> dict[str, Any]:  # fmt: skip
    """A claim on the grid mean of the per-setting % differences (mean over seeds)."""
    why = sweep.missing()
    if why is not None:
        return _absent(row, why)
    m, hw, n = grid_mean_ci(seed_pcts(sweep.rows, sweep.drl, sweep.reference, metric))
    v, ok = verdict(m, op, target, want, _pct(m), opposite, m - hw, m + hw)
    row.update(project=_pct(m), interval=_interval(m, hw, n, _pct), verdict=v,
               reproduced=ok, value=m)  # fmt: skip
    return row


def _grid_claims(sweep: _Sweep, scope_grid: str) -> list[dict[str, Any]]:
    """The claims over the grid (both scenarios): EMS kept, the CAV's average, the settings
    with the CAV 25 % better, throughput in the majority of settings."""
    out: list[dict[str, Any]] = []
    # 1. EMS kept
    out.append(_grid_row(sweep,
        _row("EMS travel time kept (grid mean of per-setting %, positive = DRL faster)",
             "EMS kept",
             'Sec. Performance comparison: "keeping the EMS vehicle travel time as same as the '
             'model-based controller"; Conclusion: "as much as previous shockwave-theoretic '
             'controllers"',
             f"{SCOPE_BOTH} (text; the EMS figure is 1x2)",
             f"same as model-based (test: >= {EMS_KEPT_PCT:+g} %)"),
        "T_ev_c", ">=", EMS_KEPT_PCT, f">= {EMS_KEPT_PCT:+g} %", None))  # fmt: skip
    # 2. CAV average
    out.append(_grid_row(sweep,
        _row("CAV travel time, grid mean of per-setting % (positive = DRL faster)",
             "CAV average",
             'Abstract: "Across 19 considered settings ... achieving an average improvement '
             'of 9%"', scope_grid, "+9 % (19 settings)"),
        "T_cav_c", ">=", 9.0, ">= +9 %", 0.0))  # fmt: skip
    out.append(_cav_25_claim(sweep, scope_grid))
    out.append(_throughput_claim(sweep))
    return out


def _cav_25_claim(sweep: _Sweep, scope_grid: str) -> dict[str, Any]:
    """3. Settings >= 25 % better (count over per-setting means)."""
    row = _row("Settings with CAV travel time >= 25 % better (of per-setting means)",
               "CAV >= 25 % settings",
               'Abstract: "the learned DRL controller excels by 25% in reducing the travel time '
               'in six instances"', scope_grid, "6 of 19")  # fmt: skip
    why = sweep.missing()
    if why is not None:
        return _absent(row, why)
    rows, drl, reference = sweep.rows, sweep.drl, sweep.reference
    cells = compare(rows, drl, reference, "T_cav_c")
    k = sum(1 for c in cells if c.pct >= 25.0)
    v, ok = verdict(float(k), ">=", 6.0, ">= 6", f"{k} of {len(cells)}")
    spread = count_range(seed_pcts(rows, drl, reference, "T_cav_c"), lambda x: x >= 25.0)
    row.update(project=f"{k} of {len(cells)}", interval=spread, verdict=v, reproduced=ok,
               value=float(k))  # fmt: skip
    return row


def _throughput_claim(sweep: _Sweep) -> dict[str, Any]:
    """4. Throughput higher in the majority of settings."""
    row = _row("Settings with higher throughput under DRL (of per-setting means)",
               "throughput majority",
               'Sec. Performance comparison: "the DRL controller can maintain superior '
               'throughput in the majority of the cases" (Figs. throughput_single, throughput)',
               SCOPE_BOTH, "majority (> half)")  # fmt: skip
    why = sweep.missing()
    if why is not None:
        return _absent(row, why)
    rows, drl, reference = sweep.rows, sweep.drl, sweep.reference
    cells = compare(rows, drl, reference, "q")
    better = sum(1 for c in cells if c.pct > 0)
    worse = sum(1 for c in cells if c.pct < 0)
    half = len(cells) / 2
    got = f"{better} of {len(cells)} ({worse} lower)"
    v, ok = verdict(float(better), ">", half, f"> {half:g}", got)
    if not ok and worse > half:
        v = f"opposite ({got} vs > {half:g})"
    m, _, _ = grid_mean_ci(seed_pcts(rows, drl, reference, "q"))
    spread = count_range(seed_pcts(rows, drl, reference, "q"), lambda x: x > 0)
    row.update(project=f"{got}; mean {_pct(m)}", interval=spread, verdict=v,
               reproduced=ok, value=float(better))  # fmt: skip
    return row


def _at_setting(sweep: _Sweep, row: dict[str, Any], named: tuple[float, float], metric: str,
                op: str, target: float, want: str, opposite: float | None) -> dict[str, Any]:  # fmt: skip
    """A claim on the % difference at one named setting (mean over seeds)."""
    s = setting_index(sweep.rows, *named)
    if s is None:
        return _absent(row, "setting not in the sweep")
    why = sweep.missing()
    if why is not None:
        return _absent(row, why)
    pcts = seed_pcts(sweep.rows, sweep.drl, sweep.reference, metric)
    m, hw, n = mean_ci([p[s] for p in pcts.values() if s in p])
    v, ok = verdict(m, op, target, want, _pct(m), opposite, m - hw, m + hw)
    row.update(project=_pct(m), interval=_interval(m, hw, n, _pct), verdict=v,
               reproduced=ok, value=m)  # fmt: skip
    return row


def _behaviour(sweep: _Sweep, row: dict[str, Any], named: tuple[float, float],
               controller: str | None, why: str, waits: bool) -> dict[str, Any]:  # fmt: skip
    """A claim that ``controller``'s CAV waits (or does not) at one named setting: its travel
    time over idle's (same seed) against WAIT_RATIO."""
    s = setting_index(sweep.rows, *named)
    if s is None:
        return _absent(row, "setting not in the sweep")
    if controller is None or controller not in sweep.have:
        return _absent(row, why)
    if "idle" not in sweep.have:
        return _absent(row, "no idle results in the sweep (the wait test needs them)")
    m, hw, n = wait_ratio(sweep.rows, controller, s)
    if math.isnan(m):
        return _absent(row, "no paired idle rows at this setting")
    does = "waits" if m >= WAIT_RATIO else "does not wait"
    want = f"{'waits' if waits else 'does not wait'}: {'>=' if waits else '<'} {WAIT_RATIO:g}x"
    ok = (m >= WAIT_RATIO) == waits
    v = "reproduced" if ok else f"opposite ({does}, {_ratio(m)}, vs {want})"
    row.update(project=f"{does} ({_ratio(m)})", interval=_interval(m, hw, n, _ratio),
               verdict=v, reproduced=ok, value=m)  # fmt: skip
    return row


def _where(rows: list[dict[str, Any]], named: tuple[float, float]) -> str:
    """A named setting as a claim names it: as swept (requested and placed), or as asked."""
    if setting_index(rows, *named) is None:
        return f"x_a = {named[0]:g} m, d = {named[1]:g} m"
    return setting_label(rows, *named)


TS2 = ('Sec. Performance comparison (Fig. ts2): "The selected instance corresponds to '
       'x_a = 1m and d = 16m. Under this setting, the learned DRL controller reduces the '
       'travel time of the CAV by 6.4%"')  # fmt: skip
TS3 = ('Sec. Performance comparison (Fig. ts3, x_a = -191.0, d = 8.5): "While CAV under the '
       'model-based controller does not wait for the EMS vehicle, DRL controller makes the '
       'CAV waits"')  # fmt: skip


def _named_setting_claims(sweep: _Sweep) -> list[dict[str, Any]]:
    """The claims at the paper's named settings (1x2 only), one dict each as
    paper_claims_table gives them."""
    rows, reference = sweep.rows, sweep.reference
    where1, where2 = _where(rows, NAMED_1), _where(rows, NAMED_2)
    return [
        _at_setting(sweep,
            _row(f"CAV travel time at {where1} (% vs model-based)", "CAV at (1, 16)", TS2,
                 SCOPE_1X2, "+6.4 %"),
            NAMED_1, "T_cav_c", ">=", 6.4, ">= +6.4 %", 0.0),
        _at_setting(sweep,
            _row(f"EMS travel time at {where1} (% vs model-based)", "EMS at (1, 16)",
                 'Sec. Performance comparison: "keeping the EMS vehicle travel time as same as '
                 'the model-based controller" (the green region of Fig. performacne)',
                 SCOPE_1X2, f"kept (test: >= {EMS_KEPT_PCT:+g} %)"),
            NAMED_1, "T_ev_c", ">=", EMS_KEPT_PCT, f">= {EMS_KEPT_PCT:+g} %", None),
        _behaviour(sweep,
            _row(f"Model-based CAV at {where2}: waits? (T_cav / idle's, same seed)",
                 "shockwave CAV drives on at (-191, 8.5)",
                 TS3 + '; "the CAV under model-based controller [does] not ... assist the EMS '
                 'vehicle and therefore drive[s] as usual"', SCOPE_1X2,
                 f"does not wait (< {WAIT_RATIO:g}x idle)"),
            NAMED_2, reference if reference in sweep.have else None, sweep.why_ref, waits=False),
        _behaviour(sweep,
            _row(f"DRL CAV at {where2}: waits? (T_cav / idle's, same seed)",
                 "DRL CAV waits at (-191, 8.5)", TS3, SCOPE_1X2,
                 f"waits (>= {WAIT_RATIO:g}x idle)"),
            NAMED_2, sweep.drl, sweep.why_drl, waits=True),
        _at_setting(sweep,
            _row(f"EMS travel time at {where2} (% vs model-based)", "EMS at (-191, 8.5)",
                 'Sec. Performance comparison: "While such behavior makes the travel time of the '
                 'EMS vehicle marginally better"', SCOPE_1X2, "marginally better (> 0 %)"),
            NAMED_2, "T_ev_c", ">", 0.0, "> 0 %", EMS_KEPT_PCT),
        _at_setting(sweep,
            _row(f"Throughput at {where2} (% vs model-based; the paper's failure case)",
                 "throughput at (-191, 8.5)",
                 'Sec. Performance comparison: "the disruption it causes on the CAV and the rest '
                 'of the following traffic is significant as can be seen from the -27% '
                 'throughput difference"', SCOPE_1X2, "-27 %"),
            NAMED_2, "q", "<=", -27.0, "<= -27 %", 0.0),
    ]  # fmt: skip


def claims_markdown(claims: list[dict[str, Any]]) -> list[str]:
    """The paper-vs-project table as markdown lines."""
    lines = ["| claim | scope (paper) | paper | source | project | 95 % interval | verdict |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in claims:
        cells = [c["claim"], c["scope"], c["paper"], c["source"], c["project"], c["interval"],
                 c["verdict"]]  # fmt: skip
        lines.append("| " + " | ".join(str(x).replace("|", "/") for x in cells) + " |")
    return lines


def claims_overview(
    scenario: str, claims: list[dict[str, Any]], baseline: str | None = None
) -> str:
    """One line for the report's top: how many claims hold, and which do not, by how much.
    ``baseline``: the controller whose rows the DRL policy's equal (e.g. idle): then none of
    its claims counts as the DRL policy's, and the line says so."""
    if baseline:
        return (f"{scenario}: the learned policy's rows equal {baseline}'s, so no claim is "
                f"measured for DRL ({baseline} is a baseline, not a result).")  # fmt: skip
    ok = [c["short"] for c in claims if c["reproduced"] is True]
    bad = [f"{c['short']}: {c['verdict']}" for c in claims if c["reproduced"] is False]
    na = [c["short"] for c in claims if c["reproduced"] is None]
    measured = len(ok) + len(bad)
    text = f"{scenario}: {len(ok)} of {measured} measured claims reproduced"
    if ok:
        text += f" ({', '.join(ok)})"
    if bad:
        text += "; " + "; ".join(bad)
    if na:
        text += f"; not measured: {', '.join(na)}"
    return text + "."


__all__ = ["EMS_KEPT_PCT", "WAIT_RATIO", "claims_markdown", "claims_overview",
           "paper_claims_table", "verdict"]  # fmt: skip

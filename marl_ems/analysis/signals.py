"""The signal-CAV study (issue 15): every CAV controller x signal controller pair on
paper_1x2_signals, EMS travel time against the cross street's delay.

The sweeps are run by ``marl_ems.signal_study.run_signal_study`` (through ``evaluate``:
resumable results folders); every function here reads result rows only: ``pair_stats`` (the
table's numbers), ``paired_diff`` (seed-paired differences between two pairs),
``signals_table``, ``plot_signals``, ``signals_paragraph`` (the study's three answers, computed
from the rows) and ``signals_section`` (the report's section, from ``run_signal_study``'s
result).

Statistics follow the project's convention: a pair's grid mean per seed, then the mean and
the 95 % Student-t interval over seeds; a difference between two pairs is taken per
(setting, seed) first, so every comparison is paired on the same traffic.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.resources import policies_dir, shown_path
from marl_ems.results import read_rows
from marl_ems.summary import fmt, mean_ci

SCENARIO = "paper_1x2_signals"
SIGNALS = ("fixed", "preempt", "max_pressure")  # the scripted signal controllers compared
CAVS = ("idle", "shockwave")
V2I = "preempt"  # deployed V2I preemption: the reference for "does a CAV still add anything"
# Arrivals after the green: settings outside the paper's grids (d <= 38.5 m there), with the
# EMS vehicle 53.5-61 m upstream, where under the plan it can reach stop line 2 after its green
# ends (measured, SUMO 1.28: T_ev about 78-80 s at d = 61 under the plan, 36-39 s with
# preemption). On the paper's own grids the plan already gives it green at both signals.
LATE_GRID: tuple[tuple[float, float], ...] = (
    (1.0, 61.0), (16.0, 61.0), (40.0, 61.0), (-179.8, 61.0), (1.0, 53.5), (40.0, 53.5),
)  # fmt: skip
GRID_TITLES = {
    "held_out": "the scenario's held-out settings (the paper's regime, d <= 38.5 m)",
    "late": "arrivals after the green (d 53.5-61 m, outside the paper's grid)",
    "test": "the test set: settings and seeds no selection saw (evaluation.test, both regimes)",
}
# The table's columns: (row key, header, format)
TABLE_METRICS = (
    ("T_ev_c", "T_ev (s)", ".1f"),
    ("T_cav_c", "T_cav (s)", ".1f"),
    ("cross_delay", "cross delay (veh s)", ".0f"),
    ("preemptions", "preemptions / ep", ".2f"),
    ("refused_advances", "refused advances / ep", ".2f"),
)


# --- names ---------------------------------------------------------------------------------


def label(name: str) -> str:
    """A controller's name as the study prints it: ``DRL (paper_1x2_signals_joint/cav)`` for a
    bundle (the pair's folder with the kind's), the scripted ones as they are."""
    if not name.startswith("rl:"):
        return name
    p = Path(name[3:])
    return f"DRL ({p.parent.name}/{p.name})" if p.name in ("cav", "tls") else f"DRL ({p.name})"


def _order(names: set[str], first: tuple[str, ...]) -> list[str]:
    """The scripted names in ``first``'s order, then the others (bundles) sorted."""
    return [n for n in first if n in names] + sorted(names - set(first))


def cav_controllers(rows: list[dict[str, Any]]) -> list[str]:
    return _order({r["controller"] for r in rows}, CAVS)


def signal_controllers(rows: list[dict[str, Any]]) -> list[str]:
    return _order({r["signal_controller"] for r in rows}, SIGNALS)


# --- numbers (pure) ------------------------------------------------------------------------


def _finite(v: Any) -> bool:
    return v is not None and not (isinstance(v, float) and math.isnan(v))


def _of(rows: list[dict[str, Any]], cav: str, sig: str) -> list[dict[str, Any]]:
    return [r for r in rows if r["controller"] == cav and r["signal_controller"] == sig]


def pair_mean(
    rows: list[dict[str, Any]], cav: str, sig: str, metric: str
) -> tuple[float, float, int]:
    """(mean over the grid, 95 % half-width over seeds, seeds) of one pair: each seed's mean
    over its settings, then mean_ci over the seeds."""
    per_seed: dict[int, list[float]] = defaultdict(list)
    for r in _of(rows, cav, sig):
        if _finite(r.get(metric)):
            per_seed[int(r["seed"])].append(float(r[metric]))
    return mean_ci([float(np.mean(v)) for v in per_seed.values()])


@dataclass(frozen=True)
class Diff:
    """a - b, seed-paired: per (setting, seed) both pairs ran, averaged over the settings per
    seed, then mean and 95 % half-width over seeds (nan with one seed)."""

    mean: float
    ci: float
    seeds: int
    settings: int
    ref: float  # b's mean over the same (setting, seed)s: the base of ``pct``

    @property
    def pct(self) -> float:
        return 100.0 * self.mean / abs(self.ref) if _finite(self.ref) and self.ref else math.nan

    @property
    def significant(self) -> bool:
        """The interval excludes 0 (never with a single seed)."""
        return self.seeds >= 2 and _finite(self.ci) and abs(self.mean) > self.ci


def paired_diff(rows: list[dict[str, Any]], a: tuple[str, str], b: tuple[str, str],
                metric: str) -> Diff:  # fmt: skip
    """``metric`` of pair ``a`` (CAV controller, signal controller) minus pair ``b``'s."""

    def by_key(pair: tuple[str, str]) -> dict[tuple[int, int], float]:
        return {(int(r["setting"]), int(r["seed"])): float(r[metric])
                for r in _of(rows, *pair) if _finite(r.get(metric))}  # fmt: skip

    ra, rb = by_key(a), by_key(b)
    shared = sorted(set(ra) & set(rb))
    per_seed: dict[int, list[float]] = defaultdict(list)
    for k in shared:
        per_seed[k[1]].append(ra[k] - rb[k])
    m, ci, n = mean_ci([float(np.mean(v)) for v in per_seed.values()])
    ref = float(np.mean([rb[k] for k in shared])) if shared else math.nan
    return Diff(m, ci, n, len({k[0] for k in shared}), ref)


def pair_stats(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One dict per (CAV controller, signal controller) pair in ``rows``: ``cav``, ``signal``,
    ``episodes``, ``seeds``, ``settings`` and ``METRIC`` / ``METRIC_ci`` for each of the
    table's metrics."""
    out = []
    for cav in cav_controllers(rows):
        for sig in signal_controllers(rows):
            mine = _of(rows, cav, sig)
            if not mine:
                continue
            s: dict[str, Any] = {
                "cav": cav, "signal": sig, "episodes": len(mine),
                "seeds": len({int(r["seed"]) for r in mine}),
                "settings": len({int(r["setting"]) for r in mine}),
                "collisions": int(sum(float(r.get("collisions", 0) or 0) for r in mine)),
            }  # fmt: skip
            for m, _, _ in TABLE_METRICS:
                s[m], s[f"{m}_ci"], _ = pair_mean(rows, cav, sig, m)
            out.append(s)
    return out


def _pm(mean: float, ci: float, spec: str) -> str:
    return f"{fmt(mean, spec)} +- {fmt(ci, spec)}" if _finite(ci) else fmt(mean, spec)


def signals_table(rows: list[dict[str, Any]]) -> list[str]:
    """Markdown: one line per pair, means over the grid with 95 % intervals over seeds."""
    head = " | ".join(h for _, h, _ in TABLE_METRICS)
    lines = [f"| CAV controller | signal controller | {head} | collisions |",
             "|---|---|" + "---|" * len(TABLE_METRICS) + "---|"]  # fmt: skip
    for s in pair_stats(rows):
        cells = [_pm(s[m], s[f"{m}_ci"], spec) for m, _, spec in TABLE_METRICS]
        lines.append(f"| {label(s['cav'])} | {label(s['signal'])} | " + " | ".join(cells)
                     + f" | {s['collisions']} |")  # fmt: skip
    return lines


# --- the figure ----------------------------------------------------------------------------

_MARKERS = ("o", "s", "^", "D", "v", "P", "X")


def plot_signals(rows: list[dict[str, Any]], title: str, path_stem: Path) -> list[Path]:
    """EMS travel time against the cross street's delay, one point per pair with 95 % interval
    bars both ways (none with one seed); the CAV controller by marker and colour, the signal
    controller by the point's label. PNG and SVG; returns their paths."""
    from marl_ems.analysis.figures import _plt, save

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 4.6))
    cavs = cav_controllers(rows)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    seen: set[str] = set()
    for s in pair_stats(rows):
        i = cavs.index(s["cav"])
        x, y = s["cross_delay"], s["T_ev_c"]
        xe, ye = (0.0 if not _finite(v) else v for v in (s["cross_delay_ci"], s["T_ev_c_ci"]))
        first = s["cav"] not in seen
        seen.add(s["cav"])
        ax.errorbar([x], [y], xerr=[xe], yerr=[ye], marker=_MARKERS[i % len(_MARKERS)],
                    color=colours[i % len(colours)], capsize=3, linestyle="none",
                    label=label(s["cav"]) if first else "_nolegend_")  # fmt: skip
        ax.annotate(label(s["signal"]), (x, y), textcoords="offset points", xytext=(5, 4),
                    fontsize=7, color=colours[i % len(colours)])  # fmt: skip
    ax.set_xlabel("cross-street stopped delay per episode (veh s)")
    ax.set_ylabel("EMS travel time, censored (s)")
    ax.grid(alpha=0.3)
    ax.legend(title="CAV controller", fontsize=8, title_fontsize=8)
    ax.set_title(title + "\n(bars: 95 % interval over seeds; labels: signal controller)",
                 fontsize=9)  # fmt: skip
    return save(fig, path_stem)


# --- the answers ---------------------------------------------------------------------------


def _diff_text(d: Diff, unit: str, spec: str = ".1f") -> str:
    """``-12.3 +- 2.1 s (-25 %)``; with one seed ``-12.3 s (-25 %; one seed, no interval)``."""
    pct, mean = f"{fmt(d.pct + 0.0, '+.0f')} %", fmt(d.mean + 0.0, "+" + spec)  # no "-0"
    if d.seeds < 2 or not _finite(d.ci):
        return f"{mean} {unit} ({pct}; one seed, no interval)"
    return f"{mean} +- {fmt(d.ci, spec)} {unit} ({pct})"


def _cap(text: str) -> str:
    return text[:1].upper() + text[1:]


def _verdict(d: Diff) -> str:
    """For an EMS time difference (negative: faster)."""
    if d.seeds < 2 or not _finite(d.ci):
        return "undecided with one seed"
    if not d.significant:
        return "no difference beyond the interval"
    return "faster" if d.mean < 0 else "slower"


def signals_paragraph(rows: list[dict[str, Any]]) -> list[str]:
    """The study's answers as markdown lines, every number computed from ``rows``: the EMS
    benefit a V2I signal (preempt, learned signals) gives over the plan, whether a CAV still
    adds anything under preemption, and the cross street's cost (delay vs the plan)."""
    cavs, sigs = cav_controllers(rows), signal_controllers(rows)
    have = {(r["controller"], r["signal_controller"]) for r in rows}
    v2i = [s for s in sigs if s == V2I or s.startswith("rl:")]
    base = ("idle", "fixed")
    out: list[str] = []
    if base not in have:
        return ["The study needs the idle CAV under the plan (idle, fixed) as its base: absent."]
    n_pre = sum(1 for r in rows if r["signal_controller"] == V2I)
    fired = sum(
        1 for r in rows if r["signal_controller"] == V2I and (r.get("preemptions") or 0) > 0
    )
    # 1. how much of the EMS benefit: each pair's cut of the EMS time against humans and the plan
    cuts = {p: paired_diff(rows, p, base, "T_ev_c") for p in sorted(have) if p != base}
    ranked = [p for p in cuts if _finite(cuts[p].mean)]
    best = min(ranked, key=lambda p: cuts[p].mean) if ranked else None
    t_base = pair_mean(rows, *base, "T_ev_c")[0]
    parts = [f"**EMS benefit of a V2I signal.** With idle CAVs (every vehicle driven by SUMO) "
             f"and the plan, the EMS travel time is {fmt(t_base, '.1f')} s. Against that "
             "(paired: same settings and seeds; 95 % interval over seeds)"]  # fmt: skip
    for s in v2i:
        if ("idle", s) in have:
            parts.append(f"{label(s)} alone changes it by {_diff_text(cuts[('idle', s)], 's')}")
    for c in cavs:
        if c != "idle" and (c, "fixed") in have:
            parts.append(f"the {label(c)} CAV alone under the plan by "
                         f"{_diff_text(cuts[(c, 'fixed')], 's')}")  # fmt: skip
    text = parts[0] + ", " + "; ".join(parts[1:]) + "." if len(parts) > 1 else parts[0] + "."
    if best is not None and cuts[best].mean < 0:
        saved = -cuts[best].mean
        # a share only of a signal that cuts it at all (a slower one's "share" reads as noise)
        shares = [f"{label(s)} alone {fmt(100 * -cuts[('idle', s)].mean / saved + 0.0, '.0f')} %"
                  if cuts[("idle", s)].mean <= 0 else f"{label(s)} alone none (it is slower)"
                  for s in v2i if ("idle", s) in have]  # fmt: skip
        text += (f" The largest cut is {label(best[0])} with {label(best[1])} ({saved:.1f} s)"
                 + (f"; of it, {', '.join(shares)}." if shares else "."))  # fmt: skip
    else:
        text += " No pair is faster than idle CAVs under the plan on these settings."
    if n_pre:
        text += f" Preemption fired in {fired} of {n_pre} episodes under {V2I}" + (
            " (it never fired: there it ran as the plan)." if not fired else "."
        )
    out += [text, ""]
    # 2. does a CAV still add anything when the signal preempts (or a learned signal decides)
    lines = []
    for s in v2i:
        for c in cavs:
            if c != "idle" and (c, s) in have and ("idle", s) in have:
                d = paired_diff(rows, (c, s), ("idle", s), "T_ev_c")
                lines.append(f"the {label(c)} CAV under {label(s)}: {_diff_text(d, 's')} "
                             f"against idle CAVs ({_verdict(d)})")  # fmt: skip
    out += ["**Does a CAV still add anything when the signal preempts?** "
            + (_cap("; ".join(lines)) + "." if lines else "No CAV controller besides idle ran with a "
               "V2I signal."), ""]  # fmt: skip
    # 3. the cross street's cost
    lines = []
    for s in [*v2i, *(s for s in sigs if s not in v2i and s != "fixed")]:
        for c in cavs:
            if (c, s) in have and (c, "fixed") in have:
                d = paired_diff(rows, (c, s), (c, "fixed"), "cross_delay")
                lines.append(f"{label(s)} with {label(c)} CAVs {_diff_text(d, 'veh s', '.0f')}")
    t = pair_mean(rows, *base, "cross_delay")[0]
    out += [f"**Cost to the cross street.** Its stopped delay under the plan with idle CAVs is "
            f"{fmt(t, '.0f')} veh s per episode; against the plan (same CAV controller, paired): "
            + ("; ".join(lines) + "." if lines else "no other signal controller ran."), ""]  # fmt: skip
    return out


# --- the shipped bundles and the report's section ------------------------------------------


def shipped_bundles(policies: Path | None = None) -> tuple[list[str], list[str], list[str]]:
    """(CAV bundles, signal bundles, notes) shipped for the study: ``paper_1x2_signals_tls/``
    (a signal policy trained alone) and ``paper_1x2_signals_joint/{cav,tls}/`` (the pair trained
    together); a note for each one that is not there, or not of its kind."""
    root = Path(policies) if policies is not None else policies_dir()
    want = ((root / f"{SCENARIO}_joint" / "cav", "cav"), (root / f"{SCENARIO}_tls", "tls"),
            (root / f"{SCENARIO}_joint" / "tls", "tls"))  # fmt: skip
    cav, tls, notes = [], [], []
    for path, kind in want:
        where = shown_path(path)
        if not (path / "SHA256SUMS").exists():
            notes.append(f"No `{where}` shipped yet: its rows are absent.")
            continue
        got = json.loads((path / "policy.json").read_text()).get("kind", "cav")
        if got != kind:
            notes.append(f"`{where}` is a {got} policy, not a {kind} one: skipped.")
            continue
        (cav if kind == "cav" else tls).append(f"rl:{path}")
    return cav, tls, notes


def study_rows(csv_path: Path, cavs: list[str], signals: list[str]) -> list[dict[str, Any]]:
    """The rows of the pairs asked for (a folder can also hold earlier runs' controllers)."""
    return [r for r in read_rows(csv_path)
            if r["controller"] in cavs and r["signal_controller"] in signals]  # fmt: skip


def signals_section(info: dict[str, Any], fig_dir: Path) -> tuple[list[str], list[Path]]:
    """The report's section: per grid the table, the figure and the answers."""
    lines = [f"## Signals and CAVs ({SCENARIO})", "",
             "Every CAV controller with every signal controller, one row per pair, on the same "
             "traffic (cross street 1000 veh/h per direction, the signals as agents tls_0, "
             "tls_1). Signals: fixed (the paper's plan), preempt (EMS preemption as deployed, "
             "MUTCD 4D.27 / FHWA-JPO-05-010: a green extension or early green for the EMS "
             "approach within V2I range, then back to the plan), max_pressure (Varaiya 2013). "
             f"{info['seeds']} seed(s) per setting. EMS and CAV times censored at the 120 s "
             "window; cross delay: the cross street's stopped delay (halting below 5 km/h) at "
             "both signals, per episode; refused advances: a signal's requests to advance during "
             "its minimum green, which the env ignored.", ""]  # fmt: skip
    lines += [f"- {n}" for n in info["notes"]] + ([""] if info["notes"] else [])
    figs: list[Path] = []
    for name, csv_path in info["csv"].items():
        rows = study_rows(csv_path, info["cavs"], info["signals"])
        grid = info["grids"][name]
        what = GRID_TITLES.get(name, name)
        lines += [f"### {what[0].upper() + what[1:]}", "",
                  f"{len(grid)} setting(s) (x_a, d): "
                  + ", ".join(f"({a:g}, {d:g})" for a, d in grid) + ".", ""]  # fmt: skip
        lines += signals_table(rows) + [""]
        title = f"{SCENARIO}, {what}: EMS time vs cross-street delay"
        paths = plot_signals(rows, title, fig_dir / f"{SCENARIO}_signals_{name}")
        figs += paths
        lines += [f"![{title}](figures/{paths[0].name})", ""]
        lines += signals_paragraph(rows)
        lines += [f"Results: `{csv_path}` (manifest beside it).", ""]
    return lines, figs

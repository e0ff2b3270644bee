"""Penetration-rate study figure: EMS travel time, mean human travel time and throughput vs the
CAV penetration rate p, per controller, with 95 % intervals over seeds (result files only)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from marl_ems.analysis.figures import _plt, save, short_name
from marl_ems.results import read_rows
from marl_ems.summary import controller_means

PEN_METRICS = (("T_ev_c", "EMS travel time (s)"), ("human_tt", "mean human travel time (s)"),
               ("q", "throughput (veh/h/lane)"))  # fmt: skip


def penetration_rows(results: str | Path, scenario: str) -> list[dict[str, Any]]:
    rows = []
    for path in sorted(Path(results).glob(f"penetration_*/{scenario}/episodes.csv")):
        rows += read_rows(path)
    return rows


def penetration_data(
    rows: list[dict[str, Any]],
) -> dict[str, dict[str, list[tuple[float, float, float]]]]:
    """controller -> metric -> [(p, mean, 95 % half-width)], p ascending."""
    out: dict[str, dict[str, list[tuple[float, float, float]]]] = {}
    rates = sorted(
        {r["penetration"] for r in rows if not math.isnan(r.get("penetration", math.nan))}
    )
    for c in sorted({r["controller"] for r in rows}):
        out[c] = {}
        for metric, _ in PEN_METRICS:
            pts = []
            for p in rates:
                sub = [r for r in rows if r["controller"] == c and r["penetration"] == p]
                if sub:
                    m, ci = controller_means(sub, c, metric)
                    pts.append((p, m, ci))
            out[c][metric] = pts
    return out


def plot_penetration(data, title: str, path_stem: Path) -> list[Path]:
    plt = _plt()
    fig, axes = plt.subplots(1, len(PEN_METRICS), figsize=(4.6 * len(PEN_METRICS), 3.6))
    for ax, (metric, label) in zip(axes, PEN_METRICS, strict=True):
        for c, series in data.items():
            pts = series[metric]
            if not pts:
                continue
            ps, ms, cis = zip(*pts, strict=True)
            cis = [0.0 if math.isnan(x) else x for x in cis]
            ax.errorbar(ps, ms, yerr=cis, marker="o", capsize=3, label=short_name(c))
        ax.set_xlabel("CAV penetration rate p")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title + " (bars: 95 % interval over seeds)", fontsize=10)
    return save(fig, path_stem)

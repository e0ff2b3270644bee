"""The reward/PPO search as a Pareto figure: every trial's best held-out evaluation (EMS travel
time against CAV travel time), the non-dominated front, and idle, shockwave and the oracle on
the same held-out settings and seeds. Reads a search's ``trials.csv`` and ``references.csv``
only (``marl-ems tune`` writes them)."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from marl_ems.analysis.figures import _plt, save

TRIAL_COLUMNS = ("trial", "status", "T_ev", "T_cav", "q", "collisions", "score", "steps")
REFERENCE_COLUMNS = ("controller", "T_ev", "T_cav", "q")
_FLOATS = ("T_ev", "T_cav", "q", "score")
_METRICS = ("T_ev", "T_cav", "q", "human_tt")  # human_tt: searches of several CAVs
Y_LABEL = {"T_cav": "CAV travel time (s)", "human_tt": "humans' mean travel time (s)"}
_INTS = ("collisions", "steps")


def _float(v: str) -> float:
    return math.nan if v.strip() in ("", "nan", "None") else float(v)


def _value(v: str) -> Any:
    """A searched parameter's value: a number where it reads as one, else the text."""
    try:
        f = float(v)
    except ValueError:
        return v
    return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f


def _read(path: Path, required: tuple[str, ...]) -> list[dict[str, str]]:
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in required if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(missing)}")
        return list(reader)


def read_trials(path: str | Path) -> list[dict[str, Any]]:
    """trials.csv rows: trial and status as text, times, q and score as floats (nan where a
    trial never evaluated), collisions and steps as ints, ``param:KEY`` values as numbers or
    text. (``results.read_rows`` would read a trial id or a status as a number or fail.)"""
    out = []
    for n, raw in enumerate(_read(Path(path), TRIAL_COLUMNS), start=2):
        r: dict[str, Any] = dict(raw)
        try:
            for k in _FLOATS:
                r[k] = _float(raw[k])
            r["human_tt"] = _float(raw.get("human_tt", "") or "")
            for k in _INTS:
                f = _float(raw[k])
                r[k] = 0 if math.isnan(f) else int(f)
        except ValueError as e:
            raise ValueError(f"{path}, line {n}: {e}") from None
        for k, v in raw.items():
            if k.startswith("param:"):
                r[k] = _value(v)
        out.append(r)
    return out


def read_references(path: str | Path) -> list[dict[str, Any]]:
    """references.csv rows: controller, T_ev, T_cav, q (and human_tt where written) as floats."""
    out = []
    for n, raw in enumerate(_read(Path(path), REFERENCE_COLUMNS), start=2):
        try:
            out.append({"controller": raw["controller"],
                        **{k: _float(raw.get(k, "") or "") for k in _METRICS}})  # fmt: skip
        except ValueError as e:
            raise ValueError(f"{path}, line {n}: {e}") from None
    return out


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point dominates (minimizing both coordinates), in
    increasing first coordinate. q dominates p when q <= p in both and q < p in one; equal
    points do not dominate each other, so both stay."""
    keep = []
    for i, (a, b) in enumerate(points):
        dominated = any(
            (c <= a and d <= b) and (c < a or d < b) for j, (c, d) in enumerate(points) if j != i
        )
        if not dominated:
            keep.append(i)
    return sorted(keep, key=lambda i: (points[i][0], points[i][1]))


def params_of(trial: dict[str, Any]) -> dict[str, Any]:
    return {k[len("param:") :]: v for k, v in trial.items() if k.startswith("param:")}


def pareto_data(trials_rows: list[dict[str, Any]], ref_rows: list[dict[str, Any]],
                y: str = "T_cav", holds: list[dict[str, Any]] | None = None) -> dict:  # fmt: skip
    """points: the trials with both coordinates (dicts: trial, status, T_ev, T_cav, human_tt,
    q, score, collisions); front: the non-dominated points (minimizing T_ev and ``y``: the CAV's
    travel time, or ``human_tt`` for several CAVs), increasing T_ev; references: controller ->
    its metrics; best: the trial of lowest finite score (or None); counts: n_trials (all rows)
    and by_status; y: the second coordinate; varying: the ``param:`` keys whose values differ
    between the trials; holds: the scripted hold:T points given (controller and metrics, in T's
    order), drawn as one family."""
    keys = ("trial", "status", "T_ev", "T_cav", "human_tt", "q", "score", "collisions")
    points = [
        {k: t.get(k, math.nan) for k in keys}
        for t in trials_rows
        if not (math.isnan(t["T_ev"]) or math.isnan(t.get(y, math.nan)))
    ]
    idx = pareto_front([(p["T_ev"], p[y]) for p in points])
    scored = [t for t in trials_rows if not math.isnan(t["score"])]
    best = min(scored, key=lambda t: (t["score"], str(t["trial"]))) if scored else None
    by_status: dict[str, int] = {}
    for t in trials_rows:
        by_status[t["status"]] = by_status.get(t["status"], 0) + 1
    refs = {r["controller"]: {k: r.get(k, math.nan) for k in _METRICS} for r in ref_rows}
    keys = sorted({k for t in trials_rows for k in t if k.startswith("param:")})
    varying = [k for k in keys if len({str(t.get(k)) for t in trials_rows}) > 1]
    return {"points": points, "front": [points[i] for i in idx], "references": refs,
            "best": best, "n_trials": len(trials_rows), "by_status": by_status, "y": y,
            "varying": varying, "holds": list(holds or [])}  # fmt: skip


_REF_STYLE = {
    "idle": ("s", "#7f7f7f"),
    "shockwave": ("D", "#1f77b4"),
    "oracle": ("*", "#2ca02c"),
    "platoon_split": ("^", "#9467bd"),
}


def trial_label(trial: dict[str, Any], keys: Iterable[str] | None = None, width: int = 44) -> str:
    """A trial as a reader names it: ``trial 8`` (Tune's number, not the run's hash prefix
    ``bdf2b_``) and its searched values by short keys (``nu2 0.3, lr 0.000859``); with
    ``keys`` (``param:...`` names, e.g. ``pareto_data``'s ``varying``) only those."""
    import re

    tid = str(trial.get("trial", "?"))
    m = re.search(r"(?:^|_)(\d+)$", tid)
    name = f"trial {int(m.group(1))}" if m else f"trial {tid}"
    params = params_of(trial)
    if keys is not None:
        wanted = {k.removeprefix("param:") for k in keys}
        params = {k: v for k, v in params.items() if k in wanted}
    short = {"learning_rate": "lr", "ent_coef": "ent", "gae_lambda": "lambda",
             "n_epochs": "epochs", "target_kl": "kl"}  # fmt: skip
    parts = []
    for k, v in sorted(params.items()):
        key = k.rsplit(".", 1)[-1]
        key = short.get(key, key)
        parts.append(f"{key} {v:.3g}" if isinstance(v, float) else f"{key} {v}")
    if not parts:
        return name
    lines, line = [], f"{name} ("
    for k, part in enumerate(parts):  # broken between values, never inside one
        part += ")" if k == len(parts) - 1 else ","
        if len(line) + 1 + len(part) > width and not line.endswith("("):
            lines.append(line)
            line = part
        else:
            line = f"{line}{'' if line.endswith('(') else ' '}{part}"
    return "\n".join([*lines, line])


def _plot_holds(ax, holds: list[dict[str, Any]], y: str) -> None:
    """The hold:T family as a line through its points in T's order, the end points' T named."""
    if not holds:
        return
    xs, ys = [h["T_ev"] for h in holds], [h[y] for h in holds]
    ts = [h["controller"].split(":", 1)[1] for h in holds]
    ax.plot(xs, ys, "-o", ms=3.5, lw=0.9, color="#8c564b", alpha=0.85, zorder=2,
            label=f"hold:T, T = {ts[0]}-{ts[-1]} s ({len(holds)})")  # fmt: skip
    for i in {0, len(holds) - 1}:
        ax.annotate(f"T {ts[i]}", (xs[i], ys[i]), textcoords="offset points", xytext=(-4, -10),
                    fontsize=7, color="#8c564b", ha="right")  # fmt: skip


def plot_pareto(data: dict, title: str, path_stem: Path) -> list[Path]:
    """The search's figure (``pareto_data``): trials as dots, the non-dominated front as a
    step line, the best-scored trial circled and named (``trial_label``), the references
    (idle, shockwave, oracle, ...) as labelled markers; a footnote under the x-axis label says
    what the times average. PNG and SVG at ``path_stem``; returns the paths."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    y = data.get("y", "T_cav")
    pts = data["points"]
    if pts:
        ax.scatter([p["T_ev"] for p in pts], [p[y] for p in pts], s=14, color="#ff7f0e",
                   alpha=0.6, label=f"trials ({len(pts)})")  # fmt: skip
    front = data["front"]
    if front:
        ax.step([p["T_ev"] for p in front], [p[y] for p in front], where="post",
                color="#d62728", lw=1.6, label="non-dominated front")  # fmt: skip
    best = data.get("best")
    if best is not None and not (math.isnan(best["T_ev"]) or math.isnan(best.get(y, math.nan))):
        ax.scatter([best["T_ev"]], [best[y]], s=90, facecolors="none", edgecolors="k",
                   lw=1.4, label=f"best score: {trial_label(best, data.get('varying'))}")  # fmt: skip
    _plot_holds(ax, [h for h in data.get("holds", [])
                     if not (math.isnan(h["T_ev"]) or math.isnan(h.get(y, math.nan)))], y)  # fmt: skip
    for name, ref in data["references"].items():
        if math.isnan(ref["T_ev"]) or math.isnan(ref[y]):
            continue
        marker, color = _REF_STYLE.get(name, ("o", "k"))
        ax.scatter([ref["T_ev"]], [ref[y]], marker=marker, s=70, color=color, zorder=3,
                   label=name)  # fmt: skip
        ax.annotate(name, (ref["T_ev"], ref[y]), textcoords="offset points",
                    xytext=(6, 4), fontsize=8, color=color)  # fmt: skip
    ax.set_xlabel("EMS travel time (s)")
    ax.set_ylabel(Y_LABEL.get(y, y))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best", framealpha=0.75)  # points under it stay visible
    ax.set_title(title, fontsize=9)
    # The footnote under the x-axis label (placed from its drawn box: never over it).
    fig.draw_without_rendering()
    box = ax.xaxis.label.get_window_extent(fig.canvas.get_renderer())
    to_fig = fig.transFigure.inverted()
    _, y0 = to_fig.transform((0, box.y0 - 4))
    x1, _ = to_fig.transform((ax.get_window_extent().x1, 0))
    fig.text(x1, y0, "held-out settings (mean over settings and eval seeds)", ha="right",
             va="top", fontsize=7, color="0.35")  # fmt: skip
    return save(fig, path_stem)

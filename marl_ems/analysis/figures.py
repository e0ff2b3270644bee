"""Figures from result files only (episodes.csv rows, trajectory .npz files); never SUMO.

Every figure is written as PNG and SVG. The data behind each figure comes from a pure function
(``heatmap_data``, ``time_space_data``) so tests can check cells, signs and marks directly.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.summary import TIME_METRICS, compare

METRIC_LABEL = {
    "T_cav": "CAV travel time",
    "T_ev": "EMS travel time",
    "q": "throughput",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path_stem: Path) -> list[Path]:
    """Write ``fig`` as PNG and SVG (``path_stem`` plus the suffix) and close it; point labels
    (annotations) that would print over another text are moved apart first
    (``separate_labels``). Returns the paths."""
    separate_labels(fig)
    path_stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for ext in ("png", "svg"):  # appended: a stem like x_16.5_46 keeps its ".5_46"
        p = path_stem.with_name(f"{path_stem.name}.{ext}")
        fig.savefig(p, dpi=130, bbox_inches="tight")
        out.append(p)
    _plt().close(fig)
    return out


# --- text labels: what is drawn, where, and overlaps ----------------------------------------


def _renderer(fig):
    if not hasattr(fig.canvas, "get_renderer"):  # a closed figure: draw it with Agg again
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        FigureCanvasAgg(fig)
    fig.draw_without_rendering()  # lays out ticks, legends and texts as a save would
    return fig.canvas.get_renderer()


def drawn_texts(fig) -> list:
    """The figure's text artists that are drawn: titles, axis and colorbar labels, tick labels
    of the ticks inside the view, legend entries, annotations and free texts (empty or
    invisible ones left out)."""
    from matplotlib.text import Text

    ticks, drawn = set(), []
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            lo, hi = sorted(axis.get_view_interval())
            eps = 1e-9 * max(1.0, abs(hi - lo))
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                labels = (tick.label1, tick.label2)
                ticks.update(labels)
                if lo - eps <= tick.get_loc() <= hi + eps and tick.get_visible():
                    drawn += [t for t in labels if t.get_visible() and t.get_text().strip()]
    for t in fig.findobj(Text):
        if t in ticks or not t.get_visible() or not t.get_text().strip():
            continue
        drawn.append(t)
    return drawn


def text_overlaps(fig, pad: float = 0.0) -> list[tuple[str, str]]:
    """Pairs of drawn texts (``drawn_texts``) whose rendered bounding boxes overlap (by more
    than ``pad`` pixels each way), as their strings: a figure whose labels print over each
    other gives a non-empty list."""
    r = _renderer(fig)
    boxes = [(t.get_text(), t.get_window_extent(r)) for t in drawn_texts(fig)]
    out = []
    for i, (a, ba) in enumerate(boxes):
        for b, bb in boxes[i + 1 :]:
            w = min(ba.x1, bb.x1) - max(ba.x0, bb.x0)
            h = min(ba.y1, bb.y1) - max(ba.y0, bb.y0)
            if w > pad and h > pad:
                out.append((a, b))
    return out


def separate_labels(fig, max_tries: int = 40) -> None:
    """Move point labels (annotations placed by an offset in points) so that none prints over
    another text of the figure: each, from the lowest up, tries offsets a line height above and
    below its place, nearest first. Labels that cannot be freed keep their place."""
    from matplotlib.text import Annotation

    if not any(isinstance(t, Annotation) for ax in fig.axes for t in ax.texts):
        return  # nothing to place (heatmaps, time-space diagrams): no layout pass
    r = _renderer(fig)
    labels = [t for t in drawn_texts(fig)
              if isinstance(t, Annotation) and t.anncoords == "offset points"]  # fmt: skip
    if not labels:
        return
    fixed = [t.get_window_extent(r) for t in drawn_texts(fig) if t not in labels]
    placed: list = []
    px_per_pt = fig.dpi / 72.0

    def free(bb) -> bool:
        return not any(
            min(bb.x1, o.x1) - max(bb.x0, o.x0) > 0 and min(bb.y1, o.y1) - max(bb.y0, o.y0) > 0
            for o in fixed + placed
        )

    for t in sorted(labels, key=lambda t: t.get_window_extent(r).y0):
        bb = t.get_window_extent(r)
        dx, dy = t.xyann
        step = (bb.height + 1.0) / px_per_pt  # a line, in points
        for k in range(max_tries + 1):
            shift = 0.0 if k == 0 else step * ((k + 1) // 2) * (1 if k % 2 else -1)
            moved = bb.translated(0, shift * px_per_pt)
            if free(moved):
                t.xyann = (dx, dy + shift)
                placed.append(moved)
                break
        else:
            placed.append(bb)


# --- heatmaps ------------------------------------------------------------------------------


# --- setting labels ------------------------------------------------------------------------


def _same(a: float, b: float) -> bool:
    # Placed positions are printed to 0.1 m: closer than that reads as the requested value.
    return abs(a - b) < 0.05


def value_label(requested: float, placed: Iterable[float], unit: str = " m") -> str:
    """``-191 m (placed -187.3 m)``: the paper's value, and where the start state put the
    vehicle when that differs (several placed values, e.g. from different rows, are all named)."""
    others = sorted({round(p, 1) for p in placed if not math.isnan(p) and not _same(p, requested)})
    text = f"{requested:g}{unit}"
    if others:
        text += " (placed " + " / ".join(f"{p:g}{unit}" for p in others) + ")"
    return text


def placed_values(
    rows: list[dict[str, Any]], x_a_req: float, d_req: float
) -> tuple[list[float], list[float]]:
    """Placed x_a and d of the rows that asked for (x_a_req, d_req)."""
    xs, ds = [], []
    for r in rows:
        if _same(r.get("x_a_req", r["x_a"]), x_a_req) and _same(r.get("d_req", r["d"]), d_req):
            xs.append(float(r["x_a"]))
            ds.append(float(r["d"]))
    return xs, ds


def setting_label(rows: list[dict[str, Any]], x_a_req: float, d_req: float) -> str:
    """``x_a = -191 m (placed -187.3 m), d = 8.5 m``: how reports and figures name a setting."""
    xs, ds = placed_values(rows, x_a_req, d_req)
    return f"x_a = {value_label(x_a_req, xs)}, d = {value_label(d_req, ds)}"


# --- heatmaps ------------------------------------------------------------------------------


@dataclass
class HeatmapData:
    x_a: list[float]  # columns: the requested (paper's) values
    d: list[float]  # rows: the requested values
    pct: np.ndarray  # (len(d), len(x_a)), nan where no setting
    significant: np.ndarray  # bool, same shape
    metric: str
    controller: str
    reference: str
    x_labels: list[str] = field(default_factory=list)  # with the placed value where it differs
    d_labels: list[str] = field(default_factory=list)


def heatmap_data(
    rows: list[dict[str, Any]], controller: str, reference: str, metric: str
) -> HeatmapData:
    """% better than the reference per (x_a, d) cell: positive = ``controller`` is better.
    Cells sit at the requested setting, so the paper's grid reads as the paper's.

    ``rows``: a sweep's rows (``marl_ems.evaluate(...)``'s, or ``read_rows`` of an
    episodes.csv) holding both controllers; ``metric``: ``T_cav``, ``T_ev`` or ``q``. Draw it
    with ``plot_heatmap``."""
    cells = compare(rows, controller, reference, TIME_METRICS.get(metric, metric))
    req = [(c.x_a if math.isnan(c.x_a_req) else c.x_a_req,
            c.d if math.isnan(c.d_req) else c.d_req) for c in cells]  # fmt: skip
    xs = sorted({round(a, 3) for a, _ in req})
    ds = sorted({round(d, 3) for _, d in req})
    pct = np.full((len(ds), len(xs)), np.nan)
    sig = np.zeros((len(ds), len(xs)), dtype=bool)
    placed_x: dict[float, list[float]] = {x: [] for x in xs}
    placed_d: dict[float, list[float]] = {d: [] for d in ds}
    for c, (a, d) in zip(cells, req, strict=True):
        i, j = ds.index(round(d, 3)), xs.index(round(a, 3))
        pct[i, j] = c.pct
        sig[i, j] = c.significant
        placed_x[xs[j]].append(c.x_a)
        placed_d[ds[i]].append(c.d)
    x_labels = [value_label(x, placed_x[x], "") for x in xs]
    d_labels = [value_label(d, placed_d[d], "") for d in ds]
    return HeatmapData(xs, ds, pct, sig, metric, controller, reference, x_labels, d_labels)


def short_name(controller: str) -> str:
    """ "DRL" for a scenario's shipped single-CAV policy, "DRL (name)" for other bundles."""
    if not controller.startswith("rl:"):
        return controller
    name = Path(controller[3:]).name
    return "DRL" if name in ("paper_1x1", "paper_1x2") else f"DRL ({name})"


HEATMAP_CMAP = "RdBu"  # diverging and colour-blind safe (ColorBrewer): red worse, blue better


def _nice_ceil(v: float) -> float:
    step = 5.0 if v <= 50 else 10.0 if v <= 200 else 50.0
    return step * math.ceil(v / step - 1e-9)


def heatmap_scale(
    pct: np.ndarray, floor: float = 5.0, spread: float = 2.5
) -> tuple[float, np.ndarray]:
    """The colour scale's half-range ``lim`` (the scale is [-lim, +lim] %) and the cells it
    clips. The scale covers every cell (rounded up to a multiple of 5 %, at least
    ``floor``) unless the largest cell exceeds ``spread`` times the 95th percentile of the
    cells' sizes: then it covers that percentile and the cells beyond are clipped (the figure
    outlines them and prints their values)."""
    finite = np.abs(pct[np.isfinite(pct)])
    if not finite.size:
        return floor, np.zeros(pct.shape, dtype=bool)
    top, p95 = float(finite.max()), max(floor, float(np.percentile(finite, 95)))
    lim = _nice_ceil(max(floor, top)) if top <= spread * p95 else _nice_ceil(p95)
    with np.errstate(invalid="ignore"):
        clipped = np.isfinite(pct) & (np.abs(pct) > lim)
    return lim, clipped


def unevenly_spaced(values: list[float]) -> bool:
    """Whether sorted category values are unevenly spaced (an axis of them is not to scale)."""
    v = np.sort(np.asarray(values, dtype=float))
    if len(v) < 3:
        return False
    gaps = np.diff(v)
    return bool(np.ptp(gaps) > 1e-6 * max(1.0, float(np.abs(v).max())))


def plot_heatmap(data: HeatmapData, title: str, path_stem: Path) -> list[Path]:
    """% better than the reference per (x_a, d) cell (``heatmap_data``), positive = better,
    on a diverging colour-blind-safe map whose scale covers the cells (or outlines the cells
    it clips, ``heatmap_scale``); n.s. marks cells within the seed-to-seed 95 % interval;
    axes of unevenly spaced values say so. PNG and SVG at ``path_stem``; returns the paths."""
    import textwrap

    from matplotlib.patches import Rectangle

    plt = _plt()
    width = max(4.2, 1.6 + 0.85 * len(data.x_a))
    fig, ax = plt.subplots(figsize=(width, 1.9 + 0.55 * len(data.d)))
    lim, clipped = heatmap_scale(data.pct)
    im = ax.imshow(np.ma.masked_invalid(data.pct), cmap=HEATMAP_CMAP, vmin=-lim, vmax=lim,
                   origin="lower", aspect="auto")  # fmt: skip
    x_labels = data.x_labels or [f"{x:g}" for x in data.x_a]
    d_labels = data.d_labels or [f"{d:g}" for d in data.d]
    ax.set_xticks(range(len(data.x_a)), x_labels, rotation=45, ha="right", rotation_mode="anchor")
    ax.set_yticks(range(len(data.d)), d_labels)
    x_note = "\n(grid values as columns, unevenly spaced)" if unevenly_spaced(data.x_a) else ""
    d_note = "\n(rows unevenly spaced)" if unevenly_spaced(data.d) else ""
    ax.set_xlabel("x_a: CAV distance to stop line 1 at t0 (m; negative: downstream)" + x_note)
    ax.set_ylabel("d: EMS distance to stop line 1 (m)" + d_note)
    for i in range(len(data.d)):
        for j in range(len(data.x_a)):
            v = data.pct[i, j]
            if math.isnan(v):
                continue
            mark = "" if data.significant[i, j] else "\n(n.s.)"
            dark = abs(v) > 0.6 * lim
            ax.text(j, i, f"{round(v):+d}%{mark}", ha="center", va="center", fontsize=7,
                    color="white" if dark else "black")  # fmt: skip
            if clipped[i, j]:
                ax.add_patch(Rectangle((j - 0.46, i - 0.46), 0.92, 0.92, fill=False, lw=1.4,
                                       ls="--", edgecolor="black"))  # fmt: skip
    finite = data.pct[np.isfinite(data.pct)]
    low, high = bool((finite < -lim).any()), bool((finite > lim).any())
    extend = {(True, True): "both", (True, False): "min", (False, True): "max"}.get((low, high),
                                                                                   "neither")  # fmt: skip
    cb = fig.colorbar(im, ax=ax, extend=extend)
    label = f"% better than {short_name(data.reference)}"
    if clipped.any():
        label += f"\n(dashed cells lie beyond +-{lim:g} %)"
    cb.set_label(label)
    ax.set_title(textwrap.fill(title, max(40, int(width * 12))), fontsize=9)
    return save(fig, path_stem)


# --- time-space diagrams -------------------------------------------------------------------


@dataclass
class TimeSpaceData:
    time: np.ndarray
    signals: list[str]
    tracks: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # id -> (t, distance, lane)
    stop_lines: list[float]  # distance downstream of the corridor entrance
    entrance_x: float
    controller: str
    x_a: float  # placed (the recorded episode's)
    d: float
    x_a_req: float = math.nan  # requested, when the caller knows it (panel titles name both)
    d_req: float = math.nan


def time_space_data(npz_path: str | Path, stop_line_x: list[float], entrance_x: float = 175.0,
                    lane: int = 1, requested: tuple[float, float] | None = None) -> TimeSpaceData:  # fmt: skip
    """Trajectories of the vehicles that were in ``lane`` (the CAV's, left) at some time, plus
    the EMS vehicle in any lane; distance is measured downstream from the corridor entrance.
    ``requested``: the (x_a, d) the sweep asked for, so titles can name it beside the placed."""
    z = np.load(npz_path, allow_pickle=False)
    ids = [str(v) for v in z["vehicle_ids"]]
    time = z["time"]
    tracks: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    step, veh, x, ln = z["step"], z["vehicle"], z["x"], z["lane"]
    for k, vid in enumerate(ids):
        m = veh == k
        if vid != "ems" and not np.any(ln[m] == lane):
            continue
        tracks[vid] = (time[step[m]], entrance_x - x[m].astype(float), ln[m])
    req = requested if requested is not None else (math.nan, math.nan)
    return TimeSpaceData(time, [str(s) for s in z["signals"]], tracks,
                         [entrance_x - s for s in stop_line_x], entrance_x,
                         str(z["controller"]), float(z["x_a"]), float(z["d"]),
                         float(req[0]), float(req[1]))  # fmt: skip


_SIGNAL_COLOR = {"G": "#2ca02c", "y": "#ffbf00", "r": "#d62728"}


def plot_time_space(
    panels: list[TimeSpaceData], title: str, path_stem: Path, lane: int = 1
) -> list[Path]:
    """Time-space diagram, one panel per recorded episode (``time_space_data``, e.g. one per
    controller at one setting): distance from the corridor entrance against time of the
    vehicles in ``lane`` (grey), the CAV (orange) and the EMS vehicle (pink; dashed while in
    the other lane); bands on each stop line: the corridor signal (green, yellow, red).
    PNG and SVG at ``path_stem``; returns the paths."""
    plt = _plt()
    fig, axes = plt.subplots(
        1, len(panels), figsize=(5.2 * len(panels), 4.2), sharey=True, squeeze=False
    )
    for ax, p in zip(axes[0], panels, strict=True):
        for vid, (t, dist, ln) in p.tracks.items():
            if vid == "ems" or vid.startswith("cav_"):
                continue
            sel = ln == lane
            ax.plot(np.where(sel, t, np.nan), np.where(sel, dist, np.nan), color="0.55", lw=0.7)
        for vid, (t, dist, _) in p.tracks.items():
            if vid.startswith("cav_"):
                ax.plot(t, dist, color="#ff7f0e", lw=2.4, label="CAV" if vid == "cav_0" else None)
        if "ems" in p.tracks:
            t, dist, ln = p.tracks["ems"]
            other = ln != lane
            ax.plot(np.where(other, t, np.nan), np.where(other, dist, np.nan), color="#e377c2",
                    lw=2.0, ls="--", label="EMS (right lane)")  # fmt: skip
            ax.plot(np.where(~other, t, np.nan), np.where(~other, dist, np.nan), color="#e377c2",
                    lw=2.2, label="EMS (left lane)")  # fmt: skip
        for k, y in enumerate(p.stop_lines):
            states = [s[k] if len(s) > k else "r" for s in p.signals]
            start = 0
            for i in range(1, len(states) + 1):
                if i == len(states) or states[i] != states[start]:
                    t0 = p.time[start - 1] if start > 0 else 0.0
                    ax.plot([t0, p.time[i - 1]], [y, y], color=_SIGNAL_COLOR.get(states[start], "k"),
                            lw=5, solid_capstyle="butt")  # fmt: skip
                    start = i
        if math.isnan(p.x_a_req):
            where = f"x_a = {p.x_a:g} m, d = {p.d:g} m"
        else:
            where = f"x_a = {value_label(p.x_a_req, [p.x_a])}, d = {value_label(p.d_req, [p.d])}"
        ax.set_title(f"{short_name(p.controller)}  ({where})", fontsize=9)
        ax.set_xlabel("time since t0 (s)")
        ax.set_xlim(0, min(float(p.time[-1]), 60.0))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("distance from the corridor entrance (m)")
    axes[0][0].legend(fontsize=7, loc="upper left")
    fig.suptitle(title + " (bands: corridor signal at each stop line)", fontsize=10)
    return save(fig, path_stem)

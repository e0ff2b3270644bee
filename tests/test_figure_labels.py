"""Every figure kind is drawn and fails when two of its text labels print over each other
(their rendered bounding boxes, matplotlib's get_window_extent with the figure's renderer);
the heatmap's colour scale covers its cells or marks the ones it clips; the Pareto figure
names trials readably. Heatmaps, signal and Pareto figures from hand-made and shipped result
files; time-space diagrams from a real SUMO sweep."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from marl_ems.analysis import figures, pareto
from marl_ems.analysis.figures import (
    HeatmapData,
    heatmap_scale,
    plot_heatmap,
    text_overlaps,
    unevenly_spaced,
)

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def drawn(monkeypatch):
    """Figures as they were saved (figures.save and pareto's import of it watched), with
    the text labels that overlap in each, after save's own placement."""
    out: dict[str, list[tuple[str, str]]] = {}
    original = figures.save

    def watch(fig, path_stem):
        paths = original(fig, path_stem)
        out[path_stem.name] = text_overlaps(fig)
        out.setdefault("_figs", []).append(fig)
        return paths

    monkeypatch.setattr(figures, "save", watch)
    monkeypatch.setattr(pareto, "save", watch)
    return out


def no_overlaps(drawn: dict) -> dict:
    return {k: v for k, v in drawn.items() if k != "_figs" and v}


def test_the_overlap_check_sees_labels_on_top_of_each_other():
    plt = figures._plt()
    fig, ax = plt.subplots()
    ax.text(0.5, 0.5, "fixed")
    ax.text(0.5, 0.5, "preempt")
    ax.text(0.1, 0.9, "alone")
    assert text_overlaps(fig) == [("fixed", "preempt")]
    plt.close(fig)


def test_point_labels_are_moved_apart_when_saved(tmp_path):
    plt = figures._plt()
    fig, ax = plt.subplots()
    for name in ("fixed", "preempt", "DRL (paper_1x2_signals_tls)"):
        ax.scatter([1.0], [2.0])
        ax.annotate(name, (1.0, 2.0), textcoords="offset points", xytext=(5, 4))
    assert len(text_overlaps(fig)) == 3
    figures.save(fig, tmp_path / "f")
    assert text_overlaps(fig) == []


def _heatmap(pct: np.ndarray, x_a: list[float], d: list[float]) -> HeatmapData:
    sig = np.isfinite(pct) & (np.abs(pct) > 3)
    return HeatmapData(x_a, d, pct, sig, "T_cav", "rl:/x/paper_1x2", "shockwave",
                       [f"{x:g}" for x in x_a], [f"{v:g}" for v in d])  # fmt: skip


def test_heatmaps_scale_and_labels(drawn, tmp_path):
    from marl_ems.config import load_scenario

    cfg = load_scenario("paper_1x2")
    xs = sorted({float(a) for a, _ in cfg.evaluation.grid})
    ds = sorted({float(b) for _, b in cfg.evaluation.grid})
    rng = np.random.default_rng(0)
    pct = rng.uniform(-11, 11, (len(ds), len(xs)))
    pct[0, 0] = -24.0  # the cell: the scale must reach it
    lim, clipped = heatmap_scale(pct)
    assert lim >= 24.0 and not clipped.any()
    plot_heatmap(_heatmap(pct, xs, ds), "paper_1x2: CAV travel time, % DRL better than "
                 "shockwave (n.s.: within the seed-to-seed 95 % interval)", tmp_path / "h1")  # fmt: skip
    # an outlier far beyond the rest: the scale keeps the rest readable, the cell is marked
    pct2 = pct.copy()
    pct2[1, 2] = -240.0
    lim2, clipped2 = heatmap_scale(pct2)
    assert lim2 < 240.0 and clipped2[1, 2] and (clipped2 == (np.abs(pct2) > lim2)).all()
    plot_heatmap(_heatmap(pct2, xs, ds), "clipped", tmp_path / "h2")
    # one column and one row: the smallest figure
    plot_heatmap(_heatmap(np.array([[-3.0]]), [1.0], [16.0]), "paper_1x1: EMS travel time, % "
                 "DRL better than oracle (n.s.: within the interval)", tmp_path / "h3")  # fmt: skip
    assert no_overlaps(drawn) == {}
    h1, h2 = drawn["_figs"][0], drawn["_figs"][1]
    assert h1.axes[0].images[0].get_cmap().name == "RdBu"
    assert unevenly_spaced(xs) and "unevenly spaced" in h1.axes[0].get_xlabel()
    assert "beyond" in h2.axes[1].get_ylabel()  # the colour bar says what dashed cells are
    assert any(p.get_linestyle() == "--" for p in h2.axes[0].patches)


def test_signal_figure_labels_of_equal_points(drawn, tmp_path):
    """The issue's case: a learned signal policy equal to the plan puts its label on the same
    point as fixed's, next to preempt's."""
    from test_analysis_signals import hand_rows, write

    from marl_ems.analysis.signals import plot_signals

    rs = hand_rows()
    rs += [dict(r, signal_controller="rl:/x/paper_1x2_signals_tls") for r in rs
           if r["signal_controller"] == "fixed"]  # fmt: skip
    rs += [dict(r, signal_controller="preempt_late", T_ev=r["T_ev"] + 0.2,
                T_ev_c=r["T_ev_c"] + 0.2) for r in rs if r["signal_controller"] == "preempt"]  # fmt: skip
    plot_signals(write(tmp_path, rs), "paper_1x2_signals: EMS time against the cross street's "
                 "delay", tmp_path / "sig")  # fmt: skip
    assert no_overlaps(drawn) == {}


@pytest.mark.parametrize("scen", ["paper_1x1", "paper_1x2"])
def test_shipped_pareto_figures(drawn, tmp_path, scen):
    from marl_ems.analysis.pareto import (
        pareto_data,
        plot_pareto,
        read_references,
        read_trials,
        trial_label,
    )

    search = ROOT / "train" / "search" / scen
    if not (search / "trials.csv").exists():
        pytest.skip(f"no shipped search for {scen}")
    refs = read_references(search / "references.csv")
    # the report's figure carries the hold:T family: points spread along it, labelled ends
    sw = next(r for r in refs if r["controller"] == "shockwave")
    holds = [{"controller": f"hold:{t}", "T_ev": sw["T_ev"] + 0.1 * k, "T_cav": sw["T_cav"] - k,
              "human_tt": math.nan, "q": math.nan} for k, t in enumerate((4, 14, 30))]  # fmt: skip
    data = pareto_data(read_trials(search / "trials.csv"), refs, holds=holds)
    plot_pareto(data, f"{scen}: search trials, EMS vs CAV travel time (held-out settings)",
                tmp_path / "pareto")  # fmt: skip
    assert no_overlaps(drawn) == {}
    fig = drawn["_figs"][0]
    texts = [t.get_text() for t in fig.legends[0].get_texts()] if fig.legends else [
        t.get_text() for t in fig.axes[0].get_legend().get_texts()]  # fmt: skip
    best = next(t for t in texts if t.startswith("best score"))
    assert "trial " in best and data["best"]["trial"] not in best  # a number, not the hash
    assert trial_label({"trial": "bdf2b_00008", "param:ppo.learning_rate": 0.000859}) == (
        "trial 8 (lr 0.000859)"
    )
    # the footnote sits under the x-axis label
    r = fig.canvas.get_renderer()
    note = next(t for t in fig.texts if t.get_text().startswith("held-out settings"))
    assert note.get_window_extent(r).y1 <= fig.axes[0].xaxis.label.get_window_extent(r).y0


def test_hand_made_pareto_with_close_references(drawn, tmp_path):
    from marl_ems.analysis.pareto import pareto_data, plot_pareto

    trials = [{"trial": f"abcde_{i:05d}", "status": "TERMINATED", "T_ev": 20.0 + i,
               "T_cav": 30.0 - i, "q": 1800.0, "score": float(i), "collisions": 0,
               "param:reward.nu1": 0.1 * i} for i in range(6)]  # fmt: skip
    refs = [{"controller": c, "T_ev": 21.0 + k * 0.05, "T_cav": 27.0, "q": math.nan,
             "human_tt": math.nan} for k, c in enumerate(("idle", "shockwave", "oracle"))]  # fmt: skip
    plot_pareto(pareto_data(trials, refs), "t", tmp_path / "p")
    assert no_overlaps(drawn) == {}


@pytest.mark.slow
def test_time_space_figure_of_a_real_sweep(drawn, tmp_path):
    from marl_ems import evaluate
    from marl_ems.analysis.figures import plot_time_space, time_space_data
    from marl_ems.config import load_scenario
    from marl_ems.results import trajectory_path

    cfg = load_scenario("paper_1x2")
    controllers = ["idle", "shockwave"]
    rows = evaluate("paper_1x2", controllers, grid=[(-191.0, 8.5)], seeds=1, out=tmp_path,
                    record=[0])  # fmt: skip
    assert len(rows) == 2
    stop_x = [0.0, -cfg.stop_line_gap]
    panels = [time_space_data(trajectory_path(tmp_path / "paper_1x2", c, 0, 0), stop_x,
                              cfg.network.approach_length, requested=(-191.0, 8.5))
              for c in controllers]  # fmt: skip
    title = ("paper_1x2, x_a = -191 m (placed -187.3 m), d = 8.5 m: left-lane vehicles, CAV "
             "and EMS vehicle")  # fmt: skip
    plot_time_space(panels, title, tmp_path / "ts2")
    plot_time_space(panels[:1], title, tmp_path / "ts1")
    assert no_overlaps(drawn) == {}

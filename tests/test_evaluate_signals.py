"""evaluate --signal-controllers on real SUMO: one row per (controller, signal controller),
the signals' columns, resume by the full key, and the inputs refused."""

from __future__ import annotations

import pytest

from marl_ems.evaluate import evaluate
from marl_ems.results import read_rows


def test_every_pair_a_row_with_the_signals_columns(tmp_path):
    path = evaluate("paper_1x2_signals", ["idle", "shockwave"], grid="1,61", seeds=1,
                    workers=2, out=tmp_path, progress=False,
                    signal_controllers=["fixed", "preempt"])  # fmt: skip
    rows = read_rows(path)
    pairs = {(r["controller"], r["signal_controller"]) for r in rows}
    assert pairs == {("idle", "fixed"), ("idle", "preempt"), ("shockwave", "fixed"),
                     ("shockwave", "preempt")}  # fmt: skip
    header = path.read_text().splitlines()[0].split(",")
    assert header[:3] == ["scenario", "controller", "signal_controller"]
    by = {(r["controller"], r["signal_controller"]): r for r in rows}
    for r in rows:
        assert r["cross_delay"] > 0 and r["refused_advances"] == 0
    # d = 61 m: under the plan the EMS vehicle misses the green at signal 2; preemption holds
    # it (the scenario file's measured 80 s vs 37 s)
    assert by[("idle", "preempt")]["T_ev_c"] < by[("idle", "fixed")]["T_ev_c"] - 10
    assert by[("idle", "preempt")]["preemptions"] >= 1 and by[("idle", "fixed")]["preemptions"] == 0
    # a rerun with one more signal controller runs only its rows
    evaluate("paper_1x2_signals", ["idle", "shockwave"], grid="1,61", seeds=1, workers=2,
             out=tmp_path, progress=False, signal_controllers=["fixed", "preempt", "max_pressure"])  # fmt: skip
    import json

    manifest = json.loads((path.parent / "manifest.json").read_text())
    assert manifest["rows_run"] == 2 and manifest["rows_total"] == 6
    assert manifest["signal_controllers"] == ["fixed", "preempt", "max_pressure"]


def test_signal_controllers_refused_where_they_cannot_run(tmp_path):
    with pytest.raises(ValueError, match="has no signal agents"):
        evaluate("paper_1x1", ["idle"], grid="1,16", seeds=1, out=tmp_path, progress=False,
                 signal_controllers=["preempt"])  # fmt: skip
    with pytest.raises(ValueError, match="unknown signal controller 'shockwave'"):
        evaluate("paper_1x1_signals", ["idle"], grid="1,16", seeds=1, out=tmp_path,
                 progress=False, signal_controllers=["shockwave"])  # fmt: skip


def test_default_signal_controller_is_the_plan(tmp_path):
    path = evaluate("paper_1x1_signals", ["idle"], grid="1,16", seeds=1, workers=1,
                    out=tmp_path, progress=False)  # fmt: skip
    (row,) = read_rows(path)
    assert row["signal_controller"] == "fixed"

"""The signal-CAV study (marl_ems.analysis.signals): its table, figure and answers on a small
hand-made result file (hand-computed numbers), one real small sweep through the report's
section, and model cards of signal-scenario bundles (a signal policy and its CAV partner)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from marl_ems.analysis.signals import (
    label,
    pair_stats,
    paired_diff,
    plot_signals,
    shipped_bundles,
    signals_paragraph,
    signals_table,
)
from marl_ems.results import read_rows, rows_to_csv

T = 4.303  # Student-t 97.5 % quantile, 2 degrees of freedom (3 seeds)


def row(cav, sig, setting, seed, T_ev, cross_delay, T_cav=20.0, preemptions=0.0, refused=0.0):
    return dict(scenario="paper_1x2_signals", controller=cav, signal_controller=sig,
                setting=setting, x_a_req=1.0, d_req=16.0 + setting, seed=seed, x_a=1.0,
                d=16.0 + setting, sumo_seed=seed, steps=240, T_ev=T_ev, T_ev_c=T_ev, T_cav=T_cav,
                T_cav_c=T_cav, cross_delay=cross_delay, preemptions=preemptions,
                refused_advances=refused, collisions=0)  # fmt: skip


def hand_rows() -> list[dict]:
    """2 settings x 3 seeds. idle+fixed: T_ev 40/42/44 (setting 0) and 60/62/64 (setting 1);
    preempt takes 10, 11, 9 s off (seeds 0, 1, 2) and adds 100, 120, 80 veh s of cross delay,
    firing in setting 1 only; the shockwave CAV takes 4 s off under the plan and 3, 2, 4 s
    more under preempt (cross delay +50 there)."""
    rs = []
    for seed, (pre_cut, pre_cost, sw_cut) in enumerate(((10, 100, 3), (11, 120, 2), (9, 80, 4))):
        for setting, base in ((0, 40.0), (1, 60.0)):
            t = base + 2 * seed
            fired = float(setting == 1)
            rs += [
                row("idle", "fixed", setting, seed, t, 1000.0),
                row("idle", "preempt", setting, seed, t - pre_cut, 1000.0 + pre_cost,
                    preemptions=fired, refused=2.0),
                row("shockwave", "fixed", setting, seed, t - 4, 1000.0, T_cav=30.0),
                row("shockwave", "preempt", setting, seed, t - pre_cut - sw_cut, 1050.0,
                    T_cav=30.0, preemptions=fired),
            ]  # fmt: skip
    return rs


def write(tmp_path, rs, name="episodes.csv"):
    path = tmp_path / name
    path.write_text(rows_to_csv(rs, list(rs[0])))
    return read_rows(path)  # through the reader the report uses


@pytest.fixture
def rows(tmp_path):
    return write(tmp_path, hand_rows())


def test_pair_means_and_intervals(rows):
    s = {(x["cav"], x["signal"]): x for x in pair_stats(rows)}
    assert list(s) == [("idle", "fixed"), ("idle", "preempt"), ("shockwave", "fixed"),
                       ("shockwave", "preempt")]  # fmt: skip
    # idle + fixed: per-seed grid means 50, 52, 54
    assert s["idle", "fixed"]["T_ev_c"] == pytest.approx(52.0)
    assert s["idle", "fixed"]["T_ev_c_ci"] == pytest.approx(T * 2.0 / math.sqrt(3))
    # idle + preempt: per-seed means 40, 41, 45
    assert s["idle", "preempt"]["T_ev_c"] == pytest.approx(42.0)
    assert s["idle", "preempt"]["T_ev_c_ci"] == pytest.approx(
        T * np.std([40, 41, 45], ddof=1) / math.sqrt(3)
    )
    assert s["idle", "preempt"]["cross_delay"] == pytest.approx(1100.0)
    assert s["idle", "preempt"]["preemptions"] == pytest.approx(0.5)  # one of two settings
    assert s["idle", "preempt"]["refused_advances"] == pytest.approx(2.0)
    assert s["shockwave", "fixed"]["T_cav_c"] == pytest.approx(30.0)
    assert s["idle", "fixed"]["episodes"] == 6 and s["idle", "fixed"]["seeds"] == 3


def test_paired_differences(rows):
    d = paired_diff(rows, ("idle", "preempt"), ("idle", "fixed"), "T_ev_c")
    assert (d.mean, d.seeds, d.settings) == (pytest.approx(-10.0), 3, 2)
    assert d.ci == pytest.approx(T * 1.0 / math.sqrt(3))  # cuts 10, 11, 9
    assert d.pct == pytest.approx(-10.0 / 52.0 * 100) and d.significant
    sw = paired_diff(rows, ("shockwave", "preempt"), ("idle", "preempt"), "T_ev_c")
    assert sw.mean == pytest.approx(-3.0) and sw.ci == pytest.approx(T / math.sqrt(3))
    cost = paired_diff(rows, ("idle", "preempt"), ("idle", "fixed"), "cross_delay")
    assert cost.mean == pytest.approx(100.0) and cost.ci == pytest.approx(T * 20 / math.sqrt(3))


def test_table_lines(rows):
    lines = signals_table(rows)
    assert lines[0].startswith("| CAV controller | signal controller | T_ev (s) | T_cav (s) |")
    assert len(lines) == 2 + 4
    idle_pre = next(ln for ln in lines if ln.startswith("| idle | preempt |"))
    ci = T * np.std([40, 41, 45], ddof=1) / math.sqrt(3)
    assert f"| 42.0 +- {ci:.1f} |" in idle_pre and "| 1100 +- " in idle_pre
    assert "| 0.50 +- 0.00 | 2.00 +- 0.00 | 0 |" in idle_pre


def test_paragraph_follows_the_numbers(rows, tmp_path):
    text = "\n".join(signals_paragraph(rows))
    ci1 = T / math.sqrt(3)
    assert f"preempt alone changes it by -10.0 +- {ci1:.1f} s (-19 %)" in text
    assert "the shockwave CAV alone under the plan by -4.0 +- 0.0 s (-8 %)" in text
    # the largest cut: shockwave + preempt, 13 s each seed; preempt alone gives 10 of it
    assert "The largest cut is shockwave with preempt (13.0 s); of it, preempt alone 77 %." in text
    assert f"The shockwave CAV under preempt: -3.0 +- {ci1:.1f} s" in text and "(faster)" in text
    assert f"preempt with idle CAVs +100 +- {T * 20 / math.sqrt(3):.0f} veh s (+10 %)" in text
    assert "Preemption fired in 6 of 12 episodes under preempt." in text
    # change one number of the file: the sentence changes with it
    rs = hand_rows()
    for r in rs:
        if (r["controller"], r["signal_controller"]) == ("shockwave", "preempt"):
            r["T_ev_c"] = next(x["T_ev_c"] for x in rs if x["controller"] == "idle"
                               and x["signal_controller"] == "preempt"
                               and (x["setting"], x["seed"]) == (r["setting"], r["seed"]))  # fmt: skip
        if (r["controller"], r["signal_controller"], r["seed"]) == ("idle", "preempt", 0):
            r["cross_delay"] = 1400.0  # +400 instead of +100 in seed 0
    text2 = "\n".join(signals_paragraph(write(tmp_path, rs, "changed.csv")))
    assert "The shockwave CAV under preempt: +0.0 +- 0.0 s (+0 %) against idle CAVs (no " \
           "difference beyond the interval)" in text2  # fmt: skip
    assert "preempt with idle CAVs +200 +- " in text2  # (400 + 120 + 80) / 3
    for r in rs:  # preempt now slows the EMS vehicle down: it has no share of the cut
        if r["signal_controller"] == "preempt":
            r["T_ev_c"] += 15.0
    text3 = "\n".join(signals_paragraph(write(tmp_path, rs, "slower.csv")))
    assert "preempt alone changes it by +5.0 +- " in text3
    assert "The largest cut is shockwave with fixed (4.0 s); of it, preempt alone none (it is " \
           "slower)." in text3  # fmt: skip


def test_one_seed_says_so(tmp_path):
    rs = [r for r in hand_rows() if r["seed"] == 0]  # idle + preempt: 30 and 50 s
    text = "\n".join(signals_paragraph(write(tmp_path, rs)))
    assert "-10.0 s (-20 %; one seed, no interval)" in text and "undecided with one seed" in text
    assert "| 40.0 | 20.0 | 1100 |" in next(ln for ln in signals_table(read_rows(tmp_path / "episodes.csv"))
                              if ln.startswith("| idle | preempt |"))  # fmt: skip


def test_never_fired_and_no_base(tmp_path):
    rs = [dict(r, preemptions=0.0) for r in hand_rows()]
    assert "(it never fired: there it ran as the plan)" in "\n".join(
        signals_paragraph(write(tmp_path, rs))
    )
    rs = [r for r in hand_rows() if r["controller"] != "idle"]
    assert "base: absent" in signals_paragraph(write(tmp_path, rs, "b.csv"))[0]


def test_figure_written(rows, tmp_path):
    paths = plot_signals(rows, "study", tmp_path / "fig")
    assert [p.suffix for p in paths] == [".png", ".svg"]
    assert all(p.stat().st_size > 1000 for p in paths)


def test_labels_and_missing_bundles(tmp_path):
    assert label("rl:/x/train/policies/paper_1x2_signals_joint/cav") == (
        "DRL (paper_1x2_signals_joint/cav)"
    )
    assert label("rl:/x/paper_1x2_signals_tls") == "DRL (paper_1x2_signals_tls)"
    assert label("preempt") == "preempt"
    cav, tls, notes = shipped_bundles(tmp_path)
    assert cav == [] and tls == [] and len(notes) == 3
    assert all("shipped yet" in n for n in notes)


# --- real SUMO ----------------------------------------------------------------------------


def test_section_from_a_real_sweep(tmp_path):
    """Two settings (one held-out, one where the EMS vehicle arrives after the green), one
    seed: the section's table and answers carry the sweep's numbers."""
    from marl_ems.analysis.signals import signals_section
    from marl_ems.signal_study import run_signal_study

    info = run_signal_study(tmp_path / "results", quick=True, workers=2,
                            cavs=["idle", "shockwave"], signals=["fixed", "preempt"],
                            grids={"held_out": [(8.5, 23.5)], "late": [(1.0, 61.0)]},
                            policies=tmp_path / "none")  # fmt: skip
    lines, figs = signals_section(info, tmp_path / "report" / "figures")
    text = "\n".join(lines)
    assert text.startswith("## Signals and CAVs (paper_1x2_signals)")
    assert text.count("### ") == 2 and len(figs) == 4 and all(f.exists() for f in figs)
    assert len(re.findall(r"^\| (idle|shockwave) \| (fixed|preempt) \|", text, re.M)) == 8
    late = read_rows(info["csv"]["late"])
    assert len(late) == 4 and {r["signal_controller"] for r in late} == {"fixed", "preempt"}
    t_ev = next(r["T_ev_c"] for r in late if (r["controller"], r["signal_controller"]) ==
                ("idle", "fixed"))  # fmt: skip
    late_text = text.split("### Arrivals after the green", 1)[1]
    assert f"the EMS travel time is {t_ev:.1f} s" in late_text
    fired = sum(1 for r in late if r["signal_controller"] == "preempt" and r["preemptions"] > 0)
    assert f"Preemption fired in {fired} of 2 episodes" in late_text
    assert "No `" in text  # the shipped bundles' notes (none under the given folder)


def _random_bundle(folder, kind, partner_cfg_name="paper_1x2_signals", seed=0):
    """A real bundle (random weights) of either kind for paper_1x2_signals, exported as the
    RLlib trainer exports its policies."""
    import torch

    from marl_ems.config import load_scenario
    from marl_ems.ems_corridor_v0 import EmsCorridorEnv
    from marl_ems.observations import observation_features
    from marl_ems.policy import export_bundle
    from marl_ems.trainers.config import load_train_config
    from marl_ems.trainers.run import bundle_meta

    scfg = load_scenario(partner_cfg_name)
    tcfg = load_train_config("train/configs/paper_1x2_signals.yaml")
    g = torch.Generator().manual_seed(seed)
    if kind == "tls":
        env = EmsCorridorEnv(scfg)
        space = env.observation_space("tls_0")
        obs = (list(env.signal_observation_features), space.low, space.high)
        n_in, n_out = space.shape[0], 2
    else:
        obs, n_in, n_out = None, len(observation_features(scfg)), 1
    state = {}
    for net in ("policy_net", "value_net"):
        state[f"mlp_extractor.{net}.0.weight"] = torch.randn(8, n_in, generator=g) * 0.3
        state[f"mlp_extractor.{net}.0.bias"] = torch.zeros(8)
    state["action_net.weight"] = torch.randn(n_out, 8, generator=g)
    state["action_net.bias"] = torch.zeros(n_out)
    state["value_net.weight"] = torch.randn(1, 8, generator=g)
    state["value_net.bias"] = torch.zeros(1)
    if kind == "cav":
        state["log_std"] = torch.zeros(1)
    meta = bundle_meta(tcfg, scfg, 1000, 12.0, folder.parent / "run")
    meta["training"].update(backend="rllib")
    action = "argmax of a categorical over Discrete(2) (signals: 0 keep, 1 advance)"
    return export_bundle(state, folder, {**meta, "policy_id": kind, "kind": kind}, scfg,
                         observation=obs, action=action if kind == "tls" else None)  # fmt: skip


def test_model_cards_of_a_joint_pair(tmp_path):
    """A signal bundle's card evaluates it as the signal controller next to fixed and preempt
    (idle, shockwave and its CAV partner); the partner's card evaluates the CAV under fixed,
    preempt and the signal partner. One setting, one seed."""
    from marl_ems.cards import write_model_card

    tls = _random_bundle(tmp_path / "joint" / "tls", "tls")
    cav = _random_bundle(tmp_path / "joint" / "cav", "cav", seed=1)
    grids = {"held_out": [(8.5, 23.5)]}
    card = write_model_card(tls, seeds=1, workers=2, grids=grids).read_text()
    assert card.startswith("# Model card: `tls` (paper_1x2_signals, signal policy)")
    assert "RLlib PPO" in card and "MLP 8 tanh" in card and "no kind frozen" in card
    assert f"trained together with: `{cav}`" in card
    rows = read_rows(tls / "evaluation" / "held_out" / "paper_1x2_signals" / "episodes.csv")
    assert {(r["controller"], r["signal_controller"]) for r in rows} == {
        (c, s) for c in ("idle", "shockwave", f"rl:{cav}") for s in (f"rl:{tls}", "fixed", "preempt")
    }  # fmt: skip
    assert "| idle | DRL (joint/tls) |" in card and "- vs preempt, idle CAVs: EMS time " in card
    ev = next(r["T_ev_c"] for r in rows if (r["controller"], r["signal_controller"])
              == ("idle", f"rl:{tls}"))  # fmt: skip
    assert f"| idle | DRL (joint/tls) | {ev:.1f} |" in card
    card = write_model_card(cav, seeds=1, workers=2, grids=grids).read_text()
    assert "(paper_1x2_signals, CAV policy)" in card and f"together with: `{tls}`" in card
    assert "- vs shockwave, signals preempt: EMS time " in card
    assert "- vs idle, signals DRL (joint/tls): " in card
    meta = json.loads((cav / "evaluation" / "held_out" / "paper_1x2_signals" /
                       "manifest.json").read_text())  # fmt: skip
    assert meta["signal_controllers"] == ["fixed", "preempt", f"rl:{tls}"]


def test_card_says_whether_the_selection_saw_the_late_settings():
    from marl_ems.cards import _late_selection

    def meta(grid: str) -> dict:
        return {"training": {"train_config": {"eval_grid": grid, "eval_seeds": 3}}}

    assert _late_selection(meta("held_out")) == ("outside the training's selection settings")
    assert _late_selection(meta("held_out;1,61;40,53.5")) == (
        "the training selected on 2 of these 6 settings, with its first 3 seeds: not "
        "independent of the selection"
    )


def test_selection_notes_name_the_settings_a_policy_was_selected_on(tmp_path):
    from marl_ems.signal_study import selection_notes

    def bundle(name: str, grid: str) -> str:
        folder = tmp_path / name
        folder.mkdir()
        (folder / "policy.json").write_text(json.dumps(
            {"training": {"train_config": {"eval_grid": grid, "eval_seeds": 3}}}))  # fmt: skip
        return f"rl:{folder}"

    grids = {"held_out": "held_out", "late": [(1.0, 61.0), (40.0, 53.5), (16.0, 61.0)]}
    notes = selection_notes([bundle("a", "held_out;1,61;40,53.5"), bundle("b", "1,16")], grids)
    assert notes == [
        "DRL (a) was selected during training on 10 of 10 held_out and 2 of 3 late settings "
        "(its first 3 seeds): its rows there are not independent of its selection."
    ]

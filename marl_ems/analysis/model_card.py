"""Model cards for shipped policies: how the bundle was trained and how it does on the
scenario's default grid against the shockwave controller, the unassisted baseline and the
oracle (``marl-ems card --policy train/policies/paper_1x2``). A bundle of a scenario with
signal agents (a signal policy, ``"kind": "tls"``, or a CAV policy trained next to signals)
is evaluated in CAV controller x signal controller pairs instead (``write_signal_card``).

The card's sweeps are run by ``marl_ems.cards`` (``write_model_card``, what ``marl-ems card``
runs); the functions here write the card from the bundle's metadata and the rows those sweeps
leave."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from marl_ems.results import atomic_write_text, read_rows
from marl_ems.summary import controller_means, fmt, same_rows, summary_table


def update_words(train_config: dict) -> str:
    """Which PPO update trained a bundle (``ppo.update``; SB3's own before the key existed)."""
    if (train_config.get("ppo") or {}).get("update", "sb3") == "fast":
        return "marl-ems's PPO update, SB3's arithmetic bit for bit"
    return "stable-baselines3 update"


def _count(n: Any, noun: str) -> str:
    """``1 seed``, ``5 seeds`` (``? seeds`` where not known)."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _value(v: Any) -> str:
    """A setting's value as text, not JSON: numbers as written (0.0003, 61), lists in
    brackets, the pairs of a list of settings in parentheses ([(8.5, 23.5), (16, 31)])."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    if v is None:
        return "none"
    if isinstance(v, list | tuple):
        if v and all(isinstance(x, list | tuple) for x in v):
            return "[" + ", ".join("(" + ", ".join(_value(y) for y in x) + ")" for x in v) + "]"
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return _settings(v)
    return str(v)


def _settings(d: dict[str, Any], sep: str = " = ", prefix: str = "") -> str:
    """Settings as a reader's list (`start.x_a` = [-200, 40], ...: nested keys dotted, each
    in backticks), not a JSON dict; ``none`` for an empty one."""
    items = []
    for k, v in d.items():
        if isinstance(v, dict) and v:
            items.append(_settings(v, sep, f"{prefix}{k}."))
        else:
            items.append(f"`{prefix}{k}`{sep}{_value(v)}")
    return ", ".join(items) or "none"


def _criterion(search: dict[str, Any]) -> str:
    if search.get("selection", "paper") == "penetration":
        return ("EMS travel time, the humans' mean travel time no higher than under the shockwave "
                "controller")  # fmt: skip
    tol = 100 * float(search.get("ems_tolerance", 0.01))
    return (f"the paper's criterion (EMS travel time within {tol:g} % of the shockwave "
            "controller's, then CAV travel time)")  # fmt: skip


def search_lines(search: str | os.PathLike) -> list[str]:
    """Markdown: the ``marl-ems tune`` search that chose the config (size, best trial)."""
    from marl_ems.analysis.pareto import read_trials

    search = Path(search)
    trials = read_trials(search / "trials.csv")
    meta = (
        json.loads((search / "search.json").read_text())
        if (search / "search.json").exists()
        else {}
    )
    status: dict[str, int] = {}
    for t in trials:
        status[t["status"]] = status.get(t["status"], 0) + 1
    done = [t for t in trials if not math.isnan(t["score"])]
    best = min(done, key=lambda t: t["score"]) if done else None
    steps = sum(t["steps"] for t in trials)
    wall = sum(float(t.get("wall_s") or 0) for t in trials if t.get("wall_s") not in ("", "nan"))
    lines = [
        f"Search: `{meta.get('command', 'marl-ems tune')}` ({search}/trials.csv): {len(trials)} "
        f"trials ({', '.join(f'{n} {k}' for k, n in sorted(status.items()))}), {steps:,} training "
        f"steps, {wall / 60:.0f} min of trial wall time, selected on the held-out settings "
        f"{_value(meta.get('search', {}).get('held_out', ''))} by {_criterion(meta.get('search', {}))}.",
    ]
    if best:
        params = {k[len("param:") :]: v for k, v in best.items() if k.startswith("param:")}
        lines += ["", f"Best trial `{best['trial']}` (score {best['score']:.2f}, T_ev "
                  f"{best['T_ev']:.2f} s, T_cav {best['T_cav']:.2f} s): {_settings(params)}."]  # fmt: skip
    return lines


def seed_sections(seed_search: str | os.PathLike, tables: dict[str, list[dict[str, Any]]]
                  ) -> list[str]:  # fmt: skip
    """Every training seed of the config against shockwave: on the default grid
    (``tables["default"]``), and on the scenario's test set where it has one
    (``tables["test"]``); the tables of ``marl_ems.cards.seed_tables``."""
    from marl_ems.analysis.seeds import seed_lines

    lines: list[str] = []
    lines += ["## Every training seed of the config (default grid, against shockwave)", "",
              f"The seeds in `{seed_search}`, each seed's best held-out policy:", "",
              *seed_lines(tables["default"]), ""]  # fmt: skip
    if tables.get("test") is not None:
        lines += ["## Every training seed on the test set (settings and seeds no selection "
                  "saw)", "", *seed_lines(tables["test"], "test set (evaluation.test)"), ""]  # fmt: skip
    return lines


def write_card(policy: str | os.PathLike, meta: dict[str, Any], sweep: dict[str, Any],
               seeds: int, search: str | os.PathLike | None = None,
               seed_search: str | os.PathLike | None = None,
               seed_tables: dict[str, list[dict[str, Any]]] | None = None,
               notes: str = "") -> Path:  # fmt: skip
    """``policy``/MODEL_CARD.md from the bundle's metadata (``meta``, its policy.json) and the
    card's sweep (``sweep``: ``csv``, the ``rl`` name, the ``others`` compared, the
    ``agents_over`` settings and ``took``, as ``marl_ems.cards.card_sweep`` gives them); with
    ``search`` the ``marl-ems tune`` search that chose its config, with ``seed_search`` and
    ``seed_tables`` every training seed of that config (``seed_sections``)."""
    policy = Path(policy)
    scen = meta["scenario"]["name"]
    tr = meta["training"]
    run = _run_dir(tr, policy)
    run_meta = json.loads((run / "run.json").read_text()) if (run / "run.json").exists() else {}
    rows, rl = read_rows(Path(sweep["csv"])), sweep["rl"]
    lines = [f"# Model card: `{policy.name}` ({scen})", ""]
    lines += _training_lines(tr, meta, run_meta)
    agents_over = sweep["agents_over"]
    lines += [
        f"## Evaluation on the default grid ({_count(len({r['setting'] for r in rows}), 'setting')} x "
        f"{_count(seeds, 'seed')}" + (f", {_settings(agents_over)}" if agents_over else "") + ")",
        "",
        f"Command: `marl-ems card --policy {policy} --seeds {seeds}` ({sweep['took']}). "
        "Means over the grid with 95 % intervals over seeds; travel times censored at the 120 s "
        "window for a vehicle that never passed.",
        "",
        *_evaluation_table(rows, rl, sweep["others"]),
        *_against_shockwave(rows, rl),
    ]  # fmt: skip
    if search:
        lines += ["## The search that chose the config", "", *search_lines(search), ""]
    if seed_search:
        lines += seed_sections(seed_search, seed_tables or {"default": []})
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    lines += [f"Results: `{sweep['csv']}`.", ""]
    path = policy / "MODEL_CARD.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def _training_lines(
    tr: dict[str, Any], meta: dict[str, Any], run_meta: dict[str, Any]
) -> list[str]:
    """The card's opening paragraph and its Training section."""
    beat = tr.get("first_beats_shockwave_wall_s") or run_meta.get("first_beats_shockwave_wall_s")
    return [
        f"Shared-policy PPO ({update_words(tr['train_config'])}, marl-ems rollout workers), "
        "MLP 3 x 32 tanh "
        "for policy and value, trained on the scenario with (x_a, d) sampled per episode from "
        f"the training ranges: {_settings(tr['train_config'].get('scenario_overrides', {}))}.",
        "",
        "## Training",
        "",
        f"- command: `{_command(tr.get('command') or run_meta.get('command', ''))}`",
        f"- total steps: {tr['total_steps']:,} (CAV-row steps), workers: {tr['workers']}, seed: {tr['seed']}",
        f"- wall time: {tr['wall_s'] / 60:.1f} min on {meta['versions']['platform']} "
        f"({os.cpu_count()} CPUs), SUMO {meta['versions']['eclipse-sumo']}, torch {meta['versions']['torch']}",
        f"- git commit at training: `{meta['git_commit']}`",
        "- time to quality (first held-out evaluation that beat the shockwave controller's mean "
        "CAV travel time at equal EMS travel time): "
        + (f"{beat / 60:.1f} min" if beat else "not reached during training"),
        f"- this bundle: {tr.get('selected_by', 'the final policy')}",
        f"- PPO settings: {_settings(tr['train_config']['ppo'])}",
        "",
    ]  # fmt: skip


def _evaluation_table(rows: list[dict[str, Any]], rl: str, others: list[str]) -> list[str]:
    """Means with 95 % intervals over seeds, collisions and vehicles not passed, a row each."""
    lines = ["| controller | T_ev (s) | T_cav (s) | q (veh/h/lane) | collisions | EMS not passed | CAV not passed |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in (rl, *others):
        cells = []
        for m in ("T_ev_c", "T_cav_c", "q"):
            mean, ci = controller_means(rows, c, m)
            cells.append(f"{fmt(mean)} +- {fmt(ci)}" if not math.isnan(ci) else fmt(mean))
        mine = [r for r in rows if r["controller"] == c]
        coll = sum(int(r.get("collisions", 0) or 0) for r in mine) if c != "oracle" else "n/a"
        ev = sum(1 for r in mine if not r.get("ems_passed", True))
        cv = sum(1 for r in mine if not r.get("cav_passed", True))
        name = c
        if c == rl:
            name = ("DRL (this policy; every row equals idle's: it drives as a human)"
                    if same_rows(rows, rl, "idle") else "DRL (this policy)")  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {coll} | {ev} | {cv} |")
    return lines


def _against_shockwave(rows: list[dict[str, Any]], rl: str) -> list[str]:
    s = summary_table(rows, rl, "shockwave")
    return [
        "",
        "Against the shockwave controller (per-setting % of the seed means, averaged over the grid; "
        "positive = better):",
        "",
        f"- CAV travel time: {fmt(s['T_cav_pct_mean'], '+.1f')} % (better in {s['T_cav_better_settings']} of {s['settings']} settings; "
        f"25 % or more better in {s['T_cav_25pct_settings']})",
        f"- EMS travel time: {fmt(s['T_ev_pct_mean'], '+.1f')} % (better in {s['T_ev_better_settings']} of {s['settings']})",
        f"- throughput: {fmt(s['q_pct_mean'], '+.1f')} % (better in {s['q_better_settings']} of {s['settings']})",
        f"- collisions: {s['collisions']}",
        "",
        "The paper's bar: EMS travel time within a few percent of the shockwave controller while "
        "lowering CAV travel time and raising throughput in most settings, with zero collisions.",
        "",
    ]  # fmt: skip


# --- bundles of scenarios with signal agents ------------------------------------------------


def partner_bundle(policy: Path, kind: str) -> Path | None:
    """The other half of a jointly trained pair (``NAME/cav`` next to ``NAME/tls``), if shipped."""
    if policy.name not in ("cav", "tls"):
        return None
    other = policy.parent / ("tls" if kind == "cav" else "cav")
    return other if (other / "SHA256SUMS").exists() else None


def late_selection_text(train_config: dict[str, Any],
                        seen: set[tuple[float, float]] | None) -> str:  # fmt: skip
    """Whether the training's selection (its ``eval_grid``, whose settings on the scenario are
    ``seen``; None where it does not parse there) saw the late settings."""
    from marl_ems.analysis.signals import LATE_GRID

    if seen is None:
        return f"the training selected on `{train_config.get('eval_grid')}`"
    n = len(seen & {tuple(map(float, p)) for p in LATE_GRID})
    if not n:
        return "outside the training's selection settings"
    return (
        f"the training selected on {n} of these {len(LATE_GRID)} settings, with its first "
        f"{_count(train_config.get('eval_seeds', '?'), 'seed')}: not independent of the selection"
    )


def _run_dir(tr: dict[str, Any], policy: Path) -> Path:
    """The bundle's run folder: recorded relative to the bundle ('..': the bundle lies in
    its run; older bundles recorded an absolute path)."""
    run = Path(tr.get("run", "") or "..")
    return run if run.is_absolute() else policy / run


def _command(command: str) -> str:
    """A recorded command as the card shows it; a Ray worker's command line (what older tune
    trials recorded, with a node's address) is no way to rerun the run, nor to be shipped."""
    if not command:
        return "see run.json"
    if "default_worker.py" in command or "--node-ip-address" in command:
        return "a Ray Tune trial's: the marl-ems train command of its row in trials.csv"
    return command


def _run_command(tr: dict[str, Any], policy: Path) -> str:
    run = _run_dir(tr, policy) / "run.json"
    if tr.get("run") and run.exists():
        return _command(json.loads(run.read_text()).get("command", ""))
    return "see run.json"


def _trained_lines(meta: dict[str, Any], kind: str, partner: Path | None,
                   policy: Path = Path(".")) -> list[str]:  # fmt: skip
    """What the bundle is and how it was trained (either backend's bundle)."""
    from marl_ems.resources import shown_path

    tr = meta["training"]
    tc = tr.get("train_config", {})
    arch = meta.get("architecture", {})
    layers = " x ".join(str(n) for n in arch.get("pi", [])) or "?"
    backend = tr.get("backend", "sb3")
    how = ("RLlib PPO (one policy per agent kind, mapped by "
           f"{_settings(tc.get('rllib', {}).get('policy_mapping', {}), ' -> ')})" if backend == "rllib"
           else f"shared-policy PPO ({update_words(tc)}, marl-ems rollout workers)")  # fmt: skip
    what = (f"A signal policy (kind tls): one network shared by every signal agent (tls_*), "
            f"{arch.get('action', 'keep / advance')}; the env enforces minimum green, yellow and "
            "maximum green whatever it asks." if kind == "tls" else
            "A CAV policy (kind cav) trained on a scenario whose signals are agents.")  # fmt: skip
    frozen = tc.get("frozen") or {}
    others = (f"the other kinds held by controllers ({_settings(frozen, ': ')})" if frozen
              else "no kind frozen (every kind learned)")  # fmt: skip
    beat = tr.get("first_beats_shockwave_wall_s")
    lines = [
        what, "",
        f"Trained with {how}, MLP {layers} tanh, on `{meta['scenario']['name']}` with "
        f"{others}; (x_a, d) sampled per episode from the training ranges "
        f"{_settings(tc.get('scenario_overrides', {}))}.", "",
        "## Training", "",
        f"- command: `{_command(tr['command']) if tr.get('command') else _run_command(tr, policy)}`",
        f"- total steps: {tr['total_steps']:,} (agent steps), workers: {tr.get('workers')}, "
        f"seed: {tr.get('seed')}",
        f"- wall time: {tr['wall_s'] / 60:.1f} min on {meta['versions']['platform']}, SUMO "
        f"{meta['versions'].get('eclipse-sumo')}, torch {meta['versions'].get('torch')}",
        f"- git commit at training: `{meta.get('git_commit')}`",
        f"- held-out selection: `{tc.get('selection', 'paper')}`; this bundle: "
        f"{tr.get('selected_by', 'the final policy')}; first held-out evaluation that met the "
        "selection's bar: " + (f"{beat / 60:.1f} min" if beat else "not reached during training"),
        f"- trained together with: `{shown_path(partner)}`" if partner else "- trained together with: "
        "no partner bundle shipped next to it",
        f"- PPO settings: {_settings(tc.get('ppo', {}))}",
        "",
    ]  # fmt: skip
    return lines


def _comparison_lines(rows: list[dict[str, Any]], rl: str, kind: str) -> list[str]:
    """Seed-paired differences of this policy against the scripted ones it replaces."""
    from marl_ems.analysis.signals import _diff_text, label, paired_diff

    have = {(r["controller"], r["signal_controller"]) for r in rows}
    out = []
    if kind == "tls":
        cavs = sorted({c for c, _ in have}, key=lambda c: (c != "idle", c != "shockwave", c))
        for ref in ("fixed", "preempt"):
            for c in cavs:
                if (c, rl) in have and (c, ref) in have:
                    ev = paired_diff(rows, (c, rl), (c, ref), "T_ev_c")
                    cd = paired_diff(rows, (c, rl), (c, ref), "cross_delay")
                    out.append(f"- vs {ref}, {label(c)} CAVs: EMS time {_diff_text(ev, 's')}, "
                               f"cross delay {_diff_text(cd, 'veh s', '.0f')}")  # fmt: skip
    else:
        sigs = sorted({s for _, s in have}, key=lambda s: (s != "fixed", s != "preempt", s))
        for ref in ("shockwave", "idle"):
            for s in sigs:
                if (rl, s) in have and (ref, s) in have:
                    ev = paired_diff(rows, (rl, s), (ref, s), "T_ev_c")
                    cv = paired_diff(rows, (rl, s), (ref, s), "T_cav_c")
                    out.append(f"- vs {ref}, signals {label(s)}: EMS time {_diff_text(ev, 's')}, "
                               f"CAV time {_diff_text(cv, 's')}")  # fmt: skip
    return out


def write_signal_card(policy: str | os.PathLike, meta: dict[str, Any],
                      evaluations: list[dict[str, Any]], seeds: int, cavs: list[str],
                      signals: list[str], partner: Path | None = None, notes: str = "",
                      late_note: str = "") -> Path:  # fmt: skip
    """``policy``/MODEL_CARD.md of a bundle of a scenario with signal agents, from its metadata
    and its sweeps (``evaluations``: per grid its ``name``, ``csv`` and ``took``, as
    ``marl_ems.cards.signal_card`` runs them with the CAV controllers ``cavs`` and the signal
    controllers ``signals``; ``partner``: the jointly trained bundle). Per grid: the study's
    table, its answers and this policy's paired differences. ``late_note``: whether the
    training's selection saw the ``late`` grid's settings."""
    from marl_ems.analysis.signals import signals_paragraph, signals_table, study_rows

    policy = Path(policy)
    scen = meta["scenario"]["name"]
    kind = meta.get("kind", "cav")
    rl = f"rl:{policy}"
    what = "signal policy" if kind == "tls" else "CAV policy"
    lines = [f"# Model card: `{policy.name}` ({scen}, {what})", "",
             *_trained_lines(meta, kind, partner, policy)]  # fmt: skip
    for ev in evaluations:
        name = ev["name"]
        rows = study_rows(Path(ev["csv"]), cavs, signals)
        n_set = len({r["setting"] for r in rows})
        where = ("the held-out settings (the training selected on these: not independent of "
                 "the selection)" if name == "held_out" else f"`{name}`")  # fmt: skip
        if name == "late":
            where = "arrivals after the green (d 53.5-61 m, " + late_note + ")"
        lines += [f"## Evaluation: {where}, {_count(n_set, 'setting')} x {_count(seeds, 'seed')}", "",
                  f"Command: `marl-ems card --policy {policy} --seeds {seeds}` ({ev['took']}). Means "
                  "over the settings with 95 % intervals over seeds; travel times censored at "
                  "the 120 s window; cross delay: the cross street's stopped delay per episode.",
                  "", *signals_table(rows), "",
                  "This policy against the scripted controllers (paired over settings and "
                  "seeds; negative = less time or delay):", "",
                  *_comparison_lines(rows, rl, kind), "", *signals_paragraph(rows)]  # fmt: skip
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    lines += ["Results: " + ", ".join(f"`{ev['csv']}`" for ev in evaluations) + ".", ""]
    path = policy / "MODEL_CARD.md"
    atomic_write_text(path, "\n".join(lines))
    return path

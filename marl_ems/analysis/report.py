"""The report of ``marl-ems reproduce``: figures, ``report/index.md`` and a self-contained
``report/index.html``, written from result folders only (``write_report``).

The sweeps it reads (the default sweeps of both paper scenarios with the shipped policies, the
shockwave controller, the unassisted baseline and the oracle; the search's hold:T family; the
penetration and signal studies) are run by ``marl_ems.reproduce``; a single setting's
time-space diagram (``marl-ems timespace``) by ``marl_ems.timespace``.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import math
import os
import time
from pathlib import Path
from typing import Any

from marl_ems.analysis.figures import (
    heatmap_data,
    plot_heatmap,
    plot_time_space,
    setting_label,
    short_name,
    time_space_data,
)
from marl_ems.analysis.objectives import (
    AUDITS,
    audit_lines,
    objectives_markdown,
    read_audit,
)
from marl_ems.analysis.paper_claims import (
    EMS_KEPT_PCT,
    WAIT_RATIO,
    claims_markdown,
    claims_overview,
    paper_claims_table,
)
from marl_ems.analysis.pareto import (
    params_of,
    pareto_data,
    plot_pareto,
    read_references,
    read_trials,
)
from marl_ems.resources import shown_path, train_dir
from marl_ems.results import atomic_write_text, read_rows, trajectory_path
from marl_ems.summary import (
    TIME_METRICS,
    controller_means,
    evaluation_means,
    fmt,
    same_rows,
    summary_table,
)
from marl_ems.versions import provenance

NAMED = ((1.0, 16.0), (-191.0, 8.5))  # the paper's Fig. 11 and Fig. 12 settings
CLAIMS_NOTE = (
    "Project: DRL vs the shockwave (model-based) controller, positive = DRL better. Grid "
    "claims: per seed, the per-setting % differences averaged over the grid, then the mean and "
    "the 95 % Student-t interval over seeds (the summary below averages the per-setting means "
    "over seeds instead, so it can differ in the last digit). Counts of settings: of the "
    'per-setting means over seeds, with their range over seeds. EMS "kept": the grid mean '
    f'is {EMS_KEPT_PCT:+g} % or better. A CAV "waits" when its travel time is >= '
    f"{WAIT_RATIO:g}x its time driving as a human (idle, same seed). Verdicts test the point "
    "value; \"opposite\" means the project's DRL goes the other way from the paper's."
)


def _safe(name: str) -> str:
    """A figure's file name: letters, digits, '-', '_' and '.' (a policy's label has spaces
    and parentheses, which Markdown image links and shells take apart)."""
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name).strip("_")


def search_path(scenario: str) -> Path:
    """Where a scenario's shipped search (``marl-ems tune``: trials.csv, references.csv) lives."""
    return train_dir() / "search" / scenario


def named_indices(grid: list[tuple[float, float]]) -> list[int]:
    return [i for i, p in enumerate(grid) if tuple(p) in NAMED]


def _baseline_of(info: dict[str, Any]) -> str | None:
    """'idle' when the headline policy's rows equal idle's (it then counts as idle)."""
    learned = [c for c in info["controllers"] if c.startswith("rl:")]
    if not learned:
        return None
    return "idle" if same_rows(read_rows(info["csv"]), learned[0], "idle") else None


def scenario_claims(scen: str, info: dict[str, Any]) -> list[dict[str, Any]]:
    rows = read_rows(info["csv"])
    learned = [c for c in info["controllers"] if c.startswith("rl:")]
    return paper_claims_table(rows, scen, learned[0] if learned else None)


def _hold_s(name: str) -> float:
    """T (s) of a ``hold:T`` controller's name in a results file."""
    return float(name.partition(":")[2])


def search_holds(holds_csv: Path | None, refs: list[dict[str, Any]]) -> tuple[list[dict], str]:
    """(hold:T means on the held-out settings, a note): the points, in T's order, only where
    the sweep's shockwave means are references.csv's (the same settings and seeds)."""
    if holds_csv is None or not Path(holds_csv).exists():
        return [], ""
    rows = read_rows(holds_csv)
    names = sorted({r["controller"] for r in rows if str(r["controller"]).startswith("hold:")},
                   key=_hold_s)  # fmt: skip
    sw = evaluation_means(rows, "shockwave")
    ref = next((r for r in refs if r["controller"] == "shockwave"), None)
    if ref is None or not all(math.isclose(sw[k], ref[k], rel_tol=1e-9, abs_tol=1e-9)
                              for k in ("T_ev", "T_cav")):  # fmt: skip
        return [], (f"The hold:T points are left out: the held-out settings or seeds of "
                    f"`{shown_path(holds_csv)}` are not the search's (its shockwave means differ "
                    "from references.csv's).")  # fmt: skip
    points = [{"controller": n, **evaluation_means(rows, n)} for n in names]
    return points, (f"hold:T (T = {', '.join(f'{_hold_s(n):g}' for n in names)} s: full "
                    "braking while the EMS vehicle is in range and upstream, for at most T s) on "
                    f"the same held-out settings and seeds (`{shown_path(holds_csv)}`).")  # fmt: skip


def search_section(scen: str, search_dir: Path, fig_dir: Path, y: str = "T_cav",
                   holds_csv: Path | None = None) -> tuple[list[str], list[Path]]:  # fmt: skip
    """The search's Pareto figure (EMS time against ``y``: the CAV's time, or ``human_tt`` for
    several CAVs) with the hold:T family where ``holds_csv`` holds it
    (``marl_ems.reproduce.run_search_holds``), trial
    count and best trial, or a line saying none is shipped."""
    lines = ["### Search", ""]
    trials_csv, refs_csv = search_dir / "trials.csv", search_dir / "references.csv"
    if not trials_csv.exists():
        return lines + [f"No search shipped (no `{shown_path(trials_csv)}`).", ""], []
    trials = read_trials(trials_csv)
    refs = read_references(refs_csv) if refs_csv.exists() else []
    holds, holds_note = search_holds(holds_csv, refs)
    data = pareto_data(trials, refs, y=y, holds=holds)
    what = "CAV travel time" if y == "T_cav" else "humans' mean travel time"
    title = f"{scen}: search trials, EMS vs {what} (held-out settings)"
    paths = plot_pareto(data, title, fig_dir / f"{scen}_pareto")
    statuses = ", ".join(f"{n} {k}" for k, n in sorted(data["by_status"].items()))
    lines += [f"{data['n_trials']} trials ({statuses}); {len(data['points'])} with a held-out "
              f"evaluation, {len(data['front'])} on the non-dominated front (lower EMS and CAV "
              "times). Times: mean over the held-out settings and evaluation seeds, censored.", ""]  # fmt: skip
    if not refs:
        lines += [f"No `{shown_path(refs_csv)}`: the figure has no references.", ""]
    best = data["best"]
    if best is not None:
        params = ", ".join(f"`{k}` = {v}" for k, v in sorted(params_of(best).items())) or "none"
        lines += [f"Best trial (lowest score {best['score']:.3g}): `{best['trial']}` "
                  f"({best['status']}, {best['steps']} steps): T_ev {fmt(best['T_ev'], '.1f')} s, "
                  f"T_cav {fmt(best['T_cav'], '.1f')} s, q {fmt(best['q'], '.0f')} veh/h/lane, "
                  f"{best['collisions']} collisions; parameters: {params}.", ""]  # fmt: skip
    reranked = search_dir / "reranked.csv"
    if reranked.exists():
        with open(reranked, newline="", encoding="utf-8") as fh:
            first = next(csv.DictReader(fh), None)
        if first:
            lines += [f"Re-ranked on the scenario's present held-out settings (`marl-ems tune "
                      f"--rerank`, `{shown_path(reranked)}`): best trial `{first['trial']}` (score "
                      f"{float(first['score']):.3g}, T_ev {float(first['T_ev']):.1f} s, T_cav "
                      f"{float(first['T_cav']):.1f} s).", ""]  # fmt: skip
    lines += [f"![{title}](figures/{paths[0].name})", "",
              f"*Each trial of the `marl-ems tune` search: its best held-out evaluation (mean "
              f"over the held-out settings and evaluation seeds), EMS against {what}; the "
              "non-dominated front, the best-scored trial and the references"
              f"{' and the scripted hold:T family' if holds else ''} on the same "
              "settings and seeds. Drawn by `marl-ems reproduce` from the trials file.*", "",
              f"Trials: `{shown_path(trials_csv)}`.", ""]  # fmt: skip
    if holds_note:
        lines += [holds_note, ""]
    return lines, paths


def scenario_section(
    scen: str,
    info: dict[str, Any],
    fig_dir: Path,
    claims: list[dict[str, Any]] | None = None,
    search_dir: Path | None = None,
) -> tuple[list[str], list[Path]]:
    rows = read_rows(info["csv"])
    controllers = info["controllers"]
    lines = [f"## {scen}", ""]
    figs: list[Path] = []
    for c in (c for c in controllers if c.startswith("rl:")):
        if same_rows(rows, c, "idle"):
            lines += [f"**The shipped policy `{short_name(c)}` drives as a human: every row of it "
                      "equals the idle controller's. Its DRL rows below are the idle baseline, "
                      "not a result; the search that found nothing better is under Search.**", ""]  # fmt: skip
    if claims is None:
        claims = scenario_claims(scen, info)
    objectives = info.get("objectives") or []
    if objectives:
        grids = {"default": rows}
        if info.get("test_csv"):
            grids["test"] = read_rows(info["test_csv"])
        lines += ["### The training objectives", "",
                  *objectives_markdown(scen, grids, objectives, OBJECTIVE_NOTES), ""]  # fmt: skip
    head = Path(objectives[0]["path"]).name if objectives else "none"
    lines += ["### The paper vs the project", "",
              f"DRL below is the headline policy, `{head}`.", "",
              *claims_markdown(claims), "", CLAIMS_NOTE, ""]  # fmt: skip
    learned = [c for c in controllers if c.startswith("rl:")]
    shown = learned[:1]  # the headline policy's figures (the others are in the objectives table)
    lines += grid_tables(rows, controllers, learned)
    heat_lines, heat_figs = heatmap_figures(scen, info, rows, shown, fig_dir)
    ts_lines, ts_figs = timespace_figures(scen, info, rows, shown, fig_dir)
    lines += heat_lines + ts_lines
    figs += heat_figs + ts_figs
    search_lines, search_figs = search_section(scen, search_dir or search_path(scen), fig_dir,
                                               holds_csv=info.get("search_holds_csv"))  # fmt: skip
    lines += search_lines
    figs += search_figs
    return lines, figs


def grid_tables(
    rows: list[dict[str, Any]], controllers: list[str], learned: list[str]
) -> list[str]:
    """The means over the grid and the summary against shockwave, a row per controller."""
    lines: list[str] = []
    lines += ["### Means over the grid (95 % interval over seeds)", "",
              "| controller | T_ev (s) | T_cav (s) | q (veh/h/lane) | human delay (s) | collisions |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for c in controllers:
        cells = []
        for m in ("T_ev_c", "T_cav_c", "q", "human_delay"):
            mean, ci = controller_means(rows, c, m)
            cells.append(
                f"{fmt(mean, '.1f')} +- {fmt(ci, '.1f')}"
                if not math.isnan(ci)
                else fmt(mean, ".1f")
            )
        coll = sum(
            int(r.get("collisions", 0) or 0) for r in rows if r["controller"] == c and c != "oracle"
        )
        lines.append(
            f"| {short_name(c)} | " + " | ".join(cells) + f" | {coll if c != 'oracle' else 'n/a'} |"
        )
    lines += ["", "T_ev and T_cav: t0 to entering the road after the last intersection, censored at "
              "the 120 s window for a vehicle that never passed. q: at the last intersection, "
              "vehicles crossing after the EMS vehicle in the same green.", ""]  # fmt: skip
    lines += ["### Summary vs the shockwave controller (positive = better)", "",
              "| controller | CAV travel time | EMS travel time | throughput | settings with CAV >= 25 % better | collisions |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for c in [*learned, "idle"]:
        s = summary_table(rows, c, "shockwave")
        lines.append(
            f"| {short_name(c)} | {fmt(s['T_cav_pct_mean'], '+.1f')} % | {fmt(s['T_ev_pct_mean'], '+.1f')} % | "
            f"{fmt(s['q_pct_mean'], '+.1f')} % | {s['T_cav_25pct_settings']} of {s['settings']} | {s['collisions']} |"
        )
    lines += [""]
    if not learned:
        lines += ["No shipped policy found under `train/policies/`: DRL rows are absent.", ""]
    return lines


def heatmap_figures(scen: str, info: dict[str, Any], rows: list[dict[str, Any]],
                    shown: list[str], fig_dir: Path) -> tuple[list[str], list[Path]]:  # fmt: skip
    """The headline policy's heatmaps against shockwave and everyone's against the oracle."""
    lines: list[str] = []
    figs: list[Path] = []
    lines += ["### Heatmaps", ""]
    pairs = [(c, "shockwave", m) for c in shown for m in ("T_cav", "T_ev", "q")]
    pairs += [(c, "oracle", m) for c in [*shown, "shockwave", "idle"] for m in ("T_cav", "T_ev")]
    for c, ref, m in pairs:
        data = heatmap_data(rows, c, ref, m)
        name = _safe(f"{scen}_heatmap_{short_name(c)}_vs_{ref}_{m}")
        title = (f"{scen}: {METRIC_TITLE[m]}, % {short_name(c)} better than {ref} "
                 "(n.s.: within the seed-to-seed 95 % interval)")  # fmt: skip
        paths = plot_heatmap(data, title, fig_dir / name)
        figs += paths
        lines += [f"![{title}](figures/{paths[0].name})", "",
                  f"*Each cell: how much {'more' if m == 'q' else 'less'} "
                  f"{METRIC_TITLE[m]} {short_name(c)} has than {ref}, in %, at that start "
                  f"setting (x_a, d) of the "
                  f"{len(info['grid'])} settings swept, mean over "
                  f"{(n_seeds := len({r['seed'] for r in rows}))} seed{'' if n_seeds == 1 else 's'} "
                  f"(positive: {short_name(c)} better; n.s.: within the seed-to-seed 95 % "
                  f"interval). Drawn by `marl-ems reproduce` from `{shown_path(info['csv'])}`.*",
                  ""]  # fmt: skip
    return lines, figs


def timespace_figures(scen: str, info: dict[str, Any], rows: list[dict[str, Any]],
                      shown: list[str], fig_dir: Path) -> tuple[list[str], list[Path]]:  # fmt: skip
    """Time-space diagrams of the named settings, a panel per controller."""
    cfg = info["cfg"]
    lines: list[str] = []
    figs: list[Path] = []
    grid = info["grid"]
    stop_x = [0.0] + ([-cfg.stop_line_gap] if cfg.network.intersections == 2 else [])
    for idx in named_indices(grid):
        panels = []
        for c in [*shown, "shockwave", "idle"]:
            p = trajectory_path(info["csv"].parent, c, idx, 0)
            if p.exists():
                panels.append(time_space_data(p, stop_x, cfg.network.approach_length,
                                              requested=grid[idx]))  # fmt: skip
        if panels:
            x_a, d = grid[idx]
            title = (
                f"{scen}, {setting_label(rows, x_a, d)}: left-lane vehicles, CAV and EMS vehicle"
            )
            paths = plot_time_space(panels, title, fig_dir / f"{scen}_timespace_set{idx}")
            figs += paths
            lines += [f"![{title}](figures/{paths[0].name})", "",
                      "*Distance against time of the vehicles in the CAV's lane (grey), the CAV "
                      "(orange) and the EMS vehicle (pink; dashed while in the other lane), one "
                      f"panel per controller, seed 0 of setting {idx}; bands: the corridor "
                      "signal at each stop line. Drawn by `marl-ems reproduce`; one setting: "
                      f"`marl-ems timespace --scenario {scen} --x-a {x_a:g} --d {d:g}`.*", ""]  # fmt: skip
    return lines, figs


METRIC_TITLE = {"T_cav": "CAV travel time", "T_ev": "EMS travel time", "q": "throughput"}


def penetration_section(info: dict[str, Any], fig_dir: Path) -> tuple[list[str], list[Path]]:
    from marl_ems.analysis.penetration import penetration_data, penetration_rows, plot_penetration

    rows = penetration_rows(info["results"], info["scenario"])
    data = penetration_data(rows)
    title = f"{info['scenario']}: CAVs at penetration rate p (standing queues and inflow)"
    paths = plot_penetration(data, title, fig_dir / f"{info['scenario']}_penetration")
    overflow = sum(int(r.get("cav_overflow", 0) or 0) for r in rows)
    lines = ["## Penetration study (paper_1x2)", "",
             "Every vehicle of the standing queues and of the inflow is a CAV with probability p "
             "(64 agent slots). DRL: the single-CAV policy run by every CAV; DRL (paper_1x2_p025): "
             "the policy trained at p = 0.25 (it learned to drive like a human). idle at p = 0 is "
             "the unassisted baseline; platoon_split at p = 1 is Jordan et al.'s setting. CAVs "
             "keep their lane, so at high p fewer vehicles change lanes, also under idle. Mean "
             "human travel time counts the vehicles that entered and left within the window.", "",
             f"![{title}](figures/{paths[0].name})", "",
             f"CAVs that found no free slot (drove as humans): {overflow} in {len(rows)} episodes.", ""]  # fmt: skip
    name = f"{info['scenario']}_p025"
    more, figs = search_section(
        name, info.get("search_dir") or search_path(name), fig_dir, "human_tt"
    )
    return lines + more, paths + figs


# What the objectives table says under each policy (beside its row)
OBJECTIVE_NOTES = {
    "eq7": "Shipped before the audit: its training config's reward has its optimum elsewhere "
    "(Reward audits below).",
    "travel_time": "Observation adds t_elapsed (agents.elapsed) and PPO starts braking "
    "(ppo.init_action_mean -1): labelled options, not the paper's; selection strict on the "
    "held-out settings.",
}


def audit_section(fig_dir: Path, root: Path | None = None) -> tuple[list[str], list[Path]]:
    """The shipped reward audits (train/audit/NAME): what each config's reward optimizes."""
    import shutil

    root = root or (train_dir() / "audit")
    lines = ["## Reward audits: where each training reward's optimum lies", "",
             "`marl-ems audit` runs the hold:T family (brake for the EMS vehicle at most T s, on "
             "the paper's observation plus a clock) with idle and shockwave under a training "
             "config, records each episode's discounted reward components, and says per "
             "setting which controller the reward prefers and which the criterion (EMS within "
             "1 % of shockwave's, then the least CAV time; several CAVs: humans no slower than "
             "under shockwave, then the least EMS time) prefers. No training is involved. The "
             "criterion's per-setting best is what a policy on that observation can reach.", ""]  # fmt: skip
    figs = []
    for name, config in AUDITS:
        summary = read_audit(root / name)
        if summary is None:
            continue
        lines += audit_lines(name, config, summary)
        png = root / name / "audit.png"
        if png.exists():
            fig_dir.mkdir(parents=True, exist_ok=True)
            dst = fig_dir / f"audit_{name}.png"
            tmp = dst.with_name(f".{dst.name}.tmp")  # whole or not at all
            shutil.copyfile(png, tmp)
            os.replace(tmp, dst)
            figs.append(dst)
            lines += ["", f"![audit of {config}](figures/{dst.name})", "",
                      f"*Audit of `{config}`: each controller's mean EMS against CAV travel time "
                      "relative to shockwave over the default grid (penetration: EMS vs idle "
                      "against the humans vs shockwave), the reward's per-setting optimum (star) "
                      "and the criterion's per-setting best (diamond). Files: "
                      f"`train/audit/{name}/`.*"]  # fmt: skip
        lines += [""]
    return (lines if figs or len(lines) > 2 else []), figs


def write_report(sweeps: dict[str, dict[str, Any]], out: Path, command: str, wall_s: float,
                 penetration: dict[str, Any] | None = None,
                 search_root: Path | None = None,
                 signals: dict[str, Any] | None = None) -> Path:  # fmt: skip
    """The report, from result folders: ``sweeps`` per scenario (its ``csv``, ``controllers``,
    ``grid``, ``cfg`` and optional ``objectives``, ``test_csv``, ``search_holds_csv``, as
    ``marl_ems.reproduce.run_sweeps`` gives them); ``penetration``: ``run_penetration``'s
    result; ``search_root``: the folder holding SCENARIO/trials.csv (default: train/search);
    ``signals``: ``marl_ems.signal_study.run_signal_study``'s result (the signal-CAV section)."""
    fig_dir = out / "figures"
    body = ["# marl-ems: reproduction of Suo, Jayawardana & Wu (corridor clearance)", ""]
    prov = provenance()
    body += [f"Made by `{command}` in {wall_s:.0f} s on {prov['versions']['platform']} "
             f"({os.cpu_count()} CPUs), git commit `{prov['git_commit']}`, "
             f"SUMO {prov['versions']['eclipse-sumo']}, at {time.strftime('%Y-%m-%d %H:%M %Z')}.", ""]  # fmt: skip
    claims = {scen: scenario_claims(scen, info) for scen, info in sweeps.items()}
    body += ["## The paper's claims: verdicts", ""]
    body += [
        f"- {claims_overview(scen, c, _baseline_of(sweeps[scen]))}" for scen, c in claims.items()
    ]
    body += ["", "Each scenario's section opens with the table (paper, source, project value, "
             "95 % interval, verdict).", ""]  # fmt: skip
    figures: list[Path] = []
    for scen, info in sweeps.items():
        search_dir = Path(search_root) / scen if search_root is not None else None
        lines, figs = scenario_section(scen, info, fig_dir, claims[scen], search_dir)
        body += lines
        figures += figs
        body += [f"Results: `{info['csv']}` (manifest beside it).", ""]
    lines, figs = audit_section(fig_dir)
    body += lines
    figures += figs
    if penetration:
        lines, figs = penetration_section(penetration, fig_dir)
        body += lines
        figures += figs
    if signals:
        from marl_ems.analysis.signals import signals_section

        lines, figs = signals_section(signals, fig_dir)
        body += lines
        figures += figs
    body += ["## Versions", "", "```", json.dumps(prov["versions"], indent=1), "```", ""]
    md = "\n".join(body) + "\n"
    atomic_write_text(out / "index.md", md)
    atomic_write_text(out / "index.html", _html(md, out))
    return out / "index.md"


def _html(md: str, out: Path) -> str:
    """A self-contained HTML page of the report's Markdown, rendered by Python-Markdown
    (tables, fenced code, lists, emphasis, code spans), the figures embedded as data URIs."""
    import markdown

    mime = {".png": "image/png", ".svg": "image/svg+xml", ".jpg": "image/jpeg"}
    lines = []
    for line in md.splitlines():
        # An image line becomes its <img> (a figure's file name may hold spaces or parentheses,
        # which a Markdown link cannot): a raw HTML block, blank lines around it.
        if line.startswith("![") and line.rstrip().endswith(")") and "](" in line:
            alt, src = line[2:].rstrip()[:-1].split("](", 1)
            path = out / src
            data = base64.b64encode(path.read_bytes()).decode()
            kind = mime.get(path.suffix.lower(), "application/octet-stream")
            lines += ["", f"<p><img alt=\"{html.escape(alt)}\" src=\"data:{kind};base64,{data}\"></p>",
                      ""]  # fmt: skip
        else:
            lines.append(line)
    body = markdown.markdown("\n".join(lines), extensions=["tables", "fenced_code", "sane_lists"],
                             output_format="html")  # fmt: skip
    head = ("<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<title>marl-ems report</title><style>body{font-family:sans-serif;max-width:1100px;"
            "margin:auto;padding:0 1em;line-height:1.45}table{border-collapse:collapse;"
            "margin:0.5em 0}td,th{border:1px solid #ccc;padding:3px 6px}th{background:#f3f3f3}"
            "code{background:#f3f3f3;padding:0 2px}pre{background:#f6f6f6;padding:0.6em;"
            "overflow-x:auto}img{max-width:100%}</style></head><body>")  # fmt: skip
    return head + "\n" + body + "\n</body></html>\n"


def timespace_figure(scenario: str, cfg: Any, csv_path: Path, x_a: float, d: float,
                     controllers: list[str], out: Path) -> list[Path]:  # fmt: skip
    """Time-space diagram of one setting (seed 0 of the sweep's only setting), one panel per
    controller but the oracle, from the episodes recorded beside ``csv_path`` (``cfg``:
    ``scenario``'s config): ``out``/SCENARIO_timespace_X_A_D.png and .svg."""
    stop_x = [0.0] + ([-cfg.stop_line_gap] if cfg.network.intersections == 2 else [])
    panels = [time_space_data(trajectory_path(csv_path.parent, c, 0, 0), stop_x, cfg.network.approach_length,
                              requested=(x_a, d))
              for c in controllers if c != "oracle"]  # fmt: skip
    label = setting_label(read_rows(csv_path), x_a, d)
    title = f"{scenario}, {label}: left-lane vehicles, CAV and EMS vehicle"
    return plot_time_space(panels, title, out / f"{scenario}_timespace_{x_a:g}_{d:g}")


__all__ = ["TIME_METRICS", "timespace_figure", "write_report"]

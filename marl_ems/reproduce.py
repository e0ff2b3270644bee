"""``marl-ems reproduce``: the sweeps the report needs, then the report.

The default sweeps of both paper scenarios with the shipped policies, the shockwave controller,
the unassisted baseline and the oracle (and, where the scenario has one, its test set), the
scripted hold:T family on each shipped search's held-out settings, the penetration study and
the signal-CAV study (marl_ems.signal_study). Sweeps reuse complete results on a rerun. The
report itself (figures, ``report/index.md``, ``report/index.html``) is written by
``marl_ems.analysis.report.write_report`` from the result folders these sweeps leave.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from marl_ems.analysis.objectives import shipped_objectives
from marl_ems.analysis.report import named_indices, search_path, write_report
from marl_ems.config import load_scenario
from marl_ems.evaluate import evaluate
from marl_ems.policy import continuous_action
from marl_ems.resources import policies_dir
from marl_ems.versions import command_line

SCENARIOS = ("paper_1x1", "paper_1x2")
# The objective whose policy the claims table and the figures show, per scenario: the one
# whose shipped policy meets the bar (paper_1x1's travel-time policy; paper_1x2's travel-time
# policy does not, so its section keeps the Eq. 7 policy shipped before).
HEADLINE = {"paper_1x1": "travel_time", "paper_1x2": "eq7"}
# hold:T on the search's figure (every T of the audit; three in --quick)
SEARCH_HOLDS = (4, 6, 8, 10, 12, 14, 17, 20, 30)
QUICK_SEARCH_HOLDS = (6, 14, 30)
PENETRATION_RATES = (0.0, 0.1, 0.25, 0.5, 1.0)


def policy_path(scenario: str) -> Path:
    return policies_dir() / scenario


def quick_grid(grid: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The named settings plus the first and last of the grid: every step still runs."""
    keep = sorted(set(named_indices(grid)) | {0, len(grid) - 1})
    return [tuple(grid[i]) for i in keep]


def run_sweeps(results: Path, quick: bool, workers: int, backend: str = "local",
               address: str | None = None) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Per paper scenario: the default grid's sweep (every shipped objective's policy, the
    headline first, shockwave, idle, oracle; the named settings recorded), the test set's and
    the search's hold:T family. Returns what ``write_report`` takes (paths and names)."""
    out = {}
    for scen in SCENARIOS:
        cfg = load_scenario(scen)
        grid = [tuple(p) for p in cfg.evaluation.grid]
        if quick:
            grid = quick_grid(grid)
        # every shipped objective's policy, the headline first (travel time where shipped)
        objectives = shipped_objectives(scen, policies_dir())
        objectives.sort(key=lambda o: o["key"] != HEADLINE.get(scen, "travel_time"))
        learned = [f"rl:{o['path']}" for o in objectives]
        controllers = [*learned, "shockwave", "idle", "oracle"]
        sub = results / ("quick" if quick else "full")
        csv_path = evaluate(scen, controllers, grid=grid, seeds=1 if quick else 5, workers=workers,
                            out=sub, record=named_indices(grid), backend=backend,
                            address=address)  # fmt: skip
        test_csv = None
        if learned and cfg.evaluation.test:  # the test set, which no selection saw
            test = [tuple(p) for p in cfg.evaluation.test]
            test_csv = evaluate(scen, [*learned, "shockwave", "idle"],
                                grid=[test[0], test[-1]] if quick else test,
                                seeds=1 if quick else 3, workers=workers, out=sub / "test",
                                backend=backend, address=address)  # fmt: skip
        out[scen] = {"csv": csv_path, "controllers": controllers, "grid": grid, "cfg": cfg,
                     "objectives": objectives, "test_csv": test_csv,
                     "search_holds_csv": run_search_holds(scen, sub, quick, workers, backend,
                                                          address)}  # fmt: skip
    return out


def run_search_holds(scen: str, results: Path, quick: bool, workers: int,
                     backend: str = "local", address: str | None = None) -> Path | None:  # fmt: skip
    """The scripted hold:T family, and shockwave as the check that the settings and seeds are
    the references' (references.csv), on the shipped search's held-out settings and evaluation
    seeds: the points next to the trials on the Pareto figure. None without a shipped search."""
    meta_path = search_path(scen) / "search.json"
    if not meta_path.exists():
        return None
    from marl_ems.trainers.tune import search_from_dict, trial_train_config

    cfg = search_from_dict(json.loads(meta_path.read_text())["search"], shipped_config=True)
    tcfg = trial_train_config(cfg, {}, 0)
    # hold:T gives accelerations: the continuous action, whatever the search trained with
    scfg = continuous_action(load_scenario(tcfg.scenario, tcfg.scenario_overrides or None))
    holds = QUICK_SEARCH_HOLDS if quick else SEARCH_HOLDS
    return evaluate(scfg, ["shockwave", *(f"hold:{t}" for t in holds)], grid="held_out",
                    seeds=tcfg.eval_seeds, workers=workers, out=results / "search_holds",
                    progress=False, backend=backend, address=address)  # fmt: skip


def run_penetration(results: Path, quick: bool, workers: int, backend: str = "local",
                    address: str | None = None) -> dict[str, Any]:  # fmt: skip
    """paper_1x2 at several CAV penetration rates: idle, shockwave, platoon_split and the
    single-CAV policy run by every CAV (does a policy trained alone generalize to many?)."""
    from marl_ems.evaluate import evaluate_penetration

    scen = "paper_1x2"
    cfg = load_scenario(scen)
    grid = [tuple(p) for p in cfg.evaluation.grid]
    rates = (0.0, 0.5) if quick else PENETRATION_RATES
    controllers = ["idle", "shockwave", "platoon_split"]
    for pol in (policy_path(scen), policy_path(f"{scen}_p025")):
        if (pol / "SHA256SUMS").exists():
            controllers.insert(0, f"rl:{pol}")
    sub = results / ("quick" if quick else "full")
    evaluate_penetration(scen, controllers, rates, out=sub, grid=quick_grid(grid) if quick else grid,
                         seeds=1 if quick else 5, workers=workers, backend=backend,
                         address=address)  # fmt: skip
    return {"results": sub, "scenario": scen}


def reproduce(quick: bool = False, out: str | os.PathLike = "report",
              results: str | os.PathLike = "results", workers: int = 2, backend: str = "local",
              address: str | None = None) -> Path:  # fmt: skip
    """The sweeps (``backend`` ``ray``: as Ray tasks, on the cluster at ``address`` if given;
    one Ray session for all of them), the figures and the report."""
    from marl_ems.evaluate import backend_session
    from marl_ems.signal_study import run_signal_study

    t = time.perf_counter()
    with backend_session(backend, address, workers):
        sweeps = run_sweeps(Path(results), quick, workers, backend, address)
        pen = run_penetration(Path(results), quick, workers, backend, address)
        sig = run_signal_study(Path(results), quick, workers, backend, address)
    command = command_line()
    return write_report(sweeps, Path(out), command, time.perf_counter() - t, pen, signals=sig)


__all__ = ["reproduce", "run_penetration", "run_search_holds", "run_sweeps"]

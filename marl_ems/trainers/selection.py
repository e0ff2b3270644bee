"""Held-out evaluation during training and the selection that picks a run's best/: the
references (shockwave; idle or preemption for some selections) on the held-out settings, the
means of an evaluation's rows, and the scores and verdicts of each selection rule.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from marl_ems.agents import kind_folder
from marl_ems.results import read_rows
from marl_ems.summary import evaluation_means
from marl_ems.trainers.config import TrainConfig

# --- evaluation during training ----------------------------------------------------------


def held_out_means(
    csv_path: Path, controller: str, signal_controller: str = ""
) -> dict[str, float]:
    """The means a held-out evaluation's episodes.csv gives ``controller`` (summary's
    evaluation_means: censored times, so stuck CAVs count)."""
    return evaluation_means(read_rows(csv_path), controller, signal_controller)


def held_out_evaluation(r: Any) -> dict[str, float]:
    """The current policies on the held-out settings (``r``: a run of either backend, its
    learning kinds exported to evals/current_policy/): the means of their rows."""
    from marl_ems.evaluate import evaluate

    folder = r.path / "evals" / "current_policy"
    r.export_policies(folder)
    bundles = {k: f"rl:{kind_folder(folder, k)}" for k in r.learning_kinds()}
    name, signals = held_out_pair(r.tcfg, r.scfg, bundles)
    out = r.path / "evals" / f"step_{r.steps():012d}"
    path = evaluate(r.scfg, [name], grid=r.tcfg.eval_grid, seeds=r.tcfg.eval_seeds,
                    workers=r.tcfg.eval_workers, out=out, progress=False,
                    signal_controllers=signals)  # fmt: skip
    return held_out_means(path, name)


def beats_shockwave(
    rl: dict[str, float], sw: dict[str, float], ems_tolerance: float = 0.02
) -> bool:
    """Lower mean CAV travel time at (within ``ems_tolerance``) equal mean EMS travel time, no
    collisions."""
    return (
        rl["T_cav"] < sw["T_cav"]
        and rl["T_ev"] <= sw["T_ev"] * (1 + ems_tolerance)
        and rl["collisions"] == 0
        and rl["ems_failed"] == 0
    )


def eval_score(rl: dict[str, float], sw: dict[str, float], ems_tolerance: float = 0.02) -> float:
    """Lower is better: CAV travel time, with EMS travel time beyond ``ems_tolerance`` over
    shockwave weighted heavily (the EMS vehicle comes first: the paper's criterion)."""
    excess = max(0.0, rl["T_ev"] - sw["T_ev"] * (1 + ems_tolerance))
    return rl["T_cav"] + 10.0 * excess + 100.0 * (rl["collisions"] + rl["ems_failed"])


STRICT_MISS = 1000.0  # added to the score of an evaluation outside the EMS tolerance


def strict_score(rl: dict[str, float], sw: dict[str, float], ems_tolerance: float) -> float:
    """Lower is better, lexicographic: CAV travel time if the EMS travel time is within
    ``ems_tolerance`` of shockwave's and nothing collided or failed, else STRICT_MISS plus the
    EMS excess (s) and the CAV time, so that every evaluation within ranks first."""
    excess = max(0.0, rl["T_ev"] - sw["T_ev"] * (1 + ems_tolerance))
    bad = rl["collisions"] + rl["ems_failed"]
    if excess <= 0 and bad == 0:
        return rl["T_cav"]
    return STRICT_MISS + 10.0 * excess + rl["T_cav"] + 100.0 * bad


def selection_score(
    tcfg: TrainConfig, rl: dict[str, float], refs: dict[str, dict[str, float]]
) -> float:
    """The held-out score that picks best/ (lower is better). ``paper``: eval_score against the
    shockwave controller. ``penetration`` (several CAVs): EMS travel time, with mean human travel
    time beyond the shockwave controller's weighted heavily (CAVs may help the EMS vehicle only
    at no more cost to the other traffic than the shockwave controller's)."""
    if tcfg.selection == "paper" and tcfg.selection_strict:
        return strict_score(rl, refs["shockwave"], tcfg.selection_ems_tolerance)
    if tcfg.selection == "paper":
        return eval_score(rl, refs["shockwave"], tcfg.selection_ems_tolerance)
    if tcfg.selection == "signals":
        # EMS travel time, with cross-street delay beyond deployed preemption's counted at
        # 0.1 s per veh s (a choice: preemption spends ~30 veh s of it for ~40 s of EMS time)
        excess = max(0.0, rl["cross_delay"] - refs["preempt"]["cross_delay"])
        return rl["T_ev"] + 0.1 * excess + 100.0 * (rl["collisions"] + rl["ems_failed"])
    excess = max(0.0, rl["human_tt"] - refs["shockwave"]["human_tt"])
    return rl["T_ev"] + 10.0 * excess + 100.0 * (rl["collisions"] + rl["ems_failed"])


def selection_beats(
    tcfg: TrainConfig, rl: dict[str, float], refs: dict[str, dict[str, float]]
) -> bool:
    """``paper``: beats_shockwave. ``penetration``: EMS travel time below idle's, mean human
    travel time no higher than under the shockwave controller, no collisions."""
    if tcfg.selection == "paper":
        return beats_shockwave(rl, refs["shockwave"], tcfg.selection_ems_tolerance)
    if tcfg.selection == "signals":  # beats deployed preemption on both counts
        return (
            rl["T_ev"] < refs["preempt"]["T_ev"]
            and rl["cross_delay"] <= refs["preempt"]["cross_delay"]
            and rl["collisions"] == 0
            and rl["ems_failed"] == 0
        )
    return (
        rl["T_ev"] < refs["idle"]["T_ev"]
        and rl["human_tt"] <= refs["shockwave"]["human_tt"]
        and rl["collisions"] == 0
        and rl["ems_failed"] == 0
    )


def score_evaluation(
    r: Any,
    steps: int,
    rl: dict[str, float],
    export_best: Callable[[dict[str, Any]], None],
    on_eval: Callable[[dict[str, Any]], None] | None,
) -> None:
    """What a held-out evaluation's means ``rl`` do to a run of either backend (``r``: its
    tcfg, refs, meta, eval_log, best_score, first_beat and wall()): the selection's verdict
    and score, best/ exported (``export_best(facts)``) when the score improves, a row of
    evals.csv, and ``on_eval`` told."""
    beat = selection_beats(r.tcfg, rl, r.refs)
    if beat and r.first_beat is None:
        r.first_beat = r.wall()
    score = selection_score(r.tcfg, rl, r.refs)
    if score < r.best_score:
        r.best_score = score
        export_best({"command": r.meta["command"], "first_beats_shockwave_wall_s": r.first_beat,
                     "selected_by": f"held-out score {score:.2f} at {steps} steps"})  # fmt: skip
    eval_row = {
        "steps": steps, "wall_s": round(r.wall(), 1),
        **{f"rl_{k}": v for k, v in rl.items()},
        **{f"{c}_{k}": v for c, means in r.refs.items() for k, v in means.items()},
        "beats_shockwave": beat, "score": score,
    }  # fmt: skip
    r.eval_log.add(eval_row)
    if on_eval is not None:
        on_eval({**eval_row, "best_score": r.best_score})


def references(scfg, tcfg: TrainConfig, run: Path) -> dict[str, dict[str, float]]:
    """The held-out means the selection compares with: shockwave (and idle for ``penetration``),
    with their own continuous action where the CAVs train with agents.action hold_go (the same
    settings, seeds and traffic)."""
    from marl_ems.evaluate import evaluate
    from marl_ems.policy import continuous_action

    scfg = continuous_action(scfg)
    if scfg.signals.agents:
        # the CAV reference under the plan (key shockwave) and under preemption (preempt);
        # a frozen signal kind: under its controller
        plan = tcfg.frozen.get("tls", "fixed")
        signals = [plan] if tcfg.selection != "signals" else sorted({plan, "fixed", "preempt"})
        path = evaluate(scfg, ["shockwave"], grid=tcfg.eval_grid, seeds=tcfg.eval_seeds,
                        workers=tcfg.eval_workers, out=run / "evals" / "references",
                        progress=False, signal_controllers=signals)  # fmt: skip
        refs = {sc: held_out_means(path, "shockwave", sc) for sc in signals}
        return {"shockwave": refs[plan], **{k: v for k, v in refs.items() if k != plan}}
    names = ["shockwave"] if tcfg.selection == "paper" else ["shockwave", "idle"]
    folder = "shockwave" if tcfg.selection == "paper" else "references"
    path = evaluate(scfg, names, grid=tcfg.eval_grid, seeds=tcfg.eval_seeds,
                    workers=tcfg.eval_workers, out=run / "evals" / folder, progress=False)  # fmt: skip
    return {c: held_out_means(path, c) for c in names}


def held_out_pair(tcfg: TrainConfig, scfg, bundles: dict[str, str]) -> tuple[str, list[str] | None]:
    """(controller, signal controllers) of a held-out evaluation: each kind's bundle being
    trained (``bundles``: kind -> rl:PATH), else its frozen controller, else idle CAVs and the
    signals' plan."""
    cav = bundles.get("cav") or tcfg.frozen.get("cav", "idle")
    if not scfg.signals.agents:
        return cav, None
    return cav, [bundles.get("tls") or tcfg.frozen.get("tls", "fixed")]

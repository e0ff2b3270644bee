"""marl-ems audit: where a training config's reward has its optimum, before training."""

from __future__ import annotations

import argparse

from marl_ems.cli.common import add_verb, overrides_from


def add_parser(sub) -> argparse.ArgumentParser:
    a = add_verb(sub, "audit", "where a training config's reward has its optimum, before training",
                 "Run the hold:T family (brake for the EMS vehicle at most T s) with idle, shockwave "
                 "and any controllers given, under a training config's scenario, and record each "
                 "episode's metrics and discounted reward components. Then say, per setting, "
                 "which controller the config's reward prefers and which the selection criterion "
                 "(EMS within tolerance of shockwave, then CAV time) prefers, and where the "
                 "reward's per-setting optimum lands; --search-weights scores a grid of weights.",
                 ["marl-ems audit --config train/configs/paper_1x2.yaml --out runs/audit/1x2",
                  "marl-ems audit --config train/configs/paper_1x1.yaml --search-weights "
                  "--gammas 0.99,0.999 --grid held_out --out runs/audit/1x1"])  # fmt: skip
    a.add_argument("--config", required=True, help="training YAML whose reward is audited")
    a.add_argument("--out", default="runs/audit", help="audit folder (resumed if it exists)")
    a.add_argument("--holds", default="4,6,8,10,12,14,17,20,30",
                   help="T values (s) of the hold:T family")  # fmt: skip
    a.add_argument("--controllers", default=None,
                   help="more controllers, comma-separated (rl:PATH, py:MODULE:CLASS, ...)")  # fmt: skip
    a.add_argument("--grid", default="default",
                   help="default (the scenario's grid), held_out, test, train (every queue-slot "
                   "pair of the config's start ranges) or 'x_a,d;x_a,d'")  # fmt: skip
    a.add_argument("--seeds", type=int, default=5, help="seeds per setting and controller")
    a.add_argument("--gammas", default=None,
                   help="discounts to score, comma-separated (default: the config's ppo.gamma)")  # fmt: skip
    a.add_argument("--search-weights", action="store_true",
                   help="score every weight vector of the kind's grid at every gamma")  # fmt: skip
    a.add_argument("--kind", choices=("paper", "fork", "travel_time"), default=None,
                   help="reward kind of --search-weights (default: the config's)")  # fmt: skip
    a.add_argument("--tolerance", type=float, default=None,
                   help="EMS tolerance of the criterion, a fraction of shockwave's time "
                   "(default: the claim's 0.01)")  # fmt: skip
    a.add_argument("--workers", type=int, default=2, help="processes, one SUMO each")
    a.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a training key (scenario_overrides.reward.nu2=0.3)")  # fmt: skip
    return a


def run(args: argparse.Namespace) -> int:
    from marl_ems.audit import audit, summary_lines

    def floats(text: str, what: str) -> list[float]:
        try:
            return [float(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"{what} takes numbers separated by commas, got {text!r}") from None

    res = audit(
        args.config, controllers=[c for c in (args.controllers or "").split(",") if c.strip()],
        holds=floats(args.holds, "--holds"), settings=args.grid, seeds=args.seeds,
        gammas=floats(args.gammas, "--gammas") if args.gammas else None, out=args.out,
        workers=args.workers, search=args.search_weights, search_kind=args.kind,
        tolerance=args.tolerance, overrides=overrides_from(args.set),
    )  # fmt: skip
    print("\n".join(summary_lines(res)))
    return 0

"""marl-ems clone: a behaviour-cloned policy bundle, a warm start for PPO."""

from __future__ import annotations

import argparse

from marl_ems.cli.common import add_verb, overrides_from


def add_parser(sub) -> argparse.ArgumentParser:
    c = add_verb(sub, "clone", "a policy bundle that imitates a controller, to start PPO from",
                 "Behaviour cloning for a warm start: run the controller once in every queue slot "
                 "setting of a training config's start ranges and fit the config's policy network "
                 "to its actions (braking, or no command as full acceleration, which SUMO caps by "
                 "its safe speed). The bundle is an init_policy for that config, not a result.",
                 ["marl-ems clone --config train/configs/paper_1x1_travel_time.yaml "
                  "--controller hold:30 --out train/warm/paper_1x1_hold30"])  # fmt: skip
    c.add_argument("--config", required=True, help="training YAML (scenario, observation, network)")
    c.add_argument("--controller", default="hold:30", help="the controller to imitate")
    c.add_argument("--out", required=True, help="bundle folder to write")
    c.add_argument("--seed", type=int, default=0, help="SUMO and torch seed")
    c.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a training key (scenario_overrides.agents.elapsed=true)")  # fmt: skip
    return c


def run(args: argparse.Namespace) -> int:
    from marl_ems.trainers.warm_start import clone

    path = clone(args.config, args.controller, args.out, overrides=overrides_from(args.set),
                 seed=args.seed)  # fmt: skip
    print(f"{path}  (a behaviour clone of {args.controller}: give it as init_policy)")
    return 0

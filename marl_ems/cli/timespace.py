"""marl-ems timespace: a time-space diagram of one setting, a panel per controller."""

from __future__ import annotations

import argparse

from marl_ems.cli.common import add_verb, finite_float


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``timespace`` verb's sub-parser and arguments."""
    ts = add_verb(sub, "timespace", "time-space diagram of one setting, a panel per controller",
                  "Record one episode (seed 0) of one (x_a, d) setting per controller and draw its "
                  "time-space diagram, one panel per controller; prints the figure files.",
                  ["marl-ems timespace --scenario paper_1x2 --x-a 16 --d 46 --controllers shockwave,idle"])  # fmt: skip
    ts.add_argument("--scenario", default="paper_1x2", help="name or YAML path")
    ts.add_argument("--x-a", type=finite_float, required=True,
                    help="CAV start, m upstream of stop line 1 (negative: downstream)")  # fmt: skip
    ts.add_argument("--d", type=finite_float, required=True,
                    help="EMS vehicle start, m upstream of stop line 1")  # fmt: skip
    ts.add_argument("--controllers", default="rl:train/policies/paper_1x2,shockwave,idle",
                    help="comma-separated, one panel each (as in evaluate --controllers)")  # fmt: skip
    ts.add_argument("--out", default="report/timespace",
                    help="folder of the figures; the recorded episodes go to OUT/results/X_A_D "
                    "(one folder per setting)")  # fmt: skip
    return ts


def run(args: argparse.Namespace) -> int:
    from marl_ems.timespace import timespace

    paths = timespace(args.scenario, args.x_a, args.d, args.controllers.split(","), args.out)
    print("\n".join(str(p) for p in paths))
    return 0

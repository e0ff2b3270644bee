"""marl-ems evaluate: a sweep of (x_a, d) settings x controllers x seeds, and its summary."""

from __future__ import annotations

import argparse

from marl_ems.cli.common import STRICT_HELP, add_backend, add_verb, finite_float, overrides_from


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``evaluate`` verb's sub-parser and arguments."""
    e = add_verb(sub, "evaluate", "sweep (x_a, d) settings x controllers x seeds",
                 "Sweep controllers over a grid of (x_a, d) start settings and seeds (in SUMO; the "
                 "oracle analytically), write one CSV row per episode and a manifest to "
                 "OUT/SCENARIO/, and print a summary per controller.",
                 ["marl-ems evaluate --scenario paper_1x2 --controllers idle,shockwave,oracle --seeds 5",
                  "marl-ems evaluate --scenario paper_1x2 --controllers rl:train/policies/paper_1x2,shockwave "
                  "--grid held_out",
                  "marl-ems evaluate --scenario paper_1x1 --controllers idle --grid '40,60;1,16' --seeds 1"])  # fmt: skip
    e.add_argument("--scenario", default="paper_1x2", help="name(s), comma-separated, or YAML path")
    e.add_argument(
        "--controllers",
        default="idle,shockwave,oracle",
        help="idle,shockwave,platoon_split,oracle,rl:PATH,py:MODULE:CLASS (or py:FILE.py:CLASS)",
    )
    e.add_argument("--grid", default="default",
                   help="start settings: default (the scenario's evaluation.grid) | held_out "
                   "(evaluation.held_out) | 'x_a,d;x_a,d;...'")  # fmt: skip
    e.add_argument("--seeds", type=int, default=5, help="episodes per setting and controller")
    e.add_argument("--workers", type=int, default=2, help="processes, one SUMO each")
    e.add_argument("--out", default="results",
                   help="results folder: rows in OUT/SCENARIO/episodes.csv")  # fmt: skip
    e.add_argument(
        "--record", default="none", help="trajectories: none | all | setting indices 0,13"
    )
    e.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scenario key")
    e.add_argument(
        "--penetration", default=None, help="CAV penetration rates, e.g. 0,0.1,0.25,0.5,1"
    )
    e.add_argument("--max-cavs", type=int, default=64, help="agent slots with --penetration")
    e.add_argument("--strict", action="store_true", help=STRICT_HELP)
    add_backend(e)
    e.add_argument("--signal-controllers", default=None,
                   help="scenarios with signal agents: fixed,preempt,max_pressure,rl:PATH,py:MODULE:CLASS "
                   "(default fixed); every controller runs with each")  # fmt: skip
    return e


def run(args: argparse.Namespace) -> int:
    import time

    from marl_ems.evaluate import backend_session
    from marl_ems.results import sweep_summary

    record: str | list[int] = args.record
    if args.record not in ("none", "all"):
        try:
            record = [int(i) for i in args.record.split(",")]
        except ValueError:
            raise ValueError(
                f"--record takes none, all or setting indices like 0,13; got {args.record!r}"
            ) from None
    t = time.perf_counter()
    kwargs = dict(grid=args.grid, seeds=args.seeds, workers=args.workers, out=args.out,
                  record=record, overrides=overrides_from(args.set), strict=args.strict,
                  backend=args.backend, address=args.address)  # fmt: skip
    if args.signal_controllers:
        kwargs["signal_controllers"] = args.signal_controllers.split(",")
    controllers = args.controllers.split(",")
    with backend_session(args.backend, args.address, args.workers):  # Ray starts once
        paths = _evaluate_scenarios(args, controllers, kwargs)
    for path in paths:
        print(f"{path}  ({path.parent / 'manifest.json'})")
        print(sweep_summary(path))
    print(f"wall {time.perf_counter() - t:.1f} s")
    return 0


def _evaluate_scenarios(args: argparse.Namespace, controllers: list[str], kwargs: dict) -> list:
    from marl_ems.evaluate import evaluate, evaluate_penetration

    paths = []
    for scenario in args.scenario.split(","):
        if args.penetration:
            try:
                rates = [finite_float(v) for v in args.penetration.split(",")]
            except argparse.ArgumentTypeError as e:
                raise ValueError(f"--penetration: {e}") from None
            paths += evaluate_penetration(
                scenario, controllers, rates, max_cavs=args.max_cavs, **kwargs
            )
        else:
            paths.append(evaluate(scenario, controllers, **kwargs))
    return paths

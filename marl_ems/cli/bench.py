"""marl-ems bench: timings of the env, a sweep, training or a soak."""

from __future__ import annotations

import argparse

from marl_ems.cli.common import add_verb, finite_float, overrides_from
from marl_ems.config import load_scenario


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``bench`` verb's sub-parser and arguments."""
    b = add_verb(sub, "bench",
                 "env steps/s vs raw libsumo and reset time (a scenario with "
                 "signal agents: with vs without them); or --sweep, --train, --soak",
                 "Time the env: steps/s against raw libsumo and the reset time (a scenario with "
                 "signal agents: with and without them); or, instead, an evaluation sweep (--sweep), "
                 "training (--train), a CAV penetration rate (--penetration) or a soak (--soak).",
                 ["marl-ems bench --scenario paper_1x2",
                  "marl-ems bench --sweep --seeds 2 --workers 2",
                  "marl-ems bench --train --scenario paper_1x2 --steps 40000"])  # fmt: skip
    b.add_argument("--scenario", default="paper_1x2", help="name or YAML path")
    b.add_argument(
        "--episodes", type=int, default=10, help="rounds (raw, idle env, commanded env each)"
    )
    b.add_argument("--sweep", action="store_true", help="time the default evaluation sweep instead")
    b.add_argument(
        "--train", action="store_true", help="time training instead (vs raw libsumo, SB3+SuperSuit)"
    )
    b.add_argument("--steps", type=int, default=40_000, help="with --train: steps to time")
    b.add_argument(
        "--penetration", type=finite_float, default=None, help="time steps at this CAV rate vs 0"
    )
    b.add_argument("--soak", type=int, nargs="?", const=1000, default=None, metavar="N",
                   help="N episodes (default 1000) through one env and the evaluate pool: "
                   "memory at start/middle/end, SUMO processes before/after, episodes/s")  # fmt: skip
    b.add_argument("--seeds", type=int, default=5, help="with --sweep: episodes per setting")
    b.add_argument("--workers", type=int, default=2, help="with --sweep, --train or --soak")
    b.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="with --train: override a training key (ppo.overlap_update=true)")  # fmt: skip
    b.add_argument("--backend", choices=("local", "ray", "rllib"), default="local",
                   help="with --sweep: ray times the sweep on the local pool and then on Ray "
                   "(same --workers) and prints Ray's overhead per episode; with --train: "
                   "rllib times RLlib against the project's rollout workers (--samplers each)")  # fmt: skip
    b.add_argument("--address", default=None,
                   help="with --sweep --backend ray: Ray cluster (auto | HOST:PORT)")  # fmt: skip
    b.add_argument("--samplers", type=int, default=1,
                   help="with --train --backend rllib: env runners / rollout workers each")  # fmt: skip
    return b


def run(args: argparse.Namespace) -> int:
    from marl_ems.bench import bench_env, bench_sweep, bench_train

    if args.soak is not None:
        from marl_ems.bench import bench_soak

        bench_soak(args.scenario, n=args.soak, workers=args.workers)
    elif args.penetration:
        from marl_ems.bench import bench_penetration

        bench_penetration(args.scenario, rate=args.penetration, episodes=args.episodes)
    elif args.train and args.backend == "rllib":
        from marl_ems.bench import bench_rllib

        bench_rllib(args.scenario, steps=args.steps, samplers=args.samplers,
                    overrides=overrides_from(args.set))  # fmt: skip
    elif args.train:
        if args.backend != "local":
            raise ValueError("bench --train takes --backend rllib (or none: the project's own)")
        bench_train(args.scenario, steps=args.steps, workers=args.workers,
                    overrides=overrides_from(args.set))  # fmt: skip
    elif args.backend == "rllib":
        raise ValueError("--backend rllib goes with bench --train")
    elif args.sweep:
        bench_sweep(args.scenario, seeds=args.seeds, workers=args.workers, backend=args.backend,
                    address=args.address)  # fmt: skip
    elif args.backend != "local" or args.address:
        raise ValueError("--backend and --address go with bench --sweep")
    elif load_scenario(args.scenario).signals.agents:
        from marl_ems.bench import bench_signals

        bench_signals(args.scenario, episodes=args.episodes)  # with and without signal agents
    else:
        bench_env(args.scenario, episodes=args.episodes)
    return 0

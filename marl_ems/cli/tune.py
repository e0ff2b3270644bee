"""marl-ems tune: a Ray Tune search of reward weights and PPO settings."""

from __future__ import annotations

import argparse

from marl_ems.cli.common import add_verb, overrides_from


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``tune`` verb's sub-parser and arguments."""
    tu = add_verb(sub, "tune", "search reward weights and PPO settings on Ray Tune",
                  "Search reward weights and PPO settings on Ray Tune (the [ray] extra): one training "
                  "per trial; the trials and their scores in the search folder's trials.csv.",
                  ["marl-ems tune --config train/tune/paper_1x2.yaml --out runs/tune/paper_1x2",
                   "marl-ems tune --out runs/tune/paper_1x2 --resume",
                   "marl-ems tune --out runs/tune/paper_1x2 --collect"])  # fmt: skip
    tu.add_argument("--config", default=None,
                    help="search YAML, e.g. train/tune/paper_1x2.yaml (not with --resume)")  # fmt: skip
    tu.add_argument("--out", default=None, help="search folder (default: runs/tune/NAME)")
    tu.add_argument(
        "--address", default=None, help="Ray cluster (auto | HOST:PORT); default: local"
    )
    tu.add_argument("--resume", action="store_true", help="continue the search in --out")
    tu.add_argument("--collect", action="store_true",
                    help="write trials.csv from the saved Tune experiment, running nothing")  # fmt: skip
    tu.add_argument("--rerank", action="store_true",
                    help="re-evaluate each trial's best/ on the scenario's held-out settings now")  # fmt: skip
    tu.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a search key (trial.total_steps=4000)")  # fmt: skip
    return tu


def run(args: argparse.Namespace) -> int:
    from marl_ems.trainers.tune import collect, rerank, run_search

    if args.collect:
        if not args.out:
            raise ValueError("--collect needs --out DIR, the search folder")
        print(f"trials: {collect(args.out)}")
        return 0
    if args.rerank:
        if not args.out:
            raise ValueError("--rerank needs --out DIR, the search folder")
        print(f"reranked: {rerank(args.out)}")
        return 0

    csv_path = run_search(args.config, out=args.out, address=args.address, resume=args.resume,
                          overrides=overrides_from(args.set))  # fmt: skip
    print(f"trials: {csv_path}")
    return 0

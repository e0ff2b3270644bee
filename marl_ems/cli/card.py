"""marl-ems card: a policy bundle evaluated and its MODEL_CARD.md."""

from __future__ import annotations

import argparse

from marl_ems.cli.common import add_verb


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``card`` verb's sub-parser and arguments."""
    cd = add_verb(sub, "card", "evaluate a policy bundle and write its MODEL_CARD.md",
                  "Evaluate a policy bundle beside the baselines on its scenario's settings, write "
                  "MODEL_CARD.md into the bundle and print it.",
                  ["marl-ems card --policy train/policies/paper_1x2 --seeds 5"])  # fmt: skip
    cd.add_argument("--policy", required=True, help="bundle folder, e.g. train/policies/paper_1x2")
    cd.add_argument("--seeds", type=int, default=5, help="episodes per setting and controller")
    cd.add_argument("--workers", type=int, default=2, help="processes, one SUMO each")
    cd.add_argument("--notes", default=None, help="a text file appended as the card's notes")
    cd.add_argument("--search", default=None, help="the marl-ems tune folder that chose the config")
    cd.add_argument("--seed-search", default=None,
                    help="a marl-ems tune folder over seeds of the config: each seed on the grid")  # fmt: skip
    return cd


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from marl_ems.cards import write_model_card

    notes = Path(args.notes).read_text() if args.notes else ""
    path = write_model_card(args.policy, seeds=args.seeds, workers=args.workers, notes=notes,
                            search=args.search, seed_search=args.seed_search)  # fmt: skip
    print(path.read_text())
    return 0

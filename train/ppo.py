"""``python -m train.ppo --scenario paper_1x2 ...`` (the same as ``marl-ems train ...``)."""

import sys

from marl_ems.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))

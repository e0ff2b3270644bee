"""``python -m marl_ems.cli ...``: the same as the ``marl-ems`` console script."""

import sys

from marl_ems.cli import main

if __name__ == "__main__":
    sys.exit(main())

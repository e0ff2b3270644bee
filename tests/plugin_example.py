"""One's own CAV observation and reward, named in a scenario as py:FILE.py:NAME
(tests/test_kinds.py)."""

from __future__ import annotations

import numpy as np

from marl_ems.observations import OBS_FEATURES, OBS_HIGH, OBS_LOW, make_observer


def speed_only(cfg):
    """The CAV's own scaled speed (the paper's feature v_cav) alone."""
    paper = make_observer(cfg)
    i = OBS_FEATURES.index("v_cav")

    def observe(snapshot, vehicle):
        return paper(snapshot, vehicle)[i : i + 1].copy()

    return ("v_cav",), OBS_LOW[i : i + 1], OBS_HIGH[i : i + 1], observe


class MinusOne:
    """-1 per step for every CAV slot holding a vehicle (it asks for nothing more: no
    counts_humans, no needs_pending_before)."""

    def __init__(self, cfg) -> None:
        self.steps = 0

    def reset(self, episode) -> None:
        self.steps = 0

    def __call__(self, episode, assigned, rewards) -> None:
        self.steps += 1
        for a, _ in assigned:
            rewards[a] = -1.0


NOT_A_FUNCTION = np.zeros(3)

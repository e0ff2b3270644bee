"""Jordan et al. (2013)'s original setting: every vehicle of the EMS vehicle's adjacent lane is a
CAV (penetration 1) and the platoon splits exactly at the splitting point x_L.

The CAVs standing in the adjacent (left) lane at t0 downstream of x_L drive on; those at or
upstream of x_L hold (v = 0) until the EMS vehicle is in their lane ahead of them (or has
crossed stop line 1 in its own), then drive as humans. CAVs that appear later drive as humans.
It is the upper reference that the single-CAV study relaxes.
"""

from __future__ import annotations

import math

import numpy as np

from marl_ems.controllers.base import Actions, Controller, EpisodeContext
from marl_ems.controllers.shockwave import ems_went_by, splitting_point


class PlatoonSplitController(Controller):
    name = "platoon_split"

    def reset(self, context: EpisodeContext) -> None:
        sw = context.cfg.shockwave
        self.x_L = splitting_point(context.d, sw.U, sw.V, sw.w)
        lanes = context.cav_lanes or (1,) * len(context.x_a)
        self._holding = {
            a for a, x, lane in zip(context.agents, context.x_a, lanes, strict=True)
            if lane == 1 and not math.isnan(x) and 0.0 <= self.x_L <= x
        }  # fmt: skip
        self._hold = np.array([-1.0], dtype=np.float32)

    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        actions: Actions = dict.fromkeys(observations)
        for a in list(self._holding):
            obs = observations.get(a)
            if obs is None or not obs.any():
                self._holding.discard(a)
                continue
            if ems_went_by(obs, 0.0):  # holding CAVs stand before stop line 1 (x >= x_L >= 0)
                self._holding.discard(a)  # drive on
                continue
            actions[a] = self._hold
        return actions

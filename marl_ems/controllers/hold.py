"""``hold:T``: the simplest holding policy on the paper's observation.

Full braking (action -1) while the EMS vehicle is in V2V range and upstream of the CAV, for at
most T s from t0; otherwise no command (the CAV drives by SUMO's IDM). T = 0 is ``idle``. It
reads only the CAV's own observation (ems_in_range, p_ev, p_cav) and a clock, so the family of
its T values is reachable by a policy on the paper's observation plus the time since t0
(``agents.elapsed``); per setting, the best T is what ``marl-ems audit`` calls the family's
optimum.
"""

from __future__ import annotations

import math

import numpy as np

from marl_ems.controllers.base import Actions, Controller, EpisodeContext

# observation indices (marl_ems.observations.OBS_FEATURES)
_P_EV, _P_CAV, _IN_RANGE = 6, 8, 9
_BRAKE = np.array([-1.0], dtype=np.float32)


def parse_hold(name: str) -> float:
    """T (s) of a ``hold:T`` controller name; ValueError naming what is wrong."""
    _, _, t = name.partition(":")
    try:
        value = float(t)
    except ValueError:
        raise ValueError(f"controller '{name}': write hold:T with T in s, e.g. hold:10") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"controller '{name}': T must be a finite number of s >= 0")
    return value


def hold_name(t: float) -> str:
    """The canonical name of hold(T): ``hold:10``, ``hold:2.5``."""
    return f"hold:{t:g}"


class HoldController(Controller):
    """Brake while the EMS vehicle is in range and behind the CAV, at most ``hold_s`` s."""

    def __init__(self, hold_s: float) -> None:
        self.hold_s = float(hold_s)
        self.name = hold_name(self.hold_s)
        self._dt = 0.5
        self._t = 0.0

    def reset(self, context: EpisodeContext) -> None:
        self._dt = context.cfg.sim.step_length
        self._t = 0.0

    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        holding = self._t < self.hold_s - 1e-9
        self._t += self._dt
        out: Actions = {}
        for agent, o in observations.items():
            behind = o[_IN_RANGE] > 0.5 and o[_P_EV] > o[_P_CAV]
            out[agent] = _BRAKE if holding and behind else None
        return out

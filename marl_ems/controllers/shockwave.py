"""The model-based ("Jordan") controller of the paper's appendix, extended to one CAV.

Formulas (Eq. 3a-3f, 6, 7 and 8, numbered as the appendix refers to them; a sequential compile
of the paper's tex numbers them (11a)-(16)) are pure functions of distances in m and speeds in
m/s; distances are measured upstream of stop line 1 like x_a and d. U: speed of discharging
traffic, V: EMS speed, w: queue-discharge wave speed, z: stop line 1 to stop line 2.

Two intersections: the paper's notation table names x_o, "the adjusted lane-changing point by
the EMS vehicle" for two intersections, but gives no equation for it, and this controller uses
the single-intersection x_L (Eq. 3f) there too. ``adjusted_splitting_point`` derives x_o from the
appendix's model (Eq. 3d = 3e written for stop line 2); the controller does not use it. With one
CAV the vehicle ahead of the gap is the CAV's leader wherever the EMS vehicle changes, so in that
model the CAV's time is the same for every change point and the EMS vehicle's is earliest with
the CAV held at x_a (``marl_ems.oracle``): x_o would only move the hold/slow threshold, and it is
negative for d < 44.75 m (U, V, w = 15, 35, 10; z = 195.8). Put in x_L's place for a 2-seed
sweep of the paper_1x2 grid, it changed every row with x_a >= 0 and was slightly worse there for
both vehicles (docs/lab-notes/results.md), so the controller keeps x_L.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marl_ems.controllers.base import Actions, Controller, EpisodeContext
from marl_ems.observations import POSITION_SCALE_M

# --- the appendix's formulas ---------------------------------------------------------------


def splitting_point(d: float, U: float, V: float, w: float) -> float:
    """x_L = d (1/w + 1/U) / (1/w + 2/U - 1/V)   (Eq. 3f)."""
    return d * (1 / w + 1 / U) / (1 / w + 2 / U - 1 / V)


@dataclass(frozen=True)
class ShockwaveTimes:
    x_L: float  # m, optimal splitting point
    t_1: float  # s, the vehicle ahead of the split starts moving (Eq. 3a)
    t_2: float  # s, the EMS vehicle starts moving (Eq. 3b)
    t_s: float  # s, the EMS vehicle reaches x_L and switches lanes (Eq. 3c)
    t_ev: float  # s, the EMS vehicle reaches the stop line (Eq. 3d)
    t_pre: float  # s, the vehicle ahead of the split reaches the stop line (Eq. 3e)


def shockwave_times(d: float, U: float, V: float, w: float) -> ShockwaveTimes:
    x_L = splitting_point(d, U, V, w)
    t_1 = x_L / w
    t_2 = d / w
    t_s = t_2 + (d - x_L) / U
    return ShockwaveTimes(x_L, t_1, t_2, t_s, t_s + x_L / V, t_1 + x_L / U)


def cav_start_time(x_a: float, w: float) -> float:
    """t_a = x_a / w: when the discharge wave lets the CAV move (Eq. 7)."""
    return x_a / w


def max_cav_speed(x_a: float, d: float, U: float, V: float, w: float) -> float:
    """Largest v_cav with (x_a - x_L) / v_cav > t_s - t_a (Eq. 6), for x_a > x_L: the CAV does
    not reach x_L before the EMS vehicle. inf when the EMS vehicle gets there before the CAV
    can move at all (t_s <= t_a)."""
    t = shockwave_times(d, U, V, w)
    slack = t.t_s - cav_start_time(x_a, w)
    if slack <= 0:
        return math.inf
    return (x_a - t.x_L) / slack


LEFT = 1.0  # observation l_ev of the CAVs' lane (left, lane index 1, of two)


def ems_went_by(obs: np.ndarray, stop_x: float) -> bool:
    """From a CAV's observation: the EMS vehicle is ahead of it in its (left) lane, or has
    crossed the stop line at ``stop_x`` (m) in its own; either way holding can no longer help."""
    if obs[9] <= 0.5:  # out of V2V range: unknown
        return False
    p_cav, p_ev = float(obs[8]) * POSITION_SCALE_M, float(obs[6]) * POSITION_SCALE_M
    return p_ev < p_cav and (abs(float(obs[5]) - LEFT) < 1e-6 or p_ev < stop_x)


def adjusted_splitting_point(d: float, z: float, U: float, V: float, w: float) -> float:
    """x_o, the two-intersection split point the paper names without an equation: where the EMS
    vehicle, changing lanes there, and the vehicle ahead of the split reach stop line 2 (z past
    stop line 1) together, d/w + (d - x)/U + (x + z)/V = x/w + (x + z)/U (Eq. 3d = 3e at stop
    line 2):  x_o = (d (1/w + 1/U) - z (1/U - 1/V)) / (1/w + 2/U - 1/V)
                  = x_L - z (1/U - 1/V) / (1/w + 2/U - 1/V).
    Negative when no split before stop line 1 gets the EMS vehicle to stop line 2 first."""
    return (d * (1 / w + 1 / U) - z * (1 / U - 1 / V)) / (1 / w + 2 / U - 1 / V)


def downstream_cav_need_not_wait(s: float, d: float, U: float, V: float, w: float) -> bool:
    """Two intersections, CAV downstream (Eq. 8): with s = z - |x_a| the CAV's distance to stop
    line 2, it drives on if s/w + s/U <= d/w + d/V, i.e. it clears intersection 2 before the EMS
    vehicle could reach intersection 1. (The premise, the EMS vehicle at V after stop line 1,
    is not the appendix model's: its right-lane platoon moves at U, see ``marl_ems.oracle``.)"""
    return s / w + s / U <= d / w + d / V


# --- the controller ------------------------------------------------------------------------


class ShockwaveController(Controller):
    """One CAV (the one nearest the splitting point, in the EMS vehicle's adjacent lane), with
    x_L (Eq. 3f) at one and at two intersections (the paper's x_o has no equation; see the
    module docstring):

    * x_a <= x_L: hold (v = 0) until the EMS vehicle has moved into the CAV's lane ahead of it
      (or has crossed the stop line ahead of the CAV in its own lane: then holding is pointless).
    * x_a > x_L: drive at most ``speed_margin * max_cav_speed`` (so it does not reach x_L before
      the EMS vehicle) and hold at x_L if it gets there first; normal driving (SUMO's IDM) once
      the EMS vehicle is in its lane ahead of it.
    * 1x2, CAV downstream of intersection 1 (x_a < 0): drive normally if Eq. 8 holds, else hold
      in the queue of intersection 2 until the EMS vehicle is in its lane ahead of it.

    Other CAVs drive by SUMO's IDM. It reads only the observation (EMS position and lane within
    V2V range) and what the context says was known at t0.
    """

    name = "shockwave"

    def reset(self, context: EpisodeContext) -> None:
        cfg = context.cfg
        sw = cfg.shockwave
        self._agents = context.agents
        self._dt = cfg.sim.step_length
        self._amax = cfg.agents.max_accel
        self._speed_scale = cfg.vehicles.ems_speed  # observations divide speeds by it
        d = context.d
        x_L = splitting_point(d, sw.U, sw.V, sw.w)
        # The CAV in the EMS vehicle's adjacent lane (left, 1) nearest the splitting point is
        # the one that splits the platoon; every other CAV drives as a human.
        lanes = context.cav_lanes or (1,) * len(context.x_a)
        candidates = [
            (abs(x - x_L), i) for i, (x, lane) in enumerate(zip(context.x_a, lanes, strict=True))
            if lane == 1 and not math.isnan(x)
        ]  # fmt: skip
        self._released = True
        self._active = None
        self.x_L = x_L
        self.mode = "none"
        if not candidates:
            return
        i = min(candidates)[1]
        self._active = context.agents[i]
        x_a = context.x_a[i]
        self._hold_at: float | None = None  # x (m) the CAV holds at; None = no hold point
        self._v_cap = math.inf
        if x_a < 0:  # downstream CAV, 1x2
            s = context.stop_line_gap + x_a
            self.mode = "drive" if downstream_cav_need_not_wait(s, d, sw.U, sw.V, sw.w) else "hold"
        elif x_a <= x_L:
            self.mode = "hold"
        else:
            self.mode = "slow"
            self._v_cap = sw.speed_margin * max_cav_speed(x_a, d, sw.U, sw.V, sw.w)
            self._hold_at = x_L
        self._released = self.mode == "drive"
        # The stop line the CAV waits behind: once the EMS vehicle has crossed it without
        # changing lanes, holding cannot help any more.
        self._stop_x = 0.0 if x_a >= 0 else -context.stop_line_gap

    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        actions: Actions = dict.fromkeys(observations)
        obs = observations.get(self._active) if self._active else None
        if obs is None or self._released or not obs.any():
            return actions
        if ems_went_by(obs, self._stop_x):
            self._released = True  # drive on
            return actions
        p_cav = float(obs[8]) * POSITION_SCALE_M
        if self.mode == "hold" or (self._hold_at is not None and p_cav <= self._hold_at):
            actions[self._active] = np.array([-1.0], dtype=np.float32)
            return actions
        # "slow": track a speed no higher than v_cap (SUMO's safe speed still applies)
        speed = float(obs[7]) * self._speed_scale
        a = (self._v_cap - speed) / self._dt / self._amax
        actions[self._active] = np.array([min(1.0, max(-1.0, a))], dtype=np.float32)
        return actions

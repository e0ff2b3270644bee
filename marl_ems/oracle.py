"""The analytic oracle (paper Sec. VII-C): travel times from the appendix's shockwave equations
with instantaneous speed changes, no simulation. It yields metric rows, not actions.

Times are t_end - t0 like the simulated metrics: until the vehicle enters the road after the
intersection, so each includes the 20.8 m junction crossing (at V for the EMS vehicle, U for the
CAV). One intersection:

* x_a <= x_L (the CAV holds, the EMS vehicle changes lanes at x_a):
  T_ev = d/w + (d - x_a)/U + x_a/V;  T_cav = d/w + (d - x_a)/w + x_a/U (Eq. 4 as printed; its
  second term uses w where Eq. 3c's kinematics would give (d - x_a)/U).
* x_a > x_L (the EMS vehicle changes lanes at x_L): T_ev = t_ev (Eq. 3d); T_cav = x_a/w + x_a/U
  (Eq. 5).

Two intersections (the appendix gives only the special case in closed form; the rest is derived
here with the same assumptions: free flow between the signals, green on arrival):

* x_a >= 0: as above to stop line 1, then z to stop line 2 at V (EMS) or U (CAV).
* x_a < 0, s = z + x_a the CAV's distance to stop line 2: the EMS vehicle reaches stop line 1
  at d/w + d/U (no split there) and then drives at V. If s/w + s/U <= d/w + d/V the CAV does not
  wait: T_cav = s/w + s/U; else it holds until the EMS vehicle passes it:
  T_cav = max(s/w, t_pass) + s/U.
"""

from __future__ import annotations

import math

from marl_ems.config import JUNCTION_CROSSING_M, ScenarioConfig
from marl_ems.controllers.shockwave import downstream_cav_need_not_wait, shockwave_times


def oracle_times(cfg: ScenarioConfig, x_a: float, d: float) -> dict[str, float]:
    sw = cfg.shockwave
    U, V, w = sw.U, sw.V, sw.w
    c = JUNCTION_CROSSING_M
    z = cfg.stop_line_gap
    t = shockwave_times(d, U, V, w)
    row: dict[str, float] = {}
    if x_a >= 0:
        if x_a <= t.x_L:
            ev_stop = d / w + (d - x_a) / U + x_a / V
            cav_stop = d / w + (d - x_a) / w + x_a / U
        else:
            ev_stop = t.t_ev
            cav_stop = x_a / w + x_a / U
        row["T_ev_1"] = ev_stop + c / V
        row["T_cav_1"] = cav_stop + c / U
        if cfg.network.intersections == 2:
            row["T_ev_2"] = ev_stop + (z + c) / V
            row["T_cav_2"] = cav_stop + (z + c) / U
    else:
        s = z + x_a
        ev_stop1 = d / w + d / U
        row["T_ev_1"] = ev_stop1 + c / V
        row["T_cav_1"] = math.nan  # the CAV starts past intersection 1
        row["T_ev_2"] = ev_stop1 + (z + c) / V
        if downstream_cav_need_not_wait(s, d, U, V, w):
            cav_stop2 = s / w + s / U
        else:
            t_pass = ev_stop1 + (z - s) / V
            cav_stop2 = max(s / w, t_pass) + s / U
        row["T_cav_2"] = cav_stop2 + c / U
    n = cfg.network.intersections
    row["T_ev"] = row[f"T_ev_{n}"]
    row["T_cav"] = row[f"T_cav_{n}"]
    row["ems_passed"] = row["cav_passed"] = True
    row["T_ev_c"], row["T_cav_c"] = row["T_ev"], row["T_cav"]
    return row

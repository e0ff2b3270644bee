"""The paper's piecewise CAV reward (Eq. 7), a pure function.

Positions are the corridor coordinate x (m upstream of stop line 1), the same coordinate as
x_a and d, so p = p_cav - p_ev > 0 means the CAV is farther upstream: the EMS vehicle is ahead
of it. This is the reading under which the paper's explanation of each case holds (case 1, "the
CAV is ahead of the EMS vehicle but in a different lane"; the nu3 term guarding against the CAV
rear-ending the EMS vehicle that has just changed into its lane); the paper's sentence on the sign
of p_cav - p_ev says the opposite and contradicts those explanations.
"""

from __future__ import annotations

from marl_ems.config import NO_EMS_RANGE, RewardConfig
from marl_ems.sim import Snapshot
from marl_ems.start_state import EMS_ID


def paper_reward(
    v_cav: float,
    p_cav: float,
    lane_cav: int,
    v_ev: float | None,
    p_ev: float | None,
    lane_ev: int | None,
    nu: RewardConfig,
) -> float:
    """r = nu1 v_ev + nu2 v_cav   if p <= 0 and the lanes differ (CAV ahead, other lane)
         nu3 v_ev + nu4 v_cav   if p > 0 (EMS vehicle ahead, either lane)
         v_cav                  if same lane and p <= 0, or no EMS vehicle (v_ev is None).
    Speeds in m/s, so the reward is in m/s."""
    if v_ev is None or p_ev is None:
        return v_cav
    p = p_cav - p_ev
    if p > 0:
        return nu.nu3 * v_ev + nu.nu4 * v_cav
    if lane_ev != lane_cav:
        return nu.nu1 * v_ev + nu.nu2 * v_cav
    return v_cav


def cav_reward(snapshot: Snapshot, agent: str, nu: RewardConfig, free_speed: float = 0.0) -> float:
    """Reward of CAV ``agent`` in ``snapshot``. The EMS vehicle counts while it is in the
    network (the reward is the trainer's, not the CAV's sensor, so it is not cut at the V2V
    range), and within ``nu.ems_range`` of the CAV if that is set. A CAV not in the network
    (it left) gets 0; with ``nu.after_exit == "ems_only"`` nu1 * v_ev while the EMS vehicle is
    in the network (and ems_range is not set); with ``"free_flow"`` the reward of driving on
    far ahead in the left lane at ``free_speed``."""
    me = snapshot.vehicles.get(agent)
    ems = snapshot.vehicles.get(EMS_ID)
    # reward.ems_range: beyond it (and once gone) the CAV earns as with no EMS vehicle
    if (
        ems is not None
        and nu.ems_range < NO_EMS_RANGE
        and (me is None or abs(me.x - ems.x) >= nu.ems_range)
    ):
        ems = None
    if me is None:
        if nu.after_exit == "zero" or (ems is None and nu.after_exit == "ems_only"):
            return 0.0
        if nu.after_exit == "ems_only":
            return nu.nu1 * ems.speed
        if ems is None:
            return free_speed
        return paper_reward(free_speed, -1e9, 1, ems.speed, ems.x, ems.lane, nu)
    if ems is None:
        return paper_reward(me.speed, me.x, me.lane, None, None, None, nu)
    return paper_reward(me.speed, me.x, me.lane, ems.speed, ems.x, ems.lane, nu)

"""CAV observations: a pure function of a snapshot and the config.

The paper's nine features plus an EMS-in-range flag, each scaled to a fixed range (see
``OBS_LOW``/``OBS_HIGH``) and clipped into it, as float32. A vehicle with no leader (or
follower) within ``agents.sensor_range`` sees the documented constants below, never SUMO's
sentinels; EMS features are zero while the EMS vehicle is out of V2V range ``agents.v2v_range``
or gone.
"""

from __future__ import annotations

import numpy as np

from marl_ems.config import ScenarioConfig
from marl_ems.sim import Snapshot
from marl_ems.start_state import EMS_ID

OBS_FEATURES = (
    "v_lead",  # leader speed / ems_speed
    "h_lead",  # gap to leader / sensor_range
    "v_follower",  # follower speed / ems_speed
    "h_follower",  # gap to follower / sensor_range
    "v_ev",  # EMS speed / ems_speed (0 out of range)
    "l_ev",  # EMS lane index / (lanes - 1) (0 out of range)
    "p_ev",  # EMS x / POSITION_SCALE_M (0 out of range)
    "v_cav",  # CAV speed / ems_speed
    "p_cav",  # CAV x / POSITION_SCALE_M
    "ems_in_range",  # 1 if the EMS vehicle is within v2v_range, else 0
)
POSITION_SCALE_M = 200.0  # x is m upstream of stop line 1; the 1x2 corridor spans about -392..175 m
OBS_LOW = np.array([0, 0, 0, 0, 0, 0, -3, 0, -3, 0], dtype=np.float32)
OBS_HIGH = np.array([1, 1, 1, 1, 1, 1, 3, 1, 3, 1], dtype=np.float32)

# No leader in sensor range: as if one stood at the range's edge driving at the top speed.
NO_LEADER = (1.0, 1.0)  # (v_lead, h_lead), scaled
# No follower in sensor range: as if one stood still at the range's edge.
NO_FOLLOWER = (0.0, 1.0)  # (v_follower, h_follower), scaled


# What an absent CAV sees: shared and read-only, so many empty slots cost nothing per step.
ZERO_OBS = np.zeros(len(OBS_FEATURES), dtype=np.float32)
ZERO_OBS.flags.writeable = False


def _clip(v: float, lo: float, hi: float) -> float:
    # Also maps nan (a vehicle on a lane outside the corridor map) to lo.
    return hi if v > hi else (v if v >= lo else lo)


def observe(snapshot: Snapshot, agent: str, cfg: ScenarioConfig) -> np.ndarray:
    """Observation of CAV ``agent``; all zeros when it is not in the network."""
    me = snapshot.vehicles.get(agent)
    if me is None:
        return ZERO_OBS
    # Plain floats, one array at the end: ~4x cheaper than numpy ops on a 10-vector.
    vs = cfg.vehicles.ems_speed
    rng = cfg.agents.sensor_range
    if me.leader_gap is None:
        v_lead, h_lead = NO_LEADER
    else:
        v_lead, h_lead = _clip(me.leader_speed / vs, 0, 1), _clip(me.leader_gap / rng, 0, 1)
    if me.follower_gap is None:
        v_fol, h_fol = NO_FOLLOWER
    else:
        v_fol, h_fol = _clip(me.follower_speed / vs, 0, 1), _clip(me.follower_gap / rng, 0, 1)
    v_ev = l_ev = p_ev = in_range = 0.0
    ems = snapshot.vehicles.get(EMS_ID)
    if ems is not None and abs(ems.x - me.x) < cfg.agents.v2v_range:
        v_ev = _clip(ems.speed / vs, 0, 1)
        l_ev = _clip(ems.lane / max(cfg.network.lanes - 1, 1), 0, 1)
        p_ev = _clip(ems.x / POSITION_SCALE_M, -3, 3)
        in_range = 1.0
    return np.array(
        [v_lead, h_lead, v_fol, h_fol, v_ev, l_ev, p_ev, _clip(me.speed / vs, 0, 1),
         _clip(me.x / POSITION_SCALE_M, -3, 3), in_range],
        dtype=np.float32,
    )  # fmt: skip

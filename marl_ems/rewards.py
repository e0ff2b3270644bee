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


def cav_and_ems(snapshot: Snapshot, agent: str, nu: RewardConfig):
    """The CAV's and the EMS vehicle's states as Eq. 7 sees them (None: not in the network);
    with reward.ems_range, the EMS vehicle beyond it (and once the CAV is gone) as absent."""
    me = snapshot.vehicles.get(agent)
    ems = snapshot.vehicles.get(EMS_ID)
    if (
        ems is not None
        and nu.ems_range < NO_EMS_RANGE
        and (me is None or abs(me.x - ems.x) >= nu.ems_range)
    ):
        ems = None
    return me, ems


def cav_reward(snapshot: Snapshot, agent: str, nu: RewardConfig, free_speed: float = 0.0) -> float:
    """Reward of CAV ``agent`` in ``snapshot``. The EMS vehicle counts while it is in the
    network (the reward is the trainer's, not the CAV's sensor, so it is not cut at the V2V
    range), and within ``nu.ems_range`` of the CAV if that is set. A CAV not in the network
    (it left) gets 0; with ``nu.after_exit == "ems_only"`` nu1 * v_ev while the EMS vehicle is
    in the network (and ems_range is not set); with ``"free_flow"`` the reward of driving on
    far ahead in the left lane at ``free_speed``."""
    me, ems = cav_and_ems(snapshot, agent, nu)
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


# --- the other reward kinds (reward.kind) ---------------------------------------------------
#
# Each kind is linear in its weights for a given trajectory: r = sum_i weight_i * component_i.
# ``reward_components`` gives the components of one step and ``reward_weights`` the weights, so
# that ``marl-ems audit`` can record an episode's discounted components once and score any
# weight vector without training (marl_ems.audit). The env computes the same reward directly.

STOOD_SPEED = 0.1  # m/s: below this a vehicle "has stood still" (the fork reward's gate)

COMPONENTS: dict[str, tuple[str, ...]] = {
    # Eq. 7: nu1 v_ev [CAV ahead, other lane] + nu2 v_cav [same] + nu3 v_ev [EMS ahead]
    # + nu4 v_cav [same] + v_cav [otherwise] (after_exit as configured)
    "paper": ("ev_ahead_other", "cav_ahead_other", "ev_behind", "cav_behind", "cav_else"),
    # fork_ev v_ev / v_max [gates] - fork_cav v_cav / v_max [gates] + v_cav / v_max [otherwise]
    "fork": ("ev_gated", "cav_gated", "cav_else"),
    # -w_ev s [EMS in corridor] - w_cav s [CAV in corridor] - w_humans veh s [humans there]
    "travel_time": ("ems_s", "cav_s", "humans_s"),
}


def reward_weights(nu: RewardConfig, kind: str | None = None) -> tuple[float, ...]:
    """The weights of ``COMPONENTS[kind]`` (kind: ``nu.kind`` by default)."""
    kind = kind or nu.kind
    if kind == "paper":
        return (nu.nu1, nu.nu2, nu.nu3, nu.nu4, 1.0)
    if kind == "fork":
        return (nu.fork_ev, -nu.fork_cav, 1.0)
    if kind == "travel_time":
        return (-nu.w_ev, -nu.w_cav, -nu.w_humans)
    raise ValueError(f"unknown reward kind {kind!r}; known: {', '.join(COMPONENTS)}")


def fork_gates(p_cav: float, p_ev: float, lane_ev: int, ev_start_lane: int, stood: bool) -> bool:
    """The authors' code reward's three gates: the CAV is ahead of the EMS vehicle (p <= 0, as
    in Eq. 7's first case), the EMS vehicle is still in the lane it started in, and both have
    stood still once (``stood``)."""
    return p_cav - p_ev <= 0 and lane_ev == ev_start_lane and stood


def fork_reward(
    v_cav: float | None,
    p_cav: float,
    v_ev: float | None,
    p_ev: float,
    lane_ev: int,
    ev_start_lane: int,
    stood: bool,
    nu: RewardConfig,
    v_max: float,
) -> float:
    """The reward of the paper's Flow code (github.com/dajiangsuo/EV_mixtedAutonomy,
    ``flow/envs/rl_forEV_env.py``, its 2021-08-17 ``compute_reward``):
    fork_ev v_ev / v_max - fork_cav v_cav / v_max while ``fork_gates`` hold, else
    v_cav / v_max; 0 with either vehicle absent (None). The CAV is paid to be slow while it is
    ahead of the EMS vehicle, that is, to hold it back for the EMS vehicle."""
    if v_cav is None or v_ev is None:
        return 0.0
    if fork_gates(p_cav, p_ev, lane_ev, ev_start_lane, stood):
        return (nu.fork_ev * v_ev - nu.fork_cav * v_cav) / v_max
    return v_cav / v_max


def travel_time_reward(
    ems_in: bool, cav_in: bool, humans: int, dt: float, nu: RewardConfig
) -> float:
    """-(w_ev [EMS vehicle in the corridor] + w_cav [this CAV in it] + w_humans humans) dt.
    "In the corridor": not yet past the last intersection at the step's start, so that an
    episode's sum is exactly -(w_ev T_ev + w_cav T_cav + w_humans H), T at step resolution
    (the env's T_ev and T_cav) and H the humans' vehicle-seconds there."""
    return -(nu.w_ev * ems_in + nu.w_cav * cav_in + nu.w_humans * humans) * dt


def fork_components(
    v_cav: float | None, p_cav: float, v_ev: float | None, p_ev: float, lane_ev: int,
    ev_start_lane: int, stood: bool, v_max: float,
) -> tuple[float, float, float]:  # fmt: skip
    if v_cav is None or v_ev is None:
        return (0.0, 0.0, 0.0)
    if fork_gates(p_cav, p_ev, lane_ev, ev_start_lane, stood):
        return (v_ev / v_max, v_cav / v_max, 0.0)
    return (0.0, 0.0, v_cav / v_max)


def paper_components(snapshot: Snapshot, agent: str, nu: RewardConfig, free_speed: float = 0.0
                     ) -> tuple[float, float, float, float, float]:  # fmt: skip
    """``cav_reward``'s terms before weighting: ``reward_weights(nu, "paper")`` dotted with them
    is ``cav_reward(snapshot, agent, nu, free_speed)``."""
    me, ems = cav_and_ems(snapshot, agent, nu)
    zero = (0.0, 0.0, 0.0, 0.0, 0.0)
    if me is None:
        if nu.after_exit == "zero" or (ems is None and nu.after_exit == "ems_only"):
            return zero
        if nu.after_exit == "ems_only":
            return (ems.speed, 0.0, 0.0, 0.0, 0.0)
        if ems is None:
            return (0.0, 0.0, 0.0, 0.0, free_speed)
        v, x, lane = free_speed, -1e9, 1
    else:
        v, x, lane = me.speed, me.x, me.lane
    if ems is None:
        return (0.0, 0.0, 0.0, 0.0, v)
    if x - ems.x > 0:
        return (0.0, 0.0, ems.speed, v, 0.0)
    if ems.lane != lane:
        return (ems.speed, v, 0.0, 0.0, 0.0)
    return (0.0, 0.0, 0.0, 0.0, v)


# --- the CAV kind's reward registry (reward.kind) -----------------------------------------
#
# A reward kind is a class built once per env from the scenario config: ``reset(episode)`` at
# each episode's start, then per step ``(episode, assigned, rewards)`` fills ``rewards[slot]``
# for every (slot, SUMO id) in ``assigned`` (the slots holding a vehicle; the others keep 0).
# ``counts_humans`` asks the adapter for the corridor's human count, ``needs_pending_before``
# for the vehicles not yet past the last signal at the step's start (both False if absent). ``reward.kind:
# py:MODULE:CLASS`` (or ``py:FILE.py:CLASS``) names one's own (marl_ems.plugins.load_object).


class PaperReward:
    """reward.kind paper: Eq. 7 per CAV (cav_reward); ``after_exit: zero`` gives a CAV that
    has left 0."""

    counts_humans = False
    needs_pending_before = False

    def __init__(self, cfg) -> None:
        self._nu, self._v_free = cfg.reward, cfg.network.speed_limit
        self._skip_absent = cfg.reward.after_exit == "zero"

    def reset(self, episode) -> None:
        pass

    def __call__(self, episode, assigned, rewards: dict[str, float]) -> None:
        snap = episode.snapshot
        nu, v_free, skip_absent, vehicles = self._nu, self._v_free, self._skip_absent, snap.vehicles
        for a, vid in assigned:
            if not (skip_absent and vid not in vehicles):
                rewards[a] = cav_reward(snap, vid, nu, v_free)


class ForkReward:
    """reward.kind fork: the authors' code reward per CAV (fork_reward), with the vehicles that
    have stood still once and the EMS vehicle's start lane."""

    counts_humans = False
    needs_pending_before = False

    def __init__(self, cfg) -> None:
        self._nu, self._v_free = cfg.reward, cfg.network.speed_limit

    def reset(self, episode) -> None:
        first = episode.snapshot.vehicles
        self._stood = {v for v, st in first.items() if st.speed < STOOD_SPEED}
        self._ev_start_lane = first[EMS_ID].lane if EMS_ID in first else 0

    def __call__(self, episode, assigned, rewards: dict[str, float]) -> None:
        vehicles, stood = episode.snapshot.vehicles, self._stood
        for vid, st in vehicles.items():  # tracked vehicles only: EMS and CAVs
            if vid not in stood and st.speed < STOOD_SPEED:
                stood.add(vid)
        ems = vehicles.get(EMS_ID)
        for a, vid in assigned:
            me = vehicles.get(vid)
            if me is None or ems is None:
                rewards[a] = 0.0
                continue
            rewards[a] = fork_reward(me.speed, me.x, ems.speed, ems.x, ems.lane,
                                     self._ev_start_lane, EMS_ID in stood and vid in stood,
                                     self._nu, self._v_free)  # fmt: skip


class TravelTimeReward:
    """reward.kind travel_time: -(w_ev, w_cav, w_humans) seconds in the corridor per step
    (travel_time_reward), "in the corridor" as at the step's start."""

    needs_pending_before = True

    def __init__(self, cfg) -> None:
        self._nu, self._dt = cfg.reward, cfg.sim.step_length
        self.counts_humans = cfg.reward.w_humans > 0

    def reset(self, episode) -> None:
        pass

    def __call__(self, episode, assigned, rewards: dict[str, float]) -> None:
        before = episode.pending_before
        ems_in, humans = EMS_ID in before, episode.snapshot.corridor_humans
        for a, vid in assigned:
            rewards[a] = travel_time_reward(ems_in, vid in before, humans, self._dt, self._nu)


REWARDS: dict[str, type] = {"paper": PaperReward, "fork": ForkReward,
                            "travel_time": TravelTimeReward}  # fmt: skip


def make_cav_reward(cfg):
    """The CAV reward of ``reward.kind``: a registered kind or ``py:MODULE:CLASS``."""
    kind = cfg.reward.kind
    if kind.startswith("py:"):
        from marl_ems.plugins import load_object

        cls = load_object(kind, "reward.kind")
        if not callable(cls):
            raise ValueError(f"reward.kind '{kind}': names no class")
        return cls(cfg)
    return REWARDS[kind](cfg)

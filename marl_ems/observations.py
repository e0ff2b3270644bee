"""CAV observations: a pure function of a snapshot and the config.

The paper's nine features plus an EMS-in-range flag, each scaled to a fixed range (see
``OBS_LOW``/``OBS_HIGH``) and clipped into it, as float32. A vehicle with no leader (or
follower) within ``agents.sensor_range`` sees the documented constants below, never SUMO's
sentinels; EMS features are zero while the EMS vehicle is out of V2V range ``agents.v2v_range``
or gone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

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


# agents.spat (SPaT to CAVs): the CAV's next signal's corridor state and the time to its next
# change, after the ten above (and before the slot one-hot).
SPAT_FEATURES = ("sig_next", "t_switch")
SPAT_SCALE_S = 60.0  # s: t_switch is the time to the next change / this, clipped to [0, 1]
_SIG_VALUE = {"G": 1.0, "y": 0.5, "r": 0.0}

# agents.elapsed: the time since t0 / this, clipped to [0, 1], after SPaT (not the paper's).
ELAPSED_FEATURES = ("t_elapsed",)
ELAPSED_SCALE_S = 120.0  # s: the evaluation window


def elapsed_feature(now: float) -> float:
    """t_elapsed: s since t0 / ELAPSED_SCALE_S, clipped to [0, 1]."""
    t = now / ELAPSED_SCALE_S
    return 1.0 if t > 1.0 else (t if t >= 0.0 else 0.0)


def spat_features(x: float, stop_lines: tuple[float, ...], signals: tuple[str, ...],
                  switch_at: tuple[float, ...], now: float) -> tuple[float, float]:  # fmt: skip
    """(sig_next, t_switch) of a CAV at corridor x: its next signal is the first stop line
    ahead of it (x > stop line x); sig_next is 1 green, 0.5 yellow, 0 red; t_switch is (when
    that signal's corridor state next changes - now) / SPAT_SCALE_S in [0, 1]. (0, 0) past the
    last signal."""
    for k, stop_x in enumerate(stop_lines):
        if x > stop_x:
            t = (switch_at[k] - now) / SPAT_SCALE_S
            return _SIG_VALUE[signals[k]], (1.0 if t > 1.0 else (t if t >= 0.0 else 0.0))
    return 0.0, 0.0


# What an absent CAV sees: shared and read-only, so many empty slots cost nothing per step.
ZERO_OBS = np.zeros(len(OBS_FEATURES), dtype=np.float32)
ZERO_OBS.flags.writeable = False


def observation_features(cfg: ScenarioConfig) -> tuple[str, ...]:
    """The env's CAV observation features in order: ``agents.observation``'s (the paper's ten
    above by default), with ``agents.spat`` the two SPaT features, with ``agents.elapsed``
    t_elapsed, then with ``agents.slot_indicator`` a one-hot of the agent slot
    (``slot_0 .. slot_{n-1}``)."""
    return make_cav_observation(cfg).features


def observation_bounds(cfg: ScenarioConfig) -> tuple[np.ndarray, np.ndarray]:
    """Low and high of each feature of ``observation_features(cfg)`` (SPaT, one-hot: 0, 1)."""
    obs = make_cav_observation(cfg)
    return obs.low, obs.high


def make_observer(cfg: ScenarioConfig) -> Callable[[Snapshot, str], np.ndarray]:
    """``observe`` with the config's constants bound once: the env calls it per CAV per step."""
    inv_vs = 1.0 / cfg.vehicles.ems_speed
    inv_rng = 1.0 / cfg.agents.sensor_range
    inv_lanes = 1.0 / max(cfg.network.lanes - 1, 1)
    inv_pos = 1.0 / POSITION_SCALE_M
    v2v = cfg.agents.v2v_range
    no_lead, no_fol = NO_LEADER, NO_FOLLOWER
    f32 = np.float32
    array = np.array

    def neighbour(gap: float | None, speed: float, absent: tuple[float, float]):
        if gap is None:  # none within sensor range: the documented constants
            return absent
        v, h = speed * inv_vs, gap * inv_rng
        return (1.0 if v > 1.0 else (v if v >= 0.0 else 0.0)), (
            1.0 if h > 1.0 else (h if h >= 0.0 else 0.0)
        )

    def obs(snapshot: Snapshot, agent: str) -> np.ndarray:
        vehicles = snapshot.vehicles
        me = vehicles.get(agent)
        if me is None:
            return ZERO_OBS
        # Plain floats and inline clips, one array at the end: numpy ops on a 10-vector and
        # function calls per feature cost more than the rest of the env's step. A clip written
        # as "hi if v > hi else (v if v >= lo else lo)" also maps nan to lo.
        v_lead, h_lead = neighbour(me.leader_gap, me.leader_speed, no_lead)
        v_fol, h_fol = neighbour(me.follower_gap, me.follower_speed, no_fol)
        x = me.x
        v = me.speed * inv_vs
        v_cav = 1.0 if v > 1.0 else (v if v >= 0.0 else 0.0)
        p = x * inv_pos
        p_cav = 3.0 if p > 3.0 else (p if p >= -3.0 else -3.0)
        ems = vehicles.get(EMS_ID)
        if ems is not None and abs(ems.x - x) < v2v:
            v = ems.speed * inv_vs
            v_ev = 1.0 if v > 1.0 else (v if v >= 0.0 else 0.0)
            v = ems.lane * inv_lanes
            l_ev = 1.0 if v > 1.0 else (v if v >= 0.0 else 0.0)
            p = ems.x * inv_pos
            p_ev = 3.0 if p > 3.0 else (p if p >= -3.0 else -3.0)
            return array(
                (v_lead, h_lead, v_fol, h_fol, v_ev, l_ev, p_ev, v_cav, p_cav, 1.0), dtype=f32
            )
        return array((v_lead, h_lead, v_fol, h_fol, 0.0, 0.0, 0.0, v_cav, p_cav, 0.0), dtype=f32)

    return obs


def observe(snapshot: Snapshot, agent: str, cfg: ScenarioConfig) -> np.ndarray:
    """Observation of CAV ``agent``; all zeros when it is not in the network."""
    return make_observer(cfg)(snapshot, agent)


# --- the CAV kind's observation registry (agents.observation) -----------------------------
#
# An observation kind is a function of the scenario config returning (features, low, high,
# observe): the names and bounds of its features and ``observe(snapshot, vehicle) ->
# float32 array`` (ZERO-free: the kind gives absent slots zeros). The SPaT, t_elapsed and
# slot one-hot features of agents.spat / elapsed / slot_indicator follow it, whichever it is.
# ``agents.observation: py:MODULE:FUNC`` (or ``py:FILE.py:FUNC``) names one's own.


def paper_observation(cfg: ScenarioConfig):
    """The paper's nine features and the EMS-in-range flag (the table of the MDP spec)."""
    return OBS_FEATURES, OBS_LOW, OBS_HIGH, make_observer(cfg)


OBSERVATIONS: dict[str, Callable] = {"paper": paper_observation}


@dataclass(frozen=True)
class CavObservation:
    """A scenario's CAV observation: every feature (the observation kind's, then the extras),
    their bounds, the kind's per-vehicle function and the read-only zero observation."""

    features: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    observe: Callable[[Snapshot, str], np.ndarray]
    zero: np.ndarray
    spat: bool
    elapsed: bool


def base_observation(cfg: ScenarioConfig):
    """(features, low, high, observe) of ``agents.observation``."""
    name = cfg.agents.observation
    if name.startswith("py:"):
        from marl_ems.plugins import load_object

        make = load_object(name, "agents.observation")
        if not callable(make):
            raise ValueError(f"agents.observation '{name}': names no function")
    else:
        make = OBSERVATIONS[name]
    features, low, high, observe = make(cfg)
    return (tuple(features), np.asarray(low, dtype=np.float32), np.asarray(high, dtype=np.float32),
            observe)  # fmt: skip


def make_cav_observation(cfg: ScenarioConfig) -> CavObservation:
    """The CAV observation of a scenario (what the CAV kind and bundles use)."""
    features, low, high, observe = base_observation(cfg)
    n = cfg.agents.num_cavs
    extra = ((SPAT_FEATURES if cfg.agents.spat else ())
             + (ELAPSED_FEATURES if cfg.agents.elapsed else ())
             + (tuple(f"slot_{i}" for i in range(n)) if cfg.agents.slot_indicator else ()))  # fmt: skip
    zero = ZERO_OBS
    if len(features) + len(extra) != len(ZERO_OBS) or features != OBS_FEATURES:
        zero = np.zeros(len(features) + len(extra), dtype=np.float32)
        zero.flags.writeable = False
    return CavObservation(
        features=features + extra,
        low=np.concatenate((low, np.zeros(len(extra), np.float32))),
        high=np.concatenate((high, np.ones(len(extra), np.float32))),
        observe=observe, zero=zero, spat=cfg.agents.spat, elapsed=cfg.agents.elapsed,
    )  # fmt: skip

"""The CAV agents ``cav_0 .. cav_{n-1}`` of one env (the kind ``cav``).

Slots, not vehicles: a slot holds the CAV placed there at t0, or (``agents.placement:
penetration``) the next inflow vehicle drawn as a CAV; a slot without a vehicle is inactive
(zero observation, zero reward, ``active`` False) and is never reused in an episode. The
observation is ``agents.observation``'s (marl_ems.observations.OBSERVATIONS; the paper's by
default) and the reward ``reward.kind``'s (marl_ems.rewards.REWARDS). The env's MDP spec
(``marl_ems.ems_corridor_v0``) describes both; this module is their per-step code, the env's
hot path: constants bound once, plain floats, loops over the slots that hold a vehicle only.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np

from marl_ems.agents import ActionError, Control, Episode
from marl_ems.config import ScenarioConfig
from marl_ems.observations import elapsed_feature, make_cav_observation, spat_features
from marl_ems.rewards import make_cav_reward
from marl_ems.start_state import EMS_ID, cav_id


def action_value(agent: str, act: Any, space: str = "Box(-1, 1, (1,))") -> float:
    """The float in one agent's action, or ActionError naming the agent and the value (the
    slow path: anything but a float array of shape (1,))."""
    try:
        arr = np.asarray(act)
    except Exception as e:  # noqa: BLE001 - e.g. ragged lists
        raise ActionError(f"action for {agent}: {act!r} is not a number ({e})") from None
    if arr.dtype.kind not in "fiu" or arr.dtype == np.bool_:
        raise ActionError(f"action for {agent}: {act!r} is not a number (dtype {arr.dtype})")
    if arr.shape not in ((), (1,)):
        raise ActionError(
            f"action for {agent}: {act!r} has shape {arr.shape}; the action space is {space}"
        )
    return float(arr.reshape(-1)[0])


class CavAgents:
    """The CAV slots of one env: spaces (known before SUMO starts) and, per episode, which
    vehicle each slot holds, its observations, rewards and infos."""

    name = "cav"

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg = cfg
        n = cfg.agents.num_cavs
        self.agents = [cav_id(i) for i in range(n)]
        obs = make_cav_observation(cfg)
        self._observe_vid = obs.observe
        self.observation_features = obs.features
        self.observation_space = gymnasium.spaces.Box(obs.low, obs.high, dtype=np.float32)
        self._zero_obs = obs.zero
        self._spat, self._elapsed = obs.spat, obs.elapsed
        self._onehot: dict[str, np.ndarray] | None = None
        if cfg.agents.slot_indicator:
            # one-hot slot features after the others (zero, like the rest, while inactive)
            eye = np.eye(n, dtype=np.float32)
            self._onehot = {a: eye[i] for i, a in enumerate(self.agents)}
        self._max_accel = cfg.agents.max_accel
        self._hold_go = cfg.agents.action == "hold_go"
        self.action_space = (gymnasium.spaces.Discrete(2) if self._hold_go else
                             gymnasium.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32))  # fmt: skip
        self._penetration = cfg.agents.placement == "penetration"
        self.reward = make_cav_reward(cfg)
        self.assigned: list[tuple[str, str]] = []
        self.overflow = 0

    # --- per episode ---
    def reset(self, episode: Episode) -> dict[str, np.ndarray]:
        plan = episode.plan
        self._x_a_of = dict(zip(self.agents, plan.x_a, strict=True))
        # (slot, SUMO id) of every slot that holds a vehicle, in slot order; slots fill from
        # cav_0 up and are never reused. CAVs standing at t0 have SUMO ids equal to their agent
        # ids; inflow CAVs keep theirs ("inflow.N"). The per-step loops visit these, not all
        # slots (most of 64 penetration slots are empty or done).
        self.assigned = [(a, a) for a, x in self._x_a_of.items() if not math.isnan(x)]
        self._next_slot = len(self.assigned)
        self.overflow = plan.overflow
        # Infos are rebuilt only when a fact in them changes (see infos).
        self._info_key: tuple | None = None
        self._info_cache: dict[str, dict[str, Any]] = {}
        self._episode_info = episode.info
        self._stop_lines = tuple(it.stop_line_x for it in episode.geometry.intersections)
        episode.pending.extend(v for _, v in self.assigned)
        self.reward.reset(episode)
        return self.observations(episode)

    def apply(self, actions: dict[str, Any], episode: Episode, control: Control) -> None:
        """Each slot's action as an acceleration (m/s^2; None: SUMO's model) of its vehicle."""
        control.accel = self._hold_go_accelerations(actions) if self._hold_go else (
            self._accelerations(actions))  # fmt: skip

    def _accelerations(self, actions: dict[str, Any]) -> dict[str, float | None]:
        limit = self._max_accel
        accel: dict[str, float | None] = {}
        isfinite, ndarray = math.isfinite, np.ndarray
        for a, vid in self.assigned:
            act = actions.get(a)
            if act is None:
                accel[vid] = None
                continue
            if type(act) is ndarray and act.shape == (1,) and act.dtype.kind == "f":
                u = float(act[0])  # the common case: a policy's float row
            else:
                u = action_value(a, act)
            if not isfinite(u):
                raise ActionError(f"action for {a}: {act!r} is not finite")
            accel[vid] = (1.0 if u > 1.0 else (u if u >= -1.0 else -1.0)) * limit
        return accel

    def _hold_go_accelerations(self, actions: dict) -> dict[str, float | None]:
        """agents.action hold_go: 1 brakes at max_accel, 0 (or None) leaves the step to IDM."""
        accel: dict[str, float | None] = {}
        for a, vid in self.assigned:
            act = actions.get(a)
            u = None if act is None else action_value(a, act, "Discrete(2)")
            if u is not None and u not in (0.0, 1.0):
                raise ActionError(f"action for {a}: {act!r} is not 0 (go) or 1 (hold)")
            accel[vid] = -self._max_accel if u == 1.0 else None
        return accel

    def after_step(self, episode: Episode) -> None:
        if self._penetration and episode.snapshot.departed:
            self._assign_inflow_cavs(episode)

    def _assign_inflow_cavs(self, episode: Episode) -> None:
        """Penetration mode: each vehicle entering with the inflow is a CAV with probability p
        (drawn in SUMO's departure order, so seeded runs repeat); it takes the next unused
        slot, or drives as a human when none is left."""
        p, rng = self.cfg.agents.penetration, episode.rng
        for vid in episode.snapshot.departed:
            if not vid.startswith("inflow") or rng.random() >= p:
                continue
            if self._next_slot >= len(self.agents):
                self.overflow += 1
                continue
            agent = self.agents[self._next_slot]
            self._next_slot += 1
            self.assigned.append((agent, vid))
            episode.pending.append(vid)
            episode.promote(vid)

    def outputs(self, episode: Episode, rewards: dict[str, float]) -> dict[str, np.ndarray]:
        obs = self.observations(episode)
        self.reward(episode, self.assigned, rewards)
        return obs

    def observations(self, episode: Episode) -> dict[str, np.ndarray]:
        # Slots without a vehicle in the network (none yet, left, or entering next step) share
        # the read-only zero observation; the others get theirs (and their one-hot, if set).
        snap = episode.snapshot
        obs = dict.fromkeys(self.agents, self._zero_obs)
        observe, onehot, vehicles = self._observe_vid, self._onehot, snap.vehicles
        spat = self._spat
        if spat:
            switch_at = (episode.switch_times(snap.time) if episode.switch_times is not None
                         else snap.signal_switch)  # fmt: skip
        elapsed = (elapsed_feature(snap.time),) if self._elapsed else ()
        for a, vid in self.assigned:
            if vid in vehicles:
                o = observe(snap, vid)
                if spat:
                    extra = spat_features(vehicles[vid].x, self._stop_lines, snap.signals,
                                          switch_at, snap.time)  # fmt: skip
                    o = np.concatenate((o, np.array(extra + elapsed, dtype=np.float32)))
                elif elapsed:
                    o = np.concatenate((o, np.array(elapsed, dtype=np.float32)))
                obs[a] = o if onehot is None else np.concatenate((o, onehot[a]))
        return obs

    # --- infos ---
    def infos(self, episode: Episode) -> dict[str, dict[str, Any]]:
        # Infos change only when a tracked vehicle appears or leaves, the EMS vehicle passes,
        # a collision happens or a slot fills. Between such events the dicts of the last change
        # are handed out again; they are never mutated once returned (a change builds new
        # ones), so a caller keeping them still sees that step's facts.
        present = episode.snapshot.vehicles
        # Which tracked vehicles are present: their count says it while the set can only
        # shrink (every CAV there from t0), else the ids themselves.
        who = len(present) if episode.tracked_complete else tuple(present)
        shared_key = (EMS_ID in episode.passed, episode.collisions, self.overflow)
        key = (who, shared_key, self._next_slot)
        if key == self._info_key:
            return self._info_cache
        if self._info_key is None or shared_key != self._info_key[1]:
            self._info_cache = self._build_infos(present, shared_key[0], episode.collisions)
        else:
            # Only which vehicles are present (or a slot's vehicle) changed: a new outer dict
            # with new dicts for the slots that changed; the others' dicts are the same objects.
            infos = dict(self._info_cache)
            for a, vid in self.assigned:
                old = infos[a]
                if old["active"] is not (vid in present) or old["sumo_id"] != vid:
                    infos[a] = self._slot_info(a, vid, present)
            self._info_cache = infos
        self._info_key = key
        return self._info_cache

    def _build_infos(self, present, passed: bool, collisions: int) -> dict[str, dict[str, Any]]:
        shared = {**self._episode_info, "ems_passed": passed, "collisions": collisions}
        if self._penetration:
            shared["cav_overflow"] = self.overflow
        self._info_shared = shared
        unused = {"active": False, "x_a": math.nan, "sumo_id": None, **shared}
        # slots no CAV has taken yet share one dict (most of 64 slots)
        infos: dict[str, dict[str, Any]] = dict.fromkeys(self.agents, unused)
        for a, vid in self.assigned:
            infos[a] = self._slot_info(a, vid, present)
        return infos

    def _slot_info(self, agent: str, vid: str, present) -> dict[str, Any]:
        # a slot holding a vehicle: its own facts, then the episode's (self._info_shared)
        return {"active": vid in present, "x_a": self._x_a_of[agent], "sumo_id": vid,
                **self._info_shared}  # fmt: skip

    def first_vehicle(self) -> str:
        """cav_0's vehicle: the first assigned slot's, if any (slots fill from cav_0 up)."""
        return self.assigned[0][1] if self.assigned else ""

    def summary(self) -> dict[str, float]:
        return {}

    def final_infos(self) -> dict[str, dict[str, Any]]:
        return {}

"""``ems_corridor_v0``: CAVs clearing a corridor for an EMS vehicle through fixed-time signals.

## Description

A PettingZoo ``ParallelEnv`` over a real SUMO simulation of the paper's 1x1 or 1x2 grid
(Suo, Jayawardana, Wu, "Model-free Learning of Corridor Clearance", IEEE T-ITS). At t0 the
corridor signal of intersection 1 turns green; standing queues fill both corridor lanes before
it (and, in 1x2, before intersection 2). The EMS vehicle stands in the right lane at distance d
from stop line 1, the CAV(s) in the left lane at x_a. Humans (and uncommanded CAVs) drive by
SUMO's IDM; the EMS vehicle (vClass emergency, desired speed 35 m/s) obeys the signals and
changes lanes by SUMO's own lane-change model when a gap opens. The CAV learns to hold back the
traffic behind it so that the EMS vehicle can move into its lane and pass.

Agents are ``cav_0 .. cav_{n-1}`` (``agents.num_cavs`` slots; with ``signals.agents`` the
signal agents ``tls_*`` follow, see below); the EMS vehicle's SUMO id is
``ems``, a CAV standing at t0 has its agent's name as SUMO id, and ``infos[a]["sumo_id"]`` says
which vehicle a slot holds. ``agents.placement`` chooses the CAVs: ``spaced`` (default, the
paper's: cav_0 at x_a, others ``cav_spacing_slots`` behind as far as the queue reaches), ``placed`` (a list of (lane, x)),
or ``penetration`` (each queued and each entering vehicle is a CAV with probability
``agents.penetration``; a new CAV takes the next unused slot, extra ones drive as humans and are
counted in ``infos[a]["cav_overflow"]``). Every slot stays in ``agents`` for the whole episode:
a slot without a vehicle (not yet used, or its CAV has left) is inactive: zero observation,
zero reward, ``infos[a]["active"] = False``; a slot is never reused within an episode.
Infos (``active``, ``x_a``, ``sumo_id``, ``d``, ``sumo_seed``, ``ems_passed``, ``collisions``,
``cav_overflow``; ``episode_summary`` at the end) are handed out again, unchanged, until one of
their facts changes: treat them as read-only (the env never alters one it has returned).

## Action space

``Box(-1, 1, (1,), float32)`` per CAV agent: the CAV's acceleration as a fraction of
``agents.max_accel`` (3 m/s^2). It is applied as a target speed ``v + a dt`` that SUMO still
caps by its safe speed, the vType's accel/decel limits and red lights, so actions cannot cause
collisions. An agent left out of ``actions`` (or given ``None``) drives by SUMO's IDM that step.
A finite action outside [-1, 1] is clipped to it (as stable-baselines3 clips its samples).
``actions`` must be a dict keyed by agent names; an action is a real number or an array of
shape (1,). A NaN or infinite action, another shape, a non-numeric value or an unknown agent
name raises ``ActionError`` (a ``ValueError``) naming the agent and the value (the actions of
slots that hold no vehicle are not read); so does a non-dict. ``step()`` after ``close()``
raises ``RuntimeError`` (``reset()`` starts SUMO again).

With ``agents.action: hold_go`` (not the paper's; a labelled option) the space is
``Discrete(2)`` per CAV agent instead: 1 brakes at ``agents.max_accel`` (the action -1 above),
0 gives the CAV to SUMO's IDM for that step (as ``None`` does). These are exactly the actions of
the ``hold:T`` controllers, so every member of that family is one such policy. An action is an
integer 0 or 1 (an integer or float array of shape () or (1,) holding one); anything else
raises ``ActionError``.

## Observation space

``Box(OBS_LOW, OBS_HIGH, (10,), float32)`` per CAV agent; x is the corridor coordinate in m upstream
of stop line 1 (negative: downstream of it), the same coordinate as x_a and d.

| idx | name         | meaning                                         | scale            | range  |
|-----|--------------|-------------------------------------------------|------------------|--------|
| 0   | v_lead       | speed of the leader (m/s)                       | / ems_speed      | [0, 1] |
| 1   | h_lead       | gap to the leader (m)                           | / sensor_range   | [0, 1] |
| 2   | v_follower   | speed of the follower (m/s)                     | / ems_speed      | [0, 1] |
| 3   | h_follower   | gap to the follower (m)                         | / sensor_range   | [0, 1] |
| 4   | v_ev         | EMS speed (m/s), 0 out of V2V range             | / ems_speed      | [0, 1] |
| 5   | l_ev         | EMS lane index (0 right), 0 out of range        | / (lanes - 1)    | [0, 1] |
| 6   | p_ev         | EMS x (m), 0 out of range                       | / 200 m          | [-3, 3]|
| 7   | v_cav        | CAV speed (m/s)                                 | / ems_speed      | [0, 1] |
| 8   | p_cav        | CAV x (m)                                       | / 200 m          | [-3, 3]|
| 9   | ems_in_range | 1 if abs(p_cav - p_ev) < v2v_range, else 0      |                  | {0, 1} |

No leader within sensor range reads as (v_lead, h_lead) = (1, 1); no follower as (0, 1).
With ``agents.slot_indicator`` a one-hot of the agent slot follows (``slot_0 .. slot_{n-1}``,
{0, 1}; ``env.observation_features`` names them all), zero like the rest while a slot is
inactive. Off by default (the paper's observation).

With ``agents.elapsed`` (off by default; not the paper's) ``t_elapsed`` follows the ten (after
SPaT's two, before the slot one-hot): the time since t0 / 120 s, clipped to [0, 1]. A policy
that holds for the EMS vehicle for a time that depends on the setting needs it to be Markov.
A bundle trained with it also runs in an env without it: its controller counts the time.

With ``agents.spat`` (SPaT to CAVs, off by default) two features follow the ten (before the
slot one-hot): ``sig_next``, the corridor state of the CAV's next signal (the first stop line
ahead of it: 1 green, 0.5 yellow, 0 red; 0 past the last), and ``t_switch``, the time until
that state next changes / 60 s, clipped to [0, 1]: the plan's switch under fixed-time signals,
the earliest the safety rules allow under signal agents (the rest of the minimum green, of a
yellow or all-red, and of the phases that keep the state, greens at their minimum).

## Rewards

``reward.kind`` chooses one of three (``marl_ems.rewards``; each is linear in its weights for
a given trajectory, which is what ``marl-ems audit`` uses to score weights without training).

**``paper``** (the default): the paper's Eq. 7 with p = p_cav - p_ev (m) and speeds in m/s:
``nu3 v_ev + nu4 v_cav`` if p > 0 (EMS vehicle ahead); ``nu1 v_ev + nu2 v_cav`` if p <= 0 and
the lanes differ; ``v_cav`` if p <= 0 in the same lane or the EMS vehicle has left the network.
nu comes from the scenario (1x1: 0.1, 0.9, 0, 1; 1x2: 1, 0.6, 1, 1). A CAV that has left the
network gets 0 (``reward.after_exit: zero``, the default), or with ``free_flow`` the reward of
driving on ahead at the speed limit (used for training: see train/configs).

**``fork``**: the reward of the authors' Flow code (github.com/dajiangsuo/EV_mixtedAutonomy,
``flow/envs/rl_forEV_env.py``, 2021-08-17), which is not Eq. 7:
``(fork_ev v_ev - fork_cav v_cav) / v_max`` (0.1, 0.9; v_max the speed limit) while the CAV is
ahead of the EMS vehicle (p <= 0), the EMS vehicle is still in the lane it started in, and both
have stood still (below 0.1 m/s) once in the episode; otherwise ``v_cav / v_max``; 0 once
either vehicle has left the network. It pays the CAV for being slow while it is ahead.

**``travel_time``**: ``-(w_ev [EMS vehicle in the corridor] + w_cav [this CAV in it] +
w_humans H) dt`` per step (defaults 10, 1, 0), where "in the corridor" is not yet past the last
intersection at the step's start and H counts the other vehicles on the corridor's lanes
(junctions included) before the last exit road. A fixed-horizon episode sums to exactly
``-(w_ev T_ev + w_cav T_cav + w_humans x human vehicle-seconds)``, T at step resolution (a
vehicle that never passes counts the whole episode).

## Signal agents (``signals.agents: true``)

Agents ``tls_0 .. tls_{n-1}`` (one per corridor signal, in corridor order) follow the CAV slots
in ``agents`` and stay there for the whole episode. Each controls its signal's phase; SUMO's
fixed-time plan no longer switches it (``env.tls_agents``, ``env.cav_agents`` list each kind).

**Action**: ``Discrete(2)``: 0 keep the current phase, 1 advance to the next phase of the
program (the other street's green, through the yellow and any all-red). An int, a NumPy
integer or an integer array of shape () or (1,); anything else raises ``ActionError``. Absent
or ``None``: keep. The action is read only at decision steps: in a green that has lasted a
whole number of ``signals.decision_interval`` (1 s; ``infos[a]["decides"]`` says whether the
next step reads it); at other steps, and in yellow and all-red, it is not read.

**Safety rules** (the env enforces them whatever the policy says; ``marl_ems.agents.signal``):
an advance before the green has lasted ``signals.min_green`` is ignored and counted
(``refused_advances``); a green that has lasted ``signals.max_green`` is advanced by the env
(``forced_advances``); every green is followed by its yellow (``signals.yellow``, 6 s) and then
by the all-red (``signals.all_red`` s, if configured) for their full durations; the two
streets' greens alternate in program order, so no two conflicting movements are ever green.
The fixed-time plan is one legal policy (``marl_ems.controllers.signals``' ``fixed``, which
advances a green once it has lasted ``signals.green``: it reproduces SUMO's own plan step for
step). At t0 each signal stands where its plan stands (intersection 1 at the corridor green's
onset, intersection 2 after ``offset_2``).

**Observation**: ``Box(0, 1, (P + 4 L + 4 L + 4,), float32)`` with P program phases (4, or 6
with an all-red) and L lanes per approach (2); approaches in the order corridor (the EMS
vehicle's), opposite corridor, cross street from the north, from the south; per-lane values
from SUMO lane-area (E2) detectors over each whole approach lane; an approach no vehicle can
enter (the corridor's opposite direction) has none and reads 0
(``env.signal_observation_features`` names the features):

| idx               | name                 | meaning                                        | scale                 |
|-------------------|----------------------|------------------------------------------------|-----------------------|
| 0 .. P-1          | phase_p              | one-hot of the current program phase           |                       |
| P                 | t_phase              | time in the current phase (s)                  | / max_green, clipped  |
| P+1 .. P+4L       | ``queue_<appr>_<l>`` | halting vehicles (speed < 1.39 m/s) on the lane| / lane capacity (24)  |
| P+4L+1 .. P+8L    | ``occ_<appr>_<l>``   | occupancy of the lane (%)                      | / 100                 |
| P+8L+1            | ems_dist             | EMS distance to this stop line (m), 0 if not in range | / v2i_range    |
| P+8L+2            | ems_lane             | EMS lane index (0 right), 0 if not in range    | / (lanes - 1)         |
| P+8L+3            | ems_in_range         | 1 while the EMS vehicle approaches within ``signals.v2i_range`` of the stop line (V2I), else 0 | |

**Reward** (per step, each signal): ``reward_ems_speed * v_ev`` (m/s, while the EMS vehicle
approaches the signal within V2I range, else 0) ``- reward_queue * Q`` (Q: halting vehicles on
all its approaches, or with ``reward_queue_term: pressure`` the absolute Varaiya pressure,
vehicles on its lanes minus those on the lanes they feed at the other signal)
``- reward_cross_delay * D`` (D: halting vehicles on the cross street's approaches, the rate
at which its stopped delay accrues, veh s per s). The CAV reward is unchanged.

**Infos** of a signal agent, every step: ``active`` (True), ``phase``, ``decides``, and the
episode's counts so far: ``advances`` (applied), ``refused_advances``, ``forced_advances``,
``early_greens`` (advances out of the other street's green before its plan end while the EMS
vehicle is in range), ``green_extensions`` (corridor greens kept past the plan's with the EMS
vehicle in range), ``preemptions`` (the two added). At the episode's end they add its sums over
steps: ``cross_queue`` and ``queue`` (halting vehicles on the cross street's / all approaches,
veh steps) and ``cross_delay`` (the cross street's stopped delay, step length x
``cross_queue``, veh s: the time its vehicles spend below 5 km/h, SUMO's E2 halting speed and
the HCM's stopped-delay threshold). The episode summary adds every signal's counts and sums up
under the same keys. Infos are reused between changes like the CAVs' (treat them read-only).

## Starting state

``reset(seed=s, options={"x_a": .., "d": ..})`` places the start state described above; without
options (x_a, d) come from the scenario's ``start`` section (fixed, or sampled uniformly per
episode from a [low, high] range with the env's seeded RNG). The EMS vehicle and cav_0
stand exactly at the requested d and x_a (their lane's queue shifts back by under 7.5 m from the
slots 1 + 7.5 k m; sampled values are slots); ``infos[a]["x_a"]`` and ``["d"]`` hold the placed ones. Each
episode runs SUMO with its own explicit ``--seed`` drawn from the env RNG (``infos[a]["sumo_seed"]``);
with ``sim.fast_reset`` (training) a ``reset()`` without a seed reloads SUMO's saved empty state
instead of restarting SUMO, its random streams running on (``sumo_seed`` -1); a seeded reset
always restarts.

## Episode end

Termination (all agents) when the EMS vehicle and every CAV have entered the road after the
corridor's last intersection (``sim.end_on_clear``); truncation at ``sim.horizon`` steps (600 of
0.5 s). A SUMO failure raises ``SimulationError``; the next ``reset()`` starts a clean SUMO.

## Arguments

``parallel_env(scenario="paper_1x2", backend="libsumo", cache_dir=None, render_mode=None,
record=False, record_corridor=False, sumo_args=(), **overrides)``: a scenario name or YAML
path, and overrides by dotted (``"sim.horizon"``) or unique bare key (``horizon=100``).
``backend="traci"`` allows several envs in one process; ``render_mode="human"`` opens sumo-gui
(traci). ``record`` keeps the episode's snapshots in ``env.episode_snapshots`` (for metrics; without it
the stop-line loops are read only at the last intersection and only as long as the episode
summary's throughput can use them, so ``snapshot.crossings`` is partial);
``record_corridor`` adds every corridor vehicle to them (for time-space diagrams);
``sumo_args`` are extra SUMO options.

## Version history

* v0: initial release; signal agents (``signals.agents``) and SPaT (``agents.spat``) added,
  both off by default (every earlier scenario steps exactly as before); reward kinds
  ``fork`` and ``travel_time`` and ``agents.elapsed`` added, off by default (likewise).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from marl_ems.agents import signal as sigk
from marl_ems.config import ConfigError, ScenarioConfig, load_scenario
from marl_ems.network import ScenarioFiles, build_scenario
from marl_ems.observations import (
    ZERO_OBS,
    elapsed_feature,
    make_observer,
    observation_bounds,
    observation_features,
    spat_features,
)
from marl_ems.rewards import STOOD_SPEED, cav_reward, fork_reward, travel_time_reward
from marl_ems.sim import Snapshot, SumoSimulation
from marl_ems.start_state import EMS_ID, StartPlan, cav_id, plan_start

__all__ = ["ActionError", "EmsCorridorEnv", "env", "parallel_env"]


class ActionError(ValueError):
    """An action the env cannot apply (not finite, wrong shape, not a number, unknown agent)."""


def _action_value(agent: str, act: Any, space: str = "Box(-1, 1, (1,))") -> float:
    """The float in one agent's action, or ActionError naming the agent and the value (the
    slow path of step(): anything but a float array of shape (1,))."""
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


# pettingzoo.test.parallel_api_test probes reset() with options={"options": 1}; any other
# unknown option is a typo and raises.
_PROBE_OPTIONS = {"options"}


def parallel_env(scenario: str | ScenarioConfig = "paper_1x2", **kwargs: Any) -> EmsCorridorEnv:
    return EmsCorridorEnv(scenario, **kwargs)


def env(scenario: str | ScenarioConfig = "paper_1x2", **kwargs: Any):
    """The AEC version (PettingZoo's parallel_to_aec)."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(scenario, **kwargs))


def _start_candidates(cfg: ScenarioConfig, which: str) -> list[float]:
    """Queue slots a scenario's ``start`` value can give: the value itself, or every slot
    inside a [low, high] range (one queue slot drawn uniformly per episode)."""
    value = getattr(cfg.start, which)
    if which == "x_a" and cfg.agents.placement != "spaced":
        return [0.0]  # x_a places no CAV here: "placed" lists positions, "penetration" draws them
    if not isinstance(value, tuple):
        return [float(value)]
    half = cfg.slot_spacing / 2
    slots = cfg.cav_slot_xs() if which == "x_a" else cfg.ems_slot_xs()
    out = [x for x in slots if value[0] - half <= x <= value[1] + half]
    if which == "x_a":  # keep slots where every extra CAV fits behind cav_0
        d = cfg.ems_slot_xs()[0]
        ok = []
        for x in out:
            try:
                plan_start(cfg, x, d)
                ok.append(x)
            except ConfigError:
                pass
        out = ok
    if not out:
        raise ConfigError(f"{cfg.name}: 'start.{which}' = {list(value)} holds no usable queue slot")
    return out


class EmsCorridorEnv(ParallelEnv):
    metadata = {"name": "ems_corridor_v0", "render_modes": ["human"], "is_parallelizable": True}

    def __init__(
        self,
        scenario: str | ScenarioConfig = "paper_1x2",
        backend: str = "libsumo",
        cache_dir: str | None = None,
        render_mode: str | None = None,
        record: bool = False,
        record_corridor: bool = False,
        sumo_args: tuple[str, ...] = (),
        **overrides: Any,
    ) -> None:
        if render_mode not in (None, "human"):
            raise ValueError(f"render_mode must be None or 'human', got {render_mode!r}")
        self.cfg: ScenarioConfig = load_scenario(scenario, overrides or None)
        self.render_mode = render_mode
        self.backend = "traci" if render_mode == "human" else backend
        self._cache_dir = cache_dir
        self.record = record
        self.record_corridor = record_corridor
        self._sumo_args = tuple(sumo_args)
        n = self.cfg.agents.num_cavs
        self.cav_agents = [cav_id(i) for i in range(n)]
        # the signal agents' kind (marl_ems.agents.signal): none unless signals.agents
        self._signals = sigk.SignalAgents(self.cfg, ActionError)
        self.tls_agents = self._signals.agents
        self._n_tls = len(self.tls_agents)
        self.possible_agents = self.cav_agents + self.tls_agents
        self.agents = self.possible_agents[:]
        self._observe_vid = make_observer(self.cfg)
        self.observation_features = observation_features(self.cfg)
        low, high = observation_bounds(self.cfg)
        self._obs_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        self._zero_obs = ZERO_OBS
        self._onehot: dict[str, np.ndarray] | None = None
        if self.cfg.agents.slot_indicator:
            # one-hot slot features after the paper's ten (zero, like the rest, while inactive)
            eye = np.eye(n, dtype=np.float32)
            self._onehot = {a: eye[i] for i, a in enumerate(self.cav_agents)}
        if len(low) != len(ZERO_OBS):  # SPaT, t_elapsed or one-hot features: zero them too
            self._zero_obs = np.zeros(len(low), dtype=np.float32)
            self._zero_obs.flags.writeable = False
        # Constants the per-step path reads, bound once.
        self._max_accel = self.cfg.agents.max_accel
        self._nu = self.cfg.reward
        self._zero_after_exit = self.cfg.reward.after_exit == "zero"
        self._v_free = self.cfg.network.speed_limit
        self._end_on_clear = self.cfg.sim.end_on_clear
        self._horizon = self.cfg.sim.horizon
        self._hold_go = self.cfg.agents.action == "hold_go"
        self._act_space = (gymnasium.spaces.Discrete(2) if self._hold_go else
                           gymnasium.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32))  # fmt: skip
        self._agent_set = frozenset(self.possible_agents)
        self.observation_spaces = dict.fromkeys(self.cav_agents, self._obs_space)
        self.action_spaces = dict.fromkeys(self.cav_agents, self._act_space)
        self._spat = self.cfg.agents.spat
        self._elapsed = self.cfg.agents.elapsed
        self._reward_kind = self.cfg.reward.kind
        self._dt = self.cfg.sim.step_length
        self._tls_set = frozenset(self.tls_agents)
        self._tls_obs_space = self._signals.observation_space
        self._tls_act_space = self._signals.action_space
        self.signal_observation_features = self._signals.observation_features
        for a in self.tls_agents:
            self.observation_spaces[a] = self._tls_obs_space
            self.action_spaces[a] = self._tls_act_space
        # SUMO starts at the first reset, never here: SuperSuit builds an env in the parent
        # process just to read its spaces.
        self._files: ScenarioFiles | None = None
        self._sim: SumoSimulation | None = None
        self._rng: np.random.Generator | None = None
        self._snapshot: Snapshot | None = None
        self._plan: StartPlan | None = None
        self._steps = 0
        self._collisions = 0
        self._sumo_seed = -1
        self.episode_snapshots: list[Snapshot] = []
        self._penetration = self.cfg.agents.placement == "penetration"
        self._x_a_slots = _start_candidates(self.cfg, "x_a")
        self._d_slots = _start_candidates(self.cfg, "d")

    # --- PettingZoo API ---------------------------------------------------------------------
    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        return self._tls_obs_space if agent in self._tls_set else self._obs_space

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        return self._tls_act_space if agent in self._tls_set else self._act_space

    # --- the signal agents (tls_*) ----------------------------------------------------------
    @property
    def files(self) -> ScenarioFiles:
        if self._files is None:
            self._files = build_scenario(self.cfg, self._cache_dir)
        return self._files

    @property
    def simulation(self) -> SumoSimulation | None:
        """The simulation adapter (None before the first reset), for benchmarks and tools that
        drive SUMO around the env; stepping it directly puts the env's episode out of step."""
        return self._sim

    def signal_layouts(self) -> tuple[sigk.SignalLayout, ...]:
        """The signals' layouts (for signal controllers' EpisodeContext); empty before the
        first reset or without signal agents."""
        return self._signals.layouts

    @property
    def snapshot(self) -> Snapshot | None:
        """The latest snapshot (read-only facts of the current step)."""
        return self._snapshot

    @property
    def start_plan(self) -> StartPlan | None:
        return self._plan

    @property
    def sumo_seed(self) -> int:
        """The explicit --seed of the current episode's SUMO run."""
        return self._sumo_seed

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
        options = dict(options or {})
        unknown = set(options) - {"x_a", "d", "sumo_seed"} - _PROBE_OPTIONS
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {sorted(unknown)}; allowed: x_a, d, sumo_seed"
            )
        x_a = float(options["x_a"]) if "x_a" in options else self._sample(self._x_a_slots)
        d = float(options["d"]) if "d" in options else self._sample(self._d_slots)
        self._sumo_seed = int(options.get("sumo_seed", self._rng.integers(0, 2**31 - 1)))
        self._plan = plan_start(self.cfg, x_a, d, self._rng)
        if self._sim is None:
            g = self.files.geometry
            self._exit_x = g.lane_x0[f"{g.last_exit_edge}_0"]
            self._sim = SumoSimulation(
                self.cfg,
                self.files,
                backend=self.backend,
                gui=self.render_mode == "human",
                record_corridor=self.record_corridor,
                extra_args=self._sumo_args,
            )
        self._sim.record_corridor = self.record_corridor
        self._sim.count_humans = self._reward_kind == "travel_time" and self.cfg.reward.w_humans > 0
        self._sim.read_events = self.record or self._penetration
        self.agents = self.possible_agents[:]
        self._steps = 0
        self._collisions = 0
        self._x_a_of = dict(zip(self.cav_agents, self._plan.x_a, strict=True))
        # (slot, SUMO id) of every slot that holds a vehicle, in slot order; slots fill from
        # cav_0 up and are never reused. CAVs standing at t0 have SUMO ids equal to their agent
        # ids; inflow CAVs keep theirs ("inflow.N"). The per-step loops visit these, not all
        # slots (most of 64 penetration slots are empty or done).
        self._assigned: list[tuple[str, str]] = [
            (a, a) for a, x in self._x_a_of.items() if not math.isnan(x)
        ]
        self._next_slot = len(self._assigned)
        self._overflow = self._plan.overflow
        # Infos are rebuilt only when a fact in them changes (see _infos).
        self._info_key: tuple | None = None
        self._info_cache: dict[str, dict[str, Any]] = {}
        # An explicit seed always restarts SUMO (the episode repeats from the seed alone).
        self._snapshot = self._sim.reset(self._sumo_seed, self._plan, restart=seed is not None)
        if not self._sim.last_reset_seeded:  # sim.fast_reset: SUMO did not restart
            self._sumo_seed = -1
        self._episode_info = {"d": self._plan.d, "sumo_seed": self._sumo_seed}  # in every info
        # Stop-line crossings: a record (metrics) needs every intersection's; otherwise only the
        # episode summary's throughput reads them, at the last intersection, up to the end of
        # the green in which the EMS vehicle crossed it (no later crossing can count).
        self._last_k = len(self.files.geometry.intersections) - 1
        self._t_ems_cross: float | None = None
        self._watch_green = not self.record
        self._sim.read_crossings_at(None if self.record else (self._last_k,))
        self.episode_snapshots = [self._snapshot] if self.record else []
        # A light log kept in every episode for the end-of-episode summary (training logs):
        # passage times and stop-line crossings are rare events, signals one char a step.
        self._t_pass: dict[str, float] = {}
        # not yet past the last intersection
        self._pending = [EMS_ID, *(v for _, v in self._assigned)]
        self._log_signals: list[tuple[str, ...]] = [self._snapshot.signals]
        # reward.kind fork: the vehicles that have stood still once, and the EMS start lane
        first = self._snapshot.vehicles
        self._stood = {v for v, st in first.items() if st.speed < STOOD_SPEED}
        self._ev_start_lane = first[EMS_ID].lane if EMS_ID in first else 0
        self._log_crossings: list[tuple[int, int, str, float]] = []
        if self._n_tls:
            self._signals.reset(self.files.geometry, self._sim.tls_start, self._snapshot,
                                self._episode_info)  # fmt: skip
        return self._observations(self._snapshot), self._infos(self._snapshot)

    def _observations(self, snap: Snapshot) -> dict[str, np.ndarray]:
        # Slots without a vehicle in the network (none yet, left, or entering next step) share
        # the read-only zero observation; the others get theirs (and their one-hot, if set).
        obs = dict.fromkeys(self.cav_agents, self._zero_obs)
        observe, onehot, vehicles = self._observe_vid, self._onehot, snap.vehicles
        spat = self._spat
        if spat:
            stop_lines = tuple(it.stop_line_x for it in self.files.geometry.intersections)
            switch_at = self._signals.switch_times(snap.time) if self._n_tls else snap.signal_switch
        elapsed = (elapsed_feature(snap.time),) if self._elapsed else ()
        for a, vid in self._assigned:
            if vid in vehicles:
                o = observe(snap, vid)
                if spat:
                    extra = spat_features(vehicles[vid].x, stop_lines, snap.signals, switch_at,
                                          snap.time)  # fmt: skip
                    o = np.concatenate((o, np.array(extra + elapsed, dtype=np.float32)))
                elif elapsed:
                    o = np.concatenate((o, np.array(elapsed, dtype=np.float32)))
                obs[a] = o if onehot is None else np.concatenate((o, onehot[a]))
        if self._n_tls:
            obs.update(self._signals.obs)
        return obs

    def _assign_inflow_cavs(self, snap: Snapshot) -> None:
        """Penetration mode: each vehicle entering with the inflow is a CAV with probability p
        (drawn in SUMO's departure order, so seeded runs repeat); it takes the next unused
        slot, or drives as a human when none is left."""
        p = self.cfg.agents.penetration
        for vid in snap.departed:
            if not vid.startswith("inflow") or self._rng.random() >= p:
                continue
            if self._next_slot >= len(self.cav_agents):
                self._overflow += 1
                continue
            agent = self.cav_agents[self._next_slot]
            self._next_slot += 1
            self._assigned.append((agent, vid))
            self._pending.append(vid)
            self._sim.promote(vid)

    def _sample(self, candidates: list[float]) -> float:
        if len(candidates) == 1:
            return candidates[0]
        return candidates[int(self._rng.integers(len(candidates)))]

    def step(self, actions: dict[str, Any]):
        if self._sim is None:
            raise RuntimeError(
                "step() on a closed env (or before reset()): call reset() to start SUMO"
            )
        if self._snapshot is None or not self.agents:
            raise RuntimeError("call reset() before step() (the episode has ended)")
        accel = self._accelerations(actions)
        if self._n_tls:
            self._signals.apply(actions, self._snapshot, self._sim.set_phase)
        snap = self._sim.step(accel)
        if self._n_tls:
            self._signals.after_step()
        self._snapshot = snap
        self._steps += 1
        if snap.collisions:
            self._collisions += len(snap.collisions)
        if self.record:
            self.episode_snapshots.append(snap)
        self._log_signals.append(snap.signals)
        if snap.crossings:
            self._log_crossings.extend(snap.crossings)
            if self._t_ems_cross is None:
                for c in snap.crossings:
                    if c.veh_id == EMS_ID and c.intersection == self._last_k:
                        self._t_ems_cross = c.time
        if (
            self._watch_green
            and self._t_ems_cross is not None
            and snap.signals[self._last_k] != "G"
            and snap.time >= self._t_ems_cross
        ):
            self._sim.read_crossings_at(())  # that green has ended: the summary has its data
            self._watch_green = False
        if self._penetration and snap.departed:
            self._assign_inflow_cavs(snap)
        pending_before = self._pending[:] if self._reward_kind == "travel_time" else None
        if self._pending:
            self._mark_passed(snap)
        agents = self.agents
        # Empty slots: reward 0; a CAV that has left earns by reward.after_exit.
        rewards = dict.fromkeys(agents, 0.0)
        if self._n_tls:
            self._signals.outputs(snap, rewards)
        obs = self._observations(snap)
        self._cav_rewards(snap, rewards, pending_before)
        cleared = self._end_on_clear and not self._pending
        truncated = self._steps >= self._horizon and not cleared
        terminations = dict.fromkeys(agents, cleared)
        truncations = dict.fromkeys(agents, truncated)
        infos = self._infos(snap)
        if cleared or truncated:
            self.agents = []
            summary = self.episode_summary()
            # copies: the cached per-agent dicts were handed out in earlier steps
            infos = {a: {**info, "episode_summary": summary} for a, info in infos.items()}
            for k, a in enumerate(self.tls_agents):
                infos[a].update(self._signals.sums(k))
        return obs, rewards, terminations, truncations, infos

    def _accelerations(self, actions: Any) -> dict[str, float | None]:
        """SUMO id -> acceleration (m/s^2; None: SUMO's model) of every slot holding a vehicle;
        ActionError for a non-dict, an unknown agent or an unusable action."""
        if not isinstance(actions, dict):
            raise ActionError(
                f"actions must be a dict of agent name -> action, got {type(actions).__name__} "
                f"{actions!r:.80}"
            )
        if not self._agent_set.issuperset(actions):
            unknown = sorted(map(str, set(actions) - self._agent_set))
            raise ActionError(
                f"actions for unknown agent(s) {unknown}: this env's agents are "
                f"{self.possible_agents[0]}..{self.possible_agents[-1]}"
            )
        # Hot path (the env's cost next to SUMO's step): constants bound at construction,
        # plain-float clipping, loops over the slots that hold a vehicle only.
        if self._hold_go:
            return self._hold_go_accelerations(actions)
        limit = self._max_accel
        accel: dict[str, float | None] = {}
        isfinite, ndarray = math.isfinite, np.ndarray
        for a, vid in self._assigned:
            act = actions.get(a)
            if act is None:
                accel[vid] = None
                continue
            if type(act) is ndarray and act.shape == (1,) and act.dtype.kind == "f":
                u = float(act[0])  # the common case: a policy's float row
            else:
                u = _action_value(a, act)
            if not isfinite(u):
                raise ActionError(f"action for {a}: {act!r} is not finite")
            accel[vid] = (1.0 if u > 1.0 else (u if u >= -1.0 else -1.0)) * limit
        return accel

    def _hold_go_accelerations(self, actions: dict) -> dict[str, float | None]:
        """agents.action hold_go: 1 brakes at max_accel, 0 (or None) leaves the step to IDM."""
        accel: dict[str, float | None] = {}
        for a, vid in self._assigned:
            act = actions.get(a)
            u = None if act is None else _action_value(a, act, "Discrete(2)")
            if u is not None and u not in (0.0, 1.0):
                raise ActionError(f"action for {a}: {act!r} is not 0 (go) or 1 (hold)")
            accel[vid] = -self._max_accel if u == 1.0 else None
        return accel

    def _mark_passed(self, snap: Snapshot) -> None:
        """Record the passing time of every pending vehicle that is gone from the network
        (only possible past the last signal) or on its exit road."""
        vehicles, exit_x = snap.vehicles, self._exit_x
        passed = [v for v in self._pending if (st := vehicles.get(v)) is None or st.x <= exit_x]
        for vid in passed:
            self._t_pass[vid] = snap.time
            self._pending.remove(vid)

    def _cav_rewards(self, snap: Snapshot, rewards: dict[str, float],
                     pending_before: list[str] | None) -> None:  # fmt: skip
        """Each CAV slot's reward by reward.kind (``pending_before``: the vehicles not yet
        past the last signal at the step's start, for travel_time)."""
        nu, vehicles = self._nu, snap.vehicles
        if self._reward_kind == "paper":
            v_free, skip_absent = self._v_free, self._zero_after_exit
            for a, vid in self._assigned:
                if not (skip_absent and vid not in vehicles):
                    rewards[a] = cav_reward(snap, vid, nu, v_free)
        elif self._reward_kind == "fork":
            self._fork_rewards(snap, rewards)
        else:
            assert pending_before is not None
            ems_in, humans = EMS_ID in pending_before, snap.corridor_humans
            for a, vid in self._assigned:
                rewards[a] = travel_time_reward(ems_in, vid in pending_before, humans,
                                                self._dt, nu)  # fmt: skip

    def _fork_rewards(self, snap: Snapshot, rewards: dict[str, float]) -> None:
        """reward.kind fork: the authors' code reward per CAV (marl_ems.rewards.fork_reward)."""
        vehicles, stood = snap.vehicles, self._stood
        for vid, st in vehicles.items():  # tracked vehicles only: EMS and CAVs
            if vid not in stood and st.speed < STOOD_SPEED:
                stood.add(vid)
        ems = vehicles.get(EMS_ID)
        for a, vid in self._assigned:
            me = vehicles.get(vid)
            if me is None or ems is None:
                rewards[a] = 0.0
                continue
            rewards[a] = fork_reward(me.speed, me.x, ems.speed, ems.x, ems.lane,
                                     self._ev_start_lane, EMS_ID in stood and vid in stood,
                                     self._nu, self._v_free)  # fmt: skip

    def episode_summary(self) -> dict[str, float]:
        """Facts of the episode so far: T_ev and T_cav (s since t0, step resolution; nan if
        not passed), throughput at the last intersection (veh/h per lane), collisions, steps."""
        from marl_ems.metrics import throughput
        from marl_ems.records import EpisodeRecord

        g = self.files.geometry
        dt = self.cfg.sim.step_length
        rec = EpisodeRecord(
            step_length=self.cfg.sim.step_length,
            stop_line_x=[it.stop_line_x for it in g.intersections],
            exit_x=[],
            time=[dt * (k + 1) for k in range(len(self._log_signals))],
            signals=["".join(sig) for sig in self._log_signals],
            crossings=[tuple(c) for c in self._log_crossings],
        )
        q, _ = throughput(rec, len(g.intersections) - 1)
        nan = float("nan")
        out = {
            "T_ev": self._t_pass.get(EMS_ID, nan),
            # cav_0's vehicle: the first assigned slot, if any (slots fill from cav_0 up)
            "T_cav": self._t_pass.get(self._assigned[0][1] if self._assigned else "", nan),
            "q": q,
            "collisions": self._collisions,
            "steps": self._steps,
        }
        if self._n_tls:  # every signal's counts and sums added up
            out.update(self._signals.summary())
        return out

    def _infos(self, snap: Snapshot) -> dict[str, dict[str, Any]]:
        # Infos change only when a tracked vehicle appears or leaves, the EMS vehicle passes,
        # a collision happens or a slot fills. Between such events the dicts of the last change
        # are handed out again; they are never mutated once returned (a change builds new
        # ones), so a caller keeping them still sees that step's facts.
        if self._n_tls:  # signal infos change every step (their sums do)
            return {**self._cav_infos(snap), **self._signals.infos()}
        return self._cav_infos(snap)

    def _cav_infos(self, snap: Snapshot) -> dict[str, dict[str, Any]]:
        present = snap.vehicles
        # Which tracked vehicles are present: their count says it while the set can only
        # shrink (every CAV there from t0), else the ids themselves.
        who = len(present) if self._sim.tracked_complete else tuple(present)
        shared_key = (EMS_ID in self._t_pass, self._collisions, self._overflow)
        key = (who, shared_key, self._next_slot)
        if key == self._info_key:
            return self._info_cache
        if self._info_key is None or shared_key != self._info_key[1]:
            self._info_cache = self._build_infos(present, shared_key[0])
        else:
            # Only which vehicles are present (or a slot's vehicle) changed: a new outer dict
            # with new dicts for the slots that changed; the others' dicts are the same objects.
            infos = dict(self._info_cache)
            for a, vid in self._assigned:
                old = infos[a]
                if old["active"] is not (vid in present) or old["sumo_id"] != vid:
                    infos[a] = self._slot_info(a, vid, present)
            self._info_cache = infos
        self._info_key = key
        return self._info_cache

    def _build_infos(self, present, passed: bool) -> dict[str, dict[str, Any]]:
        shared = {**self._episode_info, "ems_passed": passed, "collisions": self._collisions}
        if self._penetration:
            shared["cav_overflow"] = self._overflow
        self._info_shared = shared
        unused = {"active": False, "x_a": math.nan, "sumo_id": None, **shared}
        # slots no CAV has taken yet share one dict (most of 64 slots)
        infos: dict[str, dict[str, Any]] = dict.fromkeys(self.cav_agents, unused)
        for a, vid in self._assigned:
            infos[a] = self._slot_info(a, vid, present)
        return infos

    def _slot_info(self, agent: str, vid: str, present) -> dict[str, Any]:
        # a slot holding a vehicle: its own facts, then the episode's (self._info_shared)
        return {"active": vid in present, "x_a": self._x_a_of[agent], "sumo_id": vid,
                **self._info_shared}  # fmt: skip

    def render(self) -> None:
        """With render_mode="human" the sumo-gui window shows the simulation as it steps."""
        return None

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None

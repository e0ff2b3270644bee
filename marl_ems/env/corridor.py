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
a given trajectory, which is what ``marl-ems audit`` uses to score weights without training),
or names one's own, ``py:MODULE:CLASS`` (the class interface: ``marl_ems.rewards``).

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

## Agent kinds of one's own (``agents.kinds``)

The CAV slots and the signal agents are two agent kinds of one protocol (``marl_ems.agents``:
spaces, then per step ``apply``, ``after_step``, ``outputs``, ``infos``); a scenario adds its own
with ``agents.kinds: [py:MODULE:CLASS]``. Their agents follow the CAVs' and the signals', with
their kind's spaces, observations, rewards and infos (which must hold ``active``); one shared
policy per kind in training. Likewise ``agents.observation: py:MODULE:FUNC`` replaces the CAV
observation above (its own features and bounds; SPaT, t_elapsed and the slot one-hot follow it).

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
  ``fork`` and ``travel_time`` and ``agents.elapsed`` added, off by default (likewise);
  agent kinds, observations and rewards of one's own (``agents.kinds``, ``agents.observation``,
  ``reward.kind: py:...``), none by default (likewise).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from marl_ems.agents import ActionError, AgentKind, Control, Episode, load_kind_class
from marl_ems.agents import signal as sigk
from marl_ems.agents.cav import CavAgents
from marl_ems.agents.signal import SignalAgents
from marl_ems.config import ConfigError, ScenarioConfig, load_scenario
from marl_ems.network import ScenarioFiles, build_scenario
from marl_ems.sim import Snapshot, SumoSimulation
from marl_ems.start_state import EMS_ID, StartPlan, plan_start

__all__ = ["ActionError", "EmsCorridorEnv", "env", "parallel_env"]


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
        self._compose_kinds()
        # Constants the per-step path reads, bound once.
        self._end_on_clear = self.cfg.sim.end_on_clear
        self._horizon = self.cfg.sim.horizon
        # SUMO starts at the first reset, never here: SuperSuit builds an env in the parent
        # process just to read its spaces.
        self._files: ScenarioFiles | None = None
        self._sim: SumoSimulation | None = None
        self._rng: np.random.Generator | None = None
        self._snapshot: Snapshot | None = None
        self._plan: StartPlan | None = None
        self._episode: Episode | None = None
        self._sumo_seed = -1
        self.episode_snapshots: list[Snapshot] = []
        self._penetration = self.cfg.agents.placement == "penetration"
        self._x_a_slots = _start_candidates(self.cfg, "x_a")
        self._d_slots = _start_candidates(self.cfg, "d")

    def _compose_kinds(self) -> None:
        """The agent kinds of this scenario (marl_ems.agents): the CAV slots, the signal agents
        with signals.agents, then agents.kinds' own; their agents, in that order, are the
        env's, each with its kind's spaces."""
        self._cavs = CavAgents(self.cfg)
        self._signals = SignalAgents(self.cfg) if self.cfg.signals.agents else None
        extras = [load_kind_class(name)(self.cfg) for name in self.cfg.agents.kinds]
        self._kinds: list[AgentKind] = [self._cavs, *([self._signals] if self._signals else []),
                                        *extras]  # fmt: skip
        self.cav_agents = self._cavs.agents
        self.tls_agents = self._signals.agents if self._signals else []
        self.possible_agents = [a for k in self._kinds for a in k.agents]
        self.agents = self.possible_agents[:]
        self._agent_set = frozenset(self.possible_agents)
        self.observation_features = self._cavs.observation_features
        self.signal_observation_features = (
            self._signals.observation_features if self._signals else ()
        )
        self.kind_observation_features = {k.name: k.observation_features for k in self._kinds}
        self.observation_spaces = {a: k.observation_space for k in self._kinds for a in k.agents}
        self.action_spaces = {a: k.action_space for k in self._kinds for a in k.agents}
        # what the CAV reward asks of the adapter and the env (a reward of one's own may say
        # neither: marl_ems.rewards)
        reward = self._cavs.reward
        self._counts_humans = bool(getattr(reward, "counts_humans", False))
        self._needs_pending_before = bool(getattr(reward, "needs_pending_before", False))

    # --- PettingZoo API ---------------------------------------------------------------------
    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        return self.action_spaces[agent]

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
        return self._signals.layouts if self._signals else ()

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

    # --- reset ------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
        x_a, d = self._start_setting(options)
        self._sumo_seed = int((options or {}).get("sumo_seed", self._rng.integers(0, 2**31 - 1)))
        self._plan = plan_start(self.cfg, x_a, d, self._rng)
        self._start_simulation()
        self.agents = self.possible_agents[:]
        # An explicit seed always restarts SUMO (the episode repeats from the seed alone).
        self._snapshot = self._sim.reset(self._sumo_seed, self._plan, restart=seed is not None)
        if not self._sim.last_reset_seeded:  # sim.fast_reset: SUMO did not restart
            self._sumo_seed = -1
        ep = self._episode = self._new_episode()
        self._control = Control(self._sim.set_phase)
        self._reset_logs()
        # last kind first: the CAVs' SPaT features read the signal agents' timers
        first = {kind.name: kind.reset(ep) for kind in reversed(self._kinds)}
        obs = {a: o for kind in self._kinds for a, o in first[kind.name].items()}
        return obs, self._infos(ep)

    def _start_setting(self, options: dict[str, Any] | None) -> tuple[float, float]:
        """(x_a, d) of the episode: the options', else drawn from the start slots."""
        options = dict(options or {})
        unknown = set(options) - {"x_a", "d", "sumo_seed"} - _PROBE_OPTIONS
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {sorted(unknown)}; allowed: x_a, d, sumo_seed"
            )
        x_a = float(options["x_a"]) if "x_a" in options else self._sample(self._x_a_slots)
        d = float(options["d"]) if "d" in options else self._sample(self._d_slots)
        return x_a, d

    def _start_simulation(self) -> None:
        """The adapter (started at the first reset) and what it reads this episode."""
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
        self._sim.count_humans = self._counts_humans
        self._sim.read_events = self.record or self._penetration

    def _new_episode(self) -> Episode:
        """The episode's facts the kinds read, at t0."""
        sim = self._sim
        return Episode(
            cfg=self.cfg, geometry=self.files.geometry, rng=self._rng, plan=self._plan,
            info={"d": self._plan.d, "sumo_seed": self._sumo_seed},  # in every info
            snapshot=self._snapshot, tls_start=sim.tls_start,
            # not yet past the last intersection (the CAV kind adds its vehicles)
            pending=[EMS_ID], tracked_complete=sim.tracked_complete, promote=sim.promote,
            switch_times=self._signals.switch_times if self._signals else None,
        )  # fmt: skip

    def _reset_logs(self) -> None:
        """The episode's light log, kept in every episode for the end-of-episode summary
        (training logs): passage times and stop-line crossings are rare events, signals one
        char a step."""
        # Stop-line crossings: a record (metrics) needs every intersection's; otherwise only the
        # episode summary's throughput reads them, at the last intersection, up to the end of
        # the green in which the EMS vehicle crossed it (no later crossing can count).
        self._last_k = len(self.files.geometry.intersections) - 1
        self._t_ems_cross: float | None = None
        self._watch_green = not self.record
        self._sim.read_crossings_at(None if self.record else (self._last_k,))
        self.episode_snapshots = [self._snapshot] if self.record else []
        self._log_signals: list[tuple[str, ...]] = [self._snapshot.signals]
        self._log_crossings: list[tuple[int, int, str, float]] = []

    def _sample(self, candidates: list[float]) -> float:
        if len(candidates) == 1:
            return candidates[0]
        return candidates[int(self._rng.integers(len(candidates)))]

    # --- step -------------------------------------------------------------------------------
    def step(self, actions: dict[str, Any]):
        ep = self._check_step(actions)
        control = self._control
        for kind in self._kinds:  # before SUMO's step, on the snapshot the agents saw
            kind.apply(actions, ep, control)
        snap = self._sim.step(control.accel)
        self._snapshot = ep.snapshot = snap
        ep.steps += 1
        self._log_step(snap)
        for kind in self._kinds:
            kind.after_step(ep)
        ep.pending_before = ep.pending[:] if self._needs_pending_before else None
        if ep.pending:
            self._mark_passed(ep)
        agents = self.agents
        # Empty slots: reward 0; a CAV that has left earns by reward.after_exit.
        rewards = dict.fromkeys(agents, 0.0)
        obs: dict[str, np.ndarray] = {}
        for kind in self._kinds:
            obs.update(kind.outputs(ep, rewards))
        cleared = self._end_on_clear and not ep.pending
        truncated = ep.steps >= self._horizon and not cleared
        terminations = dict.fromkeys(agents, cleared)
        truncations = dict.fromkeys(agents, truncated)
        ep.tracked_complete = self._sim.tracked_complete  # a CAV taken from the inflow ends it
        infos = self._infos(ep)
        if cleared or truncated:
            infos = self._end_episode(infos)
        return obs, rewards, terminations, truncations, infos

    def _check_step(self, actions: Any) -> Episode:
        """The running episode; RuntimeError before reset() or after close(), ActionError for
        a non-dict or an unknown agent (each kind checks its agents' actions)."""
        if self._sim is None:
            raise RuntimeError(
                "step() on a closed env (or before reset()): call reset() to start SUMO"
            )
        if self._snapshot is None or not self.agents:
            raise RuntimeError("call reset() before step() (the episode has ended)")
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
        return self._episode

    def _log_step(self, snap: Snapshot) -> None:
        """The step's collisions, record and log (signals, crossings), and the end of the
        green after which the summary's crossings are known."""
        ep = self._episode
        if snap.collisions:
            ep.collisions += len(snap.collisions)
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

    def _mark_passed(self, ep: Episode) -> None:
        """Record the passing time of every pending vehicle that is gone from the network
        (only possible past the last signal) or on its exit road."""
        vehicles, exit_x, snap = ep.snapshot.vehicles, self._exit_x, ep.snapshot
        passed = [v for v in ep.pending if (st := vehicles.get(v)) is None or st.x <= exit_x]
        for vid in passed:
            ep.passed[vid] = snap.time
            ep.pending.remove(vid)

    def _end_episode(self, infos: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        """The last step's infos: every agent's with the episode summary, each kind's own
        additions (the signals' sums) after it."""
        self.agents = []
        summary = self.episode_summary()
        # copies: the cached per-agent dicts were handed out in earlier steps
        infos = {a: {**info, "episode_summary": summary} for a, info in infos.items()}
        for kind in self._kinds:
            for a, extra in kind.final_infos().items():
                infos[a].update(extra)
        return infos

    def episode_summary(self) -> dict[str, float]:
        """Facts of the episode so far: T_ev and T_cav (s since t0, step resolution; nan if
        not passed), throughput at the last intersection (veh/h per lane), collisions, steps."""
        from marl_ems.metrics import throughput
        from marl_ems.records import EpisodeRecord

        g, ep = self.files.geometry, self._episode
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
            "T_ev": ep.passed.get(EMS_ID, nan),
            "T_cav": ep.passed.get(self._cavs.first_vehicle(), nan),
            "q": q,
            "collisions": ep.collisions,
            "steps": ep.steps,
        }
        for kind in self._kinds:  # the signals' counts and sums added up; others' own keys
            out.update(kind.summary())
        return out

    def _infos(self, ep: Episode) -> dict[str, dict[str, Any]]:
        # The CAVs' infos change only when one of their facts does (marl_ems.agents.cav);
        # signal infos every step (their sums do).
        if len(self._kinds) == 1:
            return self._cavs.infos(ep)
        out: dict[str, dict[str, Any]] = {}
        for kind in self._kinds:
            out.update(kind.infos(ep))
        return out

    def render(self) -> None:
        """With render_mode="human" the sumo-gui window shows the simulation as it steps."""
        return None

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None

"""The signal agent kind (``tls_0 .. tls_{n-1}``): layout, safety rules, observation, reward.

No SUMO here: ``SignalAgents`` (what the env composes next to its CAV slots) reads the
adapter's snapshots (``Snapshot.lane_areas``) and sets phases through the adapter's
``set_phase``; the pieces it is built from (``SignalTimer``, the safety state machine;
``signal_observation``, ``pressure``, ``signal_reward``) are functions of plain values, tested
by hand. The MDP (action, observation table, reward, safety rules, infos) is specified in the
env's module docstring (``marl_ems.ems_corridor_v0``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np

from marl_ems.agents import ActionError, Control, Episode
from marl_ems.config import ConfigError, ScenarioConfig
from marl_ems.network import APPROACH_NAMES, CROSS_APPROACHES, SignalGeometry
from marl_ems.start_state import EMS_ID

KEEP, ADVANCE = 0, 1
GREEN, YELLOW, ALL_RED = "green", "yellow", "all_red"


def tls_id(k: int) -> str:
    return f"tls_{k}"


@dataclass(frozen=True)
class SignalLayout:
    """What a signal's agent and its controllers may know about it (from the built net)."""

    index: int  # k: tls_k, corridor order
    kinds: tuple[str, ...]  # per program phase: GREEN, YELLOW or ALL_RED
    durations: tuple[float, ...]  # s, the fixed-time plan's phase durations
    serves: tuple[tuple[int, ...], ...]  # per phase, the approaches whose through links are green
    corridor_green: int  # the phase in which the corridor (the EMS vehicle's approach) is green
    downstream: tuple[tuple[int, int] | None, ...]  # per approach: (signal, approach) it feeds
    lanes: int  # per approach
    capacity: int  # the most vehicles a detector (the whole lane) counts at jam spacing
    # vehicles on a detector per unit of occupancy (a fraction): lane length / vehicle length;
    # occupancy x this is the number of vehicles on the lane (whole ones exactly)
    vehicles_at_full: float
    stop_line_x: float  # m, corridor x of the stop line
    corridor_chars: tuple[str, ...]  # per phase, the corridor movement's state: 'G', 'y', 'r'

    @property
    def n_phases(self) -> int:
        return len(self.kinds)

    @property
    def green_phases(self) -> tuple[int, ...]:
        return tuple(p for p, k in enumerate(self.kinds) if k == GREEN)

    def next_green(self, phase: int) -> int:
        """The green phase the program reaches next after ``phase``."""
        p = (phase + 1) % self.n_phases
        while self.kinds[p] != GREEN:
            p = (p + 1) % self.n_phases
        return p


def phase_kind(state: str) -> str:
    """A program phase's kind from its SUMO state string."""
    if "G" in state or "g" in state:
        return GREEN
    return YELLOW if ("y" in state or "Y" in state) else ALL_RED


def movement_char(c: str) -> str:
    """A link's SUMO state as the corridor movement's: 'G' (G, g), 'y' (y, Y) or 'r'."""
    return "G" if c in "Gg" else ("y" if c in "yY" else "r")


def signal_layouts(geometry_signals: Sequence[SignalGeometry], stop_line_x: Sequence[float],
                   corridor_links: Sequence[int], jam_spacing: float, vehicle_length: float
                   ) -> tuple[SignalLayout, ...]:  # fmt: skip
    out = []
    for k, sg in enumerate(geometry_signals):
        kinds = tuple(phase_kind(st) for st in sg.phase_states)
        corridor = [p for p, served in enumerate(sg.serves) if 0 in served]
        out.append(
            SignalLayout(
                index=k,
                kinds=kinds,
                durations=sg.phase_durations,
                serves=sg.serves,
                corridor_green=corridor[0],
                downstream=sg.downstream,
                lanes=sg.lanes,
                # whole vehicles at jam spacing plus one partly on the detector
                capacity=int(sg.lane_length // jam_spacing) + 1,
                vehicles_at_full=sg.lane_length / vehicle_length,
                stop_line_x=float(stop_line_x[k]),
                corridor_chars=tuple(
                    movement_char(st[corridor_links[k]]) for st in sg.phase_states
                ),
            )
        )
    return tuple(out)


def expected_phases(cfg: ScenarioConfig) -> int:
    """Phases of netgenerate's plan: green, yellow (and all-red) for each of the two streets.
    Known before SUMO runs, so the observation space can be built without the net."""
    return 6 if cfg.signals.all_red > 0 else 4


# --- the safety rules: a pure state machine ---------------------------------------------------

# Events of SignalTimer.before_step
NONE, ADVANCED, REFUSED, FORCED, TRANSITION = 0, 1, 2, 3, 4


class SignalTimer:
    """One signal's phase and time in it, counted in steps, and the rules that the env enforces
    whatever the policy asks:

    * a green ends only by an advance at a decision step once it has lasted ``min_steps``
      (an earlier advance is refused), or by the env once it has lasted ``max_steps``;
    * a green is always followed by its yellow, and that by the all-red if the plan has one,
      each for its full plan duration (``durations[p]`` steps); actions are not read then;
    * the next green follows in program order (the two streets alternate).

    ``before_step`` is called before each simulation step with whether the policy advances; it
    returns the event and leaves ``phase`` as it must be shown during that step. ``after_step``
    counts the step. ``elapsed`` is how many steps the current phase has been shown.
    """

    __slots__ = ("decision_steps", "durations", "elapsed", "green", "max_steps", "min_steps",
                 "phase")  # fmt: skip

    def __init__(self, kinds: Sequence[str], durations_steps: Sequence[int], min_steps: int,
                 max_steps: int, decision_steps: int, phase: int, elapsed: int) -> None:  # fmt: skip
        self.green = tuple(k == GREEN for k in kinds)
        self.durations = tuple(int(d) for d in durations_steps)
        self.min_steps, self.max_steps = int(min_steps), int(max_steps)
        self.decision_steps = int(decision_steps)
        self.phase, self.elapsed = int(phase), int(elapsed)

    @property
    def decides(self) -> bool:
        """Whether the action of the coming step is read: in a green that has lasted a whole
        number of decision intervals."""
        return self.green[self.phase] and self.elapsed % self.decision_steps == 0

    def before_step(self, advance: bool) -> int:
        p = self.phase
        if not self.green[p]:
            if self.elapsed >= self.durations[p]:
                self._switch()
                return TRANSITION
            return NONE
        if advance and self.elapsed % self.decision_steps == 0:
            if self.elapsed < self.min_steps:
                return REFUSED  # min_steps <= max_steps: no forced end due either
            self._switch()
            return ADVANCED
        if self.elapsed >= self.max_steps:
            self._switch()
            return FORCED
        return NONE

    def _switch(self) -> None:
        self.phase = (self.phase + 1) % len(self.green)
        self.elapsed = 0

    def after_step(self) -> None:
        self.elapsed += 1

    def earliest_change_steps(self, chars: Sequence[str]) -> int:
        """Steps until a movement's state (``chars[p]``: 'G', 'y' or 'r' in phase p) can next
        change at the earliest (SPaT under signal agents): the rest of the current phase (a
        green at its minimum), plus the following phases in which its state stays the same."""
        p, n = self.phase, len(self.green)
        total = max((self.min_steps if self.green[p] else self.durations[p]) - self.elapsed, 0)
        q = (p + 1) % n
        while q != p and chars[q] == chars[p]:
            total += self.min_steps if self.green[q] else self.durations[q]
            q = (q + 1) % n
        return total


def steps_of(seconds: float, dt: float) -> int:
    """Whole steps of a duration (config validation makes them whole)."""
    return int(round(seconds / dt))


# --- observation --------------------------------------------------------------------------


def signal_observation_features(n_phases: int, lanes: int) -> tuple[str, ...]:
    """Names of a signal agent's observation features, in order (see the env's MDP table)."""
    lane_names = [f"{a}_{lane}" for a in APPROACH_NAMES for lane in range(lanes)]
    return (
        *(f"phase_{p}" for p in range(n_phases)),
        "t_phase",
        *(f"queue_{n}" for n in lane_names),
        *(f"occ_{n}" for n in lane_names),
        "ems_dist",
        "ems_lane",
        "ems_in_range",
    )


def signal_observation_bounds(n_phases: int, lanes: int) -> tuple[np.ndarray, np.ndarray]:
    n = len(signal_observation_features(n_phases, lanes))
    return np.zeros(n, np.float32), np.ones(n, np.float32)


def ems_approach(ems_x: float | None, stop_line_x: float, v2i_range: float) -> float | None:
    """Distance (m) of the EMS vehicle to a signal's stop line while it approaches it within
    V2I range (0 <= distance <= range); None otherwise (out of range, passed, or gone)."""
    if ems_x is None:
        return None
    dist = ems_x - stop_line_x
    return dist if 0.0 <= dist <= v2i_range else None


def signal_observation(phase: int, elapsed_s: float, halting: Sequence[int],
                       occupancy: Sequence[float], ems_dist: float | None, ems_lane: int,
                       n_phases: int, max_green: float, capacity: float, v2i_range: float,
                       lanes: int) -> np.ndarray:  # fmt: skip
    """One signal's observation (the env's MDP table), from plain values; for tests and tools.
    The env builds the same values through ``make_signal_observer``."""
    onehot = [0.0] * n_phases
    onehot[phase] = 1.0
    t = min(elapsed_s / max_green, 1.0)
    q = [min(h / capacity, 1.0) for h in halting]
    o = [min(max(x / 100.0, 0.0), 1.0) for x in occupancy]
    if ems_dist is None:
        ems = [0.0, 0.0, 0.0]
    else:
        ems = [ems_dist / v2i_range, min(ems_lane / max(lanes - 1, 1), 1.0), 1.0]
    return np.array([*onehot, t, *q, *o, *ems], dtype=np.float32)


# --- rewards and the quantities metrics sum --------------------------------------------------


def pressure(vehicles_by_signal: Sequence[Sequence[float]], k: int, layout: SignalLayout,
             approaches: Sequence[int] | None = None) -> float:  # fmt: skip
    """Varaiya's pressure at signal ``k`` over ``approaches`` (all by default): sum over their
    lanes of the vehicles on the lane minus those on the lane it feeds, where that lane is an
    approach of another signal (a lane leaving the network counts as empty). Per-lane values
    are in ``SignalGeometry.e2_ids`` order (approach, then lane)."""
    lanes = layout.lanes
    here = vehicles_by_signal[k]
    total = 0.0
    for a in range(len(layout.downstream)) if approaches is None else approaches:
        down = layout.downstream[a]
        for lane in range(lanes):
            q = here[a * lanes + lane]
            if down is not None:
                q -= vehicles_by_signal[down[0]][down[1] * lanes + lane]
            total += q
    return total


def signal_reward(ems_speed: float | None, queue_term: float, cross_halting: float,
                  w_ems: float, w_queue: float, w_cross: float) -> float:  # fmt: skip
    """r = w_ems v_ev (m/s, 0 unless the EMS vehicle approaches the signal within V2I range)
    - w_queue queue_term (halting vehicles, or |pressure|) - w_cross cross_halting (the cross
    street's halting vehicles: its stopped delay accrues at this many veh s per s)."""
    r = -w_queue * queue_term - w_cross * cross_halting
    if ems_speed is not None:
        r += w_ems * ems_speed
    return r


def cross_halting(halting: Sequence[int], lanes: int) -> int:
    """Halting vehicles on the cross street's approaches of one signal. Summed over steps and
    times the step length it is the cross street's stopped delay (veh s): the time its vehicles
    spend below 5 km/h (SUMO's E2 halting speed, 1.39 m/s; the HCM's stopped-delay threshold)."""
    first = CROSS_APPROACHES[0] * lanes
    return sum(halting[first : first + len(CROSS_APPROACHES) * lanes])


# --- the kind as the env composes it ---------------------------------------------------------

# Per-signal counts in infos and (added up) in the episode summary.
COUNTERS = (
    "advances",  # the policy's advances applied
    "refused_advances",  # advances during the minimum green (ignored)
    "forced_advances",  # greens the env ended at max_green
    "early_greens",  # advances out of another street's green before its plan end, EMS in range
    "green_extensions",  # corridor greens kept past the plan's green with the EMS in range
)
SUMS = ("cross_delay", "cross_queue", "queue")  # per signal at the episode's end, and added up


def parse_action(agent: str, act: Any, error: type[Exception]) -> int:
    """A signal's action as 0 (keep) or 1 (advance); ``error`` naming the agent otherwise. A
    bool is not an action (``True`` is an int in Python, but no policy or controller means
    "advance" by it: a comparison's result passed on by mistake is refused)."""
    if type(act) is int or (isinstance(act, np.integer) and not isinstance(act, np.bool_)):
        value = int(act)
    else:
        try:
            arr = np.asarray(act)
        except Exception as e:  # noqa: BLE001 - e.g. ragged lists
            raise error(f"action for {agent}: {act!r} is not 0 or 1 ({e})") from None
        if arr.dtype.kind not in "iu" or arr.shape not in ((), (1,)):
            raise error(
                f"action for {agent}: {act!r} is not 0 (keep) or 1 (advance); the action "
                "space is Discrete(2)"
            )
        value = int(arr.reshape(-1)[0])
    if value not in (0, 1):
        raise error(f"action for {agent}: {act!r} is not 0 (keep) or 1 (advance)")
    return value


class SignalAgents:
    """The signal agents ``tls_0 .. tls_{n-1}`` of one env: their spaces (known before SUMO
    starts), and per episode their timers, observations, rewards, counts and sums. It reads
    only snapshots and sets phases through the adapter's ``set_phase``; the env calls
    ``reset``, then each step ``apply`` (before SUMO's step), ``after_step`` and ``outputs``."""

    name = "tls"

    def __init__(self, cfg: ScenarioConfig, error: type[Exception] = ActionError) -> None:
        sig, dt, lanes = cfg.signals, cfg.sim.step_length, cfg.network.lanes
        self.cfg, self._error = cfg, error
        n = cfg.network.intersections if sig.agents else 0
        self.agents = [tls_id(k) for k in range(n)]
        self.n_phases = expected_phases(cfg)
        self.observation_features = signal_observation_features(self.n_phases, lanes)
        low, high = signal_observation_bounds(self.n_phases, lanes)
        self.observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gymnasium.spaces.Discrete(2)
        self._dt = dt
        self._decision_steps = steps_of(sig.decision_interval, dt)
        self._min_steps, self._max_steps = steps_of(sig.min_green, dt), steps_of(sig.max_green, dt)
        self._plan_green = steps_of(sig.green, dt)
        self._onehots = tuple(tuple(float(i == p) for i in range(self.n_phases))
                              for p in range(self.n_phases))  # fmt: skip
        self._t_scale = dt / sig.max_green  # t_phase per step in the phase
        self._cross_first = CROSS_APPROACHES[0] * lanes  # first cross-street lane, e2_ids order
        self._pressure_term = sig.reward_queue_term == "pressure"
        self._inv_v2i, self._inv_lanes = 1.0 / sig.v2i_range, 1.0 / max(lanes - 1, 1)
        self.layouts: tuple[SignalLayout, ...] = ()
        self.timers: list[SignalTimer] = []
        self._stats: list[dict[str, int]] = []

    def reset(self, episode: Episode) -> dict[str, np.ndarray]:
        """Timers from where each plan stands at t0 (the reset's insertion step counted);
        returns the first observations."""
        cfg, geometry, tls_start = self.cfg, episode.geometry, episode.tls_start
        snap, episode_info = episode.snapshot, episode.info
        if not self.layouts:
            if len(geometry.signals) != len(self.agents):
                raise ConfigError(f"{cfg.name}: the build has no signal detectors")
            self.layouts = signal_layouts(
                geometry.signals,
                [it.stop_line_x for it in geometry.intersections],
                [it.link_indices[0] for it in geometry.intersections],
                cfg.slot_spacing,
                cfg.vehicles.length,
            )
            for lay in self.layouts:
                if lay.n_phases != self.n_phases:
                    raise ConfigError(
                        f"{cfg.name}: signal {lay.index} has {lay.n_phases} phases, the "
                        f"observation space was built for {self.n_phases}"
                    )
            n_lanes = len(APPROACH_NAMES) * cfg.network.lanes
            # per signal and observation feature: what the raw value is multiplied by
            self._capacity = self.layouts[0].capacity
            row = ([1.0] * (self.n_phases + 1) + [1.0 / self._capacity] * n_lanes
                   + [0.01] * n_lanes + [1.0] * 3)  # fmt: skip
            self._shape = (len(self.layouts), len(row))
            self._scale = np.array([row] * len(self.layouts), dtype=np.float32)
            self._vehicles_per_pct = self.layouts[0].vehicles_at_full * 0.01
        dt = self._dt
        self.timers = [
            SignalTimer(lay.kinds, [steps_of(d, dt) for d in lay.durations], self._min_steps,
                        self._max_steps, self._decision_steps, phase, steps_of(into, dt) + 1)
            for lay, (phase, into) in zip(self.layouts, tls_start, strict=True)
        ]  # fmt: skip
        self._stats = [dict.fromkeys(COUNTERS, 0) for _ in self.layouts]
        self._sums = [[0, 0] for _ in self.layouts]  # cross-street and all halting, summed
        self._version = [0] * len(self.layouts)  # bumped when a signal's counts change
        self._info_cache: list[dict[tuple, dict[str, Any]]] = [{} for _ in self.layouts]
        self._episode_info = episode_info
        # (agent, timer, layout, counts) per signal: what the per-step loops walk
        self._loop = tuple(zip(self.agents, self.timers, self.layouts, self._stats, strict=True))
        self.obs = self._outputs(snap, None)
        return self.obs

    def apply(self, actions: dict[str, Any], episode: Episode, control: Control) -> None:
        """Before the SUMO step: each signal's action (read at its decision steps only) through
        the safety rules; a phase change is set in SUMO now (``control.set_phase(k, phase)``).
        The EMS vehicle's position is the snapshot the agents acted on (what the signal
        knew)."""
        set_phase = control.set_phase
        ems = episode.snapshot.vehicles.get(EMS_ID)
        ems_x = ems.x if ems is not None else None
        v2i, plan_green, error = self.cfg.signals.v2i_range, self._plan_green, self._error
        for k, (a, timer, lay, stats) in enumerate(self._loop):
            phase, elapsed = timer.phase, timer.elapsed
            if timer.green[phase]:
                decides = elapsed % timer.decision_steps == 0
                if not decides and elapsed < timer.max_steps and elapsed != plan_green:
                    continue  # the common step: nothing is read, nothing can happen
                act = actions.get(a) if decides else None
                advance = act is not None and parse_action(a, act, error) == ADVANCE
            elif elapsed < timer.durations[phase]:
                continue  # inside a yellow or all-red
            else:
                advance = False
            event = timer.before_step(advance)
            if event == NONE:
                if (phase == lay.corridor_green and timer.elapsed == plan_green
                        and ems_x is not None and 0.0 <= ems_x - lay.stop_line_x <= v2i):  # fmt: skip
                    stats["green_extensions"] += 1  # kept past the plan for the EMS
                    self._version[k] += 1
                continue
            self._version[k] += 1
            if event == REFUSED:
                stats["refused_advances"] += 1
                continue
            if event == ADVANCED:
                stats["advances"] += 1
                if (phase != lay.corridor_green and elapsed < timer.durations[phase]
                        and ems_x is not None and 0.0 <= ems_x - lay.stop_line_x <= v2i):  # fmt: skip
                    stats["early_greens"] += 1  # the other street's green cut short for the EMS
            elif event == FORCED:
                stats["forced_advances"] += 1
            set_phase(k, timer.phase)

    def after_step(self, episode: Episode) -> None:
        for timer in self.timers:
            timer.elapsed += 1  # SignalTimer.after_step, inlined

    def outputs(self, episode: Episode, rewards: dict[str, float]) -> dict[str, np.ndarray]:
        return self._outputs(episode.snapshot, rewards)

    def _outputs(self, snap: Any, rewards: dict[str, float] | None) -> dict[str, np.ndarray]:
        """Each signal's observation (the env's MDP table) and, after a step (``rewards``
        given), its reward and the episode's sums of halting vehicles. One pass per signal
        over plain values, one array for all: this is the signal agents' per-step cost."""
        ems = snap.vehicles.get(EMS_ID)
        sig = self.cfg.signals
        v2i, inv_v2i, inv_lanes = sig.v2i_range, self._inv_v2i, self._inv_lanes
        t_scale, onehots = self._t_scale, self._onehots
        w_ems, w_queue, w_cross = sig.reward_ems_speed, sig.reward_queue, sig.reward_cross_delay
        cross_at, all_sums, pressure_term = self._cross_first, self._sums, self._pressure_term
        # pressure: vehicles on each lane (occupancy x vehicles_at_full), as max_pressure
        per_pct = self._vehicles_per_pct
        vehicles_all = (
            [[o * per_pct for o in la.occupancy] for la in snap.lane_areas] if pressure_term else ()
        )
        flat: list[float] = []
        over = False
        cap = self._capacity
        for k, ((a, timer, lay, _), la) in enumerate(zip(self._loop, snap.lane_areas,
                                                         strict=True)):  # fmt: skip
            t = timer.elapsed * t_scale
            halting = la.halting
            dist = -1.0 if ems is None else ems.x - lay.stop_line_x
            if 0.0 <= dist <= v2i:
                lane = ems.lane * inv_lanes
                ems_feat = (dist * inv_v2i, lane if lane < 1.0 else 1.0, 1.0)
                v_ev = ems.speed
            else:
                ems_feat, v_ev = (0.0, 0.0, 0.0), None
            flat.extend((*onehots[timer.phase], t if t < 1.0 else 1.0, *halting, *la.occupancy,
                         *ems_feat))  # fmt: skip
            if max(halting) > cap:
                over = True
            if rewards is None:
                continue
            # the cross street's halting vehicles: its stopped delay this step is dt x this
            cross = sum(halting[cross_at:])
            queue = sum(halting)
            sums = all_sums[k]
            sums[0] += cross
            sums[1] += queue
            term = abs(pressure(vehicles_all, k, lay)) if pressure_term else queue
            r = -w_queue * term - w_cross * cross
            rewards[a] = r + w_ems * v_ev if v_ev is not None else r
        # Raw counts and % of every signal in one flat array, scaled by one multiply (queue /
        # capacity, % / 100); each signal's observation is a row of this step's array.
        arr = np.array(flat, dtype=np.float32).reshape(self._shape)
        arr *= self._scale
        if over:  # a queue above capacity: never at jam spacing; the space's bound
            np.minimum(arr, 1.0, out=arr)
        self.obs = dict(zip(self.agents, arr, strict=True))
        return self.obs

    def infos(self, episode: Episode | None = None) -> dict[str, dict[str, Any]]:
        """Each signal's infos: rebuilt only when its phase, ``decides`` or a count changes
        (one handed out is never changed afterwards, as the CAVs')."""
        out = {}
        for k, (a, timer, _, stats) in enumerate(self._loop):
            key = (timer.phase, timer.decides, self._version[k])
            cache = self._info_cache[k]
            info = cache.get(key)
            if info is None:
                if len(cache) > 8:  # old phases and counts: never asked for again
                    cache.clear()
                info = cache[key] = {
                    "active": True, "phase": timer.phase, "decides": timer.decides, **stats,
                    "preemptions": stats["early_greens"] + stats["green_extensions"],
                    **self._episode_info,
                }  # fmt: skip
            out[a] = info
        return out

    def sums(self, k: int) -> dict[str, float]:
        """Signal k's sums over the episode's steps (its last infos; added up in the summary):
        halting vehicles on the cross street's / all approaches (veh steps) and the cross
        street's stopped delay (veh s)."""
        cross, queue = self._sums[k]
        return {"cross_delay": cross * self._dt, "cross_queue": cross, "queue": queue}

    def final_infos(self) -> dict[str, dict[str, Any]]:
        """Each signal's sums over the episode, added to its last infos."""
        return {a: self.sums(k) for k, a in enumerate(self.agents)}

    def summary(self) -> dict[str, float]:
        """Every signal's counts and sums added up (the episode summary's signal keys)."""
        out: dict[str, float] = {key: sum(st[key] for st in self._stats) for key in COUNTERS}
        out["preemptions"] = out["early_greens"] + out["green_extensions"]
        sums = [self.sums(k) for k in range(len(self.layouts))]
        for key in SUMS:
            out[key] = sum(sm[key] for sm in sums)
        return out

    def switch_times(self, now: float) -> tuple[float, ...]:
        """SPaT under signal agents: per signal, the earliest time (s since t0) its corridor
        state can change under the safety rules."""
        dt = self._dt
        return tuple(
            now + timer.earliest_change_steps(lay.corridor_chars) * dt
            for timer, lay in zip(self.timers, self.layouts, strict=True)
        )

"""The signal agent kind (``tls_0 .. tls_{n-1}``): layout, safety rules, observation, reward.

Pure code: the env reads SUMO through the adapter's snapshot (``Snapshot.lane_areas``) and
sets phases through it; everything here is a function of plain values, so it is unit-tested by
hand. The MDP (action, observation table, reward, safety rules) is specified in the env's
module docstring (``marl_ems.ems_corridor_v0``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from marl_ems.config import ScenarioConfig
from marl_ems.network import APPROACH_NAMES, CROSS_APPROACHES, SignalGeometry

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

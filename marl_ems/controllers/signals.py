"""Scripted signal controllers for the signal agents ``tls_*`` (``signals.agents: true``).

Same interface as the CAV controllers (``reset(context)`` per episode, ``act(observations)``
per step); they read only the signal agents' observations and what ``EpisodeContext`` says
was known at t0 (the plan, ``context.signals``: each signal's phases, the approaches each
green serves and where each approach leads). Actions are 0 (keep) or 1 (advance) per signal
agent; the env's safety rules (minimum and maximum green, yellow, all-red) apply to all of
them. ``JointController`` runs a CAV controller and a signal controller together.

Observation indices of signal agent k (see the env's MDP table): ``phase_*`` one-hot (P
phases), ``t_phase`` = time in phase / max_green, per lane ``queue_*`` = halting vehicles /
lane capacity and ``occ_*``, then ``ems_dist``, ``ems_lane``, ``ems_in_range``.
"""

from __future__ import annotations

import numpy as np

from marl_ems.agents.signal import ADVANCE, GREEN, KEEP, SignalLayout, pressure
from marl_ems.controllers.base import Actions, Controller, EpisodeContext

SIGNAL_CONTROLLERS = ("fixed", "preempt", "max_pressure")  # plus rl:PATH (the lead's)


class _SignalReader:
    """Reads a signal agent's observation back into plain values (phase, s in phase,
    halting vehicles per lane, EMS in range)."""

    def __init__(self, context: EpisodeContext) -> None:
        if not context.signals:
            raise ValueError(
                "a signal controller needs signal agents: run a scenario with signals.agents: "
                "true (e.g. paper_1x2_signals)"
            )
        cfg = context.cfg
        self.agents = context.tls_agents
        self.layouts = context.signals
        self.n_phases = context.signals[0].n_phases
        self.max_green = cfg.signals.max_green
        self.half_step = cfg.sim.step_length / 2  # tolerance of float32 times
        self.lanes = context.signals[0].lanes
        self.n_lanes = 4 * self.lanes

    def phase(self, obs: np.ndarray) -> int:
        return int(np.argmax(obs[: self.n_phases]))

    def elapsed(self, obs: np.ndarray) -> float:
        return float(obs[self.n_phases]) * self.max_green

    def halting(self, obs: np.ndarray, layout: SignalLayout) -> tuple[int, ...]:
        q = obs[self.n_phases + 1 : self.n_phases + 1 + self.n_lanes]
        return tuple(int(round(float(x) * layout.capacity)) for x in q)

    def vehicles(self, obs: np.ndarray, layout: SignalLayout) -> tuple[float, ...]:
        """Vehicles on each lane, from its occupancy (exact for whole vehicles)."""
        start = self.n_phases + 1 + self.n_lanes
        return tuple(float(x) * layout.vehicles_at_full for x in obs[start : start + self.n_lanes])

    @staticmethod
    def ems_in_range(obs: np.ndarray) -> bool:
        return bool(obs[-1] > 0.5)


class FixedSignalController(Controller):
    """The paper's fixed-time plan: a green is advanced once it has lasted its plan duration
    (31 s in the paper's scenarios), so with ``decision_interval`` dividing it the signals
    switch exactly when SUMO's own plan would (tested)."""

    name = "fixed"

    def reset(self, context: EpisodeContext) -> None:
        self._r = _SignalReader(context)

    def plan_action(self, obs: np.ndarray, layout: SignalLayout) -> int:
        p = self._r.phase(obs)
        if layout.kinds[p] != GREEN:
            return KEEP
        return ADVANCE if self._r.elapsed(obs) >= layout.durations[p] - self._r.half_step else KEEP

    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        r = self._r
        return {
            a: self.plan_action(observations[a], lay)
            for a, lay in zip(r.agents, r.layouts, strict=True)
            if a in observations
        }


class PreemptController(FixedSignalController):
    """EMS signal preemption as deployed (the sequence of the U.S. MUTCD, 2009 edition,
    Section 4D.27 "Preemption and Priority Control of Traffic Control Signals", described
    for emergency vehicles in U.S. DOT ITS JPO / FHWA, "Traffic Signal Preemption for
    Emergency Vehicles: A Cross-Cutting Study", FHWA-JPO-05-010, 2006): once the EMS vehicle
    is detected approaching (here: within ``signals.v2i_range`` of the stop line, the
    observation's ``ems_in_range``),

    * if its approach (the corridor) is green, the green is held (green extension), up to the
      env's maximum green;
    * otherwise the conflicting green is ended as soon as the minimum green allows (early
      green), through its full yellow and all-red (MUTCD 4D.27: the yellow change and red
      clearance are not shortened), and the corridor's green follows and is held;
    * once the EMS vehicle has passed the stop line (no longer approaching), the signal goes
      back to the plan at once: a green that has run past its plan duration is advanced.

    Departures from deployed practice: the minimum green is not shortened on preemption (the
    env enforces it for every policy), and there is no dedicated exit phase.
    """

    name = "preempt"

    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        r = self._r
        out: Actions = {}
        for a, lay in zip(r.agents, r.layouts, strict=True):
            obs = observations.get(a)
            if obs is None:
                continue
            if not r.ems_in_range(obs):
                out[a] = self.plan_action(obs, lay)
                continue
            p = r.phase(obs)
            if p == lay.corridor_green or lay.kinds[p] != GREEN:
                out[a] = KEEP  # hold the EMS vehicle's green; clearance intervals run by themselves
            else:  # a conflicting green: end it once the minimum green allows
                min_green = self._min_green
                out[a] = ADVANCE if r.elapsed(obs) >= min_green - r.half_step else KEEP
        return out

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        self._min_green = context.cfg.signals.min_green


class MaxPressureController(Controller):
    """Max-pressure control (P. Varaiya, "Max pressure control of a network of signalized
    intersections", Transportation Research Part C 36, 2013, 177-195) over the lane-area
    detectors: at each decision a signal computes the pressure of each of its green phases,
    the sum over the lanes that phase serves of (vehicles on the lane - vehicles on the lane it
    feeds; a lane leaving the network counts as empty; the lanes an approach feeds at another
    signal are read from that signal's observation), and advances when another green has a
    strictly higher pressure than the current one and the minimum green has passed.
    Vehicles on a lane come from its occupancy (Varaiya's queue is the number of vehicles on
    the link; halting vehicles alone would count a discharging platoon as empty and cut its
    green). Varaiya's stage choice made with the program's fixed phase order and the env's
    safety rules: in a two-phase plan, advancing is choosing the other stage."""

    name = "max_pressure"

    def reset(self, context: EpisodeContext) -> None:
        self._r = _SignalReader(context)
        self._min_green = context.cfg.signals.min_green

    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        r = self._r
        if any(a not in observations for a in r.agents):
            return {}
        vehicles = [r.vehicles(observations[a], lay) for a, lay in zip(r.agents, r.layouts,
                                                                       strict=True)]  # fmt: skip
        out: Actions = {}
        for k, (a, lay) in enumerate(zip(r.agents, r.layouts, strict=True)):
            obs = observations[a]
            p = r.phase(obs)
            if lay.kinds[p] != GREEN or r.elapsed(obs) < self._min_green - r.half_step:
                out[a] = KEEP
                continue
            here = pressure(vehicles, k, lay, lay.serves[p])
            best = max(
                pressure(vehicles, k, lay, lay.serves[g]) for g in lay.green_phases if g != p
            )
            out[a] = ADVANCE if best > here else KEEP
        return out


class JointController(Controller):
    """A CAV controller for the ``cav_*`` agents and a signal controller for the ``tls_*``."""

    def __init__(self, cav: Controller, tls: Controller) -> None:
        self.cav, self.tls = cav, tls
        self.name = f"{cav.name}+{tls.name}"

    def reset(self, context: EpisodeContext) -> None:
        self.cav.reset(context)
        self.tls.reset(context)
        self._tls_agents = frozenset(context.tls_agents)

    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        tls = self._tls_agents
        cav_obs = {a: o for a, o in observations.items() if a not in tls}
        tls_obs = {a: o for a, o in observations.items() if a in tls}
        return {**self.cav.act(cav_obs), **self.tls.act(tls_obs)}


def make_signal_controller(name: str) -> Controller:
    """A scripted signal controller by name: ``fixed``, ``preempt`` or ``max_pressure``."""
    if name == "fixed":
        return FixedSignalController()
    if name == "preempt":
        return PreemptController()
    if name == "max_pressure":
        return MaxPressureController()
    raise ValueError(f"unknown signal controller '{name}'; known: {', '.join(SIGNAL_CONTROLLERS)}")

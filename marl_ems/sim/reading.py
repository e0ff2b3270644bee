"""SumoSimulation's per-step reading into the Snapshot, one method per kind of data: the
tracked vehicles (subscriptions), the signals (re-read at their switch times only), the
stop-line crossings, collisions, the lane-area detectors, the corridor's vehicles (recording)
and the humans on it; events (teleports, arrivals, departures) are read in line.

:class:`SnapshotReader` is a base class of SumoSimulation, not an object of its own: the hot
path stays plain method calls on one object and bound getters, with no layer added per step.
It reads the simulation's state that SumoSimulation sets (annotated below).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from marl_ems.sim.protocol import (
    LAST_STEP_OCCUPANCY,
    LAST_STEP_VEHICLE_HALTING_NUMBER,
    SIGNAL,
    VAR_FOLLOWER,
    VAR_LANE_ID,
    VAR_LANEPOSITION,
    VAR_LEADER,
    VAR_SPEED,
)
from marl_ems.sim.snapshot import Collision, Crossing, LaneAreas, Snapshot, VehicleState

if TYPE_CHECKING:
    from marl_ems.config import ScenarioConfig
    from marl_ems.network import ScenarioFiles

_new = tuple.__new__  # builds a NamedTuple from a tuple without its Python-level __new__


def detector_layout(lane_ids: tuple[str, ...], detected: tuple[bool, ...]):
    """(ids of the lanes with a detector, getter that maps their values plus a trailing 0 onto
    every lane in order, the 0 where there is no detector)."""
    ids = tuple(d for d, has in zip(lane_ids, detected, strict=True) if has)
    pos, zero = iter(range(len(ids))), len(ids)
    return ids, operator.itemgetter(*[next(pos) if has else zero for has in detected])


def lane_index(lane_id: str) -> int:
    # SUMO lane ids end in "_<index>", internal junction lanes included.
    return int(lane_id.rsplit("_", 1)[1])


class SnapshotReader:
    """The reads of one step into a :class:`Snapshot` (a base class of SumoSimulation)."""

    # Set by SumoSimulation: the connection, the episode's clock and tracked vehicles, what to
    # read, the signal plans read at the first start.
    _conn: Any
    backend: str
    signal_agents: bool
    read_events: bool
    record_corridor: bool
    count_humans: bool
    _dt: float
    _t0: float
    _prev_time: float
    _steps: int
    _tls_phases: dict[str, list[float]]
    _tls_states: dict[str, list[str]]
    _last: Snapshot

    # --- set once: what each step reads ---------------------------------------------------
    def _init_reads(self, cfg: ScenarioConfig, files: ScenarioFiles) -> None:
        """The tables the reads use, built once per simulation from the scenario's geometry."""
        # Corridor lane id -> (x of lane position 0, lane index); others added when first seen.
        self._lane_info: dict[str, tuple[float, int]] = {
            lane: (x0, lane_index(lane)) for lane, x0 in files.geometry.lane_x0.items()
        }
        self._corridor_lanes = tuple(self._lane_info)
        g = files.geometry
        exit_x = g.lane_x0[f"{g.last_exit_edge}_0"]
        self._upstream_lanes = frozenset(
            ln for ln in self._corridor_lanes if self._lane_info[ln][0] > exit_x + 1e-6
        )
        # (intersection, ((loop id, lane), ...)): the stop-line loops grouped by intersection
        dets = files.geometry.detectors  # loop id -> (intersection, lane)
        self._loops_at = tuple(
            (k, tuple((d, lane) for d, (kk, lane) in dets.items() if kk == k))
            for k in sorted({k for k, _ in dets.values()})
        )
        self._loops_read = self._loops_at
        # (signal id, link index of the corridor's through movement) per intersection
        self._tls_pairs = tuple(
            (it.tls_id, it.link_indices[0]) for it in files.geometry.intersections
        )
        # Per signal: its detectors' ids, and a getter that spreads their values (plus a 0 for
        # lanes without a detector, appended last) over all its lanes in e2_ids order.
        self._e2 = tuple(
            detector_layout(sg.e2_ids(k), sg.detected())
            for k, sg in enumerate(files.geometry.signals)
        )
        if self.signal_agents and not self._e2:
            raise ValueError("signal agents need a build with lane-area detectors (signals.agents)")
        # SPaT: the plan's next change of the corridor movement per intersection (fixed plan only)
        self._spat = cfg.agents.spat and not self.signal_agents
        # Stop-line loops of an intersection red in the previous and this step cannot see a
        # crossing (vehicles obey red; a bluelight EMS vehicle may not), so they are not read.
        self._skip_red = cfg.vehicles.ems_mode != "bluelight"

    def _bind_reads(self) -> None:
        """Bound SUMO getters, looked up once per episode rather than per step."""
        c = self._conn
        self._get_vehicles = c.vehicle.getAllSubscriptionResults
        self._get_speed = c.vehicle.getSpeed
        self._get_loop = c.inductionloop.getVehicleData
        self._get_tls = c.trafficlight.getRedYellowGreenState
        self._get_next_switch = c.trafficlight.getNextSwitch
        self._get_teleports = c.simulation.getStartingTeleportNumber
        self._get_arrived = c.simulation.getArrivedIDList
        self._get_departed = c.simulation.getDepartedIDList
        self._get_lane_vehicles = c.lane.getLastStepVehicleIDs
        self._get_lane_number = c.lane.getLastStepVehicleNumber
        self._get_lane_pos = c.vehicle.getLanePosition
        self._get_colliding = c.simulation.getCollidingVehiclesNumber
        self._get_tls_phase = c.trafficlight.getPhase
        la = c.lanearea
        self._get_e2_subs = la.getAllSubscriptionResults
        # libsumo: the compiled functions under its Python wrappers (24 calls a step in 1x2;
        # the wrapper's extra Python frame doubled their cost), the wrappers if they move.
        raw = getattr(c, "_libsumo", None) if self.backend == "libsumo" else None
        self._get_halting, self._get_occupancy = (
            getattr(raw, f"lanearea_{name}", None) or getattr(la, name)
            for name in ("getLastStepHaltingNumber", "getLastStepOccupancy")
        )

    def _begin_reads(self) -> None:
        """Per-episode read state: signals re-read at their switch times, every loop until
        read_crossings_at says less, subscriptions read while a tracked vehicle is about."""
        n_tls = len(self._tls_pairs)
        self._signal_cache: list[str] = [""] * n_tls
        self._signal_valid_until = [-1.0] * n_tls
        self._switch_at = [math.inf] * n_tls  # SPaT: next corridor state change (s since t0)
        self._signals_until = -1.0
        self._signals_now: tuple[str, ...] = ()
        self._prev_signals: tuple[str, ...] = ()
        self._loops_read = self._loops_at
        self._tracked_alive = True
        self._all_seen = False

    # --- every step ---------------------------------------------------------------------
    def _read(self) -> Snapshot:
        # Per-step hot path (the env's cost next to SUMO's): plain loops, bound getters, and
        # tuples built by tuple.__new__ (a NamedTuple's own constructor costs 2.5x as much).
        self._steps += 1
        now = self._steps * self._dt  # s since t0; exact, and saves a call per step
        t0 = self._t0
        # Once every tracked vehicle has left, nothing is subscribed until promote(): skip the
        # call (tracked vehicles do not come back; all of them were in the first read).
        subs = self._get_vehicles() if self._tracked_alive else {}
        if not subs and self._all_seen:
            self._tracked_alive = False
        vehicles: dict[str, VehicleState] = {}
        if subs:
            self._read_vehicles(subs, vehicles)
        # Loops, signals and counters are read by direct getters: in libsumo a getter costs
        # ~0.1-0.2 us, a fifth of reading a subscription result (and loop data subscriptions
        # come back as an opaque TraCIResult). Vehicles, the bulk, come by subscription.
        sim_time = t0 + now
        signals = (
            self._signals_now if sim_time < self._signals_until - 1e-9 else self._signals(sim_time)
        )
        crossings = self._read_crossings(signals, t0) if self._loops_read else ()
        self._prev_signals = signals
        collisions = self._read_collisions(now) if self._get_colliding() else ()
        snap = _new(
            Snapshot,
            (
                now,
                vehicles,
                signals,
                crossings,
                collisions,
                self._get_teleports() if self.read_events else 0,
                self._get_arrived() if self.read_events else (),
                self._get_departed() if self.read_events else (),
                self._read_corridor() if self.record_corridor else (),
                self._read_lane_areas() if self._e2 else (),
                tuple(self._switch_at) if self._spat else (),
                self._count_humans(vehicles) if self.count_humans else 0,
            ),
        )
        self._prev_time = sim_time
        self._last = snap
        return snap

    def _read_vehicles(self, subs: dict, vehicles: dict[str, VehicleState]) -> None:
        lane_info = self._lane_info
        get_speed = self._get_speed
        # Only tracked vehicles are subscribed, and a vehicle's subscription ends when it
        # leaves: iterate the results, not the tracked ids (most of which may be gone).
        for vid, r in subs.items():
            lane_id = r[VAR_LANE_ID]
            info = lane_info.get(lane_id)
            if info is None:  # off the corridor (cannot happen on these grids): x unknown
                info = lane_info[lane_id] = (math.nan, lane_index(lane_id))
            lg = ls = fg = fs = None
            if len(r) > 3:  # a CAV: leader and follower subscribed too
                lead = r[VAR_LEADER]
                if lead and lead[0]:  # libsumo: None or ('', -1) when there is no leader
                    lg, ls = lead[1], get_speed(lead[0])
                fol = r[VAR_FOLLOWER]
                if fol and fol[0]:  # ('', -1.0) when there is no follower
                    fg, fs = fol[1], get_speed(fol[0])
            vehicles[vid] = _new(
                VehicleState,
                (info[0] - r[VAR_LANEPOSITION], r[VAR_SPEED], info[1], lane_id, lg, ls, fg, fs),
            )

    def _signals(self, sim_time: float) -> tuple[str, ...]:
        # A fixed-time plan changes state only at its switch times: re-read only then.
        cache, until = self._signal_cache, self._signal_valid_until
        for k, (tls, link) in enumerate(self._tls_pairs):
            if sim_time >= until[k] - 1e-9:
                cache[k] = SIGNAL.get(self._get_tls(tls)[link], "r")
                until[k] = self._get_next_switch(tls)
                if self._spat:
                    self._switch_at[k] = self._next_change(k, tls, link, until[k]) - self._t0
        self._signals_until = min(until)
        self._signals_now = tuple(cache)
        return self._signals_now

    def _next_change(self, k: int, tls: str, link: int, switch: float) -> float:
        """When the corridor movement's state next changes in the fixed-time plan: the phase
        switch at ``switch``, or later where the next phases keep its state (s, SUMO time)."""
        durations, states = self._tls_phases[tls], self._tls_states[tls]
        p = self._get_tls_phase(tls)
        now = SIGNAL.get(states[p][link], "r")
        t = switch
        for _ in range(len(durations)):
            p = (p + 1) % len(durations)
            if SIGNAL.get(states[p][link], "r") != now:
                break
            t += durations[p]
        return t

    def _read_crossings(self, signals: tuple[str, ...], t0: float) -> tuple[Crossing, ...]:
        was = self._prev_signals if self._skip_red else ()
        crossings: list[Crossing] = []
        prev = self._prev_time + 1e-9
        get_loop = self._get_loop
        for k, loops in self._loops_read:
            if was and was[k] == "r" and signals[k] == "r":
                continue
            for det_id, lane in loops:
                for data in get_loop(det_id):
                    if data[2] > prev:  # entry time within this step: a new crossing
                        crossings.append(_new(Crossing, (k, lane, data[0], data[2] - t0)))
        return tuple(crossings) if crossings else ()

    def _read_collisions(self, now: float) -> tuple[Collision, ...]:
        """The collisions SUMO detected during this step (read only when it counts some)."""
        return tuple(
            Collision(col.collider, col.victim, col.type, now)
            for col in self._conn.simulation.getCollisions()
        )

    def _read_lane_areas(self) -> tuple[LaneAreas, ...]:
        """Each signal's E2 detectors: bound getters in libsumo (a getter costs a fifth of a
        subscription result there), the subscription results over traci."""
        if self.backend == "libsumo":
            halt, occ = self._get_halting, self._get_occupancy
            return tuple([
                _new(LaneAreas, (spread((*map(halt, ids), 0)), spread((*map(occ, ids), 0.0))))
                for ids, spread in self._e2
            ])  # fmt: skip
        subs = self._get_e2_subs()
        out = []
        for ids, spread in self._e2:
            rows = [subs[d] for d in ids]
            out.append(_new(LaneAreas, (
                spread((*[r[LAST_STEP_VEHICLE_HALTING_NUMBER] for r in rows], 0)),
                spread((*[r[LAST_STEP_OCCUPANCY] for r in rows], 0.0)),
            )))  # fmt: skip
        return tuple(out)

    def _count_humans(self, vehicles: Mapping[str, VehicleState]) -> int:
        """Vehicles on the corridor's lanes (junctions' included) before the last exit road,
        less the tracked ones there."""
        lanes = self._upstream_lanes
        n = sum(map(self._get_lane_number, lanes))
        return n - sum(1 for st in vehicles.values() if st.lane_id in lanes)

    def _read_corridor(self) -> tuple[tuple[str, float, int, float], ...]:
        """Every vehicle on the corridor's lanes (for time-space diagrams; recording only)."""
        out = []
        speed, pos = self._get_speed, self._get_lane_pos
        for lane_id in self._corridor_lanes:
            x0, lane = self._lane_info[lane_id]
            for vid in self._get_lane_vehicles(lane_id):
                out.append((vid, x0 - pos(vid), lane, speed(vid)))
        return tuple(out)

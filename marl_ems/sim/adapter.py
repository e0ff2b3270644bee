"""The simulation adapter: the only module that imports libsumo or traci.

It starts SUMO (explicit ``--seed``, collision checks on, no teleports), inserts the start state,
applies CAV commands and signal phases, and, once per step, reads the subscribed values (and,
with signal agents, the lane-area detectors) into a plain :class:`Snapshot` that the rest of
the code reads. SUMO ids and sentinels stay in here.

:class:`SumoSimulation` holds the lifecycle (start, reset, close) and the commands (the step
with its accelerations, set_phase, promote); its parts live beside it in marl_ems.sim:
``start`` (SUMO's command line, starting libsumo or traci, the start state at t0 and the
subscriptions), ``reading`` (the per-step reads into the Snapshot, a base class of
SumoSimulation), ``snapshot`` (the plain types returned), ``protocol`` (TraCI ids), ``errlog``
(SUMO's messages) and ``errors``. Those modules get the libsumo or traci module from here as a
parameter, never importing it.
"""

from __future__ import annotations

import contextlib
import time
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from marl_ems.config import ScenarioConfig
from marl_ems.network import CorridorGeometry, ScenarioFiles
from marl_ems.sim.errlog import ErrorLog
from marl_ems.sim.errors import BackendInUseError, SimulationError
from marl_ems.sim.protocol import (
    LAST_STEP_OCCUPANCY,
    LAST_STEP_VEHICLE_HALTING_NUMBER,
    VAR_FOLLOWER,
    VAR_LANE_ID,
    VAR_LANEPOSITION,
    VAR_LEADER,
    VAR_SPEED,
)
from marl_ems.sim.reading import SnapshotReader
from marl_ems.sim.snapshot import Collision, Crossing, LaneAreas, Snapshot, VehicleState
from marl_ems.sim.start import (
    HOLD_S,
    explain,
    insert_vehicles,
    launch_libsumo,
    launch_traci,
    set_signals_at_t0,
    subscribe_cav,
    subscribe_lane_areas,
    subscribe_tracked,
    sumo_args,
)
from marl_ems.start_state import StartPlan

Backend = Literal["libsumo", "traci"]

_LIBSUMO_OWNER: weakref.ref | None = None


class SumoSimulation(SnapshotReader):
    """One SUMO simulation of a scenario's files.

    ``backend="libsumo"`` (default, in-process, fast; one per process) or ``"traci"`` (a SUMO
    subprocess per simulation; also what ``gui=True`` needs).
    """

    def __init__(
        self,
        cfg: ScenarioConfig,
        files: ScenarioFiles,
        backend: Backend = "libsumo",
        gui: bool = False,
        record_corridor: bool = False,
        extra_args: tuple[str, ...] = (),
    ) -> None:
        if backend not in ("libsumo", "traci"):
            raise ValueError(f"backend must be 'libsumo' or 'traci', got {backend!r}")
        if gui and backend == "libsumo":
            raise ValueError("gui=True needs backend='traci'")
        self.cfg = cfg
        self.files = files
        self.geometry: CorridorGeometry = files.geometry
        self.backend = backend
        self.gui = gui
        self.record_corridor = record_corridor
        # Arrived and departed ids and the teleport counter are read only when someone uses
        # them (records, penetration; the env sets this at each reset): three getters a step
        # otherwise spent for nothing.
        self.read_events = True
        # Count the humans on the corridor's lanes each step (Snapshot.corridor_humans).
        self.count_humans = False
        self.extra_args = tuple(extra_args)  # more SUMO options, e.g. output files
        self._conn: Any = None
        self._label = f"marl_ems_{id(self)}"
        self._tracked: tuple[str, ...] = ()
        self._commanded: set[str] = set()
        self._t0 = 0.0
        self._dt = cfg.sim.step_length
        self._prev_time = 0.0
        self._steps = 0
        self._needs_restart = False
        self._state: Path | None = None  # saved empty start state (sim.fast_reset)
        self.last_reset_seeded = False  # whether the last reset restarted SUMO with its seed
        # Benchmarks: set to 0.0 and step() adds SUMO's own step time to it (s); None: off.
        self.sumo_seconds: float | None = None
        self._errlog = ErrorLog()  # SUMO's --error-log; no file left in the temp folder
        self._log = self._errlog.path
        self._tls_phases: dict[str, list[float]] = {}  # phase durations, read at the first start
        self._tls_states: dict[str, list[str]] = {}  # phase states, read with them
        # Signal agents: the env sets the phases (set_phase) and SUMO's plan never switches one.
        self.signal_agents = cfg.signals.agents
        self.tls_start: tuple[tuple[int, float], ...] = ()  # (phase, s into it) at t0, per signal
        self._init_reads(cfg, files)  # the lanes, loops, signals and detectors each step reads

    # --- start --------------------------------------------------------------------------
    def _start(self, seed: int) -> None:
        args = sumo_args(self.files, self._dt, seed, self._log, self.gui, self.extra_args)
        if self.backend == "libsumo":
            self._start_libsumo(args)
        else:
            self._start_traci(args)

    def _start_libsumo(self, args: list[str]) -> None:
        global _LIBSUMO_OWNER
        owner = _LIBSUMO_OWNER() if _LIBSUMO_OWNER else None
        if owner is not None and owner is not self and owner._conn is not None:
            raise BackendInUseError(
                "libsumo runs one simulation per process and this process already has one "
                "open (a second start would silently restart the first). Close the other env, "
                "use one process per env (e.g. SuperSuit concat_vec_envs_v1 with "
                "num_cpus == num_envs), or pass backend='traci'."
            )
        import libsumo

        self._exc_types: tuple[type[BaseException], ...] = (
            libsumo.TraCIException,
            libsumo.FatalTraCIError,
        )
        try:
            launch_libsumo(libsumo, args, self._conn is not None, self._errlog)
        except SimulationError:
            self._conn = None
            raise
        self._conn = libsumo
        # libsumo.simulationStep also manages traci-style step listeners; skip that layer.
        self._advance = libsumo.simulation.step
        _LIBSUMO_OWNER = weakref.ref(self)

    def _start_traci(self, args: list[str]) -> None:
        import traci

        self._exc_types = (traci.TraCIException, traci.FatalTraCIError)
        if self._conn is not None:
            self._close_conn()
        self._conn = launch_traci(traci, args, self._label, self.gui, self._errlog)
        self._advance = self._conn.simulationStep

    def _explain(self, what: str, e: BaseException) -> str:
        return explain(what, e, self._errlog)

    # --- reset --------------------------------------------------------------------------
    def reset(
        self, seed: int, plan: StartPlan, subscribe: bool = True, restart: bool = False
    ) -> Snapshot:
        """Start a fresh simulation with ``--seed seed`` and the start state ``plan``.
        With ``sim.fast_reset`` a running simulation reloads its saved empty state instead
        (``seed`` unused) unless ``restart``.
        ``subscribe=False`` (benchmarks of raw stepping only) leaves out the subscriptions, so
        SUMO's step does nothing for the env; snapshots then see no tracked vehicles."""
        self._errlog.mark()  # this episode's SUMO messages only (for error reports)
        fast = self._start_or_reload(seed, restart)
        try:
            self._place_start_state(plan, subscribe, fast)
            self._bind_reads()
            self._bind_commands()
            self._begin_reads()
            snap = self._read()
            # Only if every tracked vehicle was inserted at t0 can an empty read mean "all gone".
            self._all_seen = subscribe and len(snap.vehicles) == len(self._tracked)
            return snap
        except self._exc_types as e:
            self._needs_restart = True
            raise SimulationError(
                self._explain("SUMO failed while placing the start state", e)
            ) from None

    def _start_or_reload(self, seed: int, restart: bool) -> bool:
        """(Re)start SUMO with ``seed``, unless sim.fast_reset will reload its saved empty state
        (a running simulation, no ``restart``): then it returns True and starts nothing."""
        if self._needs_restart:
            self._close_conn()
            self._needs_restart = False
            self._state = None
        fast = (
            self.cfg.sim.fast_reset
            and not restart
            and self._conn is not None
            and self._state is not None
        )
        if not fast:
            self._start(seed)
        return fast

    def _place_start_state(self, plan: StartPlan, subscribe: bool, fast: bool) -> None:
        """The episode at t0: the empty network (reloaded, or saved for sim.fast_reset), the
        signals set, the standing queues inserted and moved in by one step, the tracked
        vehicles subscribed."""
        c = self._conn
        if fast:
            # Empty network at t0, flows and signals as after the first start; SUMO's
            # random streams go on from the last episode.
            c.simulation.loadState(str(self._state))
        elif self.cfg.sim.fast_reset:
            self._state = self._log.with_suffix(".state.xml")
            c.simulation.saveState(str(self._state))
        self.last_reset_seeded = not fast
        self.tls_start = set_signals_at_t0(c, self.geometry, self.cfg.signals.offset_2,
                                           self.signal_agents, self._tls_phases,
                                           self._tls_states)  # fmt: skip
        if self._e2 and subscribe and self.backend == "traci":
            subscribe_lane_areas(c, self._e2)
        insert_vehicles(c, plan.spawns)
        self._tracked = tuple(s.veh_id for s in plan.spawns if s.vtype != "human")
        self._commanded = set()
        self._t0 = c.simulation.getTime()
        self._prev_time = self._t0
        self._steps = 0
        c.simulationStep()  # inserts the standing queues; they move from the next step on
        if subscribe:
            subscribe_tracked(c, self._tracked, self.cfg.agents.sensor_range, self.backend)

    def _bind_commands(self) -> None:
        """Bound SUMO setters, looked up once per episode rather than per step."""
        c = self._conn
        self._set_speed = c.vehicle.setSpeed
        self._set_tls_phase = c.trafficlight.setPhase
        self._set_tls_duration = c.trafficlight.setPhaseDuration

    # --- between steps and the step -----------------------------------------------------
    @property
    def tracked_complete(self) -> bool:
        """Every tracked vehicle of the start state was in the network from t0 on and none was
        added since (promote): the tracked set can then only shrink."""
        return self._all_seen

    def read_crossings_at(self, intersections: tuple[int, ...] | None) -> None:
        """Read the stop-line loops of these corridor intersections only (None: all, the
        default), from the next step on; ``Snapshot.crossings`` then holds only theirs."""
        keep = None if intersections is None else set(intersections)
        self._loops_read = tuple(
            (k, loops) for k, loops in self._loops_at if keep is None or k in keep
        )

    def set_phase(self, k: int, phase: int) -> None:
        """Signal agents: switch signal ``k`` (corridor order) to program phase ``phase`` now,
        before the next step, and hold it there until the next call."""
        tls = self._tls_pairs[k][0]
        try:
            self._set_tls_phase(tls, phase)
            self._set_tls_duration(tls, HOLD_S)
        except self._exc_types as e:
            self._needs_restart = True
            raise SimulationError(self._explain(f"SUMO failed to set signal {tls}", e)) from None
        self._signal_valid_until[k] = -1.0  # re-read its corridor state at the next read
        self._signals_until = -1.0

    def promote(self, vid: str) -> None:
        """Make a vehicle already in the network a tracked CAV (penetration studies): the CAV
        type (same dynamics as a human), CAV subscriptions, no lane changes. Seen from the next
        step on."""
        c = self._conn
        try:
            c.vehicle.setType(vid, "cav")
            subscribe_cav(c, vid, self.cfg.agents.sensor_range, self.backend)
        except self._exc_types as e:
            self._needs_restart = True
            raise SimulationError(self._explain(f"SUMO failed to make {vid} a CAV", e)) from None
        self._tracked += (vid,)
        self._tracked_alive = True
        self._all_seen = False  # the tracked set grew: an empty read no longer means "all gone"

    def step(self, accelerations: Mapping[str, float | None]) -> Snapshot:
        """Apply CAV accelerations (m/s^2; None or absent: SUMO's own IDM) and advance one step.

        A command becomes a target speed v + a*dt that SUMO still caps by its safe speed,
        the vType's accel/decel limits and red lights (speed mode 31), so commands cannot make
        a CAV hit its leader or run a red light.
        """
        if self._conn is None or self._needs_restart:
            raise SimulationError("the simulation is not running: call reset() first")
        try:
            last = self._last.vehicles
            for vid, a in accelerations.items():
                state = last.get(vid)
                if state is None:
                    continue
                if a is None:
                    if vid in self._commanded:
                        self._set_speed(vid, -1.0)  # hand control back to SUMO's model
                        self._commanded.discard(vid)
                    continue
                v = state.speed + a * self._dt
                self._set_speed(vid, v if v > 0.0 else 0.0)
                self._commanded.add(vid)
            if self.sumo_seconds is None:
                self._advance()
            else:
                t = time.perf_counter()
                self._advance()
                self.sumo_seconds += time.perf_counter() - t
            return self._read()
        except self._exc_types as e:
            self._needs_restart = True
            raise SimulationError(
                self._explain(f"SUMO failed at t = {self._prev_time - self._t0:.1f} s", e)
            ) from None

    def raw_step(self) -> None:
        """Advance SUMO one step without reading anything (for benchmarks of raw stepping)."""
        self._advance()

    # --- close --------------------------------------------------------------------------
    def _close_conn(self) -> None:
        global _LIBSUMO_OWNER
        if self._conn is None:
            return
        with contextlib.suppress(Exception):  # closing a broken SUMO must not raise
            self._conn.close()
        self._conn = None
        if self.backend == "libsumo" and _LIBSUMO_OWNER is not None and _LIBSUMO_OWNER() is self:
            _LIBSUMO_OWNER = None

    def close(self) -> None:
        self._close_conn()
        self._errlog.release()
        if self._state is not None:
            self._state.unlink(missing_ok=True)
            self._state = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


__all__ = [
    "HOLD_S",
    "LAST_STEP_OCCUPANCY",
    "LAST_STEP_VEHICLE_HALTING_NUMBER",
    "VAR_FOLLOWER",
    "VAR_LANEPOSITION",
    "VAR_LANE_ID",
    "VAR_LEADER",
    "VAR_SPEED",
    "Backend",
    "BackendInUseError",
    "Collision",
    "Crossing",
    "LaneAreas",
    "SimulationError",
    "Snapshot",
    "SumoSimulation",
    "VehicleState",
]

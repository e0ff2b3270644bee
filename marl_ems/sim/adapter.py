"""The simulation adapter: the only module that imports libsumo or traci.

It starts SUMO (explicit ``--seed``, collision checks on, no teleports), inserts the start state,
applies CAV commands and signal phases, and, once per step, reads the subscribed values (and,
with signal agents, the lane-area detectors) into a plain :class:`Snapshot` that the rest of
the code reads. SUMO ids and sentinels stay in here.
"""

from __future__ import annotations

import contextlib
import math
import operator
import os
import sys
import tempfile
import time
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, NamedTuple

from marl_ems.config import ScenarioConfig
from marl_ems.network import CorridorGeometry, ScenarioFiles
from marl_ems.start_state import StartPlan

Backend = Literal["libsumo", "traci"]

# traci.constants values (stable TraCI protocol ids), so the constants module need not be imported
# at module load. Checked against traci.constants in the tests.
VAR_SPEED = 0x40
VAR_LANE_ID = 0x51
VAR_LANEPOSITION = 0x56
VAR_LEADER = 0x68
VAR_FOLLOWER = 0x78


class SimulationError(RuntimeError):
    """SUMO failed to start or failed mid-episode; the message carries SUMO's own words."""


class BackendInUseError(SimulationError):
    """A second libsumo simulation was opened in a process that already runs one."""


class VehicleState(NamedTuple):
    """One tracked vehicle (EMS or CAV) in one step. Distances in m, speeds in m/s."""

    x: float  # corridor coordinate: m upstream of stop line 1 (negative: downstream of it)
    speed: float
    lane: int  # lane index, 0 = right
    lane_id: str
    leader_gap: float | None = None  # bumper-to-bumper gap minus minGap, None: no leader in range
    leader_speed: float | None = None
    follower_gap: float | None = None
    follower_speed: float | None = None


class Crossing(NamedTuple):
    intersection: int  # 0-based index along the corridor
    lane: int
    veh_id: str
    time: float  # s, interpolated moment the front bumper reached the stop-line detector


class Collision(NamedTuple):
    collider: str
    victim: str
    kind: str
    time: float


class LaneAreas(NamedTuple):
    """One signal's lane-area (E2) detectors in one step, per lane in ``SignalGeometry.e2_ids``
    order (approach, then lane); a lane no vehicle can enter has no detector and reads 0."""

    halting: tuple[int, ...]  # vehicles slower than 1.39 m/s (5 km/h, SUMO's E2 default)
    occupancy: tuple[float, ...]  # % of the detector's length occupied


class Snapshot(NamedTuple):
    """Everything the env, observations, rewards and metrics read about one step."""

    time: float  # s since t0 (the corridor green onset at intersection 1)
    vehicles: Mapping[str, VehicleState]  # tracked vehicles still in the network
    signals: tuple[str, ...]  # corridor through-movement state per intersection: 'G', 'y' or 'r'
    crossings: tuple[Crossing, ...]  # stop-line crossings this step (see read_crossings_at)
    collisions: tuple[Collision, ...]  # collisions SUMO detected during this step
    # Teleports started this step (read_events only, else 0; stays 0 with teleporting off).
    teleports: int
    # Every vehicle that left the network / was inserted this step (read_events only, else ()).
    arrived: tuple[str, ...]
    departed: tuple[str, ...]
    # With record_corridor: (veh_id, x, lane index, speed) of every vehicle on a corridor lane.
    corridor: tuple[tuple[str, float, int, float], ...] = ()
    # With signal agents: each signal's E2 detectors (else ()).
    lane_areas: tuple[LaneAreas, ...] = ()
    # With agents.spat and the fixed-time plan: per intersection, the time (s since t0) at
    # which the corridor movement's state (signals) next changes (else ()).
    signal_switch: tuple[float, ...] = ()
    # With count_humans: vehicles other than the tracked ones (EMS, CAVs) on the corridor's
    # lanes before the last intersection's exit road (the travel-time reward's w_humans term).
    corridor_humans: int = 0


# As few variables as the snapshot needs: each one costs in every step's result conversion.
# The lane index comes from the lane id (a table built once), not from a variable of its own.
_OTHER_VARS = [VAR_SPEED, VAR_LANE_ID, VAR_LANEPOSITION]
_CAV_VARS = [*_OTHER_VARS, VAR_LEADER, VAR_FOLLOWER]
_LIBSUMO_OWNER: weakref.ref | None = None
_new = tuple.__new__  # builds a NamedTuple from a tuple without its Python-level __new__
_SIGNAL = {"G": "G", "g": "G", "y": "y", "Y": "y"}  # anything else stops the corridor: 'r'
# A phase set by the signal agents lasts this long (s) unless the env switches it: SUMO's own
# timing never ends it.
HOLD_S = 1e6
# traci.constants of the lane-area values (traci subscribes to them; libsumo reads getters)
LAST_STEP_OCCUPANCY = 0x13
LAST_STEP_VEHICLE_HALTING_NUMBER = 0x14
_E2_VARS = [LAST_STEP_VEHICLE_HALTING_NUMBER, LAST_STEP_OCCUPANCY]
# sumo-gui as a TraCI server accepts the client's connection at once but answers nothing until
# its simulation runs: without --start it waits for a click on Play, so traci.start's first
# command (getVersion) blocks for ever (measured under Xvfb: the env hung, a bare
# `sumo-gui -n NET --remote-port P` only looked fine because nothing was sent to it).
# --quit-on-end: the window closes with the client; traci.close() waits for the process to end.
_GUI_ARGS = ("--start", "--quit-on-end")


@contextlib.contextmanager
def _stderr_to(path: Path):
    """Send this process's fd 2 to ``path`` for the block. libsumo prints the reason a start
    failed to the C++ stderr and raises only "Process Error"; this is how the reason is kept."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as fh:
        os.dup2(fh.fileno(), 2)
    try:
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


class _ErrorLog:
    """SUMO's ``--error-log`` of one simulation, named in the temp folder only while SUMO opens
    it. SUMO (re)creates the file at each start or load; once a start has succeeded, a read
    descriptor of it is kept and its name unlinked, so its messages stay readable (SUMO writes
    on into the same file) and nothing is left in the temp folder, not even by a process that
    is killed (a sweep's pool worker). Where an open file cannot be unlinked (Windows) the name
    stays until release(). release(), garbage collection and interpreter exit remove what is
    left, the fast-reset state file beside it included."""

    def __init__(self) -> None:
        fd, name = tempfile.mkstemp(prefix="marl_ems_sumo_", suffix=".log")
        os.close(fd)
        self.path = Path(name)
        self.path.unlink()  # the name is reserved; a simulation never started leaves nothing
        self._fds: list[int] = []  # the descriptor held (at most one), shared with the finalizer
        self._since = 0  # where this episode's messages start in it
        weakref.finalize(self, _ErrorLog._release, self.path, self._fds)

    @staticmethod
    def _close_all(fds: list[int]) -> None:
        while fds:
            with contextlib.suppress(OSError):
                os.close(fds.pop())

    @staticmethod
    def _release(path: Path, fds: list[int]) -> None:
        _ErrorLog._close_all(fds)
        for p in (path, path.with_suffix(".state.xml")):
            with contextlib.suppress(OSError):
                p.unlink(missing_ok=True)

    def release(self) -> None:
        """Close and remove it (the simulation has closed; a later start makes a new one)."""
        self._release(self.path, self._fds)

    def adopt(self) -> None:
        """After a successful start or load: hold the log SUMO opened, unlink its name."""
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return  # no new file: SUMO writes on into the one held
        self._close_all(self._fds)
        self._fds.append(fd)
        self._since = 0
        with contextlib.suppress(OSError):
            self.path.unlink()

    def discard(self) -> None:
        """After a failed start, its messages read: the name goes."""
        with contextlib.suppress(OSError):
            self.path.unlink(missing_ok=True)

    def mark(self) -> None:
        """A new episode begins: error reports hold only its messages."""
        with contextlib.suppress(OSError):
            if self.path.exists():  # a name that could not be unlinked
                if self.path.stat().st_size:
                    self.path.write_text("")
            elif self._fds:
                self._since = os.fstat(self._fds[0]).st_size

    def read(self) -> str:
        """This episode's messages ("" if none or unreadable)."""
        try:
            if self.path.exists():  # a start that failed (or a name kept)
                return self.path.read_text(errors="replace")
            if not self._fds:
                return ""
            fd = self._fds[0]
            os.lseek(fd, self._since, os.SEEK_SET)
            chunks = []
            while chunk := os.read(fd, 1 << 16):
                chunks.append(chunk)
            return b"".join(chunks).decode(errors="replace")
        except OSError:
            return ""


def _detector_layout(lane_ids: tuple[str, ...], detected: tuple[bool, ...]):
    """(ids of the lanes with a detector, getter that maps their values plus a trailing 0 onto
    every lane in order, the 0 where there is no detector)."""
    ids = tuple(d for d, has in zip(lane_ids, detected, strict=True) if has)
    pos, zero = iter(range(len(ids))), len(ids)
    return ids, operator.itemgetter(*[next(pos) if has else zero for has in detected])


def _lane_index(lane_id: str) -> int:
    # SUMO lane ids end in "_<index>", internal junction lanes included.
    return int(lane_id.rsplit("_", 1)[1])


def _sumo_binary(gui: bool) -> str:
    import sumo

    name = "sumo-gui" if gui else "sumo"
    path = Path(sumo.SUMO_HOME) / "bin" / name
    return str(path) if path.exists() else name


class SumoSimulation:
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
        self._errlog = _ErrorLog()  # SUMO's --error-log; no file left in the temp folder
        self._log = self._errlog.path
        # Corridor lane id -> (x of lane position 0, lane index); others added when first seen.
        self._lane_info: dict[str, tuple[float, int]] = {
            lane: (x0, _lane_index(lane)) for lane, x0 in files.geometry.lane_x0.items()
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
        self._tls_phases: dict[str, list[float]] = {}  # phase durations, read at the first start
        self._tls_states: dict[str, list[str]] = {}  # phase states, read with them
        # Signal agents: the env sets the phases (set_phase) and SUMO's plan never switches one.
        self.signal_agents = cfg.signals.agents
        self.tls_start: tuple[tuple[int, float], ...] = ()  # (phase, s into it) at t0, per signal
        # Per signal: its detectors' ids, and a getter that spreads their values (plus a 0 for
        # lanes without a detector, appended last) over all its lanes in e2_ids order.
        self._e2 = tuple(
            _detector_layout(sg.e2_ids(k), sg.detected())
            for k, sg in enumerate(files.geometry.signals)
        )
        if self.signal_agents and not self._e2:
            raise ValueError("signal agents need a build with lane-area detectors (signals.agents)")
        # SPaT: the plan's next change of the corridor movement per intersection (fixed plan only)
        self._spat = cfg.agents.spat and not self.signal_agents
        # Stop-line loops of an intersection red in the previous and this step cannot see a
        # crossing (vehicles obey red; a bluelight EMS vehicle may not), so they are not read.
        self._skip_red = cfg.vehicles.ems_mode != "bluelight"

    # --- lifecycle ----------------------------------------------------------------------
    def _args(self, seed: int) -> list[str]:
        return [
            _sumo_binary(self.gui),
            "-n", str(self.files.net),
            "-r", str(self.files.routes),
            "-a", str(self.files.additional),
            "--step-length", f"{self._dt}",
            "--seed", str(int(seed)),  # never --random: it seeds from the clock
            "--collision.action", "warn",  # never 'none': that hides collisions
            "--collision.check-junctions", "true",
            "--time-to-teleport", "-1",  # a jam stays a jam
            "--default.action-step-length", f"{self._dt}",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--error-log", str(self._log),
            *(_GUI_ARGS if self.gui else ()),
            *self.extra_args,
        ]  # fmt: skip

    def _start(self, seed: int) -> None:
        global _LIBSUMO_OWNER
        args = self._args(seed)
        if self.backend == "libsumo":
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
                with _stderr_to(self._log):
                    if self._conn is None:
                        libsumo.start(args)
                    else:
                        libsumo.simulation.load(args[1:])
            except self._exc_types as e:
                self._conn = None
                msg = self._explain("SUMO failed to start", e)
                self._errlog.discard()
                raise SimulationError(msg) from None
            self._errlog.adopt()
            self._conn = libsumo
            # libsumo.simulationStep also manages traci-style step listeners; skip that layer.
            self._advance = libsumo.simulation.step
            _LIBSUMO_OWNER = weakref.ref(self)
        else:
            import traci

            self._exc_types = (traci.TraCIException, traci.FatalTraCIError)
            if self._conn is not None:
                self._close_conn()
            if self.gui and sys.platform != "win32" and not os.environ.get("DISPLAY"):
                # else sumo-gui exits at once and traci restarts it on a new port 60 times
                raise SimulationError(
                    "render_mode='human' opens sumo-gui, which needs a display, and DISPLAY is "
                    "not set: run it on a desktop, or under a virtual display, e.g. "
                    "xvfb-run -a -s '-screen 0 1280x1024x24' python SCRIPT"
                )
            try:
                traci.start(args, label=self._label)
            except self._exc_types + (OSError,) as e:
                msg = self._explain("SUMO failed to start", e)
                self._errlog.discard()
                raise SimulationError(msg) from None
            self._errlog.adopt()
            self._conn = traci.getConnection(self._label)
            self._advance = self._conn.simulationStep

    def _explain(self, what: str, e: BaseException) -> str:
        log = self._errlog.read().strip()
        return f"{what}: {log or e}"

    def reset(
        self, seed: int, plan: StartPlan, subscribe: bool = True, restart: bool = False
    ) -> Snapshot:
        """Start a fresh simulation with ``--seed seed`` and the start state ``plan``.
        With ``sim.fast_reset`` a running simulation reloads its saved empty state instead
        (``seed`` unused) unless ``restart``.
        ``subscribe=False`` (benchmarks of raw stepping only) leaves out the subscriptions, so
        SUMO's step does nothing for the env; snapshots then see no tracked vehicles."""
        self._errlog.mark()  # this episode's SUMO messages only (for error reports)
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
        c = self._conn
        try:
            if fast:
                # Empty network at t0, flows and signals as after the first start; SUMO's
                # random streams go on from the last episode.
                c.simulation.loadState(str(self._state))
            elif self.cfg.sim.fast_reset:
                self._state = self._log.with_suffix(".state.xml")
                c.simulation.saveState(str(self._state))
            self.last_reset_seeded = not fast
            self._set_signals_at_t0()
            if self._e2 and subscribe and self.backend == "traci":
                self._subscribe_e2()
            for s in plan.spawns:
                c.vehicle.add(
                    s.veh_id, s.route, typeID=s.vtype, depart="now", departLane=str(s.lane),
                    departPos=f"{s.depart_pos:.3f}", departSpeed="0",
                )  # fmt: skip
            self._tracked = tuple(s.veh_id for s in plan.spawns if s.vtype != "human")
            self._commanded = set()
            self._t0 = c.simulation.getTime()
            self._prev_time = self._t0
            self._steps = 0
            c.simulationStep()  # inserts the standing queues; they move from the next step on
            if subscribe:
                self._subscribe()
            self._bind()
            # Per-episode read state: signals re-read at their switch times, every loop until
            # read_crossings_at says less, subscriptions read while a tracked vehicle is about.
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
            snap = self._read()
            # Only if every tracked vehicle was inserted at t0 can an empty read mean "all gone".
            self._all_seen = subscribe and len(snap.vehicles) == len(self._tracked)
            return snap
        except self._exc_types as e:
            self._needs_restart = True
            raise SimulationError(
                self._explain("SUMO failed while placing the start state", e)
            ) from None

    def _set_signals_at_t0(self) -> None:
        """Corridor green at intersection 1 starts now (t0); intersection 2 after offset_2.
        With signal agents every phase is held (the env switches them) and ``tls_start``
        says where each signal stands in its plan at t0."""
        c = self._conn
        start = []
        for k, it in enumerate(self.geometry.intersections):
            offset = self.cfg.signals.offset_2 if k == 1 else 0.0
            durations = self._tls_phases.get(it.tls_id)
            if durations is None:  # fixed-time plans: the same in every episode
                phases = c.trafficlight.getAllProgramLogics(it.tls_id)[0].phases
                durations = self._tls_phases[it.tls_id] = [p.duration for p in phases]
                self._tls_states[it.tls_id] = [p.state for p in phases]
            cycle = sum(durations)
            # Time into the cycle (counted from the corridor green onset) at t0.
            into = (-offset) % cycle
            p = it.green_phase
            while into >= durations[p] - 1e-9:
                into -= durations[p]
                p = (p + 1) % len(durations)
            c.trafficlight.setPhase(it.tls_id, p)
            c.trafficlight.setPhaseDuration(
                it.tls_id, HOLD_S if self.signal_agents else durations[p] - into
            )
            start.append((p, into))
        self.tls_start = tuple(start)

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

    def _subscribe_e2(self) -> None:
        """traci: the detectors by subscription (one round trip a step instead of one a value)."""
        sub = self._conn.lanearea.subscribe
        for ids, _ in self._e2:
            for det in ids:
                sub(det, _E2_VARS)

    def _subscribe(self) -> None:
        for vid in self._tracked:
            if vid.startswith("cav_"):
                self._subscribe_cav(vid)
            else:
                self._conn.vehicle.subscribe(vid, _OTHER_VARS)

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

    def promote(self, vid: str) -> None:
        """Make a vehicle already in the network a tracked CAV (penetration studies): the CAV
        type (same dynamics as a human), CAV subscriptions, no lane changes. Seen from the next
        step on."""
        c = self._conn
        try:
            c.vehicle.setType(vid, "cav")
            self._subscribe_cav(vid)
        except self._exc_types as e:
            self._needs_restart = True
            raise SimulationError(self._explain(f"SUMO failed to make {vid} a CAV", e)) from None
        self._tracked += (vid,)
        self._tracked_alive = True
        self._all_seen = False  # the tracked set grew: an empty read no longer means "all gone"

    def _subscribe_cav(self, vid: str) -> None:
        r = self.cfg.agents.sensor_range
        # libsumo takes the look-ahead distance as a plain float, traci as a packed ("d", value).
        dist: Any = r if self.backend == "libsumo" else ("d", r)
        self._conn.vehicle.subscribe(
            vid, _CAV_VARS, parameters={VAR_LEADER: dist, VAR_FOLLOWER: dist}
        )
        # The CAV has longitudinal control only (as in the paper): it keeps its lane.
        self._conn.vehicle.setLaneChangeMode(vid, 0)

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

    def _bind(self) -> None:
        """Bound SUMO getters, looked up once per episode rather than per step."""
        c = self._conn
        self._get_vehicles = c.vehicle.getAllSubscriptionResults
        self._get_speed = c.vehicle.getSpeed
        self._set_speed = c.vehicle.setSpeed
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
        self._set_tls_phase = c.trafficlight.setPhase
        self._set_tls_duration = c.trafficlight.setPhaseDuration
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

    def _signals(self, sim_time: float) -> tuple[str, ...]:
        # A fixed-time plan changes state only at its switch times: re-read only then.
        cache, until = self._signal_cache, self._signal_valid_until
        for k, (tls, link) in enumerate(self._tls_pairs):
            if sim_time >= until[k] - 1e-9:
                cache[k] = _SIGNAL.get(self._get_tls(tls)[link], "r")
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
        now = _SIGNAL.get(states[p][link], "r")
        t = switch
        for _ in range(len(durations)):
            p = (p + 1) % len(durations)
            if _SIGNAL.get(states[p][link], "r") != now:
                break
            t += durations[p]
        return t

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

    def _read_vehicles(self, subs: dict, vehicles: dict[str, VehicleState]) -> None:
        lane_info = self._lane_info
        get_speed = self._get_speed
        # Only tracked vehicles are subscribed, and a vehicle's subscription ends when it
        # leaves: iterate the results, not the tracked ids (most of which may be gone).
        for vid, r in subs.items():
            lane_id = r[VAR_LANE_ID]
            info = lane_info.get(lane_id)
            if info is None:  # off the corridor (cannot happen on these grids): x unknown
                info = lane_info[lane_id] = (math.nan, _lane_index(lane_id))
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
        collisions: tuple[Collision, ...] = ()
        if self._get_colliding():
            collisions = tuple(
                Collision(col.collider, col.victim, col.type, now)
                for col in self._conn.simulation.getCollisions()
            )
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

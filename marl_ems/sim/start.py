"""How SumoSimulation starts an episode: SUMO's command line, starting (or reloading) libsumo or
a traci SUMO, and the start state at t0 (every signal where its plan stands, the standing
queues inserted, the tracked vehicles and the lane-area detectors subscribed).

The libsumo or traci module comes in as a parameter: marl_ems.sim.adapter stays the only module
that imports them.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from marl_ems.network import CorridorGeometry, ScenarioFiles, sumo_bin
from marl_ems.sim.errlog import ErrorLog, stderr_to
from marl_ems.sim.errors import SimulationError
from marl_ems.sim.protocol import CAV_VARS, E2_VARS, OTHER_VARS, VAR_FOLLOWER, VAR_LEADER
from marl_ems.start_state import Spawn

# A phase set by the signal agents lasts this long (s) unless the env switches it: SUMO's own
# timing never ends it.
HOLD_S = 1e6
# sumo-gui as a TraCI server accepts the client's connection at once but answers nothing until
# its simulation runs: without --start it waits for a click on Play, so traci.start's first
# command (getVersion) blocks for ever (measured under Xvfb: the env hung, a bare
# `sumo-gui -n NET --remote-port P` only looked fine because nothing was sent to it).
# --quit-on-end: the window closes with the client; traci.close() waits for the process to end.
GUI_ARGS = ("--start", "--quit-on-end")


def sumo_args(files: ScenarioFiles, dt: float, seed: int, log: Path, gui: bool,
              extra_args: tuple[str, ...]) -> list[str]:  # fmt: skip
    """SUMO's command line for the scenario's files, step ``dt`` and ``--seed seed``."""
    return [
        sumo_bin("sumo-gui" if gui else "sumo"),
        "-n", str(files.net),
        "-r", str(files.routes),
        "-a", str(files.additional),
        "--step-length", f"{dt}",
        "--seed", str(int(seed)),  # never --random: it seeds from the clock
        "--collision.action", "warn",  # never 'none': that hides collisions
        "--collision.check-junctions", "true",
        "--time-to-teleport", "-1",  # a jam stays a jam
        "--default.action-step-length", f"{dt}",
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--error-log", str(log),
        *(GUI_ARGS if gui else ()),
        *extra_args,
    ]  # fmt: skip


def explain(what: str, e: BaseException, errlog: ErrorLog) -> str:
    """An error message: what failed, then SUMO's own words of this episode (else ``e``'s)."""
    log = errlog.read().strip()
    return f"{what}: {log or e}"


def launch_libsumo(libsumo: Any, args: list[str], running: bool, errlog: ErrorLog) -> None:
    """Start libsumo's simulation with ``args`` (where one is ``running``: load them into it).
    Raises SimulationError with SUMO's message (libsumo prints it to the C++ stderr)."""
    try:
        with stderr_to(errlog.path):
            if not running:
                libsumo.start(args)
            else:
                libsumo.simulation.load(args[1:])
    except (libsumo.TraCIException, libsumo.FatalTraCIError) as e:
        msg = explain("SUMO failed to start", e, errlog)
        errlog.discard()
        raise SimulationError(msg) from None
    errlog.adopt()


def launch_traci(traci: Any, args: list[str], label: str, gui: bool, errlog: ErrorLog) -> Any:
    """Start a SUMO subprocess with ``args`` and return its traci connection (``label``).
    Raises SimulationError with SUMO's message."""
    if gui and sys.platform != "win32" and not os.environ.get("DISPLAY"):
        # else sumo-gui exits at once and traci restarts it on a new port 60 times
        raise SimulationError(
            "render_mode='human' opens sumo-gui, which needs a display, and DISPLAY is "
            "not set: run it on a desktop, or under a virtual display, e.g. "
            "xvfb-run -a -s '-screen 0 1280x1024x24' python SCRIPT"
        )
    try:
        traci.start(args, label=label)
    except (traci.TraCIException, traci.FatalTraCIError, OSError) as e:
        msg = explain("SUMO failed to start", e, errlog)
        errlog.discard()
        raise SimulationError(msg) from None
    errlog.adopt()
    return traci.getConnection(label)


def set_signals_at_t0(conn: Any, geometry: CorridorGeometry, offset_2: float, hold: bool,
                      phases: dict[str, list[float]],
                      states: dict[str, list[str]]) -> tuple[tuple[int, float], ...]:  # fmt: skip
    """Corridor green at intersection 1 starts now (t0); intersection 2 after ``offset_2``.
    With ``hold`` (signal agents) every phase is held (the env switches them). Returns where
    each signal stands in its plan at t0: (phase, s into it). ``phases`` and ``states`` cache
    each signal's phase durations and states, read at the first start."""
    start = []
    for k, it in enumerate(geometry.intersections):
        offset = offset_2 if k == 1 else 0.0
        durations = phases.get(it.tls_id)
        if durations is None:  # fixed-time plans: the same in every episode
            program = conn.trafficlight.getAllProgramLogics(it.tls_id)[0].phases
            durations = phases[it.tls_id] = [p.duration for p in program]
            states[it.tls_id] = [p.state for p in program]
        cycle = sum(durations)
        # Time into the cycle (counted from the corridor green onset) at t0.
        into = (-offset) % cycle
        p = it.green_phase
        while into >= durations[p] - 1e-9:
            into -= durations[p]
            p = (p + 1) % len(durations)
        conn.trafficlight.setPhase(it.tls_id, p)
        conn.trafficlight.setPhaseDuration(it.tls_id, HOLD_S if hold else durations[p] - into)
        start.append((p, into))
    return tuple(start)


def insert_vehicles(conn: Any, spawns: Iterable[Spawn]) -> None:
    """Insert the start state's vehicles now, standing."""
    for s in spawns:
        conn.vehicle.add(
            s.veh_id, s.route, typeID=s.vtype, depart="now", departLane=str(s.lane),
            departPos=f"{s.depart_pos:.3f}", departSpeed="0",
        )  # fmt: skip


def subscribe_tracked(conn: Any, tracked: Iterable[str], sensor_range: float, backend: str) -> None:
    """Subscribe the tracked vehicles: the CAVs with their leader and follower too."""
    for vid in tracked:
        if vid.startswith("cav_"):
            subscribe_cav(conn, vid, sensor_range, backend)
        else:
            conn.vehicle.subscribe(vid, OTHER_VARS)


def subscribe_cav(conn: Any, vid: str, sensor_range: float, backend: str) -> None:
    """A CAV's subscription (leader and follower within ``sensor_range``), and no lane
    changes: the CAV has longitudinal control only (as in the paper), it keeps its lane."""
    # libsumo takes the look-ahead distance as a plain float, traci as a packed ("d", value).
    dist: Any = sensor_range if backend == "libsumo" else ("d", sensor_range)
    conn.vehicle.subscribe(vid, CAV_VARS, parameters={VAR_LEADER: dist, VAR_FOLLOWER: dist})
    conn.vehicle.setLaneChangeMode(vid, 0)


def subscribe_lane_areas(conn: Any, e2: Iterable[tuple[tuple[str, ...], Any]]) -> None:
    """traci: the detectors by subscription (one round trip a step instead of one a value)."""
    sub = conn.lanearea.subscribe
    for ids, _ in e2:
        for det in ids:
            sub(det, E2_VARS)

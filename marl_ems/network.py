"""Build a scenario's SUMO files (net, routes, detectors) outside the env, cached by hash.

The net comes from SUMO's own ``netgenerate`` (from the eclipse-sumo wheel); routes and
detectors are generated here. Files go into ``<cache>/<hash>/``, where the hash covers every
field that changes a file and the SUMO version, so a changed scenario gets new files and an
unchanged one is built once. A build writes into a temporary folder that is renamed into place
in one step, so two processes building the same scenario never see half a file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from marl_ems.config import JUNCTION_CROSSING_M, ScenarioConfig
from marl_ems.versions import SUMO_VERSION

BUILD_FORMAT = 2  # bump when this module changes what it writes


class NetworkBuildError(RuntimeError):
    """netgenerate (or the check of what it made) failed; the message carries its stderr."""


@dataclass(frozen=True)
class Intersection:
    tls_id: str
    approach_edge: str  # corridor edge that ends at this signal's stop line
    exit_edge: str  # corridor edge after it
    link_indices: tuple[int, ...]  # the signal's link indices of the corridor's through movement
    green_phase: int  # program phase in which those links are green
    stop_line_x: float  # corridor coordinate of the stop line (0 for intersection 1)


# The order of a signal's approaches in its observation and in SignalGeometry.approaches:
# the corridor's (the EMS vehicle's), the corridor's opposite direction, then the cross street
# from the north (top) and from the south (bottom).
APPROACH_NAMES = ("corridor", "opposite", "north", "south")
CROSS_APPROACHES = (2, 3)  # indices of the cross street's approaches


@dataclass(frozen=True)
class SignalGeometry:
    """One signal as its agent, controllers and metrics see it (built from the net)."""

    tls_id: str
    approaches: tuple[str, ...]  # incoming edge per APPROACH_NAMES entry
    lanes: int  # lanes per approach; E2 detector ids e2_<k>_<approach>_<lane>
    lane_length: float  # m, length of every approach lane (and of its E2 detector)
    phase_states: tuple[str, ...]  # SUMO's program, one state string per phase
    phase_durations: tuple[float, ...]  # s, the fixed-time plan
    # per phase, the approaches whose through links are green ('G'); () for yellow, all-red
    serves: tuple[tuple[int, ...], ...]
    # per approach, (signal, approach) that the through movement feeds, or None (leaves the net)
    downstream: tuple[tuple[int, int] | None, ...]
    # per approach, whether any vehicle can enter it (a route lists it or a flow starts on it;
    # the corridor's opposite direction carries none): only these get detectors, the others'
    # lanes read 0 (a detector there costs SUMO time each step and can only read 0)
    entered: tuple[bool, ...] = (True, True, True, True)

    @property
    def green_phases(self) -> tuple[int, ...]:
        return tuple(p for p, served in enumerate(self.serves) if served)

    def e2_ids(self, k: int) -> tuple[str, ...]:
        """Lane ids of signal ``k`` (this one) in observation order, approach then lane, as
        detector ids (``e2_<k>_<approach>_<lane>``); only ``entered`` approaches have one."""
        return tuple(
            f"e2_{k}_{a}_{lane}" for a in range(len(self.approaches)) for lane in range(self.lanes)
        )

    def detected(self) -> tuple[bool, ...]:
        """Per lane in ``e2_ids`` order: whether it has a detector."""
        return tuple(e for e in self.entered for _ in range(self.lanes))

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SignalGeometry:
        return cls(
            tls_id=d["tls_id"],
            approaches=tuple(d["approaches"]),
            lanes=int(d["lanes"]),
            lane_length=float(d["lane_length"]),
            phase_states=tuple(d["phase_states"]),
            phase_durations=tuple(float(x) for x in d["phase_durations"]),
            serves=tuple(tuple(x) for x in d["serves"]),
            downstream=tuple(
                None if x is None else (int(x[0]), int(x[1])) for x in d["downstream"]
            ),
            entered=tuple(bool(x) for x in d.get("entered", (True,) * len(d["approaches"]))),
        )


@dataclass(frozen=True)
class CorridorGeometry:
    """How SUMO's lanes map onto the corridor coordinate x (m upstream of stop line 1).

    For a vehicle on lane ``l`` at lane position ``s``: ``x = lane_x0[l] - s``.
    """

    edges: tuple[str, ...]
    intersections: tuple[Intersection, ...]
    lane_x0: dict[str, float]
    lane_length: dict[str, float]
    detectors: dict[str, tuple[int, int]]  # detector id -> (intersection index, lane index)
    approach_length: float
    stop_line_gap: float  # z (1x2), 0 for 1x1
    # Every signal's approaches, plan and E2 detectors (built with signals.agents; older
    # cached builds have none).
    signals: tuple[SignalGeometry, ...] = ()

    @property
    def last_exit_edge(self) -> str:
        return self.intersections[-1].exit_edge

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["intersections"] = [asdict(i) for i in self.intersections]
        d["signals"] = [asdict(sg) for sg in self.signals]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> CorridorGeometry:
        return cls(
            edges=tuple(d["edges"]),
            intersections=tuple(
                Intersection(**{**i, "link_indices": tuple(i["link_indices"])})
                for i in d["intersections"]
            ),
            lane_x0=dict(d["lane_x0"]),
            lane_length=dict(d["lane_length"]),
            detectors={k: tuple(v) for k, v in d["detectors"].items()},
            approach_length=d["approach_length"],
            stop_line_gap=d["stop_line_gap"],
            signals=tuple(SignalGeometry.from_json(sg) for sg in d.get("signals", ())),
        )


@dataclass(frozen=True)
class ScenarioFiles:
    folder: Path
    net: Path
    routes: Path
    additional: Path
    geometry: CorridorGeometry
    build_hash: str


def network_fields(cfg: ScenarioConfig) -> dict[str, Any]:
    """The fields that change a generated file (and nothing else: changing nu or the horizon
    reuses the cached files)."""
    signals: dict[str, Any] = {"green": cfg.signals.green, "yellow": cfg.signals.yellow}
    # Newer fields only where they change a file, so older scenarios keep their build hash.
    if cfg.signals.all_red > 0:
        signals["all_red"] = cfg.signals.all_red
    if cfg.signals.agents:
        signals["e2"] = 2  # lane-area detectors on every approach vehicles can enter
    return {
        "format": BUILD_FORMAT,
        "sumo": SUMO_VERSION,
        "network": asdict(cfg.network),
        "signals": signals,
        "vehicles": asdict(cfg.vehicles),
        "demand": {
            "corridor_inflow": cfg.demand.corridor_inflow,
            "cross_inflow": cfg.demand.cross_inflow,
        },
        "end": cfg.sim.horizon * cfg.sim.step_length,
    }


def build_hash(cfg: ScenarioConfig) -> str:
    blob = json.dumps(network_fields(cfg), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def default_cache_dir() -> Path:
    env = os.environ.get("MARL_EMS_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "marl_ems" / "networks"


def build_scenario(
    cfg: ScenarioConfig, cache_dir: str | os.PathLike | None = None
) -> ScenarioFiles:
    """Return the scenario's files, building them first if the cache has none."""
    root = Path(cache_dir) if cache_dir else default_cache_dir()
    h = build_hash(cfg)
    folder = root / h
    if not (folder / "geometry.json").exists():
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{h}-", dir=root))
        try:
            _build_into(cfg, tmp)
            try:
                os.replace(tmp, folder)  # atomic; fails if another process got there first
            except OSError:
                if not (folder / "geometry.json").exists():
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    geometry = CorridorGeometry.from_json(json.loads((folder / "geometry.json").read_text()))
    return ScenarioFiles(
        folder=folder,
        net=folder / "net.net.xml",
        routes=folder / "routes.rou.xml",
        additional=folder / "detectors.add.xml",
        geometry=geometry,
        build_hash=h,
    )


# --- the build itself ---------------------------------------------------------------------


def sumo_bin(name: str) -> str:
    """A SUMO tool of the eclipse-sumo wheel (``netgenerate``, ``sumo``, ``sumo-gui``); the
    bare name (PATH's) if the wheel lacks it."""
    import sumo  # the eclipse-sumo wheel; no system SUMO needed

    path = Path(sumo.SUMO_HOME) / "bin" / name
    return str(path) if path.exists() else name


def netgenerate_args(cfg: ScenarioConfig, out: Path) -> list[str]:
    n = cfg.network
    half = JUNCTION_CROSSING_M / 2
    # netgenerate's lengths are node to node; junction shapes cut each lane by half a junction
    # at each end, so add them back to get lanes of exactly approach_length.
    return [
        sumo_bin("netgenerate"),
        "--grid",
        "--grid.x-number", str(n.intersections),
        "--grid.y-number", "1",
        "--grid.x-length", f"{n.approach_length + 2 * half:.3f}",
        "--grid.y-length", f"{n.approach_length + 2 * half:.3f}",
        "--grid.attach-length", f"{n.approach_length + half:.3f}",
        "--default.lanenumber", str(n.lanes),
        "--default.speed", f"{n.speed_limit}",
        "--tls.guess", "true",
        "--tls.default-type", "static",
        "--tls.green.time", f"{cfg.signals.green:g}",
        "--tls.yellow.time", f"{cfg.signals.yellow:g}",
        *(("--tls.allred.time", f"{cfg.signals.all_red:g}") if cfg.signals.all_red > 0 else ()),
        "--no-turnarounds", "true",
        "--seed", "0",
        "-o", str(out),
    ]  # fmt: skip


def _corridor_ids(n_int: int) -> tuple[list[str], list[str]]:
    nodes = [f"{chr(ord('A') + i)}0" for i in range(n_int)]
    chain = ["left0", *nodes, "right0"]
    edges = [a + b for a, b in zip(chain[:-1], chain[1:], strict=True)]
    return nodes, edges


def _build_into(cfg: ScenarioConfig, folder: Path) -> None:
    net = folder / "net.net.xml"
    proc = subprocess.run(netgenerate_args(cfg, net), capture_output=True, text=True)
    if proc.returncode != 0 or not net.exists():
        raise NetworkBuildError(
            f"netgenerate failed (exit {proc.returncode}): {proc.stderr.strip() or proc.stdout.strip()}"
        )
    geometry = _read_geometry(cfg, net)
    routes = routes_xml(cfg, geometry)
    (folder / "routes.rou.xml").write_text(routes)
    entered = entered_edges(routes)
    geometry = dataclasses.replace(geometry, signals=tuple(
        dataclasses.replace(sg, entered=tuple(e in entered for e in sg.approaches))
        for sg in geometry.signals
    ))  # fmt: skip
    (folder / "detectors.add.xml").write_text(detectors_xml(geometry, e2=cfg.signals.agents))
    (folder / "geometry.json").write_text(json.dumps(geometry.to_json(), indent=1))
    (folder / "build.json").write_text(json.dumps(network_fields(cfg), indent=1, sort_keys=True))


def _read_geometry(cfg: ScenarioConfig, net_path: Path) -> CorridorGeometry:
    import sumolib

    net = sumolib.net.readNet(str(net_path), withInternal=True, withPrograms=True)
    nodes, edges = _corridor_ids(cfg.network.intersections)
    lane_x0: dict[str, float] = {}
    lane_length: dict[str, float] = {}
    intersections: list[Intersection] = []
    first = net.getEdge(edges[0])
    x = first.getLanes()[0].getLength()
    stop_line_gap = 0.0
    for i, edge_id in enumerate(edges):
        edge = net.getEdge(edge_id)
        _read_approach_lanes(cfg, edge, x, lane_x0, lane_length)
        x -= edge.getLanes()[0].getLength()
        if i == len(edges) - 1:
            break
        it, via_len = _read_intersection(net, edge, nodes[i], edges[i + 1], x, lane_x0,
                                         lane_length)  # fmt: skip
        intersections.append(it)
        x -= via_len
        if i == 1:
            stop_line_gap = intersections[0].stop_line_x - it.stop_line_x
    return _corridor_geometry(cfg, net, edges, intersections, lane_x0, lane_length,
                              stop_line_gap)  # fmt: skip


def _read_approach_lanes(cfg: ScenarioConfig, edge: Any, x: float, lane_x0: dict[str, float],
                         lane_length: dict[str, float]) -> None:  # fmt: skip
    """Enter a corridor edge's lanes (starting at ``x``) into ``lane_x0`` and ``lane_length``;
    raises NetworkBuildError where one is not ``network.approach_length`` long."""
    for lane in edge.getLanes():
        lane_x0[lane.getID()] = x
        lane_length[lane.getID()] = lane.getLength()
        if abs(lane.getLength() - cfg.network.approach_length) > 0.01:
            raise NetworkBuildError(
                f"lane {lane.getID()} is {lane.getLength():.2f} m, expected "
                f"{cfg.network.approach_length} m: netgenerate's junction size changed"
            )


def _read_intersection(net: Any, edge: Any, tls_id: str, exit_edge: str, stop_x: float,
                       lane_x0: dict[str, float],
                       lane_length: dict[str, float]) -> tuple[Intersection, float]:  # fmt: skip
    """The intersection at the end of ``edge`` (its stop line at ``stop_x``), its straight
    crossing's lanes entered into ``lane_x0`` and ``lane_length``: (it, the crossing's
    length)."""
    via_len = None
    links: list[int] = []
    for lane in edge.getLanes():
        for con in lane.getOutgoing():
            if con.getTo().getID() != exit_edge:
                continue
            via = net.getLane(con.getViaLaneID())
            lane_x0[via.getID()] = stop_x
            lane_length[via.getID()] = via.getLength()
            via_len = via.getLength()
            links.append(con.getTLLinkIndex())
    if via_len is None or abs(via_len - JUNCTION_CROSSING_M) > 0.01:
        raise NetworkBuildError(
            f"junction {tls_id}: straight crossing is {via_len} m, expected {JUNCTION_CROSSING_M}"
        )
    program = next(iter(net.getTLS(tls_id).getPrograms().values()))
    phases = program.getPhases()
    green = [k for k, ph in enumerate(phases) if all(ph.state[j] in "Gg" for j in links)]
    if len(green) != 1:
        raise NetworkBuildError(f"signal {tls_id}: no single corridor green phase in {phases}")
    it = Intersection(
        tls_id=tls_id,
        approach_edge=edge.getID(),
        exit_edge=exit_edge,
        link_indices=tuple(sorted(links)),
        green_phase=green[0],
        stop_line_x=stop_x,
    )
    return it, via_len


def _corridor_geometry(cfg: ScenarioConfig, net: Any, edges: list[str],
                       intersections: list[Intersection], lane_x0: dict[str, float],
                       lane_length: dict[str, float], stop_line_gap: float) -> CorridorGeometry:  # fmt: skip
    """The geometry read, shifted so that stop line 1 is x = 0, with its detectors and (with
    signal agents) its signals."""
    shift = intersections[0].stop_line_x
    lane_x0 = {k: v - shift for k, v in lane_x0.items()}
    intersections = [
        Intersection(**{**asdict(it), "stop_line_x": it.stop_line_x - shift})
        for it in intersections
    ]
    detectors = {
        f"stop{k}_{lane}": (k, lane)
        for k in range(len(intersections))
        for lane in range(cfg.network.lanes)
    }
    signals = _read_signals(cfg, net, intersections) if cfg.signals.agents else ()
    return CorridorGeometry(
        edges=tuple(edges),
        intersections=tuple(intersections),
        lane_x0=lane_x0,
        lane_length=lane_length,
        detectors=detectors,
        approach_length=cfg.network.approach_length,
        stop_line_gap=stop_line_gap,
        signals=signals,
    )


def _read_signals(cfg: ScenarioConfig, net: Any, intersections: list[Intersection]):
    """Each signal's approaches (in APPROACH_NAMES order), plan, served approaches per phase and
    where each through movement leads."""
    approaches: list[tuple[str, ...]] = []
    for it in intersections:
        node = net.getEdge(it.approach_edge).getToNode()
        exit_to = net.getEdge(it.exit_edge).getToNode().getID()
        by_from = {
            e.getFromNode().getID(): e.getID()
            for e in node.getIncoming()
            if not e.getID().startswith(":")  # internal junction lanes
        }
        opposite = by_from.get(exit_to)
        north = [e for f, e in by_from.items() if f.startswith("top")]
        south = [e for f, e in by_from.items() if f.startswith("bottom")]
        if opposite is None or len(north) != 1 or len(south) != 1 or len(by_from) != 4:
            raise NetworkBuildError(f"signal {it.tls_id}: not a 4-way junction {sorted(by_from)}")
        approaches.append((it.approach_edge, opposite, north[0], south[0]))
    where = {e: (k, a) for k, apps in enumerate(approaches) for a, e in enumerate(apps)}
    out = []
    for k, it in enumerate(intersections):
        link_from: dict[int, int] = {}  # through link index -> approach
        downstream: list[tuple[int, int] | None] = []
        for a, edge_id in enumerate(approaches[k]):
            to = None
            for lane in net.getEdge(edge_id).getLanes():
                for con in lane.getOutgoing():
                    if con.getDirection() == "s":
                        link_from[con.getTLLinkIndex()] = a
                        to = con.getTo().getID()
            downstream.append(where.get(to) if to is not None else None)
        program = next(iter(net.getTLS(it.tls_id).getPrograms().values()))
        phases = program.getPhases()
        serves = tuple(
            tuple(sorted({a for i, a in link_from.items() if ph.state[i] == "G"})) for ph in phases
        )
        if [p for p, sv in enumerate(serves) if 0 in sv] != [it.green_phase]:
            raise NetworkBuildError(f"signal {it.tls_id}: the corridor is green in more phases")
        out.append(
            SignalGeometry(
                tls_id=it.tls_id,
                approaches=approaches[k],
                lanes=cfg.network.lanes,
                lane_length=net.getEdge(approaches[k][0]).getLanes()[0].getLength(),
                phase_states=tuple(ph.state for ph in phases),
                phase_durations=tuple(float(ph.duration) for ph in phases),
                serves=serves,
                downstream=tuple(downstream),
            )
        )
    return tuple(out)


def ems_speed_factor(cfg: ScenarioConfig) -> float:
    return cfg.vehicles.ems_speed / cfg.network.speed_limit


def routes_xml(cfg: ScenarioConfig, geo: CorridorGeometry) -> str:
    v = cfg.vehicles
    common = (
        f'carFollowModel="{v.car_follow_model}" accel="{v.accel}" decel="{v.decel}" '
        f'tau="{v.tau}" length="{v.length}" minGap="{v.min_gap}"'
    )
    bluelight = (
        '\n        <param key="has.bluelight.device" value="true"/>'
        if v.ems_mode == "bluelight"
        else ""
    )
    end = cfg.sim.horizon * cfg.sim.step_length
    lines = [
        "<routes>",
        # CAVs share the human type: with no command a CAV drives exactly like a human.
        f'    <vType id="human" {common} speedDev="{v.speed_dev}"/>',
        f'    <vType id="cav" {common} speedDev="{v.speed_dev}" color="1,0.5,0"/>',
        f'    <vType id="ems" vClass="emergency" guiShape="emergency" {common} '
        f'maxSpeed="{v.ems_speed}" speedFactor="{ems_speed_factor(cfg):.6f}" speedDev="0" '
        f'lcSpeedGain="{v.ems_lc_speed_gain:g}" '
        f'color="1,0,1">{bluelight}',
        "    </vType>",
        f'    <route id="corridor" edges="{" ".join(geo.edges)}"/>',
    ]
    if len(geo.edges) > 2:
        lines.append(f'    <route id="corridor_from2" edges="{" ".join(geo.edges[1:])}"/>')
    if cfg.demand.corridor_inflow > 0:
        lines.append(
            f'    <flow id="inflow" type="human" route="corridor" begin="0" end="{end:g}" '
            f'vehsPerHour="{cfg.demand.corridor_inflow:g}" departLane="random" departSpeed="desired"/>'
        )
    if cfg.demand.cross_inflow > 0:
        for k, it in enumerate(geo.intersections):
            col = it.tls_id[0]
            top, bottom = f"top{k}", f"bottom{k}"
            for a, b, name in ((top, bottom, "sb"), (bottom, top, "nb")):
                lines.append(
                    f'    <flow id="cross{k}_{name}" type="human" begin="0" end="{end:g}" '
                    f'from="{a}{col}0" to="{col}0{b}" vehsPerHour="{cfg.demand.cross_inflow:g}" '
                    'departLane="random" departSpeed="desired"/>'
                )
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


def entered_edges(routes: str) -> set[str]:
    """Edges a vehicle of these routes can be on as it approaches a signal: every edge of a
    ``<route>`` and the first edge of every ``<flow from=..>`` (the generated flows each cross
    one junction, so that edge is their only approach)."""
    out: set[str] = set()
    for edges in re.findall(r'<route [^>]*edges="([^"]*)"', routes):
        out.update(edges.split())
    out.update(re.findall(r'<flow [^>]*from="([^"]*)"', routes))
    return out


def detectors_xml(geo: CorridorGeometry, e2: bool = False) -> str:
    """The stop-line loops of the corridor; with ``e2`` (signal agents) a lane-area detector
    over every lane of every approach of every signal (the signal agents' queues)."""
    lines = ["<additional>"]
    for det, (k, lane) in geo.detectors.items():
        lane_id = f"{geo.intersections[k].approach_edge}_{lane}"
        # 0.1 m before the stop line: ahead of the first queued front bumper (1 m before it).
        lines.append(
            f'    <inductionLoop id="{det}" lane="{lane_id}" pos="-0.1" period="86400" '
            f'file="{os.devnull}"/>'
        )
    for k, sg in enumerate(geo.signals if e2 else ()):
        ids = iter(sg.e2_ids(k))
        for edge, entered in zip(sg.approaches, sg.entered, strict=True):
            for lane in range(sg.lanes):
                det = next(ids)
                if entered:  # the whole lane, from its start to the stop line
                    lines.append(
                        f'    <laneAreaDetector id="{det}" lane="{edge}_{lane}" pos="0" '
                        f'endPos="{sg.lane_length:.2f}" period="86400" file="{os.devnull}"/>'
                    )
    lines.append("</additional>")
    return "\n".join(lines) + "\n"

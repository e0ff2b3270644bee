"""Typed, frozen scenario configuration loaded from YAML.

A scenario file has one mapping per section (``network``, ``signals``, ...). Every key is a field
of the section's dataclass below; unknown keys, duplicate keys, wrong types and values outside a
field's allowed range are rejected with one message naming the file, the key and what is allowed.

Overrides (from Python or the CLI) use dotted keys (``"sim.horizon"``) or, where a field name is
unique across sections, the bare name (``horizon``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml

# Jam spacing of the standing queues: vehicle length + minGap (checked against the vType).
QUEUE_FIRST_SLOT_M = 1.0  # front bumper of the first queued vehicle, metres before the stop line


class ConfigError(ValueError):
    """A scenario file or override that cannot be used; the message says where and why."""


def _rng(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False) -> dict:
    return {"range": (lo, hi, lo_open)}


@dataclass(frozen=True)
class NetworkConfig:
    intersections: int = field(
        default=2, metadata=_rng(1, 2)
    )  # corridor signals: 1 (1x1) or 2 (1x2)
    lanes: int = field(default=2, metadata=_rng(2, 2))  # lanes per approach (the study needs 2)
    approach_length: float = field(default=175.0, metadata=_rng(50.0, 1000.0))  # m, lane length
    speed_limit: float = field(default=15.0, metadata=_rng(0.0, 40.0, lo_open=True))  # m/s


@dataclass(frozen=True)
class SignalConfig:
    green: float = field(default=31.0, metadata=_rng(0.0, 300.0, lo_open=True))  # s
    yellow: float = field(default=6.0, metadata=_rng(0.0, 30.0, lo_open=True))  # s
    offset_2: float = field(
        default=0.0, metadata=_rng(0.0, 600.0)
    )  # s, corridor green of int. 2 after t0


@dataclass(frozen=True)
class VehicleConfig:
    car_follow_model: Literal["IDM", "EIDM", "Krauss"] = "IDM"
    accel: float = field(default=3.0, metadata=_rng(0.0, 10.0, lo_open=True))  # m/s^2, all vehicles
    decel: float = field(default=3.0, metadata=_rng(0.0, 10.0, lo_open=True))  # m/s^2, all vehicles
    tau: float = field(
        default=1.0, metadata=_rng(0.0, 5.0, lo_open=True)
    )  # s, desired time headway
    length: float = field(default=5.0, metadata=_rng(1.0, 20.0))  # m
    min_gap: float = field(default=2.5, metadata=_rng(0.0, 10.0))  # m
    speed_dev: float = field(default=0.1, metadata=_rng(0.0, 0.5))  # humans' desired-speed spread
    ems_speed: float = field(default=35.0, metadata=_rng(0.0, 60.0, lo_open=True))  # m/s, desired
    ems_mode: Literal["plain", "bluelight"] = "plain"  # bluelight: SUMO's device, may pass red


@dataclass(frozen=True)
class DemandConfig:
    corridor_inflow: float = field(default=1000.0, metadata=_rng(0.0, 3600.0))  # veh/h, both lanes
    cross_inflow: float = field(
        default=0.0, metadata=_rng(0.0, 3600.0)
    )  # veh/h per cross street dir.
    queue_slots: int = field(default=12, metadata=_rng(1, 60))  # standing vehicles per lane, int. 1
    downstream_queue_slots: int = field(default=4, metadata=_rng(0, 60))  # per lane, int. 2 (1x2)


@dataclass(frozen=True)
class SimConfig:
    step_length: float = field(default=0.5, metadata=_rng(0.0, 5.0, lo_open=True))  # s
    horizon: int = field(default=600, metadata=_rng(1, 100000))  # steps
    end_on_clear: bool = True  # terminate once the EMS vehicle and every CAV have passed


@dataclass(frozen=True)
class AgentConfig:
    num_cavs: int = field(default=1, metadata=_rng(1, 64))
    cav_spacing_slots: int = field(
        default=3, metadata=_rng(1, 60)
    )  # extra CAVs: slots behind cav_0
    v2v_range: float = field(default=300.0, metadata=_rng(0.0, 2000.0, lo_open=True))  # m, r
    sensor_range: float = field(default=100.0, metadata=_rng(1.0, 1000.0))  # m, leader/follower
    max_accel: float = field(default=3.0, metadata=_rng(0.0, 10.0, lo_open=True))  # m/s^2, |action|


@dataclass(frozen=True)
class RewardConfig:
    nu1: float = 0.1  # EMS speed weight, CAV ahead of the EMS vehicle in the other lane
    nu2: float = 0.9  # CAV speed weight, same case
    nu3: float = 0.0  # EMS speed weight, EMS vehicle ahead of the CAV
    nu4: float = 1.0  # CAV speed weight, same case


# A start coordinate is a fixed value (m) or a [low, high] range sampled uniformly per episode.
StartValue = float | tuple[float, float]


@dataclass(frozen=True)
class StartConfig:
    x_a: StartValue = 40.0  # m upstream of stop line 1 (negative: downstream, 1x2 only)
    d: StartValue = 60.0  # m upstream of stop line 1, right lane


@dataclass(frozen=True)
class ScenarioConfig:
    name: str = "custom"
    description: str = ""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    signals: SignalConfig = field(default_factory=SignalConfig)
    vehicles: VehicleConfig = field(default_factory=VehicleConfig)
    demand: DemandConfig = field(default_factory=DemandConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    agents: AgentConfig = field(default_factory=AgentConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    start: StartConfig = field(default_factory=StartConfig)

    def to_dict(self) -> dict[str, Any]:
        return _plain(dataclasses.asdict(self))

    # --- derived geometry of the start state (pure) ------------------------------------------
    @property
    def slot_spacing(self) -> float:
        return self.vehicles.length + self.vehicles.min_gap

    @property
    def stop_line_gap(self) -> float:
        """z: distance between the stop lines of intersections 1 and 2 (netgenerate's 20.8 m
        junction crossing plus one approach); only meaningful in 1x2."""
        return self.network.approach_length + JUNCTION_CROSSING_M

    def upstream_slot_x(self, k: int) -> float:
        return QUEUE_FIRST_SLOT_M + k * self.slot_spacing

    def downstream_slot_x(self, k: int) -> float:
        """x (negative) of slot k of the queue before intersection 2."""
        return -(self.stop_line_gap - QUEUE_FIRST_SLOT_M - k * self.slot_spacing)


# netgenerate's 2-lane 4-way junction: the straight internal lane is 20.8 m long
# (grid spacing 195.8 m - 175 m lane). Asserted against the built net in network.py.
JUNCTION_CROSSING_M = 20.8

_SECTIONS: dict[str, type] = {
    k: v
    for k, v in typing.get_type_hints(ScenarioConfig).items()
    if k not in ("name", "description")
}


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple | list):
        return [_plain(v) for v in obj]
    return obj


# --- YAML loading --------------------------------------------------------------------------


class _UniqueKeyLoader(yaml.SafeLoader):
    """safe_load that refuses duplicate keys (plain safe_load keeps the last one silently)."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise ConfigError(f"duplicate key '{key}' (line {key_node.start_mark.line + 1})")
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def scenarios_dir() -> Path:
    env = os.environ.get("MARL_EMS_SCENARIOS")
    return Path(env) if env else Path(__file__).resolve().parent.parent / "scenarios"


def available_scenarios() -> list[str]:
    return sorted(p.stem for p in scenarios_dir().glob("*.yaml"))


def resolve_scenario_path(scenario: str | os.PathLike) -> Path:
    p = Path(scenario)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.exists():
            raise ConfigError(f"scenario file {p} does not exist")
        return p
    named = scenarios_dir() / f"{scenario}.yaml"
    if not named.exists():
        raise ConfigError(
            f"unknown scenario '{scenario}': give a path to a .yaml file or one of "
            f"{available_scenarios()} (from {scenarios_dir()})"
        )
    return named


def load_scenario(
    scenario: str | os.PathLike | ScenarioConfig = "paper_1x2",
    overrides: dict[str, Any] | None = None,
) -> ScenarioConfig:
    """Load a scenario by name or path (or take a config) and apply overrides."""
    if isinstance(scenario, ScenarioConfig):
        cfg, source = scenario, f"scenario '{scenario.name}'"
    else:
        path = resolve_scenario_path(scenario)
        source = str(path)
        try:
            with open(path, encoding="utf-8") as fh:
                data = yaml.load(fh, Loader=_UniqueKeyLoader)  # noqa: S506 - SafeLoader subclass
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from None
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML: {e}") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: the top level must be a mapping of sections")
        data.setdefault("name", path.stem)
        cfg = config_from_dict(data, source)
    if overrides:
        cfg = apply_overrides(cfg, overrides, source="overrides")
    return cfg


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> ScenarioConfig:
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key in ("name", "description"):
            kwargs[key] = _convert(value, str, source, key, {})
        elif key in _SECTIONS:
            kwargs[key] = _section_from_dict(_SECTIONS[key], value, source, key)
        else:
            raise ConfigError(
                f"{source}: unknown key '{key}'; allowed: {sorted(['name', 'description', *_SECTIONS])}"
            )
    cfg = ScenarioConfig(**kwargs)
    validate(cfg, source)
    return cfg


def _section_from_dict(cls: type, value: Any, source: str, section: str):
    if value is None:
        value = {}
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: '{section}' must be a mapping of keys to values")
    hints = typing.get_type_hints(cls)
    fields_ = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in value.items():
        if k not in fields_:
            raise ConfigError(
                f"{source}: unknown key '{section}.{k}'; allowed in '{section}': {sorted(fields_)}"
            )
        kwargs[k] = _convert(v, hints[k], source, f"{section}.{k}", dict(fields_[k].metadata))
    return cls(**kwargs)


def _type_name(tp: Any) -> str:
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    return str(tp)


def _convert(value: Any, tp: Any, source: str, key: str, meta: dict) -> Any:
    def fail(what: str) -> ConfigError:
        return ConfigError(f"{source}: '{key}' {what}")

    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        # StartValue: a number or a [low, high] pair.
        if isinstance(value, list | tuple):
            if len(value) != 2:
                raise fail(f"must be a number or a [low, high] pair, got {value!r}")
            lo, hi = (_convert(v, float, source, key, meta) for v in value)
            if lo > hi:
                raise fail(f"range [{lo}, {hi}] has low > high")
            return (lo, hi)
        return _convert(value, float, source, key, meta)
    if origin is Literal:
        if value not in get_args(tp):
            raise fail(f"must be {_type_name(tp)}, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise fail(f"must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise fail(f"must be a string, got {value!r} (quote it in YAML)")
        return value
    if tp in (int, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            hint = (
                " (YAML reads 1e3 as a string: write 1.0e+3 or 1000)"
                if isinstance(value, str)
                else ""
            )
            raise fail(f"must be {_type_name(tp)}, got {value!r}{hint}")
        if tp is int:
            if isinstance(value, float) and not value.is_integer():
                raise fail(f"must be an integer, got {value!r}")
            value = int(value)
        else:
            value = float(value)
            if not math.isfinite(value):
                raise fail(f"must be finite, got {value!r}")
        if "range" in meta:
            lo, hi, lo_open = meta["range"]
            bad = (lo is not None and (value < lo or (lo_open and value == lo))) or (
                hi is not None and value > hi
            )
            if bad:
                left = "(" if lo_open else "["
                raise fail(f"= {value!r} is outside the allowed range {left}{lo}, {hi}]")
        return value
    raise fail(f"has an unsupported type {tp}")  # pragma: no cover - a programming error


def _leaf_index() -> dict[str, list[str]]:
    idx: dict[str, list[str]] = {}
    for sec, cls in _SECTIONS.items():
        for f in dataclasses.fields(cls):
            idx.setdefault(f.name, []).append(f"{sec}.{f.name}")
    return idx


def apply_overrides(
    cfg: ScenarioConfig, overrides: dict[str, Any], source: str = "overrides"
) -> ScenarioConfig:
    """Return a new config with dotted (``sim.horizon``) or unique bare (``horizon``) keys set."""
    data = cfg.to_dict()
    leaves = _leaf_index()
    for key, value in overrides.items():
        if key in ("name", "description"):
            data[key] = value
            continue
        dotted = key.replace("__", ".")
        if "." not in dotted:
            paths = leaves.get(dotted, [])
            if len(paths) != 1:
                raise ConfigError(
                    f"{source}: unknown key '{key}'"
                    if not paths
                    else f"{source}: '{key}' is ambiguous, use one of {paths}"
                )
            dotted = paths[0]
        sec, _, leaf = dotted.partition(".")
        if sec not in _SECTIONS or leaf not in {f.name for f in dataclasses.fields(_SECTIONS[sec])}:
            raise ConfigError(f"{source}: unknown key '{key}'")
        data[sec][leaf] = value
    return config_from_dict(data, f"{cfg.name} with {source}")


def parse_override(text: str) -> tuple[str, Any]:
    """``"sim.horizon=100"`` -> ("sim.horizon", 100); the value is read as YAML."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' must look like key=value")
    k, v = text.split("=", 1)
    return k.strip(), yaml.safe_load(v)


# --- cross-field validation ---------------------------------------------------------------


def _values(v: StartValue) -> tuple[float, float]:
    return (v, v) if isinstance(v, float | int) else (float(v[0]), float(v[1]))


def validate(cfg: ScenarioConfig, source: str = "<config>") -> None:
    """Checks that need more than one field. Raises ConfigError naming the key."""
    n, dmd, veh = cfg.network, cfg.demand, cfg.vehicles
    spacing = cfg.slot_spacing
    half = spacing / 2
    max_up = cfg.upstream_slot_x(dmd.queue_slots - 1)
    if max_up > n.approach_length - veh.length:
        raise ConfigError(
            f"{source}: 'demand.queue_slots' = {dmd.queue_slots} does not fit a "
            f"{n.approach_length} m approach (at most {int((n.approach_length - veh.length - QUEUE_FIRST_SLOT_M) // spacing) + 1})"
        )
    if n.intersections == 2 and dmd.downstream_queue_slots:
        max_dn = QUEUE_FIRST_SLOT_M + (dmd.downstream_queue_slots - 1) * spacing
        if max_dn > n.approach_length - veh.length:
            raise ConfigError(
                f"{source}: 'demand.downstream_queue_slots' does not fit the approach"
            )
    d_lo, d_hi = _values(cfg.start.d)
    if d_lo < 0 or d_hi > max_up + half:
        raise ConfigError(
            f"{source}: 'start.d' must lie in [0, {max_up + half:g}] m (the right-lane queue of "
            f"{dmd.queue_slots} slots), got {cfg.start.d!r}"
        )
    x_lo, x_hi = _values(cfg.start.x_a)
    if x_hi > max_up + half:
        raise ConfigError(
            f"{source}: 'start.x_a' must be at most {max_up + half:g} m (the left-lane queue), got {cfg.start.x_a!r}"
        )
    if x_lo < 0:
        if n.intersections == 1:
            raise ConfigError(
                f"{source}: 'start.x_a' = {cfg.start.x_a!r} is downstream of the only intersection; "
                "negative x_a needs network.intersections: 2"
            )
        if dmd.downstream_queue_slots == 0:
            raise ConfigError(
                f"{source}: negative 'start.x_a' needs demand.downstream_queue_slots >= 1"
            )
        lowest = cfg.downstream_slot_x(0) - half
        highest = cfg.downstream_slot_x(dmd.downstream_queue_slots - 1) + half
        if x_lo < lowest or (x_hi < 0 and x_hi > highest):
            raise ConfigError(
                f"{source}: negative 'start.x_a' must lie in [{lowest:g}, {highest:g}] m (the queue "
                f"before intersection 2, {dmd.downstream_queue_slots} slots), got {cfg.start.x_a!r}"
            )
        if x_hi >= 0 and x_lo < 0:
            raise ConfigError(
                f"{source}: a 'start.x_a' range may not span both sides of intersection 1; give "
                "one side (sample the other in a second scenario)"
            )
    ag = cfg.agents
    extra = (ag.num_cavs - 1) * ag.cav_spacing_slots
    slots = dmd.downstream_queue_slots if x_hi < 0 else dmd.queue_slots
    if extra >= slots:
        raise ConfigError(
            f"{source}: 'agents.num_cavs' = {ag.num_cavs} CAVs spaced {ag.cav_spacing_slots} slots "
            f"need more than the {slots} left-lane queue slots"
        )
    if n.intersections == 1 and cfg.signals.offset_2 != 0:
        raise ConfigError(f"{source}: 'signals.offset_2' needs network.intersections: 2")

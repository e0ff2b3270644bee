"""Typed, frozen scenario configuration loaded from YAML.

A scenario file has one mapping per section (``network``, ``signals``, ...). Every key is a field
of the section's dataclass below; unknown keys, duplicate keys, wrong types and values outside a
field's allowed range are rejected with one message naming the file, the key and what is allowed.

Overrides (from Python or the CLI) use dotted keys (``"sim.horizon"``) or, where a field name is
unique across sections, the bare name (``horizon``).
"""

from __future__ import annotations

import copy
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


Setting = tuple[float, float]  # (x_a, d) in m, or (lane, x) for placed CAVs


@dataclass(frozen=True)
class NetworkConfig:
    intersections: int = field(
        default=2, metadata=_rng(1, 2)
    )  # corridor signals: 1 (1x1) or 2 (1x2)
    lanes: int = field(default=2, metadata=_rng(2, 2))  # lanes per approach (the study needs 2)
    approach_length: float = field(default=175.0, metadata=_rng(50.0, 1000.0))  # m, lane length
    speed_limit: float = field(default=15.0, metadata=_rng(0.0, 40.0, lo_open=True))  # m/s


def _new(**meta: Any) -> dict:
    """Metadata of a field added after scenarios were shipped: ``to_dict`` leaves it out while
    it holds its default, so the config hash of every older scenario stays what it was (an
    evaluation's manifest records it, and resuming checks it)."""
    return {**meta, "omit_default": True}


@dataclass(frozen=True)
class SignalConfig:
    green: float = field(default=31.0, metadata=_rng(0.0, 300.0, lo_open=True))  # s
    yellow: float = field(default=6.0, metadata=_rng(0.0, 30.0, lo_open=True))  # s
    offset_2: float = field(
        default=0.0, metadata=_rng(0.0, 600.0)
    )  # s, corridor green of int. 2 after t0
    # Signal agents tls_0 .. tls_{n-1} (Discrete(2): keep, advance). Off: the fixed-time plan
    # above runs in SUMO and no agent sees or sets a signal (the paper).
    agents: bool = field(default=False, metadata=_new())
    # s between the signal agents' decisions (a multiple of sim.step_length); between them a
    # signal's action is not read.
    decision_interval: float = field(default=1.0, metadata=_new(**_rng(0.0, 600.0, lo_open=True)))
    # s: an advance before a green has lasted this long is refused (and counted); a green is
    # ended (advanced) by the env once it has lasted max_green.
    min_green: float = field(default=7.0, metadata=_new(**_rng(0.0, 300.0)))
    max_green: float = field(default=60.0, metadata=_new(**_rng(0.0, 600.0, lo_open=True)))
    # s of all-red after each yellow (0: none, as netgenerate's plan); whole seconds
    # (netgenerate's --tls.allred.time takes an integer). In the plan too, agents or not.
    all_red: float = field(default=0.0, metadata=_new(**_rng(0.0, 30.0)))
    # m: a signal sees the EMS vehicle (distance to its stop line, lane) within this distance
    # upstream of its stop line (V2I).
    v2i_range: float = field(default=300.0, metadata=_new(**_rng(0.0, 2000.0, lo_open=True)))
    # Signal reward per step: reward_ems_speed * v_ev (m/s, EMS within v2i_range of the
    # signal) - reward_queue * (halting vehicles on its approaches, or with reward_queue_term
    # "pressure" the absolute pressure of Varaiya's max-pressure) - reward_cross_delay * the
    # cross street's halting vehicles (its stopped delay rate, veh s per s).
    reward_ems_speed: float = field(default=1.0, metadata=_new(**_rng(0.0, 1000.0)))
    reward_queue: float = field(default=0.1, metadata=_new(**_rng(0.0, 1000.0)))
    reward_queue_term: Literal["queue", "pressure"] = field(default="queue", metadata=_new())
    reward_cross_delay: float = field(default=0.1, metadata=_new(**_rng(0.0, 1000.0)))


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
    # LC2013 lcSpeedGain of the EMS vehicle. With SUMO's default 1 it seldom takes the gap a
    # holding CAV opens (SUMO 1.28); 10 does more often (see docs/lab-notes/results.md and scenarios/*.yaml).
    ems_lc_speed_gain: float = field(default=10.0, metadata=_rng(0.0, 1000.0))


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
    # Reset by reloading a state saved right after SUMO's first start (~3 ms a reset in
    # marl-ems bench) instead of restarting SUMO with a new --seed (8-9 ms). SUMO's random
    # streams then run on across episodes, so an episode can be repeated only as part of its
    # run (infos sumo_seed = -1); the run as a whole stays deterministic. For training;
    # seeded resets and evaluation always restart.
    fast_reset: bool = False


@dataclass(frozen=True)
class AgentConfig:
    num_cavs: int = field(default=1, metadata=_rng(1, 64))
    cav_spacing_slots: int = field(
        default=3, metadata=_rng(1, 60)
    )  # extra CAVs: slots behind cav_0
    v2v_range: float = field(default=300.0, metadata=_rng(0.0, 2000.0, lo_open=True))  # m, r
    sensor_range: float = field(default=100.0, metadata=_rng(1.0, 1000.0))  # m, leader/follower
    max_accel: float = field(default=3.0, metadata=_rng(0.0, 10.0, lo_open=True))  # m/s^2, |action|
    # How CAVs appear. "spaced": cav_0 at x_a, the others cav_spacing_slots behind it (left lane;
    # those the queue cannot hold drive as humans, their slots empty all episode).
    # "placed": at the (lane, x) pairs of `placed`. "penetration": every vehicle of the standing
    # queues and of the inflow is a CAV with probability `penetration` (the env's seeded RNG);
    # num_cavs is then the number of agent slots (max_cavs): a CAV takes the next unused slot, a
    # slot is never reused within an episode, extra CAVs drive as humans (counted in infos).
    placement: Literal["spaced", "placed", "penetration"] = "spaced"
    placed: tuple[Setting, ...] = ()  # (lane, x) pairs: lane 0 right, 1 left; x in m
    penetration: float = field(default=0.0, metadata=_rng(0.0, 1.0))
    # Append a one-hot of the agent slot (num_cavs features) to every observation, so a shared
    # policy can tell placed CAVs apart (off: the paper's observation; measured in
    # train/policies/paper_1x2_2cav.notes.md).
    slot_indicator: bool = False
    # SPaT to CAVs (V2I; the paper's future work): the observation gains the state of the
    # CAV's next signal for the corridor and the time to its next switch (off: the paper's).
    spat: bool = field(default=False, metadata=_new())
    # The time since t0 in the observation (t_elapsed, after SPaT, before the slot one-hot):
    # not the paper's; what a hold-for-T-seconds policy needs to be Markov (marl-ems audit).
    elapsed: bool = field(default=False, metadata=_new())
    # The CAV's action. "accel": the paper's, a continuous acceleration. "hold_go": Discrete(2),
    # 1 brakes at agents.max_accel (hold), 0 gives the CAV to SUMO's IDM for the step (go):
    # exactly the hold:T family's actions, so a policy choosing when to stop holding can
    # represent every member of it (not the paper's; a labelled option).
    action: Literal["accel", "hold_go"] = field(default="accel", metadata=_new())


NO_EMS_RANGE = 1e6  # m: reward.ems_range that cuts nothing


@dataclass(frozen=True)
class RewardConfig:
    nu1: float = 0.1  # EMS speed weight, CAV ahead of the EMS vehicle in the other lane
    nu2: float = 0.9  # CAV speed weight, same case
    nu3: float = 0.0  # EMS speed weight, EMS vehicle ahead of the CAV
    nu4: float = 1.0  # CAV speed weight, same case
    # Reward of a CAV that has left the network. "zero" (the env's spec). For training, where
    # "zero" pays a CAV for staying in the network (each step with the EMS vehicle about earns
    # nu * v_ev), i.e. for waiting: "ems_only" keeps paying the EMS term nu1 * v_ev (the CAV's
    # own speed term stops), "free_flow" pays as if it drove on ahead at the speed limit.
    after_exit: Literal["zero", "ems_only", "free_flow"] = "zero"
    # m. The EMS speed terms (nu1, nu3) count only for a CAV within this distance of the EMS
    # vehicle; farther, and after the CAV has left, it earns as with no EMS vehicle (v_cav; 0,
    # or free_speed with "free_flow", once gone). The default, NO_EMS_RANGE, cuts nothing: the
    # paper's, every CAV shares v_ev. With several CAVs a short range credits the EMS
    # vehicle's speed to the CAVs that can affect it.
    ems_range: float = field(default=NO_EMS_RANGE, metadata=_rng(0.0, NO_EMS_RANGE, lo_open=True))
    # Which reward (marl_ems.rewards): "paper" (Eq. 7 with nu1..nu4, above), "fork" (the
    # authors' code reward: fork_ev v_ev / v_max - fork_cav v_cav / v_max while the CAV is
    # ahead of the EMS vehicle, the EMS vehicle in its start lane and both have stood still
    # once, else v_cav / v_max) or "travel_time" (-w_ev per s the EMS vehicle is in the
    # corridor, -w_cav per s for the CAV, -w_humans per human vehicle-second in the corridor).
    kind: Literal["paper", "fork", "travel_time"] = field(default="paper", metadata=_new())
    fork_ev: float = field(default=0.1, metadata=_new(**_rng(-10.0, 10.0)))  # fork: v_ev weight
    fork_cav: float = field(default=0.9, metadata=_new(**_rng(-10.0, 10.0)))  # fork: -v_cav weight
    w_ev: float = field(default=10.0, metadata=_new(**_rng(0.0, 1000.0)))  # per s of T_ev
    w_cav: float = field(default=1.0, metadata=_new(**_rng(0.0, 1000.0)))  # per s of T_cav
    w_humans: float = field(default=0.0, metadata=_new(**_rng(0.0, 1000.0)))  # per human veh s


# A start coordinate is a fixed value (m) or a [low, high] range sampled uniformly per episode.
StartValue = float | tuple[float, float]


@dataclass(frozen=True)
class StartConfig:
    x_a: StartValue = 40.0  # m upstream of stop line 1 (negative: downstream, 1x2 only)
    d: StartValue = 60.0  # m upstream of stop line 1, right lane


@dataclass(frozen=True)
class ShockwaveConfig:
    """The model-based controller's and the oracle's parameters (paper appendix)."""

    U: float = field(default=15.0, metadata=_rng(0.0, 60.0, lo_open=True))  # m/s, traffic speed
    V: float = field(default=35.0, metadata=_rng(0.0, 60.0, lo_open=True))  # m/s, EMS speed
    w: float = field(default=10.0, metadata=_rng(0.0, 60.0, lo_open=True))  # m/s, discharge wave
    speed_margin: float = field(default=0.9, metadata=_rng(0.0, 1.0, lo_open=True))  # v_cav factor


@dataclass(frozen=True)
class EvaluationConfig:
    grid: tuple[Setting, ...] = ()  # the default (x_a, d) settings of sweeps
    held_out: tuple[Setting, ...] = ()  # settings for periodic evaluation during training
    # Settings no selection sees (neither training's held-out evaluations nor a search's), off
    # the grid and the held-out ones: the test set of a shipped policy (--grid test).
    test: tuple[Setting, ...] = field(default=(), metadata=_new())
    episode_steps: int = field(default=240, metadata=_rng(1, 100000))  # every eval episode runs all
    base_seed: int = field(default=20240, metadata=_rng(0, 2**31 - 1))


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
    shockwave: ShockwaveConfig = field(default_factory=ShockwaveConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)

    def to_dict(self) -> dict[str, Any]:
        """Every field, less the newer ones (see ``_new``) while they hold their defaults."""
        return _plain(_asdict_omitting_defaults(self))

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

    def ems_slot_xs(self) -> list[float]:
        """x of the right-lane queue slots before intersection 1 (where d can be)."""
        return [self.upstream_slot_x(k) for k in range(self.demand.queue_slots)]

    def cav_slot_xs(self) -> list[float]:
        """x of the left-lane queue slots (where x_a can be), both queues in 1x2."""
        down = self.demand.downstream_queue_slots if self.network.intersections >= 2 else 0
        return [self.downstream_slot_x(k) for k in range(down)] + self.ems_slot_xs()


# netgenerate's 2-lane 4-way junction: the straight internal lane is 20.8 m long
# (grid spacing 195.8 m - 175 m lane). Asserted against the built net in network.py.
JUNCTION_CROSSING_M = 20.8

_SECTIONS: dict[str, type] = {
    k: v
    for k, v in typing.get_type_hints(ScenarioConfig).items()
    if k not in ("name", "description")
}


def _asdict_omitting_defaults(obj: Any) -> Any:
    if not dataclasses.is_dataclass(obj):
        return copy.deepcopy(obj)
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if f.metadata.get("omit_default") and value == f.default:
            continue
        out[f.name] = _asdict_omitting_defaults(value)
    return out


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
    from marl_ems.resources import scenarios_dir as shipped

    return shipped()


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
        data = _read_yaml(path)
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
    return dataclass_from_dict(cls, value, source, section)


def _read_yaml(path: Path) -> dict[str, Any]:
    """yaml.safe_load that refuses duplicate keys and names the file in every error."""
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.load(fh, Loader=_UniqueKeyLoader)  # noqa: S506 - SafeLoader subclass
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e}") from None
    if data is None:  # an empty file (or only comments): a typo'd path or a lost file's stub
        raise ConfigError(f"{path}: the file is empty (no sections); built-in defaults are not "
                          "run silently: give the sections, or name a scenario such as paper_1x2")  # fmt: skip
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections")
    return data


def dataclass_from_yaml(
    cls: type, path: str | os.PathLike, overrides: dict[str, Any] | None = None
):
    """Load a flat-or-sectioned frozen dataclass (e.g. the training config) from YAML with the
    same checks as scenarios: unknown and duplicate keys, types and ranges, file named."""
    path = Path(path)
    data = _read_yaml(path)
    # The file alone first, so an error in an override is not blamed on the file.
    dataclass_from_dict(cls, copy.deepcopy(data), str(path))
    if not overrides:
        return dataclass_from_dict(cls, data, str(path))
    return dataclass_from_dict(cls, merge_dotted(data, overrides), f"{path} with overrides")


def check_value(cls: type, key: str, value: Any, source: str) -> Any:
    """``value`` converted and range-checked as the (dotted) field ``key`` of dataclass
    ``cls`` takes it; errors name ``source`` (e.g. the command-line flag that set it)."""
    *sections, leaf = key.replace("__", ".").split(".")
    for sec in sections:
        hints = typing.get_type_hints(cls)
        if sec not in hints or not dataclasses.is_dataclass(hints[sec]):
            raise ConfigError(f"{source}: unknown key '{key}'")
        cls = hints[sec]
    fields_ = {f.name: f for f in dataclasses.fields(cls)}
    if leaf not in fields_:
        raise ConfigError(f"{source}: unknown key '{key}'")
    return _convert(
        value, typing.get_type_hints(cls)[leaf], source, key, dict(fields_[leaf].metadata)
    )


def merge_dotted(data: dict[str, Any], overrides: dict[str, Any] | None) -> dict[str, Any]:
    """Set ``"ppo.n_steps"``-style (or ``ppo__n_steps``) keys into nested mappings, in place."""
    for key, value in (overrides or {}).items():
        node = data
        parts = key.replace("__", ".").split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return data


def dataclass_from_dict(cls: type, data: dict[str, Any], source: str, section: str = ""):
    hints = typing.get_type_hints(cls)
    fields_ = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in data.items():
        key = f"{section}.{k}" if section else k
        if k not in fields_:
            where = f" in '{section}'" if section else ""
            raise ConfigError(f"{source}: unknown key '{key}'; allowed{where}: {sorted(fields_)}")
        tp = hints[k]
        if dataclasses.is_dataclass(tp):
            if not isinstance(v, dict):
                raise ConfigError(f"{source}: '{key}' must be a mapping")
            kwargs[k] = dataclass_from_dict(tp, v, source, key)
        else:
            kwargs[k] = _convert(v, tp, source, key, dict(fields_[k].metadata))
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
    if origin is tuple and len(get_args(tp)) == 2 and get_args(tp)[1] is Ellipsis:
        inner = get_args(tp)[0]
        if inner is int:  # a list of integers (layer sizes)
            if not isinstance(value, list | tuple) or not value:
                raise fail(f"must be a non-empty list of integers, got {value!r}")
            return tuple(_convert(v, int, source, f"{key}[{i}]", meta) for i, v in enumerate(value))
        # A list of (x_a, d) pairs.
        if not isinstance(value, list | tuple):
            raise fail(f"must be a list of [x_a, d] pairs, got {value!r}")
        pairs = []
        for i, item in enumerate(value):
            if not isinstance(item, list | tuple) or len(item) != 2:
                raise fail(f"item {i} must be an [x_a, d] pair, got {item!r}")
            pairs.append(tuple(_convert(v, float, source, f"{key}[{i}]", {}) for v in item))
        return tuple(pairs)
    if origin is dict:
        if not isinstance(value, dict):
            raise fail(f"must be a mapping, got {value!r}")
        return dict(value)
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
            hint = ""
            if isinstance(value, str) and _looks_like_number(value):
                hint = (
                    f" (a number in quotes is a string in YAML: write {value.strip()} without "
                    "quotes)"
                    if _yaml_number(value.strip())
                    else f" (YAML reads {value.strip()} as a string: write 1.0e+3 or 1000)"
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


def _yaml_number(text: str) -> bool:
    """Whether YAML reads ``text`` unquoted as a number ('175', '1.0e+3'; not '1e3'): a
    string that does was quoted."""
    try:
        v = yaml.safe_load(text)
    except yaml.YAMLError:
        return False
    return isinstance(v, int | float) and not isinstance(v, bool)


def _looks_like_number(text: str) -> bool:
    """'1e3', '-2.5E-1', '7' (what YAML 1.1 may leave a string); not 'fast', 'nan' or 'inf'."""
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def parse_override(text: str) -> tuple[str, Any]:
    """``"sim.horizon=100"`` -> ("sim.horizon", 100); the value is read as YAML (plain values
    only: an explicit tag such as ``!!python/name:...`` or ``!!binary`` is refused)."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' must look like key=value")
    k, v = text.split("=", 1)
    k = k.strip()
    if not k:
        raise ConfigError(f"override '{text}' has no key before '='")
    try:
        if any(isinstance(tok, yaml.TagToken) for tok in yaml.scan(v)):
            raise ConfigError(f"override '{k}': YAML tags (!...) are not allowed, got {v!r}")
        return k, yaml.load(v, Loader=_UniqueKeyLoader)  # noqa: S506 - SafeLoader subclass
    except ConfigError as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith("override") else f"override '{k}': {msg}") from None
    except yaml.YAMLError as e:
        detail = getattr(e, "problem", None) or " ".join(str(e).split())
        raise ConfigError(f"override '{k}': the value {v!r} is not valid YAML ({detail})") from None


# --- cross-field validation ---------------------------------------------------------------


def _values(v: StartValue) -> tuple[float, float]:
    return (v, v) if isinstance(v, float | int) else (float(v[0]), float(v[1]))


def _near(x: float, slots: list[float], half: float) -> bool:
    return any(abs(x - s) <= half + 1e-9 for s in slots)


def _check_start_value(cfg: ScenarioConfig, source: str, key: str, value: StartValue) -> None:
    """A fixed value must lie within half a slot of a queue slot; a range must hold a slot."""
    half = cfg.slot_spacing / 2
    slots = cfg.cav_slot_xs() if key.endswith("x_a") else cfg.ems_slot_xs()
    where = (
        "the left-lane queue slots" + (" (both queues)" if cfg.network.intersections == 2 else "")
        if key.endswith("x_a")
        else "the right-lane queue slots"
    )
    span = f"[{min(slots):g}, {max(slots):g}] m"
    lo, hi = _values(value)
    if lo == hi:
        if not _near(lo, slots, half):
            extra = ""
            if lo < 0 and cfg.network.intersections == 1:
                extra = "; negative x_a (downstream) needs network.intersections: 2"
            raise ConfigError(
                f"{source}: '{key}' = {value!r} is not at one of {where}, which span {span} "
                f"every {cfg.slot_spacing:g} m{extra}"
            )
    elif not any(lo - half <= s <= hi + half for s in slots):
        raise ConfigError(f"{source}: '{key}' range {list(value)} holds none of {where} ({span})")


def validate(cfg: ScenarioConfig, source: str = "<config>") -> None:
    """Checks that need more than one field. Raises ConfigError naming the key."""
    n, dmd, veh = cfg.network, cfg.demand, cfg.vehicles
    spacing = cfg.slot_spacing
    for key, slots in (
        ("queue_slots", dmd.queue_slots),
        ("downstream_queue_slots", dmd.downstream_queue_slots),
    ):
        if slots and QUEUE_FIRST_SLOT_M + (slots - 1) * spacing > n.approach_length - veh.length:
            most = int((n.approach_length - veh.length - QUEUE_FIRST_SLOT_M) // spacing) + 1
            raise ConfigError(
                f"{source}: 'demand.{key}' = {slots} does not fit a {n.approach_length:g} m "
                f"approach at {spacing:g} m spacing (at most {most})"
            )
    _check_start_value(cfg, source, "start.x_a", cfg.start.x_a)
    _check_start_value(cfg, source, "start.d", cfg.start.d)
    ev = cfg.evaluation
    for key in ("grid", "held_out", "test"):
        for i, (x_a, d) in enumerate(getattr(ev, key)):
            _check_start_value(cfg, source, f"evaluation.{key}[{i}] x_a", x_a)
            _check_start_value(cfg, source, f"evaluation.{key}[{i}] d", d)
    seen = {tuple(p) for p in (*ev.grid, *ev.held_out)}
    for i, p in enumerate(ev.test):
        if tuple(p) in seen:
            raise ConfigError(f"{source}: 'evaluation.test[{i}]' {list(p)} is also in the grid "
                              "or the held-out settings: a test setting is one no selection sees")  # fmt: skip
    ag = cfg.agents
    if ag.placement == "placed":
        if not ag.placed or len(ag.placed) > ag.num_cavs:
            raise ConfigError(
                f"{source}: 'agents.placed' must list 1..num_cavs ({ag.num_cavs}) (lane, x) pairs, "
                f"got {len(ag.placed)}"
            )
        for i, (lane, x) in enumerate(ag.placed):
            if lane not in (0.0, 1.0):
                raise ConfigError(
                    f"{source}: 'agents.placed[{i}]' lane must be 0 or 1, got {lane:g}"
                )
            _check_start_value(cfg, source, f"agents.placed[{i}] x_a", x)
    if ag.placement == "spaced" and (ag.num_cavs - 1) * ag.cav_spacing_slots >= dmd.queue_slots:
        raise ConfigError(
            f"{source}: 'agents.num_cavs' = {ag.num_cavs} CAVs spaced {ag.cav_spacing_slots} slots "
            f"need more than the {dmd.queue_slots} left-lane queue slots"
        )
    if n.intersections == 1 and cfg.signals.offset_2 != 0:
        raise ConfigError(f"{source}: 'signals.offset_2' needs network.intersections: 2")
    _validate_signals(cfg, source)


def _whole_steps(value: float, dt: float) -> bool:
    return abs(value / dt - round(value / dt)) < 1e-9


def _validate_signals(cfg: ScenarioConfig, source: str) -> None:
    sig, dt = cfg.signals, cfg.sim.step_length
    if not float(sig.all_red).is_integer():
        raise ConfigError(
            f"{source}: 'signals.all_red' = {sig.all_red:g} must be whole seconds "
            "(netgenerate's --tls.allred.time takes an integer)"
        )
    if not sig.agents:
        return
    # the env counts phases in steps: each duration must be a whole number of them
    for key in ("decision_interval", "min_green", "max_green", "green", "yellow", "offset_2"):
        value = getattr(sig, key)
        if not _whole_steps(value, dt):
            raise ConfigError(
                f"{source}: 'signals.{key}' = {value:g} s is not a whole number of "
                f"sim.step_length ({dt:g} s) steps"
            )
    if not sig.min_green <= sig.green <= sig.max_green:
        raise ConfigError(
            f"{source}: signal agents need signals.min_green <= signals.green <= "
            f"signals.max_green (the plan must be a legal policy), got {sig.min_green:g}, "
            f"{sig.green:g}, {sig.max_green:g}"
        )

"""Markdown for the docs site's generated reference pages (``docs/hooks.py`` calls these).

Pure functions of the code itself, importable without SUMO or Ray: the CLI page walks the
argparse parser of ``marl_ems.cli``; the scenario and training key pages walk the config
dataclasses (type, default, bounds from the field metadata, the comment beside or above the
field as its meaning, a unit from the tables below); the CSV page renders ``CSV_COLUMNS``, the
registry of every column ``marl-ems evaluate`` writes (tests check it against a real sweep).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import io
import re
import textwrap
import tokenize
import types
import typing
from collections.abc import Iterator
from typing import Any, Literal, Union, get_args, get_origin

# --- units -----------------------------------------------------------------------------------
# Every scenario and training key has an entry (a test checks both ways); "" marks a key as
# explicitly unitless (a count, a flag, a weight, a name).
SCENARIO_UNITS: dict[str, str] = {
    "name": "",
    "description": "",
    "network.intersections": "",
    "network.lanes": "",
    "network.approach_length": "m",
    "network.speed_limit": "m/s",
    "signals.green": "s",
    "signals.yellow": "s",
    "signals.offset_2": "s",
    "signals.agents": "",
    "signals.decision_interval": "s",
    "signals.min_green": "s",
    "signals.max_green": "s",
    "signals.all_red": "s",
    "signals.v2i_range": "m",
    "signals.reward_ems_speed": "reward per m/s",
    "signals.reward_queue": "reward per veh",
    "signals.reward_queue_term": "",
    "signals.reward_cross_delay": "reward per veh",
    "vehicles.car_follow_model": "",
    "vehicles.accel": "m/s²",
    "vehicles.decel": "m/s²",
    "vehicles.tau": "s",
    "vehicles.length": "m",
    "vehicles.min_gap": "m",
    "vehicles.speed_dev": "",
    "vehicles.ems_speed": "m/s",
    "vehicles.ems_mode": "",
    "vehicles.ems_lc_speed_gain": "",
    "demand.corridor_inflow": "veh/h",
    "demand.cross_inflow": "veh/h",
    "demand.queue_slots": "veh per lane",
    "demand.downstream_queue_slots": "veh per lane",
    "sim.step_length": "s",
    "sim.horizon": "steps",
    "sim.end_on_clear": "",
    "sim.fast_reset": "",
    "agents.num_cavs": "",
    "agents.cav_spacing_slots": "slots",
    "agents.v2v_range": "m",
    "agents.sensor_range": "m",
    "agents.max_accel": "m/s²",
    "agents.placement": "",
    "agents.placed": "[lane, m]",
    "agents.penetration": "",
    "agents.slot_indicator": "",
    "agents.spat": "",
    "agents.elapsed": "",
    "agents.action": "",
    "reward.nu1": "",
    "reward.nu2": "",
    "reward.nu3": "",
    "reward.nu4": "",
    "reward.after_exit": "",
    "reward.ems_range": "m",
    "reward.kind": "",
    "reward.fork_ev": "",
    "reward.fork_cav": "",
    "reward.w_ev": "per s",
    "reward.w_cav": "per s",
    "reward.w_humans": "per veh s",
    "start.x_a": "m",
    "start.d": "m",
    "shockwave.U": "m/s",
    "shockwave.V": "m/s",
    "shockwave.w": "m/s",
    "shockwave.speed_margin": "",
    "evaluation.grid": "[m, m]",
    "evaluation.held_out": "[m, m]",
    "evaluation.test": "[m, m]",
    "evaluation.episode_steps": "steps",
    "evaluation.base_seed": "",
}

TRAINING_UNITS: dict[str, str] = {
    "scenario": "",
    "scenario_overrides": "",
    "total_steps": "steps",
    "workers": "",
    "seed": "",
    "torch_threads": "",
    "checkpoint_every": "steps",
    "checkpoint_every_s": "s",
    "rollout_timeout_s": "s",
    "keep_checkpoints": "",
    "eval_every": "steps",
    "eval_seeds": "",
    "eval_grid": "",
    "eval_workers": "",
    "ppo.n_steps": "steps",
    "ppo.batch_size": "samples",
    "ppo.n_epochs": "",
    "ppo.learning_rate": "",
    "ppo.gamma": "",
    "ppo.gae_lambda": "",
    "ppo.clip_range": "",
    "ppo.ent_coef": "",
    "ppo.target_kl": "",
    "ppo.vf_coef": "",
    "ppo.max_grad_norm": "",
    "ppo.log_std_init": "",
    "ppo.init_action_mean": "",
    "ppo.init_hold_logit": "",
    "ppo.net_arch": "",
    "ppo.normalize_reward": "",
    "ppo.mask_inactive": "",
    "ppo.overlap_update": "",
    "ppo.update": "",
    "init_policy": "",
    "selection_ems_tolerance": "",
    "selection_strict": "",
    "selection": "",
    "rllib.num_env_runners": "",
    "rllib.envs_per_env_runner": "",
    "rllib.env_backend": "",
    "rllib.policy_mapping": "",
    "rllib.vf_clip_param": "",
    "rllib.use_kl_loss": "",
    "rllib.kl_coeff": "",
    "rllib.kl_target": "",
    "frozen": "",
}

# Notes on keys, added after the comment beside the field in the code (or alone, where the
# field has none): every key must end up with a meaning (tested).
MEANING_NOTES: dict[str, str] = {
    "name": "the scenario's name (results go to OUT/NAME/); default: the file's stem",
    "description": "one line saying what the scenario is",
    "network.speed_limit": "speed limit of the non-EMS vehicles",
    "signals.green": "fixed-time plan: green of each direction",
    "signals.yellow": "fixed-time plan: yellow after each green",
    "signals.max_green": "a green that has lasted this long is ended by the env (see min_green)",
    "signals.reward_queue": "weight of the queue (or pressure) term (see reward_ems_speed)",
    "signals.reward_queue_term": "queue: halting vehicles; pressure: Varaiya's pressure",
    "signals.reward_cross_delay": "weight of the cross-street delay term (see reward_ems_speed)",
    "vehicles.car_follow_model": "SUMO car-following model of every vehicle (the paper: IDM)",
    "vehicles.length": "vehicle length (jam spacing = length + min_gap)",
    "vehicles.min_gap": "SUMO minGap: standstill gap to the leader",
    "vehicles.ems_speed": "the EMS vehicle's desired speed",
    "sim.step_length": "SUMO step length (one env step)",
    "sim.horizon": "truncation after this many env steps",
    "agents.num_cavs": "CAV agent slots cav_0 .. cav_{n-1} (with placement penetration: max_cavs)",
    "agents.v2v_range": "the CAV observes the EMS vehicle only within this distance",
    "agents.sensor_range": "range of the CAV's leader and follower sensing",
    "agents.max_accel": "action 1.0 is this acceleration",
    "agents.penetration": "with placement penetration: the probability that a vehicle is a CAV",
    "reward.nu1": "paper Eq. 7",
    "reward.nu2": "paper Eq. 7",
    "reward.nu3": "paper Eq. 7",
    "reward.nu4": "paper Eq. 7",
    "start.x_a": "the CAV's start; fixed, or [low, high] sampled per episode",
    "start.d": "the EMS vehicle's start; fixed, or [low, high] sampled per episode",
    "evaluation.base_seed": "SUMO seeds of sweeps derive from this, the setting and the seed index",
    "scenario": "the scenario (name or YAML path) trained on",
    "workers": "rollout workers",
    "ppo.batch_size": "PPO minibatch size",
    "ppo.n_epochs": "PPO epochs over each rollout",
    "ppo.learning_rate": "Adam learning rate",
    "ppo.gamma": "discount factor",
    "ppo.gae_lambda": "GAE lambda",
    "ppo.clip_range": "PPO clipping range of the probability ratio",
    "ppo.ent_coef": "entropy bonus coefficient",
    "ppo.vf_coef": "value-loss coefficient",
    "ppo.max_grad_norm": "gradient-norm clipping",
    "ppo.log_std_init": "initial log standard deviation of the Gaussian policy",
    "ppo.net_arch": "hidden layer sizes of the policy and value MLPs",
    "seed": "one seed for torch, numpy and the worker envs",
    "torch_threads": "torch threads of the update",
    "checkpoint_every": "a checkpoint every this many steps",
    "keep_checkpoints": "how many checkpoints are kept",
    "eval_every": "held-out evaluation every this many steps",
    "eval_seeds": "seeds of each held-out evaluation",
    "eval_workers": "processes of each held-out evaluation",
    "rllib.env_backend": "the env runners' SUMO binding (traci allows several envs a process)",
    "rllib.kl_coeff": "the KL penalty's initial coefficient (with use_kl_loss)",
    "rllib.kl_target": "the KL the adaptive coefficient aims at (with use_kl_loss)",
}


# --- small formatting helpers ----------------------------------------------------------------


def cell(text: str) -> str:
    """Text made safe for one cell of a Markdown table: outside code spans, pipes (the table
    would split on them), angle brackets, stars and backslashes are escaped; Python-Markdown's
    tables leave code spans whole."""
    text = " ".join(str(text).split())
    parts = re.split(r"(`[^`]*`)", text)
    for i in range(0, len(parts), 2):  # the parts outside code spans
        parts[i] = (
            parts[i]
            .replace("\\", "\\\\")
            .replace("|", "\\|")
            .replace("<", "&lt;")
            .replace("*", "\\*")
        )
    return "".join(parts)


def code(text: str) -> str:
    """An inline code span (for a table cell: Python-Markdown's tables leave it whole)."""
    text = " ".join(str(text).split())
    if not text:
        return ""
    if "`" in text:
        return f"`` {text} ``"
    return f"`{text}`"


def number(v: float | int) -> str:
    """A bound as written by hand: integers without a point, others as Python prints them."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v)
    if float(v).is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v))


def yaml_value(v: Any) -> str:
    """A default as one would write it in the YAML file (flow style)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "null"
    if isinstance(v, str):
        return v if v else '""'
    if isinstance(v, int | float):
        return number(v) if isinstance(v, int) else repr(float(v))
    if isinstance(v, list | tuple):
        return "[" + ", ".join(yaml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {yaml_value(x)}" for k, x in v.items()) + "}"
    return str(v)


def bounds(meta: typing.Mapping[str, Any]) -> str:
    """``[lo, hi]`` or ``(lo, hi]`` from a field's ``_rng`` metadata; "" without one."""
    if "range" not in meta:
        return ""
    lo, hi, lo_open = meta["range"]
    left = "(" if lo_open or lo is None else "["
    lo_s = "-inf" if lo is None else number(lo)
    hi_s, right = ("inf", ")") if hi is None else (number(hi), "]")
    return f"{left}{lo_s}, {hi_s}{right}"


def type_name(tp: Any) -> str:
    """What a config field takes, in YAML's words."""
    if tp is float:
        return "number"
    if tp is int:
        return "integer"
    if tp is bool:
        return "boolean"
    if tp is str:
        return "string"
    origin, args = get_origin(tp), get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(str(a) for a in args)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        inner = args[0]
        if inner is int:
            return "list of integers"
        if get_origin(inner) is tuple and len(get_args(inner)) == 2:
            return "list of pairs"
        return f"list of {type_name(inner)}"
    if origin is tuple and len(args) == 2:
        return "pair of " + type_name(args[0])
    if origin is dict:
        k, v = args
        if v is Any:
            return "mapping"
        return f"mapping of {type_name(k)} to {type_name(v)}"
    if origin in (Union, types.UnionType):
        names = [type_name(a) for a in args]
        if names == ["number", "pair of number"]:
            return "number or [low, high]"
        return " or ".join(names)
    raise TypeError(f"no YAML name for the type {tp!r}")


# --- comments next to dataclass fields -------------------------------------------------------


def field_comments(cls: type) -> dict[str, str]:
    """The comments that describe each field of a dataclass: the block of comment lines right
    above it, then the comment at the end of its line(s), joined. Read from the source."""
    lines, _ = inspect.getsourcelines(cls)
    src = textwrap.dedent("".join(lines))
    comments: dict[int, str] = {}
    code_lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            code_lines.update(range(tok.start[0], tok.end[0] + 1))
    (node,) = ast.parse(src).body
    out: dict[str, str] = {}
    for stmt in node.body:  # type: ignore[attr-defined]
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            continue
        above: list[str] = []
        line = stmt.lineno - 1
        while line in comments and line not in code_lines:
            above.insert(0, comments[line])
            line -= 1
        beside = [comments[n] for n in range(stmt.lineno, stmt.end_lineno + 1) if n in comments]
        text = " ".join(c for c in (*above, *beside) if c and not c.startswith("fmt:"))
        out[stmt.target.id] = text
    return out


def _strip_unit(text: str, unit: str) -> str:
    """A comment that starts with the unit ("m/s, traffic speed") without it."""
    for spelling in {unit, unit.replace("²", "^2")} if unit else ():
        if text.startswith(spelling):
            rest = text[len(spelling) :]
            if not rest or rest[0] in ",;:.":
                return rest.lstrip(",;:. ")
    return text


@dataclasses.dataclass(frozen=True)
class Key:
    """One documented config key."""

    key: str  # dotted
    type: str
    default: str
    bounds: str
    unit: str
    meaning: str


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def config_keys(
    cls: type,
    units: dict[str, str],
    extra: dict[str, str] | None = None,
    prefix: str = "",
) -> Iterator[Key]:
    """Every leaf key of a (nested) config dataclass, depth first in field order, its meaning the
    field's comment followed by ``extra``'s note. A key missing from ``units`` raises KeyError:
    each must say its unit, or "" for none."""
    hints = typing.get_type_hints(cls)
    notes = field_comments(cls)
    extra = extra or {}
    for f in dataclasses.fields(cls):
        dotted = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from config_keys(tp, units, extra, f"{dotted}.")
            continue
        unit = units[dotted]
        parts = (_strip_unit(notes.get(f.name, ""), unit), extra.get(dotted, ""))
        meaning = "; ".join(p for p in parts if p)
        default = _default(f)
        yield Key(
            key=dotted,
            type=type_name(tp),
            default="(required)" if default is dataclasses.MISSING else yaml_value(default),
            bounds=bounds(f.metadata),
            unit=unit,
            meaning=meaning,
        )


# What a section is, for the sections whose dataclass has no docstring.
SECTION_NOTES: dict[str, str] = {
    "network": "The corridor's grid, generated by SUMO's netgenerate and cached by hash.",
    "signals": "The corridor signals: the fixed-time plan, and the signal agents "
    "(`agents: true`) with their safety rules and reward.",
    "vehicles": "Vehicle types: every vehicle's car following, and the EMS vehicle's.",
    "demand": "Traffic: the inflows and the standing queues at t0.",
    "sim": "The simulation: step length, horizon, how an episode ends and resets.",
    "agents": "The CAV agents: how many, where they appear, what they sense.",
    "reward": "The CAV reward, the paper's Eq. 7 (see the MDP page).",
    "start": "The start state at t0: x_a (CAV) and d (EMS vehicle), m upstream of stop line 1.",
    "evaluation": "Sweeps and the held-out evaluation of training: settings, window, seeds.",
    "ppo": "PPO settings (both backends; the RLlib one translates them key by key).",
}


def section_docs(cls: type, notes: dict[str, str] | None = None) -> dict[str, tuple[type, str]]:
    """Nested dataclass fields of ``cls``: name -> (class, its docstring's first paragraph, or
    ``notes[name]`` where it has none)."""
    out = {}
    for name, tp in typing.get_type_hints(cls).items():
        if dataclasses.is_dataclass(tp):
            doc = inspect.getdoc(tp) or ""
            if doc.startswith(f"{tp.__name__}("):  # the dataclass's generated signature
                doc = ""
            doc = " ".join(doc.split("\n\n")[0].split()) or (notes or {}).get(name, "")
            out[name] = (tp, doc)
    return out


KEY_TABLE_HEAD = "| key | type | default | bounds | unit | meaning |\n|---|---|---|---|---|---|"


def key_row(k: Key) -> str:
    return (
        f"| {code(k.key)} | {cell(k.type)} | {code(k.default)} | {cell(k.bounds)} | "
        f"{cell(k.unit)} | {cell(k.meaning)} |"
    )


def keys_markdown(
    cls: type,
    units: dict[str, str],
    extra: dict[str, str] | None = None,
    heading: str = "##",
    top_title: str = "Top level",
) -> str:
    """Tables of every key of ``cls``: the top-level keys first, then one section per nested
    dataclass (its docstring as the section's intro)."""
    keys = list(config_keys(cls, units, extra))
    sections = section_docs(cls, SECTION_NOTES)
    out: list[str] = []
    top = [k for k in keys if "." not in k.key]
    if top:
        out += [f"{heading} {top_title}", "", KEY_TABLE_HEAD, *map(key_row, top), ""]
    for name, (_, doc) in sections.items():
        rows = [k for k in keys if k.key.startswith(f"{name}.")]
        out += [f"{heading} `{name}`", ""]
        if doc:
            out += [doc, ""]
        out += [KEY_TABLE_HEAD, *map(key_row, rows), ""]
    return "\n".join(out)


def scenario_keys_markdown() -> str:
    from marl_ems.config import ScenarioConfig

    return keys_markdown(ScenarioConfig, SCENARIO_UNITS, MEANING_NOTES)


def training_keys_markdown() -> str:
    from marl_ems.trainers.config import TrainConfig

    return keys_markdown(TrainConfig, TRAINING_UNITS, MEANING_NOTES)


# --- the CLI ---------------------------------------------------------------------------------


def _subparsers(parser: argparse.ArgumentParser) -> argparse._SubParsersAction | None:
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a
    return None


def verbs(parser: argparse.ArgumentParser) -> dict[str, tuple[argparse.ArgumentParser, str]]:
    """name -> (sub-parser, its help line), in the order they were added."""
    sub = _subparsers(parser)
    if sub is None:
        return {}
    helps = {a.dest: a.help or "" for a in sub._choices_actions}
    return {name: (p, helps.get(name, "")) for name, p in sub.choices.items()}


def options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    """The documented arguments of a parser (not -h, not the sub-command slot)."""
    return [
        a
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)
        and a.help != argparse.SUPPRESS
    ]


def _takes(parser: argparse.ArgumentParser, a: argparse.Action) -> str:
    """What an option takes, as argparse's usage line writes it ('' for a flag)."""
    if a.nargs == 0:
        return ""
    fmt = parser._get_formatter()
    return fmt._format_args(a, fmt._get_default_metavar_for_optional(a))


def _default_text(a: argparse.Action) -> str:
    if a.required:
        return "(required)"
    if a.nargs == 0:  # flags: store_true and friends
        return ""
    if a.default is None or a.default == argparse.SUPPRESS:
        return ""
    return str(a.default)


def option_row(parser: argparse.ArgumentParser, a: argparse.Action) -> str:
    """One table row: option (with what it takes), default, choices, help."""
    name = ", ".join(a.option_strings) or a.dest
    takes = _takes(parser, a)
    extras = []
    if isinstance(a, argparse._AppendAction):
        extras.append("repeatable")
    if a.nargs == "?" and a.const is not None:
        extras.append(f"without a value: {a.const}")
    help_text = (a.help or "") + (f" ({'; '.join(extras)})" if extras else "")
    choices = ", ".join(map(str, a.choices)) if a.choices is not None else ""
    return (
        f"| {code(f'{name} {takes}'.strip())} | {code(_default_text(a))} | {cell(choices)} | "
        f"{cell(help_text)} |"
    )


OPTION_TABLE_HEAD = "| option | default | choices | help |\n|---|---|---|---|"


def _usage(parser: argparse.ArgumentParser, width: int = 88) -> str:
    """The usage line(s), wrapped at a fixed width (argparse's own follows the terminal's)."""
    fmt = parser.formatter_class(parser.prog, width=width)
    fmt.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups, prefix="")
    return fmt.format_help().strip()


def cli_markdown(parser: argparse.ArgumentParser, heading: str = "##") -> str:
    """The reference of a parser and its sub-commands: each verb's usage and options."""
    prog = parser.prog
    out: list[str] = []
    if parser.description:
        out += [" ".join(parser.description.split()), ""]
    table = [
        f"| {code(f'{prog} {name}')} | {cell(help_)} |"
        for name, (_, help_) in verbs(parser).items()
    ]
    if table:
        out += ["| command | what it does |", "|---|---|", *table, ""]
    top = options(parser)
    if top:
        out += [f"{heading} Options of every command", "", f"Given before the command: "
                f"`{prog} OPTION COMMAND ...`.", "", OPTION_TABLE_HEAD, *(option_row(parser, a) for a in top), ""]  # fmt: skip
    for name, (sub, help_) in verbs(parser).items():
        out += [f"{heading} {prog} {name}", ""]
        if help_:
            out += [cell(help_[0].upper() + help_[1:]) + ".", ""]
        out += ["```", _usage(sub), "```", ""]
        opts = options(sub)
        if opts:
            out += [OPTION_TABLE_HEAD, *(option_row(sub, a) for a in opts), ""]
    return "\n".join(out)


def marl_ems_cli_markdown() -> str:
    from marl_ems.cli import build_parser

    return cli_markdown(build_parser())


# --- the result CSV of marl-ems evaluate -----------------------------------------------------

# column -> (unit, meaning). "{k}" stands for an intersection's number (1 .. intersections).
# Grouped as episodes.csv orders them: the key, then what the episode was, then the metrics
# (marl_ems.metrics.episode_metrics, the oracle's analytic rows a subset), the signal columns
# of scenarios with signal agents, and the penetration sweep's.
CSV_GROUPS: dict[str, dict[str, tuple[str, str]]] = {
    "Key (one row per scenario x controller x setting x seed)": {
        "scenario": ("", "the scenario's name"),
        "controller": (
            "",
            "the CAVs' controller: idle, shockwave, platoon_split, oracle or rl:PATH",
        ),
        "signal_controller": (
            "",
            "scenarios with signal agents only: the tls_* agents' "
            "controller (fixed, preempt, max_pressure or rl:PATH)",
        ),
        "setting": ("", "index of the (x_a, d) setting in the sweep's grid, from 0"),
        "x_a_req": ("m", "x_a as requested by the grid (CAV, left lane, upstream of stop line 1)"),
        "d_req": ("m", "d as requested by the grid (EMS vehicle, right lane)"),
        "seed": ("", "seed index 0 .. seeds-1 (the SUMO seed derives from it)"),
    },
    "What ran": {
        "x_a": ("m", "x_a as placed (equal to the request; a placed CAV's lane queue shifts)"),
        "d": ("m", "d as placed"),
        "sumo_seed": (
            "",
            "SUMO's --seed, from evaluation.base_seed, setting and seed index "
            "(-1: the analytic oracle)",
        ),  # fmt: skip
        "steps": ("steps", "env steps run (evaluation.episode_steps; 0: the oracle)"),
    },
    "Metrics": {
        "T_ev": (
            "s",
            "EMS travel time: t0 to entering the road after the last corridor "
            "intersection; nan if it did not within the window",
        ),
        "T_cav": ("s", "the same for cav_0"),
        "ems_passed": ("", "True if the EMS vehicle passed the last intersection in the window"),
        "cav_passed": ("", "True if cav_0 did"),
        "T_ev_c": (
            "s",
            "T_ev censored: the window's end where the EMS vehicle did not pass "
            "(a lower bound, so averages cannot gain from a stuck vehicle)",
        ),
        "T_cav_c": ("s", "T_cav censored the same way"),
        "T_ev_{k}": ("s", "t0 to the EMS vehicle entering the road after intersection k"),
        "T_cav_{k}": ("s", "the same for cav_0 (nan if it started past intersection k)"),
        "q_{k}": (
            "veh/h per lane",
            "throughput q = N / sum(h_i) at intersection k (paper "
            "Eq. 3): vehicles crossing its stop line after the EMS vehicle in the same "
            "green, from the stop-line loops",
        ),
        "N_{k}": ("veh", "N of q_k: vehicles that crossed after the EMS vehicle in that green"),
        "q": ("veh/h per lane", "q_k at the corridor's last intersection (the headline)"),
        "human_tt": (
            "s",
            "mean travel time of the human vehicles that entered and left within the window",
        ),
        "human_delay": ("s", "their mean delay: travel time minus route length / speed limit"),
        "humans_done": ("veh", "human vehicles that entered and left within the window"),
        "humans_open": ("veh", "human vehicles still in the network at the window's end"),
        "ems_stops": ("", "times the EMS vehicle came to a stop (below 0.1 m/s) after moving"),
        "ems_lane_changes": ("", "lane changes of the EMS vehicle"),
        "collisions": ("", "collisions reported by SUMO, each pair of vehicles once"),
        "hard_brakes": (
            "steps",
            "steps in which the EMS vehicle or a CAV braked harder than "
            "the vTypes' decel (SUMO's emergency braking)",
        ),
        "teleports": ("", "SUMO teleports (teleporting is off: 0)"),
    },
    "Signal agents (scenarios with signals.agents, all signals added up)": {
        "cross_delay": (
            "veh s",
            "the cross street's stopped delay: time its vehicles spend "
            "below 5 km/h (step length x cross_queue)",
        ),
        "cross_queue": (
            "veh steps",
            "halting vehicles on the cross street's approaches, summed over steps",
        ),
        "queue": ("veh steps", "halting vehicles on every approach, summed over steps"),
        "preemptions": ("", "early_greens + green_extensions"),
        "early_greens": (
            "",
            "advances out of the other street's green before its plan end "
            "with the EMS vehicle in range",
        ),
        "green_extensions": (
            "",
            "corridor greens kept past the plan's with the EMS vehicle in range",
        ),
        "advances": ("", "phase advances applied"),
        "refused_advances": ("", "advances refused during a minimum green"),
        "forced_advances": ("", "greens the env ended at signals.max_green"),
    },
    "Penetration sweeps (marl-ems evaluate --penetration)": {
        "penetration": ("", "the CAV penetration rate p of the row's sweep"),
        "cav_overflow": (
            "veh",
            "vehicles drawn as CAVs that found no free agent slot and drove as humans",
        ),
    },
}

CSV_COLUMNS: dict[str, tuple[str, str]] = {
    col: spec for group in CSV_GROUPS.values() for col, spec in group.items()
}


def csv_column_spec(column: str) -> tuple[str, str] | None:
    """(unit, meaning) of an episodes.csv column, or None if the registry lacks it."""
    if column in CSV_COLUMNS:
        return CSV_COLUMNS[column]
    for pattern, spec in CSV_COLUMNS.items():
        if "{k}" in pattern:
            rx = re.escape(pattern).replace(re.escape("{k}"), r"[1-9][0-9]*")
            if re.fullmatch(rx, column):
                return spec
    return None


def csv_columns_markdown(heading: str = "##") -> str:
    out: list[str] = []
    for title, cols in CSV_GROUPS.items():
        out += [f"{heading} {title}", "", "| column | unit | meaning |", "|---|---|---|"]
        out += [f"| {code(c)} | {cell(u)} | {cell(m)} |" for c, (u, m) in cols.items()]
        out.append("")
    return "\n".join(out)


# --- the hook's entry point ------------------------------------------------------------------

GENERATORS = {
    "cli": marl_ems_cli_markdown,
    "scenario-keys": scenario_keys_markdown,
    "training-keys": training_keys_markdown,
    "csv-columns": csv_columns_markdown,
}

PLACEHOLDER = re.compile(r"<!--\s*marl-ems-reference:\s*([a-z-]+)\s*-->")


def fill_placeholders(markdown: str) -> str:
    """``markdown`` with every ``<!-- marl-ems-reference: NAME -->`` replaced by that page's
    generated text; an unknown NAME raises ValueError."""

    def sub(m: re.Match[str]) -> str:
        name = m.group(1)
        if name not in GENERATORS:
            raise ValueError(f"unknown reference placeholder '{name}'; known: {sorted(GENERATORS)}")
        return GENERATORS[name]()

    return PLACEHOLDER.sub(sub, markdown)

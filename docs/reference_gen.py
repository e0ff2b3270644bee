"""Markdown for the docs site's generated reference pages (``docs/hooks.py`` calls these).

Pure functions that read the code, importable without SUMO or Ray: the CLI page walks the
argparse parser of ``marl_ems.cli``; the scenario and training key pages walk the config
dataclasses (``marl_ems.config``, ``marl_ems.trainers.config``): type, default, and the field
metadata's bounds and unit, the comment beside or above the field followed by the metadata's
note as its meaning, a section's docstring as its intro; the CSV page renders
``marl_ems.results.COLUMNS``, the registry of every column ``marl-ems evaluate`` writes (tests
check it against real sweeps). Nothing is described here: only read and formatted.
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
import typing
from collections.abc import Iterator
from typing import Any

from marl_ems.config import type_name
from marl_ems.results import COLUMN_GROUPS, COLUMNS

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


def config_keys(cls: type, prefix: str = "") -> Iterator[Key]:
    """Every leaf key of a (nested) config dataclass, depth first in field order, its meaning the
    field's comment followed by its metadata's note. A field whose metadata has no unit raises
    KeyError: each must say its unit, or "" for none (``marl_ems.config._meta``)."""
    hints = typing.get_type_hints(cls)
    notes = field_comments(cls)
    for f in dataclasses.fields(cls):
        dotted = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from config_keys(tp, f"{dotted}.")
            continue
        if "unit" not in f.metadata:
            raise KeyError(f"{dotted} has no unit in its field metadata")
        unit = f.metadata["unit"]
        parts = (_strip_unit(notes.get(f.name, ""), unit), f.metadata.get("meaning", ""))
        meaning = "; ".join(p for p in parts if p)
        default = _default(f)
        yield Key(
            key=dotted,
            # a name a user may also give as py:MODULE:NAME (marl_ems.plugins)
            type=type_name(tp) + (" or py:MODULE:NAME" if f.metadata.get("plugin") else ""),
            default="(required)" if default is dataclasses.MISSING else yaml_value(default),
            bounds=bounds(f.metadata),
            unit=unit,
            meaning=meaning,
        )


def section_docs(cls: type) -> dict[str, tuple[type, str]]:
    """Nested dataclass fields of ``cls``: name -> (class, its docstring's first paragraph, ""
    where it has none)."""
    out = {}
    for name, tp in typing.get_type_hints(cls).items():
        if dataclasses.is_dataclass(tp):
            doc = inspect.getdoc(tp) or ""
            if doc.startswith(f"{tp.__name__}("):  # the dataclass's generated signature
                doc = ""
            out[name] = (tp, " ".join(doc.split("\n\n")[0].split()))
    return out


KEY_TABLE_HEAD = "| key | type | default | bounds | unit | meaning |\n|---|---|---|---|---|---|"


def key_row(k: Key) -> str:
    return (
        f"| {code(k.key)} | {cell(k.type)} | {code(k.default)} | {cell(k.bounds)} | "
        f"{cell(k.unit)} | {cell(k.meaning)} |"
    )


def keys_markdown(cls: type, heading: str = "##", top_title: str = "Top level") -> str:
    """Tables of every key of ``cls``: the top-level keys first, then one section per nested
    dataclass (its docstring as the section's intro)."""
    keys = list(config_keys(cls))
    out: list[str] = []
    top = [k for k in keys if "." not in k.key]
    if top:
        out += [f"{heading} {top_title}", "", KEY_TABLE_HEAD, *map(key_row, top), ""]
    for name, (_, doc) in section_docs(cls).items():
        rows = [k for k in keys if k.key.startswith(f"{name}.")]
        out += [f"{heading} `{name}`", ""]
        if doc:
            out += [doc, ""]
        out += [KEY_TABLE_HEAD, *map(key_row, rows), ""]
    return "\n".join(out)


def scenario_keys_markdown() -> str:
    from marl_ems.config import ScenarioConfig

    return keys_markdown(ScenarioConfig)


def training_keys_markdown() -> str:
    from marl_ems.trainers.config import TrainConfig

    return keys_markdown(TrainConfig)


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


def csv_columns_markdown(heading: str = "##") -> str:
    """One table per group of ``marl_ems.results.COLUMNS``: column, unit, meaning."""
    out: list[str] = []
    for group, title in COLUMN_GROUPS.items():
        out += [f"{heading} {title}", "", "| column | unit | meaning |", "|---|---|---|"]
        out += [
            f"| {code(c)} | {cell(col.unit)} | {cell(col.meaning)} |"
            for c, col in COLUMNS.items()
            if col.group == group
        ]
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

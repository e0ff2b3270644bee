"""What several verbs share: the help formatter and parser class, a verb's sub-parser with its
examples, argument types and helpers (--set, --backend/--address of the sweeps)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence

from marl_ems.config import parse_override

STRICT_HELP = "refuse a policy trained on another scenario (default: warn)"

BACKEND_HELP = ("local: a pool of --workers processes, one SUMO each; ray: a Ray task per "
                "episode (the [ray] extra)")  # fmt: skip


def overrides_from(items: Sequence[str] | None) -> dict:
    """The --set KEY=VALUE items as a dict of overrides."""
    return dict(parse_override(s) for s in (items or []))


def finite_float(text: str) -> float:
    """argparse type: a finite number (float() alone takes 'nan' and 'inf')."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid float value: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


class HelpFormatter(argparse.HelpFormatter):
    """Descriptions wrapped, examples (text with line breaks) as written; each option's default
    after its help, except for flags, options without one and helps that say their own."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if (
            action.option_strings
            and action.nargs != 0
            and action.default not in (None, "")
            and action.default is not argparse.SUPPRESS
            and "(default" not in text
            and "default:" not in text
        ):
            text += " (default: %(default)s)"
        return text


class ArgumentParser(argparse.ArgumentParser):
    """argparse's, with HelpFormatter for the parser and every verb's sub-parser."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def add_verb(sub, name: str, help: str, description: str, examples: Sequence[str]):
    """A verb's sub-parser: its line in the command list, its description and examples."""
    epilog = "\n".join(["example:" if len(examples) == 1 else "examples:",
                        *(f"  {e}" for e in examples)])  # fmt: skip
    return sub.add_parser(name, help=help, description=description, epilog=epilog)


def add_backend(parser: argparse.ArgumentParser, help: str = BACKEND_HELP) -> None:
    """--backend local|ray and --address, of the verbs that run sweeps."""
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help=help)
    parser.add_argument("--address", default=None,
                        help="with --backend ray: Ray cluster (auto | HOST:PORT); default: a "
                        "local Ray with --workers CPUs")  # fmt: skip

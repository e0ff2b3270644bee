"""The CLI's version and help as a user meets them: the real ``marl-ems`` program."""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import marl_ems
from marl_ems.cli import build_parser

# The installed console script (what a user types), else the module.
_SCRIPT = Path(sys.executable).with_name("marl-ems")
MARL_EMS = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "marl_ems.cli"]


def _marl_ems(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*MARL_EMS, *args], capture_output=True, text=True, timeout=120)


def test_version_is_the_installed_package_version():
    assert marl_ems.__version__ == metadata.version("marl-ems")
    r = _marl_ems("--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"marl-ems {marl_ems.__version__} (SUMO "), r.stdout


def _verbs(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_every_verb_has_a_description_and_examples_and_every_option_a_help():
    parser = build_parser()
    verbs = _verbs(parser)
    assert len(verbs) >= 8
    missing = []
    for name, vp in {"": parser, **verbs}.items():
        if name and not (vp.description or "").strip():
            missing.append(f"{name}: no description")
        examples = [ln.strip() for ln in (vp.epilog or "").splitlines()
                    if ln.strip().startswith("marl-ems ")]  # fmt: skip
        if not examples:
            missing.append(f"{name or 'marl-ems'}: no example in the epilog")
        for ex in examples:  # each example parses as written
            argv = shlex.split(ex)[1:]
            if name:
                assert argv[0] == name, (name, ex)
            try:
                build_parser().parse_args(argv)
            except SystemExit:
                missing.append(f"{name}: example does not parse: {ex}")
        for a in vp._actions:
            if isinstance(a, argparse._HelpAction | argparse._SubParsersAction):
                continue
            if not (a.help or "").strip() or a.help == argparse.SUPPRESS:
                missing.append(f"{name or 'marl-ems'} {'/'.join(a.option_strings)}: no help")
    assert not missing, "\n".join(missing)


def test_top_level_help_is_for_users():
    r = _marl_ems("--help")
    assert r.returncode == 0, r.stderr
    assert "``" not in r.stdout and "Thin" not in r.stdout
    for verb in _verbs(build_parser()):
        assert f"\n    {verb}" in r.stdout, verb
    assert "examples:\n  marl-ems " in r.stdout


def test_every_verb_help_shows_its_defaults():
    """`marl-ems VERB --help` of the real program: exit 0, the description, an example, and
    each option with a default shows it."""
    for verb, vp in _verbs(build_parser()).items():
        r = _marl_ems(verb, "--help")
        assert r.returncode == 0, (verb, r.stderr)
        text = " ".join(r.stdout.split())  # unwrapped
        assert " ".join(vp.description.split()) in text, verb
        assert f"marl-ems {verb} " in r.stdout.split("example")[-1], verb
        for a in vp._actions:
            if not a.option_strings or a.nargs == 0 or a.default in (None, "", argparse.SUPPRESS):
                continue
            assert "default" in a.help or f"(default: {a.default})" in text, (verb, a.dest)

"""The docs site's generated reference (docs/reference_gen.py) and its build.

The reference pages are generated from the code: these tests walk the CLI parser and the config
dataclasses on their own and check that every verb, option and key is in the generated text and
that every key's field metadata says its unit; they run real sweeps and check that every column
written is in the CSV registry (marl_ems.results.COLUMNS); they check that every module of the
package has its API page or is named as internal on the API overview; and they build the site
with ``mkdocs build --strict`` (broken links and references fail it)."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import re
import subprocess
import sys
import typing
from dataclasses import dataclass, field
from html import unescape
from pathlib import Path
from typing import Literal

import pytest
import yaml

from marl_ems import results
from marl_ems.cli import build_parser
from marl_ems.config import ScenarioConfig, _meta, load_scenario
from marl_ems.trainers.config import TrainConfig

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "docs"))  # the generator lives beside docs/hooks.py
import reference_gen as ref  # noqa: E402


def leaf_keys(cls: type, prefix: str = "") -> list[str]:
    """Dotted keys of a nested config dataclass, walked independently of reference_gen."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out += leaf_keys(hints[f.name], f"{prefix}{f.name}.")
        else:
            out.append(f"{prefix}{f.name}")
    return out


def flat(d: dict, prefix: str = "", stop: tuple[str, ...] = ()) -> list[str]:
    """Dotted keys of a nested mapping (mappings under a key in ``stop`` are values)."""
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key not in stop:
            out += flat(v, f"{key}.", stop)
        else:
            out.append(key)
    return out


def section(md: str, heading: str) -> str:
    """The text of a markdown section from its heading line to the next heading of its level."""
    level = heading.split(" ", 1)[0]
    start = md.index(f"\n{heading}\n")
    nxt = md.find(f"\n{level} ", start + 1)
    return md[start : nxt if nxt > 0 else None]


# --- the CLI ---------------------------------------------------------------------------------


def test_every_cli_verb_and_option_is_in_the_cli_reference():
    md = ref.marl_ems_cli_markdown()
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(sub.choices) >= 8  # rollout, evaluate, train, tune, reproduce, card, ...
    for verb, vp in sub.choices.items():
        text = section(md, f"## marl-ems {verb}")
        assert f"| `marl-ems {verb}` |" in md  # the table of commands
        opts = [a for a in vp._actions if a.option_strings and "-h" not in a.option_strings]
        assert opts, verb
        for a in opts:
            for s in a.option_strings:
                assert re.search(rf"^\| `{re.escape(s)}[ `]", text, re.M), (verb, s)
            row = next(ln for ln in text.splitlines() if ln.startswith(f"| `{a.option_strings[0]}"))
            if a.default not in (None, False, argparse.SUPPRESS) and a.nargs != 0:
                assert f"`{a.default}`" in row, (verb, row)
            for c in a.choices or ():
                assert str(c) in row.split("|")[3], (verb, row)
            if a.help:
                assert a.help.split()[0].replace("|", "\\|") in row, (verb, row)
    assert "| `--debug` |" in md  # the option before the verb


def test_cli_markdown_of_a_small_parser():
    p = argparse.ArgumentParser(prog="tool", description="A tool.")
    p.add_argument("--verbose", action="store_true", help="say more")
    sub = p.add_subparsers(dest="cmd")
    r = sub.add_parser("run", help="run it")
    r.add_argument("--n", type=int, default=3, help="how many")
    r.add_argument("--mode", choices=("a", "b"), default="a", help="a | b")
    r.add_argument("--set", action="append", metavar="K=V", help="override")
    r.add_argument("--path", required=True)
    r.add_argument("--soak", type=int, nargs="?", const=100, default=None, metavar="N")
    sub.add_parser("stop", help="stop it")
    lines = ref.cli_markdown(p).splitlines()
    expected = [
        "A tool.",
        "| `tool run` | run it |",
        "| `tool stop` | stop it |",
        "## Options of every command",
        "| `--verbose` |  |  | say more |",
        "## tool run",
        "Run it.",
        "tool run [-h] [--n N] [--mode {a,b}] [--set K=V] --path PATH [--soak [N]]",
        "| `--n N` | `3` |  | how many |",
        "| `--mode {a,b}` | `a` | a, b | a \\| b |",
        "| `--set K=V` |  |  | override (repeatable) |",
        "| `--path PATH` | `(required)` |  |  |",
        "| `--soak [N]` |  |  | (without a value: 100) |",
        "## tool stop",
        "Stop it.",
    ]
    for line in expected:
        assert line in lines, line
    # in that order, and the stop verb has no option table
    pos = [lines.index(e) for e in expected]
    assert pos == sorted(pos)
    assert "| option |" not in "\n".join(lines[lines.index("## tool stop") :])


# --- config keys -----------------------------------------------------------------------------


def test_every_scenario_key_is_in_the_scenario_reference():
    md = ref.scenario_keys_markdown()
    keys = leaf_keys(ScenarioConfig)
    assert len(keys) > 50
    # the keys a shipped scenario file sets (its to_dict) are among them
    cfg = load_scenario("paper_1x2_signals")
    assert set(flat(cfg.to_dict())) <= set(keys)
    for k in keys:
        assert f"| `{k}` |" in md, k
        if "." in k:  # under its section's heading
            assert f"| `{k}` |" in section(md, f"## `{k.split('.')[0]}`"), k


def test_every_training_key_is_in_the_training_reference():
    md = ref.training_keys_markdown()
    keys = leaf_keys(TrainConfig)
    for k in keys:
        assert f"| `{k}` |" in md, k
    # every key a shipped training config sets is a documented key
    stop = ("scenario_overrides", "frozen", "rllib.policy_mapping")
    for path in sorted((ROOT / "train" / "configs").glob("*.yaml")):
        for k in flat(yaml.safe_load(path.read_text()), stop=stop):
            assert k in keys, (path.name, k)


def leaf_fields(cls: type, prefix: str = "") -> dict[str, dataclasses.Field]:
    """Dotted key -> its dataclass field, walked like ``leaf_keys``."""
    hints = typing.get_type_hints(cls)
    out: dict[str, dataclasses.Field] = {}
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out |= leaf_fields(hints[f.name], f"{prefix}{f.name}.")
        else:
            out[f"{prefix}{f.name}"] = f
    return out


@pytest.mark.parametrize("cls", [ScenarioConfig, TrainConfig], ids=["scenario", "training"])
def test_every_key_has_a_unit_and_a_meaning(cls):
    fields = leaf_fields(cls)
    for key, f in fields.items():  # a unit (or "" for unitless) in each field's metadata
        assert isinstance(f.metadata.get("unit"), str), f"{key} has no unit in its metadata"
        assert f.metadata.get("meaning", "x"), f"{key} has an empty meaning note"
    keys = list(ref.config_keys(cls))
    assert [k.key for k in keys] == list(fields)
    for k in keys:
        assert k.unit == fields[k.key].metadata["unit"], k
        assert k.meaning, f"{k.key} has neither a comment in the code nor a meaning note"
        assert fields[k.key].metadata.get("meaning", "") in k.meaning, k
        assert "typing." not in k.type and "<class" not in k.type, k
    if cls is ScenarioConfig:
        for key, f in fields.items():
            if key.endswith(("approach_length", "_range", "min_gap")) or key.startswith("start."):
                assert f.metadata["unit"] == "m", key


def test_every_section_has_an_intro():
    for cls in (ScenarioConfig, TrainConfig):
        for name, (_, doc) in ref.section_docs(cls).items():
            assert doc, f"section {name} of {cls.__name__} has no docstring"


@dataclass(frozen=True)
class _Inner:
    """The inner part."""

    speed: float = field(default=2.5, metadata=_meta("m/s", 0.0, 10.0, lo_open=True))  # m/s, cruise
    # how the thing is
    # named
    label: Literal["x", "y"] = field(default="x", metadata=_meta(""))


@dataclass(frozen=True)
class _Outer:
    count: int = field(default=4, metadata=_meta("", 1, 8, meaning="at most 8"))  # parts
    inner: _Inner = field(default_factory=_Inner)
    pairs: tuple[tuple[float, float], ...] = field(
        default=(), metadata=_meta("m", meaning="pairs of things")
    )
    start: float | tuple[float, float] = field(default=1.5, metadata=_meta("m"))  # m upstream
    weights: dict[str, str] = field(default_factory=lambda: {"a_": "a"}, metadata=_meta(""))


@dataclass(frozen=True)
class _NoUnit:
    inner: _Inner = field(default_factory=_Inner)
    speed: float = 1.0  # m/s


def test_keys_markdown_of_a_small_dataclass():
    md = ref.keys_markdown(_Outer)
    lines = md.splitlines()
    expected = [
        "## Top level",
        ref.KEY_TABLE_HEAD.splitlines()[0],
        "| `count` | integer | `4` | [1, 8] |  | parts; at most 8 |",
        "| `pairs` | list of pairs | `[]` |  | m | pairs of things |",
        "| `start` | number or [low, high] | `1.5` |  | m | m upstream |",
        "| `weights` | mapping of string to string | `{a_: a}` |  |  |  |",
        "## `inner`",
        "The inner part.",
        "| `inner.speed` | number | `2.5` | (0, 10] | m/s | cruise |",
        "| `inner.label` | one of x, y | `x` |  |  | how the thing is named |",
    ]
    for line in expected:
        assert line in lines, line
    pos = [lines.index(e) for e in expected]
    assert pos == sorted(pos)


def test_a_key_without_a_unit_is_an_error():
    with pytest.raises(KeyError, match="speed has no unit"):
        ref.keys_markdown(_NoUnit)


def test_small_formatters():
    assert ref.bounds({"range": (0.0, 1.0, True)}) == "(0, 1]"
    assert ref.bounds({"range": (-5.0, 2.5, False)}) == "[-5, 2.5]"
    assert ref.bounds({"range": (1, 2**31 - 1, False)}) == "[1, 2147483647]"
    assert ref.bounds({}) == ""
    assert ref.yaml_value(True) == "true"
    assert ref.yaml_value("") == '""'
    assert ref.yaml_value(()) == "[]"
    assert ref.yaml_value((32, 32)) == "[32, 32]"
    assert ref.yaml_value(1e-3) == "0.001"
    assert ref.cell("a | b `c|d` <e> 2 * 3") == "a \\| b `c|d` &lt;e> 2 \\* 3"
    assert ref.code("") == ""
    assert ref.code("x`y") == "`` x`y ``"


def test_fill_placeholders():
    out = ref.fill_placeholders("intro\n\n<!-- marl-ems-reference: csv-columns -->\n")
    assert out.startswith("intro\n\n## Key")
    assert "| `T_ev` | s |" in out
    with pytest.raises(ValueError, match="unknown reference placeholder 'nope'"):
        ref.fill_placeholders("<!-- marl-ems-reference: nope -->")


# --- CSV columns of real sweeps --------------------------------------------------------------


def test_column_spec_patterns():
    spec = results.column_spec
    assert spec("T_ev_2") == results.COLUMNS["T_ev_{k}"]
    assert spec("q_1") == results.COLUMNS["q_{k}"]
    assert spec("q") == results.COLUMNS["q"]
    assert spec("q_0") is None
    assert spec("T_ev_x") is None
    assert spec("nonsense") is None
    for col, c in results.COLUMNS.items():
        assert c.meaning, col
        assert c.group in results.COLUMN_GROUPS, col
        if col.startswith("T_"):
            assert c.unit == "s", col
    # the writer's key and info columns are registered, under their groups
    for col in results.KEY_COLUMNS:
        assert results.COLUMNS[col].group == "key", col
    assert results.COLUMNS["signal_controller"].group == "key"
    for col in results.INFO_COLUMNS:
        assert results.COLUMNS[col].group == "info", col
    # a group's columns stand together, as the page lists them
    groups = [c.group for c in results.COLUMNS.values()]
    assert [g for i, g in enumerate(groups) if i == 0 or groups[i - 1] != g] == list(
        results.COLUMN_GROUPS
    )


def header(path: Path) -> list[str]:
    with open(path, newline="") as fh:
        return next(csv.reader(fh))


def assert_registered(columns: list[str]) -> None:
    missing = [c for c in columns if results.column_spec(c) is None]
    assert not missing, f"columns of episodes.csv missing from results.COLUMNS: {missing}"


def test_every_column_of_a_real_sweep_is_in_the_registry(tmp_path):
    from marl_ems.evaluate import evaluate

    cfg = load_scenario("paper_1x1")
    path = evaluate(
        "paper_1x1", ["idle", "oracle"], grid=[cfg.evaluation.grid[0]], seeds=1, workers=1,
        out=tmp_path, overrides={"evaluation.episode_steps": 80}, progress=False,
    )  # fmt: skip
    cols = header(path)
    assert {"T_ev", "T_cav", "q", "T_ev_1", "q_1", "collisions"} <= set(cols)
    assert_registered(cols)


def test_every_column_of_a_signals_sweep_is_in_the_registry(tmp_path):
    from marl_ems.evaluate import evaluate
    from marl_ems.metrics import SIGNAL_COLUMNS

    cfg = load_scenario("paper_1x2_signals")
    path = evaluate(
        "paper_1x2_signals", ["idle"], grid=[cfg.evaluation.held_out[0]], seeds=1, workers=1,
        out=tmp_path, overrides={"evaluation.episode_steps": 80}, progress=False,
        signal_controllers=["fixed"],
    )  # fmt: skip
    cols = header(path)
    assert {"signal_controller", "T_ev_2", "q_2", *SIGNAL_COLUMNS} <= set(cols)
    assert_registered(cols)


def test_every_column_of_a_penetration_sweep_is_in_the_registry(tmp_path):
    from marl_ems.evaluate import evaluate_penetration

    cfg = load_scenario("paper_1x1")
    (path,) = evaluate_penetration(
        "paper_1x1", ["idle"], [0.5], max_cavs=4, grid=[cfg.evaluation.grid[0]], seeds=1,
        workers=1, out=tmp_path, overrides={"evaluation.episode_steps": 80}, progress=False,
    )  # fmt: skip
    cols = header(path)
    assert {"penetration", "cav_overflow"} <= set(cols)
    assert_registered(cols)


# --- the site --------------------------------------------------------------------------------


API = ROOT / "docs" / "reference" / "api"
INTERNAL = "Not documented here, as internals:"


def package_modules() -> list[str]:
    """Every module of the package by its dotted name (packages by their own name)."""
    out = []
    for path in sorted((ROOT / "marl_ems").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if not any(p.startswith("_") for p in parts):
            out.append(".".join(parts))
    return out


def owning_module(target: str, modules: list[str]) -> str:
    """The module a ``::: target`` directive renders from: the longest module prefix."""
    return max((m for m in modules if target == m or target.startswith(m + ".")), key=len)


def test_every_module_has_an_api_page_or_is_named_internal():
    modules = package_modules()
    index = (API / "index.md").read_text()
    table, _, internal = index.partition(INTERNAL)
    assert internal, f"index.md lacks its paragraph on internals ({INTERNAL!r})"
    named_internal = set(re.findall(r"`(marl_ems[\w.]*)`", internal))
    rows = dict(re.findall(r"^\| \[`(marl_ems[\w.]*)`\]\(([\w/]+\.md)\) \| .+ \|$", table, re.M))
    pages = {p.relative_to(API).as_posix() for p in API.rglob("*.md")} - {"index.md"}
    # the table: one row per page, each row's module the one its page renders
    assert sorted(rows.values()) == sorted(pages)
    documented = set()
    for module, page in rows.items():
        targets = re.findall(r"^::: (marl_ems[\w.]*)", (API / page).read_text(), re.M)
        assert targets, page
        assert owning_module(targets[0], modules) == module, (page, targets[0])
        documented |= {owning_module(t, modules) for t in targets}
    for m in modules:
        ancestors = {".".join(m.split(".")[:i]) for i in range(2, m.count(".") + 1)}
        if m in documented or m in named_internal or ancestors & named_internal:
            continue
        # a package whose own file only gathers its modules is covered by theirs
        if any(d.startswith(m + ".") for d in documented):
            continue
        raise AssertionError(f"{m}: neither an API page (docs/reference/api/) nor named as "
                             "internal in docs/reference/api/index.md")  # fmt: skip
    for m in named_internal:  # every internal named is a module of the package
        assert m in modules, m


def build_site(out: Path) -> subprocess.CompletedProcess:
    """``mkdocs build --strict`` of the repository's site into ``out`` (not with ``-q``: in
    mkdocs 1.6 it hides the warnings from ``--strict`` too, and the build passes)."""
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
         "-d", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


OBS_ROWS = ("v_lead", "h_lead", "v_follower", "h_follower", "v_ev", "l_ev", "p_ev", "v_cav",
            "p_cav", "ems_in_range")  # fmt: skip


def observation_table(html: str) -> str | None:
    """The HTML table whose cells name the CAV observation's features, in order."""
    for table in re.findall(r"<table>.*?</table>", html, re.S):
        cells = re.findall(r"<td>([^<]*)</td>", table)
        names = [c for c in cells if c in OBS_ROWS]
        if names == list(OBS_ROWS):
            return table
    return None


def test_the_site_builds_strictly_with_the_generated_pages(tmp_path):
    site = tmp_path / "site"
    res = build_site(site)
    assert res.returncode == 0, res.stderr[-4000:]
    assert "WARNING" not in res.stderr, res.stderr[-4000:]
    mdp = (site / "concepts" / "mdp.html").read_text()
    assert observation_table(mdp) is not None, "the MDP page lacks the observation table"
    # the spec is marl_ems.env.corridor's docstring (the facade's __doc__ is set at run time
    # only, which the docs' static analysis does not see): every section of it is on the page
    headings = [unescape(re.sub(r"<[^>]+>", "", h)) for h in re.findall(
        r'<h2 id="marl_ems\.env\.corridor--[^"]*"[^>]*>(.*?)</h2>', mdp, re.S)]  # fmt: skip
    for name in ("Description", "Action space", "Observation space", "Rewards", "Signal agents",
                 "Agent kinds of one's own", "Starting state", "Episode end", "Arguments"):  # fmt: skip
        assert any(h.startswith(name) for h in headings), (name, headings)
    for page, must in (
        ("cli.html", "marl-ems evaluate"),
        ("scenario-keys.html", "signals.min_green"),
        ("training-keys.html", "ppo.n_steps"),
        ("csv-columns.html", "cross_delay"),
        ("api/index.html", "marl_ems.analysis.figures"),
        ("api/env/corridor.html", "marl_ems.env.corridor.parallel_env"),
        # the facade users import from names each export and links to where it is documented
        ("api/ems_corridor_v0.html", 'href="env/corridor.html#marl_ems.env.corridor.parallel_env"'),
        ("api/ems_corridor_v0.html", 'href="env/gym.html#marl_ems.env.gym.gym_env"'),
        ("api/trainers/config.html", "marl_ems.trainers.config.TrainConfig"),
        ("api/results.html", "marl_ems.results.COLUMNS"),
        ("api/controllers.html", "marl_ems.controllers.shockwave.ShockwaveController"),
        ("api/analysis/figures.html", "marl_ems.analysis.figures.heatmap_data"),
    ):
        html = (site / "reference" / page).read_text()
        assert must in html, page
        assert "marl-ems-reference:" not in html, page  # every placeholder was filled
    assert not (site / "hooks.py").exists()
    assert not (site / "reference_gen.py").exists()
    assert not (site / "__pycache__").exists()
    # the Python API is one page per module, none of them a megabyte (issue 24)
    api_pages = sorted((site / "reference" / "api").rglob("*.html"))
    assert len(api_pages) > 20
    big = {p.name: p.stat().st_size for p in api_pages if p.stat().st_size > 600_000}
    assert not big, big
    # the notebook's page, generated by docs/hooks.py, and the notebook itself beside it
    page = (site / "notebooks" / "quickstart.html").read_text()
    assert "ShockwaveController" in page and 'href="quickstart.ipynb"' in page
    assert (site / "notebooks" / "quickstart.ipynb").read_bytes() == (
        ROOT / "docs" / "notebooks" / "quickstart.ipynb"
    ).read_bytes()

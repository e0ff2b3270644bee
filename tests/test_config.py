from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from marl_ems.config import (
    ConfigError,
    ScenarioConfig,
    apply_overrides,
    load_scenario,
    parse_override,
    scenarios_dir,
)


def write(tmp_path: Path, text: str, name: str = "s.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_paper_scenarios_hold_the_papers_parameters():
    c1, c2 = load_scenario("paper_1x1"), load_scenario("paper_1x2")
    for c in (c1, c2):
        assert c.network.lanes == 2 and c.network.approach_length == 175.0
        assert c.network.speed_limit == 15.0 and c.vehicles.ems_speed == 35.0
        assert c.vehicles.accel == 3.0 and c.vehicles.decel == 3.0
        assert c.vehicles.car_follow_model == "IDM"
        assert (c.signals.green, c.signals.yellow) == (31.0, 6.0)
        assert c.demand.corridor_inflow == 1000.0 and c.demand.cross_inflow == 0.0
        assert (c.sim.step_length, c.sim.horizon) == (0.5, 600)
        assert c.agents.num_cavs == 1
    assert c1.network.intersections == 1 and c2.network.intersections == 2
    r1, r2 = c1.reward, c2.reward
    assert (r1.nu1, r1.nu2, r1.nu3, r1.nu4) == (0.1, 0.9, 0.0, 1.0)
    assert (r2.nu1, r2.nu2, r2.nu3, r2.nu4) == (1.0, 0.6, 1.0, 1.0)


def test_named_and_path_scenarios_are_the_same():
    assert load_scenario("paper_1x2") == load_scenario(scenarios_dir() / "paper_1x2.yaml")


def test_config_is_frozen():
    c = load_scenario("paper_1x2")
    with pytest.raises(AttributeError):
        c.sim.horizon = 3  # type: ignore[misc]


def test_an_empty_file_is_refused_but_a_named_one_runs_on_defaults(tmp_path):
    # An empty (or comment-only) file ran on the built-in defaults without a word (issue 13).
    for text in ("", "# only a comment\n"):
        with pytest.raises(ConfigError, match=r"s\.yaml: the file is empty"):
            load_scenario(write(tmp_path, text))
    c = load_scenario(write(tmp_path, "name: mine\n"))  # saying anything at all is deliberate
    assert isinstance(c, ScenarioConfig) and c.name == "mine"


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("sim:\n  horizonn: 5\n", "unknown key 'sim.horizonn'"),
        ("simm:\n  horizon: 5\n", "unknown key 'simm'"),
        ("sim:\n  horizon: 5\n  horizon: 6\n", "duplicate key 'horizon'"),
        ("sim:\n  step_length: fast\n", "'sim.step_length' must be a number"),
        ("demand:\n  corridor_inflow: 1e3\n", "YAML reads 1e3 as a string"),
        ("sim:\n  end_on_clear: 1\n", "'sim.end_on_clear' must be true or false"),
        ("vehicles:\n  ems_mode: no\n", "'vehicles.ems_mode' must be one of 'plain', 'bluelight'"),
        ("network:\n  approach_length: -175\n", "'network.approach_length' = -175.0 is outside"),
        (
            "signals:\n  green: 0\n",
            "'signals.green' = 0.0 is outside the allowed range (0.0, 300.0]",
        ),
        ("sim:\n  horizon: 2.5\n", "'sim.horizon' must be an integer"),
        ("start:\n  d: 170\n", "'start.d' = 170.0 is not at one of the right-lane queue slots"),
        ("start:\n  x_a: 100\n", "'start.x_a' = 100.0 is not at one of the left-lane queue slots"),
        ("start:\n  x_a: [100, 120]\n", "holds none of the left-lane queue slots"),
        ("evaluation:\n  grid: [[1, 16], [1, 500]]\n", "'evaluation.grid[1] d' = 500.0"),
        ("evaluation:\n  grid: [1, 16]\n", "item 0 must be an [x_a, d] pair"),
        (
            "network:\n  intersections: 1\nstart:\n  x_a: -20\n",
            "negative x_a (downstream) needs network.intersections: 2",
        ),
        ("agents:\n  num_cavs: 5\n", "'agents.num_cavs' = 5"),
        ("demand:\n  queue_slots: 30\n", "'demand.queue_slots' = 30 does not fit"),
        ("start:\n  x_a: [50, 10]\n", "low > high"),
        ("- 1\n- 2\n", "top level must be a mapping"),
        ("sim: [\n", "not valid YAML"),
    ],
)
def test_bad_files_name_file_key_and_range(tmp_path, text, needle):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    assert needle in str(e.value)
    assert str(p) in str(e.value)


def test_unknown_scenario_lists_the_known_ones():
    with pytest.raises(ConfigError, match="paper_1x1"):
        load_scenario("paper_9x9")


def test_overrides_dotted_and_bare():
    c = load_scenario("paper_1x2", {"sim.horizon": 100, "nu1": 0.5, "agents__v2v_range": 150})
    assert c.sim.horizon == 100 and c.reward.nu1 == 0.5 and c.agents.v2v_range == 150.0
    base = load_scenario("paper_1x2")
    assert apply_overrides(base, {"horizon": 100}).sim.horizon == 100
    assert base.sim.horizon == 600  # the original is untouched


def test_bad_overrides_are_named():
    with pytest.raises(ConfigError, match="unknown key 'horizonn'"):
        load_scenario("paper_1x2", {"horizonn": 1})
    with pytest.raises(ConfigError, match="'sim.horizon' = 0 is outside"):
        load_scenario("paper_1x2", {"horizon": 0})
    with pytest.raises(ConfigError, match="'start.x_a' = -5.0 is not at one of"):
        load_scenario("paper_1x1", {"x_a": -5.0})


def test_parse_override_reads_yaml_values():
    assert parse_override("sim.horizon=100") == ("sim.horizon", 100)
    assert parse_override("x_a=[10, 20]") == ("x_a", [10, 20])
    with pytest.raises(ConfigError):
        parse_override("horizon")


def test_range_start_values():
    c = load_scenario("paper_1x2", {"x_a": [10, 40], "d": 16})
    assert c.start.x_a == (10.0, 40.0) and c.start.d == 16.0

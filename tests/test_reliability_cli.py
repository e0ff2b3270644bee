"""Command-line and config errors end as one clear line (issue 13)."""

from __future__ import annotations

import pytest
from test_cli import cli

from marl_ems.config import ConfigError, check_value, load_scenario, parse_override


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("sim.horizon=[1", r"override 'sim.horizon': the value '\[1' is not valid YAML \(expected"),
        ("sim.horizon=a: b: c", r"override 'sim.horizon': .* not valid YAML"),
        ("sim.horizon=!!python/name:os.system", r"override 'sim.horizon': YAML tags"),
        ("horizon=!!int 3", r"override 'horizon': YAML tags"),
        ("start.d=[!!float 8, 9]", r"override 'start.d': YAML tags"),
        ("name=!!binary aGVsbG8=", r"override 'name': YAML tags"),
        ("name={a: 1, a: 2}", r"override 'name': duplicate key 'a'"),
        ("=5", r"no key before '='"),
        ("horizon", r"must look like key=value"),
    ],
)
def test_bad_set_values_are_config_errors_naming_the_key(text, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_override(text)


def test_plain_set_values_still_parse():
    assert parse_override("sim.horizon=100") == ("sim.horizon", 100)
    assert parse_override("start.d=[8.5, 61]") == ("start.d", [8.5, 61])
    assert parse_override("name=a=b") == ("name", "a=b")  # only the first '=' splits


def test_number_hint_only_for_strings_that_look_like_numbers():
    with pytest.raises(ConfigError, match=r"YAML reads 1e3 as a string"):
        load_scenario("paper_1x2", {"accel": "1e3"})
    with pytest.raises(ConfigError) as e:
        load_scenario("paper_1x2", {"accel": "fast"})
    assert "'vehicles.accel' must be a number, got 'fast'" in str(e.value)
    assert "YAML reads" not in str(e.value)
    with pytest.raises(ConfigError) as e:
        load_scenario("paper_1x2", {"accel": "nan"})
    assert "YAML reads" not in str(e.value)


def test_check_value_names_its_source():
    from marl_ems.trainers.config import TrainConfig

    assert check_value(TrainConfig, "total_steps", 5, "--total-steps") == 5
    assert check_value(TrainConfig, "ppo.n_steps", 64, "x") == 64
    with pytest.raises(ConfigError, match=r"^--total-steps: 'total_steps' = 0 is outside"):
        check_value(TrainConfig, "total_steps", 0, "--total-steps")
    with pytest.raises(ConfigError, match=r"^x: unknown key 'ppo.nope'"):
        check_value(TrainConfig, "ppo.nope", 1, "x")


def test_train_overrides_are_not_blamed_on_the_file(tmp_path):
    from marl_ems.trainers.config import load_train_config

    good = tmp_path / "t.yaml"
    good.write_text("scenario: paper_1x1\nworkers: 1\n")
    with pytest.raises(ConfigError, match=r"t\.yaml with overrides: 'ppo.n_steps' = 0"):
        load_train_config(good, {"ppo.n_steps": 0})
    bad = tmp_path / "b.yaml"
    bad.write_text("scenario: paper_1x1\nworkers: 0\n")
    with pytest.raises(ConfigError, match=r"b\.yaml: 'workers' = 0"):  # the file's own error
        load_train_config(bad, {"ppo.n_steps": 64})


def test_cli_errors_name_the_flag_or_file(tmp_path):
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    p = cli("rollout", "--scenario", str(empty))
    assert p.returncode == 2 and "empty.yaml: the file is empty" in p.stderr, p.stderr
    p = cli("rollout", "--x-a", "nan")
    assert p.returncode == 2 and "argument --x-a: must be a finite number, got 'nan'" in p.stderr
    p = cli("timespace", "--x-a", "1", "--d", "inf")
    assert p.returncode == 2 and "argument --d: must be a finite number" in p.stderr
    p = cli("train", "--out", str(tmp_path / "run"), "--total-steps", "0")
    assert p.returncode == 2
    assert p.stderr.strip() == (
        "marl-ems: error: --total-steps: 'total_steps' = 0 is outside the allowed range "
        "[1, 10000000000]"
    )
    p = cli("rollout", "--set", "sim.horizon=[1")
    assert p.returncode == 2 and p.stderr.startswith("marl-ems: error: override 'sim.horizon'")
    assert not (tmp_path / "run").exists()


def test_every_project_error_is_one_line_and_exit_2(monkeypatch, capsys):
    """CheckpointError and WorkerError are RuntimeErrors main() let through as tracebacks."""
    import marl_ems.cli as cli_mod
    from marl_ems.sim.adapter import SimulationError
    from marl_ems.trainers.rollout_workers import WorkerError
    from marl_ems.trainers.run import CheckpointError

    for exc in (
        CheckpointError("runs/x/checkpoints/ckpt.pt is truncated"),
        WorkerError(
            "rollout worker 1 (pid 7): KeyError: 'x'\nTraceback (most recent call last):\n  ..."
        ),
        SimulationError("SUMO failed to start: no such net"),
        FileNotFoundError(2, "No such file or directory", "notes.txt"),
    ):

        def boom(args, exc=exc):
            raise exc

        monkeypatch.setattr(cli_mod, "cmd_rollout", boom)
        monkeypatch.delenv("MARL_EMS_DEBUG", raising=False)
        assert cli_mod.main(["rollout"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("marl-ems: error: ") and err.count("\n") == 1, err
        assert "Traceback" not in err
        monkeypatch.setenv("MARL_EMS_DEBUG", "1")
        assert cli_mod.main(["rollout"]) == 2
        err = capsys.readouterr().err
        assert "Traceback (most recent call last)" in err and "marl-ems: error: " in err
    assert cli_mod.main(["--debug", "rollout"]) == 2
    assert "Traceback" in capsys.readouterr().err

    def bug(args):
        raise KeyError("a bug, not a user error")

    monkeypatch.setattr(cli_mod, "cmd_rollout", bug)
    with pytest.raises(KeyError):  # programming errors keep their traceback
        cli_mod.main(["rollout"])

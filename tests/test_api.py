"""marl_ems.evaluate(...), the Python API of evaluation, on real SUMO: its rows are the CLI's for
the same sweep (names, and Controller instances run in this process), its files the CLI's
with ``out``; ``marl_ems.evaluate`` stays the sweep module for every import form."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

import marl_ems
from marl_ems import evaluate
from marl_ems.controllers import Controller, IdleController, ShockwaveController
from marl_ems.results import read_rows

ROOT = Path(__file__).resolve().parent.parent
GRID = "1,16;38.5,61"


def same(a: list[dict], b: list[dict]) -> bool:
    """Rows equal value for value (nan equal to nan: read_rows' nans are distinct objects)."""

    def eq(x, y):
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            return True
        return type(x) is type(y) and x == y

    return len(a) == len(b) and all(
        r.keys() == s.keys() and all(eq(r[k], s[k]) for k in r) for r, s in zip(a, b, strict=True)
    )


@pytest.fixture(scope="module")
def cli_sweep(tmp_path_factory) -> Path:
    """The CLI's sweep: idle, shockwave and the oracle on two settings x 2 seeds."""
    out = tmp_path_factory.mktemp("cli")
    subprocess.run([sys.executable, "-m", "marl_ems.cli", "evaluate", "--scenario", "paper_1x1",
                    "--controllers", "idle,shockwave,oracle", "--grid", GRID, "--seeds", "2",
                    "--workers", "2", "--out", str(out)], check=True, capture_output=True,
                   cwd=ROOT, timeout=300)  # fmt: skip
    return out / "paper_1x1"


def test_named_controllers_give_the_clis_rows(cli_sweep):
    rows = evaluate("paper_1x1", ["idle", "shockwave", "oracle"], grid=[(1, 16), (38.5, 61)],
                    seeds=2)  # fmt: skip
    cli = read_rows(cli_sweep / "episodes.csv")
    assert len(cli) == 12 and same(rows, cli)


def test_instances_run_here_and_write_the_clis_files(cli_sweep, tmp_path):
    rows = evaluate("paper_1x1", [IdleController(), ShockwaveController(), "oracle"], grid=GRID,
                    seeds=2, out=tmp_path, workers=2)  # fmt: skip
    assert same(rows, read_rows(cli_sweep / "episodes.csv"))
    mine = tmp_path / "paper_1x1"
    assert (mine / "episodes.csv").read_text() == (cli_sweep / "episodes.csv").read_text()
    m_cli = json.loads((cli_sweep / "manifest.json").read_text())
    m_api = json.loads((mine / "manifest.json").read_text())
    differ = {k for k in m_cli.keys() | m_api.keys() if m_cli.get(k) != m_api.get(k)}
    # what the run was, not what it found: the command, its times and its worker count
    assert differ <= {"command", "wall_s", "finished", "episodes_per_s", "workers"}
    assert m_api["workers"] == 1 and m_api["status"] == "complete"


class Braker(Controller):
    """A user's controller with a parameter (a py: name could not carry it)."""

    def __init__(self, steps: int):
        self.steps, self.name = steps, f"braker{steps}"

    def reset(self, context):
        self.t = 0

    def act(self, observations):
        self.t += 1
        return {a: ([-1.0] if self.t <= self.steps else None) for a in observations}


def test_an_instance_with_state_is_named_by_its_name(tmp_path):
    rows = evaluate("paper_1x1", [Braker(0), Braker(30)], grid="1,16", seeds=1, out=tmp_path)
    assert [r["controller"] for r in rows] == ["braker0", "braker30"]
    idle = evaluate("paper_1x1", ["idle"], grid="1,16", seeds=1)
    braker0 = {k: v for k, v in rows[0].items() if k != "controller"}
    assert same([braker0], [{k: v for k, v in idle[0].items() if k != "controller"}])
    assert rows[1]["T_cav"] > rows[0]["T_cav"]  # it held back


def test_rows_are_this_sweeps_only(tmp_path):
    """A folder holding more rows (another grid, more seeds, controllers): only this sweep's."""
    evaluate("paper_1x1", ["oracle"], grid=GRID, seeds=3, out=tmp_path)
    rows = evaluate("paper_1x1", ["oracle"], grid="1,16", seeds=2, out=tmp_path)
    assert [(r["setting"], r["seed"]) for r in rows] == [(0, 0), (0, 1)]
    assert len(read_rows(tmp_path / "paper_1x1" / "episodes.csv")) == 6


@pytest.mark.parametrize(("controllers", "kwargs", "match"), [
    ([IdleController(), "idle"], {}, "listed twice"),
    ([IdleController()], {"backend": "ray"}, "backend 'local'"),
    (["idle"], {"record": "all"}, "give out"),
    ([42], {}, "Controller instance"),
    (["nope"], {}, "unknown controller"),
])  # fmt: skip
def test_bad_calls_are_one_clear_error_before_any_simulation(controllers, kwargs, match):
    with pytest.raises(ValueError, match=match):
        evaluate("paper_1x1", controllers, grid="1,16", seeds=1, **kwargs)


def test_the_sweep_module_is_left_as_it_was_after_an_instance_sweep():
    import marl_ems.evaluate as ev
    from marl_ems import api

    assert ev._run_local is not api._run_here and ev.validate_controllers is not api._validate


_IMPORTS = {
    "package first": "from marl_ems import evaluate as f\nimport marl_ems.evaluate as m",
    "module first": "import marl_ems.evaluate as m\nfrom marl_ems import evaluate as f",
    "from the module first": "from marl_ems.evaluate import read_rows, evaluate as sweep\n"
                             "import marl_ems.evaluate as m\nfrom marl_ems import evaluate as f",
    "dotted name": "import marl_ems.evaluate\nm = f = marl_ems.evaluate",
}  # fmt: skip


@pytest.mark.parametrize("order", list(_IMPORTS))
def test_every_import_form_in_a_fresh_interpreter(order):
    checks = """
import inspect, pickle, types, sys
from marl_ems.results import read_rows
from marl_ems.evaluate import evaluate as sweep
from marl_ems.pool import SweepError
from marl_ems.api import evaluate as api_evaluate
assert f is m is sys.modules["marl_ems.evaluate"] and isinstance(m, types.ModuleType)
assert callable(f) and sweep is m.evaluate and sweep.__module__ == "marl_ems.evaluate"
assert list(inspect.signature(f).parameters) == list(inspect.signature(api_evaluate).parameters)
assert pickle.loads(pickle.dumps(read_rows)) is read_rows  # workers find functions by name
assert f("paper_1x1", ["oracle"], grid="1,16", seeds=1)[0]["controller"] == "oracle"
print("ok")
"""
    code = _IMPORTS[order] + checks
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_a_program_read_from_stdin_runs_its_sweep_here(tmp_path):
    """``python - < script.py``: spawned workers could not import such a main module, so the
    sweep runs in the calling process (manifest: 1 worker), with the same rows."""
    code = (
        "from marl_ems import evaluate\n"
        f"rows = evaluate('paper_1x1', ['idle'], grid='1,16', seeds=1, out={str(tmp_path)!r})\n"
        "print(rows[0]['T_ev'])\n"
    )
    proc = subprocess.run([sys.executable, "-"], input=code, capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((tmp_path / "paper_1x1" / "manifest.json").read_text())
    assert manifest["workers"] == 1 and manifest["status"] == "complete"
    assert float(proc.stdout.split()[-1]) > 0


def test_the_package_exports_it():
    assert "evaluate" in marl_ems.__all__ and marl_ems.evaluate is evaluate

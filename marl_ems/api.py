"""The Python API of evaluation: ``marl_ems.evaluate(scenario, controllers, ...)``.

``marl_ems.evaluate`` is also the name of the sweep module (``marl_ems/evaluate.py``, whose
``evaluate()`` the CLI calls and which returns the CSV's path). Both work: the module object is
callable, and calling it calls :func:`evaluate` below, so::

    from marl_ems import evaluate                   # the callable module
    rows = evaluate("paper_1x1", ["idle", "shockwave"], grid="1,16", seeds=2)

    import marl_ems.evaluate as ev                  # the same module, as before
    from marl_ems.results import read_rows          # reading a sweep's files
"""

from __future__ import annotations

import contextlib
import contextvars
import inspect
import os
import sys
import tempfile
import threading
import types
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

from marl_ems.config import ScenarioConfig, load_scenario

if TYPE_CHECKING:  # imported when used: ``import marl_ems`` stays light
    from marl_ems.controllers.base import Controller


def evaluate(
    scenario: str | ScenarioConfig,
    controllers: Sequence[str | Controller],
    grid: str | Sequence[tuple[float, float]] = "default",
    seeds: int = 5,
    out: str | os.PathLike | None = None,
    **options: Any,
) -> list[dict[str, Any]]:
    """Run an evaluation sweep (every setting x controller x seed) and return its rows.

    The rows are those ``marl-ems evaluate`` writes to ``episodes.csv`` for the same sweep,
    with the same values (SUMO seeds depend only on ``evaluation.base_seed``, the setting's
    index and the seed index, so every controller meets the same traffic), as dicts of
    the CSV's columns (``reference/csv-columns``), numbers parsed, in the CSV's order
    (controller, signal controller, setting, seed).

    Args:
        scenario: a scenario name (``paper_1x1``, ``paper_1x2``, ...), a YAML path, or a
            ``ScenarioConfig``.
        controllers: names as the CLI takes them (``idle``, ``shockwave``, ``platoon_split``,
            ``hold:T``, ``oracle``, ``rl:PATH``, ``py:MODULE:CLASS``, ``py:FILE.py:CLASS``)
            and ``Controller`` instances, mixed. An instance's rows are named by its ``name``
            attribute (``module:Class`` where it keeps the default); give instances that
            differ distinct names.
        grid: ``"default"``, ``"held_out"``, ``"test"``, ``"x_a,d;x_a,d"`` (as the CLI's
            ``--grid``) or a list of ``(x_a, d)`` pairs.
        seeds: seeds per setting.
        out: a results folder: with it the sweep writes ``OUT/SCENARIO/episodes.csv`` and
            ``manifest.json`` as the CLI does (and resumes: rows already there are kept, not
            run again); without it the files go to a temporary folder, removed afterwards.
        **options: those of ``marl_ems.evaluate.evaluate`` (the CLI's options):
            ``workers`` (2), ``record`` (``"none"``, ``"all"`` or setting indices; needs
            ``out``), ``overrides`` (scenario keys), ``progress`` (False here: no bar),
            ``strict``, ``backend`` (``local`` or ``ray``), ``address``,
            ``signal_controllers``.

    Returns:
        The sweep's rows, one dict per (controller, signal controller, setting, seed).

    Controller instances run in the calling process, one episode after another, in one
    libsumo simulation (an instance is not sent to worker processes: it may hold state or
    not pickle): a sweep with any instance runs all of its episodes so, whatever ``workers``
    says (its manifest records ``workers: 1``), and needs the local backend. The rows do not
    depend on it. libsumo runs one simulation per process: close your own libsumo env before.
    Named controllers alone run in ``workers`` processes, as the CLI's do (a script needs
    the ``if __name__ == "__main__":`` guard of multiprocessing; a program read from stdin,
    whose workers could not import it, runs in this process too).

    Raises:
        ValueError: a bad scenario, controller, grid or option (before any simulation).
        marl_ems.rollout.ControllerError: a controller failed (the rows done are kept in
            ``out``).
        marl_ems.pool.SweepError: a simulation failed.
    """
    options = {"progress": False, **options}
    names, instances = _split(controllers)
    pairs, signal_names, here = _check_sweep(scenario, grid, out, instances, options)
    if here:
        options["workers"] = 1
    rows = _run_sweep(scenario, names, instances, pairs, seeds, out, here, options)
    return _this_sweep(rows, _canonical(names, instances), pairs, seeds, signal_names)


def _check_sweep(scenario, grid, out, instances: dict[str, Controller],
                 options: dict[str, Any]) -> tuple[list, list[str], bool]:  # fmt: skip
    """The checks before any simulation: (the grid's pairs, the signal controllers' names,
    whether the sweep runs in this process)."""
    from marl_ems.episodes import parse_grid, validate_signal_controllers

    if options.get("record", "none") != "none" and out is None:
        raise ValueError("record saves trajectory files: give out, the folder to keep them in")
    cfg = load_scenario(scenario, options.get("overrides"))
    pairs = parse_grid(cfg, grid)
    signal_names = validate_signal_controllers(cfg, options.get("signal_controllers"))
    local = options.get("backend", "local") == "local"
    if instances and not local:
        raise ValueError(
            "Controller instances run in this process: use backend 'local' (or give the "
            "controllers by name, e.g. py:MODULE:CLASS, to run them on Ray)"
        )
    # in this process: instances, or a caller whose worker processes could not start
    here = bool(instances) or (local and _main_not_importable())
    return pairs, signal_names, here


def _run_sweep(scenario, names: list[str], instances: dict[str, Controller], pairs: list,
               seeds: int, out, here: bool, options: dict[str, Any]) -> list[dict[str, Any]]:  # fmt: skip
    """The sweep driver's run into ``out`` (a temporary folder where None) and every row of
    its CSV."""
    import marl_ems.evaluate as ev  # the sweep module
    from marl_ems.results import read_rows

    with contextlib.ExitStack() as stack:
        if out is None:
            out = stack.enter_context(tempfile.TemporaryDirectory(prefix="marl_ems_evaluate_"))
        if here:
            stack.enter_context(_in_process(instances))
        csv_path = ev.evaluate(scenario, names, grid=pairs, seeds=seeds, out=out, **options)
        return read_rows(csv_path)


def _this_sweep(rows: list[dict[str, Any]], canon: set[str], pairs: list, seeds: int,
                signal_names: list[str]) -> list[dict[str, Any]]:  # fmt: skip
    """The rows of this sweep only: the folder may hold rows of earlier sweeps."""
    sig = set(signal_names)
    return [r for r in rows
            if r["controller"] in canon and int(r["setting"]) < len(pairs)
            and int(r["seed"]) < seeds and (not sig or r.get("signal_controller") in sig)]  # fmt: skip


def _main_not_importable() -> bool:
    """Whether spawned worker processes would fail to start: they import the caller's main
    module from its file, and a program read from stdin (``python - < script.py``) has none.
    (A notebook or ``python -c`` has no file to import, which is fine.)"""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    return getattr(main, "__spec__", None) is None and path is not None and not os.path.isfile(path)


def controller_name(controller: Controller) -> str:
    """The name an instance's rows carry: its ``name``, or ``module:Class`` where it keeps
    the default (as ``marl-ems`` names a ``py:`` class's failures)."""
    from marl_ems.rollout import controller_label

    return controller_label(controller)


def _split(controllers: Sequence[str | Controller]) -> tuple[list[str], dict[str, Controller]]:
    """The names in order (an instance by its name), and the instances by name."""
    from marl_ems.controllers.base import Controller

    if isinstance(controllers, str | Controller):
        controllers = [controllers]
    names: list[str] = []
    instances: dict[str, Controller] = {}
    for c in controllers:
        if isinstance(c, Controller):
            name = controller_name(c)
            if name in instances or name in names:
                raise ValueError(f"controllers listed twice: two are named '{name}' (give "
                                 "instances distinct name attributes)")  # fmt: skip
            instances[name] = c
            names.append(name)
        elif isinstance(c, str):
            names.append(c)
        else:
            raise ValueError(f"controller {c!r}: give a name (str) or a Controller instance, "
                             f"not {type(c).__name__}")  # fmt: skip
    return names, instances


def _canonical(names: list[str], instances: dict[str, Controller]) -> set[str]:
    import marl_ems.evaluate as ev  # the sweep module

    named = [n for n in names if n not in instances]
    return set(ev.validate_controllers(named) if named else []) | set(instances)


# --- instances in the calling process ------------------------------------------------------
#
# The sweep driver (marl_ems.evaluate) checks controller names and runs its episodes in worker
# processes, which build every controller from its name. A sweep with instances swaps two of
# its functions while it runs: the check passes the instances' names through, and the runner
# plays every episode here, in this process. The swap answers only the thread (context) that
# made it; any other caller meanwhile gets the originals.

_INSTANCES: contextvars.ContextVar[dict[str, Controller] | None] = contextvars.ContextVar(
    "marl_ems_api_instances", default=None
)
_SWAP_LOCK = threading.Lock()
_swaps = 0
_ORIGINAL: dict[str, Any] = {}


def _validate(names: Sequence[str]) -> list[str]:
    instances = _INSTANCES.get()
    check = _ORIGINAL["validate_controllers"]
    if not instances:
        return check(names)
    named = [n for n in names if n not in instances]
    canon = iter(check(named) if named else [])
    out = [n if n in instances else next(canon) for n in names]
    if len(set(out)) != len(out):
        raise ValueError(f"controllers listed twice: {out}")
    return out


def _run_here(cfg, tasks, workers, policies) -> Iterator[tuple[dict[str, Any], dict | None]]:
    instances = _INSTANCES.get()
    if instances is None:
        yield from _ORIGINAL["_run_local"](cfg, tasks, workers, policies)
        return
    import marl_ems.episodes as ep  # one sweep episode
    from marl_ems.controllers import JointController, make_controller, make_signal_controller

    cache: dict[Any, Any] = {}
    env = ep.eval_env(cfg)
    try:
        for task in tasks:
            ctl = instances.get(task.controller)
            if ctl is None:
                ctl = ep.cached_controller(cache, task.controller, policies,
                                           task.signal_controller)  # fmt: skip
            elif task.signal_controller:
                s = task.signal_controller
                key = (task.controller, s)
                if key not in cache:
                    tls = (make_controller(s, policies) if s.startswith(("rl:", "py:"))
                           else make_signal_controller(s))  # fmt: skip
                    cache[key] = JointController(ctl, tls)
                ctl = cache[key]
            yield ep.episode_row(cfg, env, ctl, task)
    finally:
        env.close()


@contextlib.contextmanager
def _in_process(instances: dict[str, Controller]):
    global _swaps
    import marl_ems.evaluate as ev  # the sweep module

    token = _INSTANCES.set(instances)
    with _SWAP_LOCK:
        if _swaps == 0:
            _ORIGINAL.update(validate_controllers=ev.validate_controllers,
                             _run_local=ev._run_local)  # fmt: skip
            ev.validate_controllers, ev._run_local = _validate, _run_here
        _swaps += 1
    try:
        yield
    finally:
        with _SWAP_LOCK:
            _swaps -= 1
            if _swaps == 0:
                ev.validate_controllers = _ORIGINAL["validate_controllers"]
                ev._run_local = _ORIGINAL["_run_local"]
        _INSTANCES.reset(token)


# --- marl_ems.evaluate: the module, callable ----------------------------------------------


class _CallableModule(types.ModuleType):
    """The module ``marl_ems.evaluate``; calling it calls ``marl_ems.api.evaluate``."""

    def __call__(self, *args: Any, **kwargs: Any) -> list[dict[str, Any]]:
        return evaluate(*args, **kwargs)

    @property
    def __signature__(self) -> inspect.Signature:
        return inspect.signature(evaluate)


def make_evaluate_callable(module: types.ModuleType) -> None:
    """Make the sweep module ``marl_ems.evaluate`` callable as :func:`evaluate` (the package
    does it at import), so that ``from marl_ems import evaluate`` is the API's function and
    ``import marl_ems.evaluate`` still the module."""
    if not isinstance(module, _CallableModule):
        module.__class__ = _CallableModule


__all__ = ["controller_name", "evaluate"]

"""The local process pool of a sweep: one SUMO per worker process, a dead worker seen at once.

A worker that dies (SIGKILL, out of memory, ``os._exit``) has its task run again once in a
fresh worker; a task that loses two workers, the work's own one-line error
(``PoolWork.user_error``: a failing controller's ``ControllerError``) or a failing simulation
(``SweepError``) ends the pool with one message naming it. The work a pool
runs (``PoolWork``: worker set-up, one task, its description) is the caller's: evaluation
sweeps, the reward audit and the benchmarks use it.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from marl_ems.config import ScenarioConfig
from marl_ems.errors import warn
from marl_ems.interrupts import die_with_parent, exit_how, sigint_ignored


class SweepError(RuntimeError):
    """An episode of a sweep could not run: its worker failed, or died twice on it; the
    message names the worker (pid, how it ended) and the task. The rows done are kept."""


@dataclass(frozen=True)
class PoolWork:
    """What a pool worker does (top-level functions, so that a spawned worker can import
    them): ``init(cfg, policies)`` once, ``run(task)`` per task; ``describe(cfg, task)`` names
    a task in messages. A sweep's episode is marl_ems.episodes.SWEEP_WORK; ``marl-ems audit``
    gives its own, with the same handling of dead workers, errors and Ctrl-C."""

    init: Any
    run: Any
    describe: Any
    name: str = "evaluate"
    close: Any = None  # close(): what init opened, when the worker ends
    # an error class of the work whose message says it all (a failing controller: one line
    # naming it and the episode): raised again as such in the parent, without a traceback
    user_error: Any = None


def _pool_worker(conn, cfg: ScenarioConfig, policies: dict[str, tuple[dict, dict]],
                 work: PoolWork) -> None:  # fmt: skip
    """A sweep worker: tasks in over ``conn``, one message back per task ("ok", result),
    ("user", message) or ("error", message); None (or the parent gone) ends it."""
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()  # a worker never outlives its evaluate, even a SIGKILLed one
    try:
        work.init(cfg, policies)
    except BaseException as e:  # noqa: BLE001 - sent to the parent, which raises it
        with contextlib.suppress(OSError):
            conn.send(("init", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
        return
    try:
        while True:
            try:
                task = conn.recv()
            except (EOFError, OSError):
                return  # the parent went away
            if task is None:
                return
            try:
                msg: tuple = ("ok", work.run(task))
            except BaseException as e:  # noqa: BLE001 - sent to the parent, which raises it
                if work.user_error is not None and isinstance(e, work.user_error):
                    msg = ("user", str(e))
                else:
                    msg = ("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
            conn.send(msg)
    finally:
        if work.close is not None:
            with contextlib.suppress(Exception):
                work.close()


@dataclass
class _Slot:
    proc: Any
    conn: Any
    task: Any = None


def run_pool(
    cfg: ScenarioConfig,
    tasks: list[Any],
    workers: int,
    policies: dict[str, tuple[dict, dict]],
    work: PoolWork,
) -> Iterator[Any]:
    """(row, trajectories or None) of every task (``work.run``'s value: PoolWork), in the
    order they finish, from ``workers``
    spawned processes (one SUMO each), one task at a time each; closing the generator stops
    them. A worker that dies (a SIGKILL, the out-of-memory killer, ``os._exit`` in a
    controller) is seen at once (its process's sentinel): its task runs again once, in a
    fresh worker (with a warning); a task that loses a second worker is a SweepError naming
    both workers, how they ended, and the task. An error of ``work.user_error``'s class (a
    controller's ControllerError) is raised again as such, any other failure in a worker is a
    SweepError (with the worker's traceback)."""
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    todo = list(reversed(tasks))  # popped from the end: in the given order
    lost: dict[Any, str] = {}  # tasks whose worker died once: how that worker ended
    slots: list[_Slot] = []

    def start() -> _Slot:
        here, there = ctx.Pipe()
        with sigint_ignored():
            proc = ctx.Process(target=_pool_worker, args=(there, cfg, policies, work),
                               daemon=True, name=f"marl-ems {work.name} worker")  # fmt: skip
            proc.start()
        there.close()  # the worker's end: a dead worker is EOF here
        slot = _Slot(proc, here)
        slots.append(slot)
        return slot

    def give(slot: _Slot, task: Any) -> None:
        slot.task = task
        with contextlib.suppress(OSError):  # a worker dead already: its sentinel says so
            slot.conn.send(task)

    def died(slot: _Slot) -> None:
        task = slot.task
        assert task is not None
        how = f"{work.name} worker (pid {slot.proc.pid}) {exit_how(slot.proc)}"
        slot.conn.close()
        slots.remove(slot)
        if task in lost:
            raise SweepError(
                f"{how} running {work.describe(cfg, task)}, as did {lost[task]} before it: "
                "the task kills its worker (a controller calling os._exit, memory?)"
            )
        lost[task] = how
        warn(f"{how} running {work.describe(cfg, task)}; running it again in a new worker")
        give(start(), task)

    try:
        for _ in range(min(workers, len(tasks))):
            give(start(), todo.pop())
        while any(s.task is not None for s in slots):
            busy = [s for s in slots if s.task is not None]
            ready = set(wait([s.conn for s in busy] + [s.proc.sentinel for s in busy]))
            for slot in busy:
                if slot.conn not in ready and slot.proc.sentinel not in ready:
                    continue
                try:
                    if not slot.conn.poll():  # the sentinel alone: the process has ended
                        raise EOFError
                    msg = slot.conn.recv()
                except (EOFError, OSError):
                    died(slot)
                    continue
                value = _pool_result(cfg, slot, msg, work)  # raises on a worker's error
                slot.task = None
                if todo:
                    give(slot, todo.pop())
                yield value
    finally:
        _stop_workers(slots)


def _pool_result(cfg: ScenarioConfig, slot: _Slot, msg: tuple[str, Any],
                 work: PoolWork) -> Any:  # fmt: skip
    """A worker's message: the value of an "ok", else the error it stands for."""
    kind, value = msg
    if kind == "ok":
        return value
    if kind == "user":
        raise work.user_error(value)
    if kind == "init":
        raise SweepError(f"{work.name} worker (pid {slot.proc.pid}) could not start "
                         f"its simulation: {value}")  # fmt: skip
    what = work.describe(cfg, slot.task)
    raise SweepError(f"{work.name} worker (pid {slot.proc.pid}) failed" + (
        f": {value}" if value.startswith(what) or what in value.split("\n")[0]
        else f" running {what}: {value}"))  # fmt: skip


def _stop_workers(slots: list[_Slot]) -> None:
    """Idle workers end on None; busy ones (an error, Ctrl-C) are terminated; all joined."""
    for slot in slots:
        with contextlib.suppress(OSError):
            if slot.task is None:
                slot.conn.send(None)
            else:
                slot.proc.terminate()
    for slot in slots:
        slot.proc.join(timeout=10)
        if slot.proc.exitcode is None:
            slot.proc.kill()
            slot.proc.join()
        slot.conn.close()

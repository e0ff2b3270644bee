"""Signals and worker processes: Ctrl-C and SIGTERM deferred to the end of a block that must not
be cut half-way (a PPO update, whose weights no checkpoint should hold, or a worker's start: a
spawned process whose parent stops while it starts prints a traceback from multiprocessing's
bootstrap), workers started with Ctrl-C ignored, and workers that die with their parent."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """A Ctrl-C (or a SIGTERM, which the CLI handles as one) during the block is delivered
    when the block has finished, to the handler it was meant for."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    sigs = (signal.SIGINT, signal.SIGTERM)
    old = {s: signal.signal(s, lambda signum, frame: caught.append(signum)) for s in sigs}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if caught:  # now to the handler it was meant for: Python's Ctrl-C (KeyboardInterrupt),
        handler = old[caught[0]]  # the CLI's SIGTERM (the same, exit 143), or a default
        if callable(handler):
            handler(caught[0], None)
        elif handler == signal.SIG_DFL:
            signal.raise_signal(caught[0])


@contextlib.contextmanager
def sigint_ignored():
    """Processes started in the block begin with SIGINT ignored (an ignored signal stays so
    across exec), so a Ctrl-C while a worker imports cannot print a traceback from it."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may set handlers (and receives SIGINT)
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def die_with_parent() -> None:
    """Linux: the kernel SIGKILLs this worker when the process that started it dies, even by
    SIGKILL (which gives it no chance to close its workers); otherwise a worker would step on
    until its next message to the dead parent, and a hung one for ever. The signal follows
    the parent *thread* that started the worker: RolloutWorkers must live in one thread."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1  # <linux/prctl.h>
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    parent = mp.parent_process()
    if parent is not None and os.getppid() != parent.pid:
        os._exit(1)  # the parent died before the prctl: nobody is left to work for


def exit_how(proc: mp.process.BaseProcess) -> str:
    """How a worker process ended: killed by SIGNAME (a SIGKILL, e.g. from the kernel's
    out-of-memory killer, leaves no output of its own) or exited with code N."""
    proc.join(timeout=5)  # its exit code is known only once it is reaped
    code = proc.exitcode
    if code is None:
        return "closed its pipe but is still running"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name}" + (" (out of memory?)" if -code == signal.SIGKILL else "")
    return f"exited with code {code}"

"""Ctrl-C and SIGTERM deferred to the end of a block that must not be cut half-way: a PPO
update (weights no checkpoint should hold) or a worker's start (a spawned process whose
parent stops while it starts prints a traceback from multiprocessing's bootstrap)."""

from __future__ import annotations

import contextlib
import signal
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

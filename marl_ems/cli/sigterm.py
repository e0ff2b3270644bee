"""SIGTERM handled as Ctrl-C while a verb runs, and the exit status of an interrupted one (130
for Ctrl-C, 143 for SIGTERM): main() and the verbs that report their own interruption."""

from __future__ import annotations

import contextlib

_TERMINATED: list[int] = []  # the SIGTERM this process received, once it has


def _on_sigterm(signum: int, frame) -> None:
    """SIGTERM (what ``timeout``, Slurm and ``docker stop`` send) as Ctrl-C: a
    KeyboardInterrupt where the program is, so that every verb's Ctrl-C path runs (train's
    checkpoint and run.json ``interrupted``, evaluate's rows kept, tune's graceful stop),
    then one line and exit 143. A second SIGTERM while that cleans up is ignored (SIGKILL
    ends it at once)."""
    if _TERMINATED:
        return
    _TERMINATED.append(signum)
    raise KeyboardInterrupt


def interrupted_status(e: BaseException) -> int:
    """128 + the signal that interrupted: 130 for Ctrl-C (SIGINT), 143 for SIGTERM."""
    import signal

    signum = getattr(e, "signum", None) or (_TERMINATED[0] if _TERMINATED else signal.SIGINT)
    return 128 + int(signum)


def interrupted_by(e: BaseException) -> str:
    """' by SIGTERM' where SIGTERM interrupted, '' for Ctrl-C."""
    import signal

    return " by SIGTERM" if interrupted_status(e) == 128 + signal.SIGTERM else ""


@contextlib.contextmanager
def sigterm_as_interrupt():
    """The block with SIGTERM handled as Ctrl-C (_on_sigterm), in the main thread."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _TERMINATED.clear()
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)

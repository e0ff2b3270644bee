"""Warnings every part of the toolkit gives the same way, and ``ControllerError``.

Errors stay with their modules (``ConfigError``, ``BundleError``, ``CheckpointError``, ...),
but for ``ControllerError``, which the sweep's episode and pool must know without importing
the env (users import it from ``marl_ems.rollout``, as before). The command line turns every exception class defined in ``marl_ems`` (and ``ValueError`` and
``OSError``) into one line ``marl-ems: error: ...`` and exit code 2.
"""

from __future__ import annotations

import warnings


class MarlEmsWarning(UserWarning):
    """A run that goes on but may not be what was meant (the CLI prints it as one line)."""


def warn(message: str) -> None:
    """Warn once per message and call site (Python's default filter)."""
    warnings.warn(message, MarlEmsWarning, stacklevel=3)


class ControllerError(RuntimeError):
    """A controller's ``reset()`` or ``act()`` raised (``sys.exit`` included), or it returned
    actions the env refuses (``ActionError``: NaN, unknown agent, ...). The message names the
    controller, the episode (scenario, setting, seed) and the step: one line, not a traceback
    from inside the user's class."""


def is_user_error(e: BaseException) -> bool:
    """An error to report as one line (its cause is one a user can act on): any exception
    class defined in marl_ems (ConfigError, BundleError, CheckpointError, WorkerError,
    SimulationError, ...), a ValueError (bad input) or an OSError (a file that cannot be read
    or written). Others are bugs, which keep their traceback."""
    return isinstance(e, ValueError | OSError) or any(
        c.__module__.split(".")[0] == "marl_ems" for c in type(e).__mro__
    )

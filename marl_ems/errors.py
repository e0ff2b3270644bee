"""Warnings every part of the toolkit gives the same way.

Errors stay with their modules (``ConfigError``, ``BundleError``, ``CheckpointError``, ...);
the command line turns every exception class defined in ``marl_ems`` (and ``ValueError`` and
``OSError``) into one line ``marl-ems: error: ...`` and exit code 2.
"""

from __future__ import annotations

import warnings


class MarlEmsWarning(UserWarning):
    """A run that goes on but may not be what was meant (the CLI prints it as one line)."""


def warn(message: str) -> None:
    """Warn once per message and call site (Python's default filter)."""
    warnings.warn(message, MarlEmsWarning, stacklevel=3)

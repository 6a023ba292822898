"""The one exception family for bad user input (files, settings, payloads).

Every component raises a subclass of :class:`RigInputError` when the input it was given is wrong; the
command line prints its message as one line and exits non-zero, and services count it and keep running.
"""

from __future__ import annotations

__all__ = ["RigInputError"]


class RigInputError(ValueError):
    """Input (a file, a setting, a payload, a frame) that cannot be used; the message names what and where."""

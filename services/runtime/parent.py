"""A supervised child dies with its supervisor, even when the supervisor is SIGKILLed.

``rig up`` puts its own pid in ``RIG_SUPERVISOR_PID`` of every child; :func:`die_with_parent` (called first
thing by the ``rig`` entry point) asks Linux for SIGTERM when that parent dies (``prctl(PR_SET_PDEATHSIG)``),
then checks that the parent is still the one named (it may have died before the call). SIGTERM gives the
service its normal clean exit. Done in the child after exec rather than in a ``preexec_fn``: a supervisor
in a process with other threads (zenoh's) cannot run Python safely between fork and exec. Elsewhere than
Linux nothing is done.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Final

__all__ = ["PARENT_ENV", "die_with_parent"]

PARENT_ENV: Final = "RIG_SUPERVISOR_PID"
_PR_SET_PDEATHSIG: Final = 1


def die_with_parent() -> bool:
    """Arm the guard if ``RIG_SUPERVISOR_PID`` names a pid; returns whether it was armed."""
    text = os.environ.pop(PARENT_ENV, "").strip()  # not inherited further (a grandchild has its own parent)
    if not text.isdigit() or not sys.platform.startswith("linux"):
        return False
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        return False
    if os.getppid() != int(text):  # the supervisor is already gone: do what the signal would have done
        os.kill(os.getpid(), signal.SIGTERM)
    return True

"""Children that die with their parent: ``PR_SET_PDEATHSIG`` set between fork and exec (Linux).

A child started with ``preexec_fn=die_with_parent`` gets SIGTERM from the kernel when the thread
that started it ends, which covers a parent killed with SIGKILL (no cleanup code runs then).
Elsewhere it is a no-op. Used by the demo's services and by the Rerun viewers etpo starts.
"""

from __future__ import annotations

import ctypes
import signal
import sys

__all__ = ["die_with_parent"]

_PR_SET_PDEATHSIG = 1
# Resolved before any fork: the pre-exec hook must not import, spawn or allocate much.
_PRCTL = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None


def die_with_parent() -> None:  # runs in the child between fork and exec
    """Ask the kernel to send this process SIGTERM when its parent dies (Linux; else nothing)."""
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))

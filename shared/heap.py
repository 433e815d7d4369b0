"""Hand memory freed by the process back to the operating system (glibc's ``malloc_trim``).

A burst of short-lived objects -- the observer absorbing a flood of invented plant ids, Zenoh's
sample channel holding its backlog -- is freed once handled, but glibc keeps the freed pages for
reuse, so the resident size stays at the burst's peak. After dropping a lot at once, the observer
asks glibc to return what it can. Elsewhere (musl, macOS) this is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from collections.abc import Callable

__all__ = ["return_free_memory"]


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None


def return_free_memory() -> bool:
    """Return the heap's free pages to the OS; whether anything could be returned (False: not glibc)."""
    trim = _malloc_trim()
    return bool(trim is not None and trim(0))

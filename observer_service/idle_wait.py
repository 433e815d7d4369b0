"""How the observer's main loop waits for its next sample: block at once, or poll the channel first.

Blocking (``recv``) costs nothing while nothing comes, but on a machine whose idle CPUs are slow to wake
(a VM whose vCPUs halt at once: docs/benchmarks.md, "Latency") the wake dominates a lone sample's latency.
Polling (``try_recv``) for up to a spin time first keeps the thread running through short gaps, at the
price of up to one core while samples come closer together than the spin. Pure: any channel with
``try_recv`` and ``recv`` (Zenoh's ``FifoChannel`` handler, or a test's stand-in).
"""

from __future__ import annotations

import math
import time
from typing import Any, Protocol

from etpo.shared.errors import InputError

__all__ = ["MAX_SPIN_US", "SampleChannel", "next_sample", "spin_seconds"]

#: The longest ``--idle-spin`` accepted (1 s of polling).
MAX_SPIN_US = 1e6


def spin_seconds(us: float, flag: str = "--idle-spin") -> float:
    """``us`` microseconds of spin as seconds, or an :class:`InputError` naming ``flag``."""
    if not (math.isfinite(us) and 0 <= us <= MAX_SPIN_US):
        raise InputError(f"{flag} must be between 0 and {MAX_SPIN_US:.0f} us, got {us:g}")
    return us * 1e-6


class SampleChannel(Protocol):
    def try_recv(self) -> Any: ...

    def recv(self) -> Any: ...


def next_sample(channel: SampleChannel, spin_s: float) -> Any:
    """The channel's next item: polled for up to ``spin_s`` seconds (0: not at all), then waited for."""
    if spin_s > 0:
        end = time.perf_counter() + spin_s
        while time.perf_counter() < end:
            item = channel.try_recv()
            if item is not None:
                return item
    return channel.recv()

"""A simulating sensor's own check of the declared state range, sent in order with the samples.

The simulator knows the true state. When it leaves the declared range ``[x_min, x_max]`` (the
three tanks' sector bounds hold only there), the bracket's guarantee is gone from that instant,
whatever the observer can still see. :func:`flag_range_exit` inserts a sample at that instant with
trigger reason ``assumption`` (one of the observer's uncertified reasons): every estimate from it on
is not guaranteed and names it. The sample carries the true output ``C x(t)``, which keeps the
simulator's noise stream, hence its other samples, unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from etpo.shared.assumptions import Failure
from etpo.shared.event_law import TRIGGER_ASSUMPTION, Event
from etpo.shared.sensor_core import SampleSource

__all__ = ["exit_note", "flag_range_exit"]


def exit_note(failure: Failure) -> str:
    """The sensor's ``not_certified_because`` line for a failed declared assumption."""
    detail = f" ({failure.detail})" if failure.detail else ""
    return f"assumption failed: {failure.name} at t = {failure.t:g} s{detail}"


def flag_range_exit(events: Iterable[Event], source: SampleSource, failure: Failure | None) -> Iterator[Event]:
    """``events`` with an ``assumption`` sample at ``failure.t`` (after any event at that time), the
    later ones renumbered by one; ``events`` unchanged when ``failure`` is ``None``."""
    shift, last = 0, -1
    for ev in events:
        if failure is not None and not shift and ev.t > failure.t:
            yield Event(ev.seq, failure.t, source.output_at(failure.t), TRIGGER_ASSUMPTION, -1)
            shift = 1
        yield ev if not shift else Event(ev.seq + shift, ev.t, ev.y, ev.reason, ev.output, ev.u)
        last = ev.seq + shift
    if failure is not None and not shift and failure.t <= source.horizon:
        yield Event(last + 1, failure.t, source.output_at(failure.t), TRIGGER_ASSUMPTION, -1)

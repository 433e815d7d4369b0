"""What the dashboard logs where, how each series looks, and the default blueprint.

The one mapping from quantities to Rerun entity paths (``docs/dashboard.md`` lists it)::

    /plant/x/<state>                 true state x_i(t)              sensor   line
    /plant/y/<output>                true output y_j(t)             sensor   line
    /plant/band/<output>/lo          y_j(t_k)/(1+alpha) - delta     sensor   step (held)
    /plant/band/<output>/hi          beta y_j(t_k) + delta          sensor   step (held)
    /events/y/<output>               y_j(t_k) at each event         sensor   marker
    /events/inter_event_time         t_k - t_{k-1} [s]              sensor   marker
    /events/count/sent               samples sent so far            sensor   step
    /events/count/periodic           a periodic sensor's count      sensor   step
    /events/log                      one line per event (reason)    sensor   text log
    /observer/upper/<state>          upper estimate                 observer line
    /observer/lower/<state>          lower estimate                 observer line
    /observer/mid/<state>            midpoint (upper+lower)/2       observer line
    /observer/received/<output>      y_j(t_k) as received           observer marker
    /observer/count/accepted         samples accepted so far        observer step
    /observer/count/rejected         messages rejected so far       observer step
    /observer/status                 waiting / guaranteed / gap ... observer state change
    /observer/log                    status changes as text         observer text log

Names come from the plant's ``state_names`` / ``output_names``, escaped as entity-path parts.
Every series is on the timeline ``plant_time`` (a duration, seconds of plant time).
Held quantities (band edges, counts) are drawn ``StepAfter``: the value holds until the next
point. The true state and the estimates are continuous in time and drawn as lines.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.model import PositiveSystem

__all__ = [
    "STATUS_COLORS",
    "TIMELINE",
    "WARNING_STATUSES",
    "EntityPaths",
    "build_blueprint",
    "entity_paths",
    "series_styles",
]

#: The timeline every series is logged on (plant time, a duration in seconds).
TIMELINE = "plant_time"

#: Observer status (``etpo.shared.wire`` labels) -> colour in the state timeline (RGBA).
STATUS_COLORS: dict[str, int] = {
    "waiting": 0x9D9D9DFF,
    "guaranteed": 0x54A24BFF,
    "gap": 0xF58518FF,
    "stale": 0xE45756FF,
    "unguaranteed": 0xEECA3BFF,
    "ended": 0x4C78A8FF,
    "unproven": 0xB279A2FF,
}
#: Whether the stream was verified under the plant's key: its own timeline row, never mixed with the status.
STREAM_COLORS: dict[str, int] = {"authenticated": 0x54A24BFF, "unauthenticated": 0xE45756FF}
#: Statuses under which ``lower <= x <= upper`` is not proven (logged as warnings).
WARNING_STATUSES = frozenset({"gap", "stale", "unguaranteed"})

_TRUTH = 0xE0E0E0FF
_UPPER = 0xE45756FF
_LOWER = 0x4C78A8FF
_MID = 0x54A24BFF
_BAND = 0xF58518FF
_SENT = 0xF58518FF
_RECEIVED = 0xB279A2FF
_PERIODIC = 0x9D9D9DFF


@dataclass(frozen=True)
class EntityPaths:
    """Entity paths of one plant; per-state and per-output tuples are in model order."""

    truth_x: tuple[str, ...]
    truth_y: tuple[str, ...]
    band_lo: tuple[str, ...]
    band_hi: tuple[str, ...]
    event_y: tuple[str, ...]
    upper: tuple[str, ...]
    lower: tuple[str, ...]
    mid: tuple[str, ...]
    received_y: tuple[str, ...]
    inter_event: str = "/events/inter_event_time"
    sent: str = "/events/count/sent"
    periodic: str = "/events/count/periodic"
    event_log: str = "/events/log"
    accepted: str = "/observer/count/accepted"
    rejected: str = "/observer/count/rejected"
    status: str = "/observer/status"
    stream: str = "/observer/stream"
    observer_log: str = "/observer/log"


def entity_paths(system: PositiveSystem) -> EntityPaths:
    """The entity paths for ``system``'s states and outputs."""
    import rerun as rr

    xs = [rr.escape_entity_path_part(s) for s in system.state_names]
    ys = [rr.escape_entity_path_part(s) for s in system.output_names]
    return EntityPaths(
        truth_x=tuple(f"/plant/x/{s}" for s in xs),
        truth_y=tuple(f"/plant/y/{s}" for s in ys),
        band_lo=tuple(f"/plant/band/{s}/lo" for s in ys),
        band_hi=tuple(f"/plant/band/{s}/hi" for s in ys),
        event_y=tuple(f"/events/y/{s}" for s in ys),
        upper=tuple(f"/observer/upper/{s}" for s in xs),
        lower=tuple(f"/observer/lower/{s}" for s in xs),
        mid=tuple(f"/observer/mid/{s}" for s in xs),
        received_y=tuple(f"/observer/received/{s}" for s in ys),
    )


def series_styles(paths: EntityPaths, design: Design) -> dict[str, Any]:
    """Static style archetype per entity path (legend name, colour, interpolation, marker)."""
    import rerun as rr

    step = rr.components.InterpolationMode.StepAfter

    def line(name: str, color: int, *, held: bool = False, width: float = 1.5) -> Any:
        return rr.SeriesLines(
            names=[name],
            colors=np.array([color], dtype=np.uint32),
            widths=[width],
            interpolation_mode=step if held else None,
        )

    def marker(name: str, color: int, shape: Any, size: float = 4.0) -> Any:
        return rr.SeriesPoints(
            names=[name], colors=np.array([color], dtype=np.uint32), markers=[shape], marker_sizes=[size]
        )

    system = design.system
    styles: dict[str, Any] = {}
    for i, s in enumerate(system.state_names):
        styles[paths.truth_x[i]] = line(f"{s} true", _TRUTH, width=2.0)
        styles[paths.upper[i]] = line(f"{s} upper", _UPPER)
        styles[paths.lower[i]] = line(f"{s} lower", _LOWER)
        styles[paths.mid[i]] = line(f"{s} midpoint", _MID, width=1.0)
    for j, s in enumerate(system.output_names):
        styles[paths.truth_y[j]] = line(f"{s} true", _TRUTH, width=2.0)
        styles[paths.band_lo[j]] = line(f"{s} band low", _BAND, held=True, width=1.0)
        styles[paths.band_hi[j]] = line(f"{s} band high", _BAND, held=True, width=1.0)
        styles[paths.event_y[j]] = marker(f"{s} sent", _SENT, rr.components.MarkerShape.Circle, 5.0)
        styles[paths.received_y[j]] = marker(f"{s} received", _RECEIVED, rr.components.MarkerShape.Cross, 4.0)
    styles[paths.inter_event] = marker("inter-event time", _SENT, rr.components.MarkerShape.Diamond)
    styles[paths.sent] = line("sent (event-based)", _SENT, held=True, width=2.0)
    styles[paths.periodic] = line("periodic would send", _PERIODIC, held=True, width=2.0)
    styles[paths.accepted] = line("accepted by observer", _RECEIVED, held=True)
    styles[paths.rejected] = line("rejected by observer", _UPPER, held=True)
    styles[paths.status] = rr.StateConfiguration(
        values=list(STATUS_COLORS), colors=np.array(list(STATUS_COLORS.values()), dtype=np.uint32)
    )
    styles[paths.stream] = rr.StateConfiguration(
        values=list(STREAM_COLORS), colors=np.array(list(STREAM_COLORS.values()), dtype=np.uint32)
    )
    return styles


def build_blueprint(paths: EntityPaths, design: Design) -> Any:
    """The default layout: one view per state, the outputs, inter-event times, packets, status.

    Every process of a run sends this same blueprint, so whichever the viewer keeps is the one.
    """
    import rerun.blueprint as rrb

    system = design.system

    def unit(u: str) -> str:
        return f" [{u}]" if u else ""

    # The whole run on the x axis (the viewer's default is a window around the time cursor).
    whole = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())

    def series(name: str, contents: list[str]) -> Any:
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents, axis_x=rrb.TimeAxis(view_range=whole))

    states = [
        series(
            f"{s}{unit(system.state_units[i])}: true, upper, lower, midpoint",
            [paths.truth_x[i], paths.upper[i], paths.lower[i], paths.mid[i]],
        )
        for i, s in enumerate(system.state_names)
    ]
    outputs = [
        series(
            f"{s}{unit(system.output_units[j])}: output, band, events",
            [paths.truth_y[j], paths.band_lo[j], paths.band_hi[j], paths.event_y[j], paths.received_y[j]],
        )
        for j, s in enumerate(system.output_names)
    ]
    inter = series("inter-event time [s]", [paths.inter_event])
    packets = series("packets: event-based vs periodic", [paths.sent, paths.periodic, paths.accepted, paths.rejected])
    status = rrb.StateTimelineView(
        name="observer status / stream",
        origin="/",
        contents=[paths.status, paths.stream],
        time_view=rrb.TimeAxis(view_range=whole),
    )
    log = rrb.TextLogView(name="events and status", origin="/", contents=[paths.event_log, paths.observer_log])
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Grid(*states, grid_columns=min(len(states), 3)),
            rrb.Horizontal(*outputs),
            rrb.Horizontal(inter, packets),
            rrb.Horizontal(status, log),
            row_shares=[3.0, 2.0, 1.5, 1.0],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
    )

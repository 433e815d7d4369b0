"""Zenoh's miss reports name a publisher; the observer maps it to the plant whose samples it sent.

Without a network: the service's item handler is fed samples carrying the source info a Zenoh
sample carries, then miss reports of those publishers (and of one nobody knows).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from stream_helpers import design_fixture, events_fixture, recorded_observer, sample_message, status_message

from etpo.observer_service.service import ITEM_MISS, ITEM_SAMPLE, ITEM_STATUS, ObserverService
from etpo.shared.event_law import Event
from etpo.shared.wire import SensorState

SHARED_FIXTURES = (design_fixture, events_fixture)
SID = 0x80000001


@dataclass(frozen=True)
class _Gid:
    """An ``EntityGlobalId``: the publisher's session (``zid``) and entity number."""

    zid: str
    eid: int


@dataclass(frozen=True)
class _SourceInfo:
    source_id: _Gid


def _service(design: Any, plants: int) -> ObserverService:
    return recorded_observer(design, batched=True, max_plants=plants)


def _feed(svc: ObserverService, design: Any, events: list[Event], plants: int, session: int, eid0: int) -> None:
    """START and the samples of every plant, round robin, each plant's samples from its own publisher."""
    for p in range(plants):
        svc.items.handle((ITEM_STATUS, f"etpo/p{p}/sensor/status", status_message(design, SensorState.START, session),
                          0.0, None))  # fmt: skip
    for ev in events[:4]:
        for p in range(plants):
            src = _SourceInfo(_Gid(f"{p:032x}", eid0))
            svc.items.handle((ITEM_SAMPLE, f"etpo/p{p}/y", sample_message(design, session, ev), 0.0, src), more=True)
    svc.items.flush()


def test_a_miss_report_reaches_the_plant_of_its_publisher_at_any_table_size(design, events: list[Event]) -> None:
    """450 plants: more than the 400 publishers a fixed cap remembered, so the first plants' were forgotten."""
    plants = 450
    svc = _service(design, plants)
    _feed(svc, design, events, plants, SID, eid0=7)
    assert svc.items.batch is not None and svc.items.batch.bulk_samples > 0  # the batch engine mapped them too
    for p in (0, 1, plants - 1):
        svc.items.handle((ITEM_MISS, "", 2, 1.0, _Gid(f"{p:032x}", 7)))
        assert svc.plants[f"p{p}"].zenoh_missed == 2
    assert svc.items.unmapped_misses == 0
    # Must break: a publisher that sent nothing here is no plant's.
    svc.items.handle((ITEM_MISS, "", 3, 1.0, _Gid("f" * 32, 7)))
    assert svc.items.unmapped_misses == 3


def test_a_new_session_maps_its_new_publisher(design, events: list[Event]) -> None:
    svc = _service(design, 2)
    _feed(svc, design, events, 2, SID, eid0=7)
    _feed(svc, design, events, 2, SID + 1, eid0=9)  # the sensors restarted: new sessions, new publishers
    svc.items.handle((ITEM_MISS, "", 1, 1.0, _Gid(f"{0:032x}", 9)))
    assert svc.plants["p0"].zenoh_missed == 1 and svc.items.unmapped_misses == 0

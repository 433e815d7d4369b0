"""What the tests of the observer's per-plant state share: the academic design and its samples,
the sensor's wire messages, and the offline reference estimate.

The fixtures carry ``name=``: a test module imports ``design_fixture`` and ``events_fixture``
(and names them once, e.g. in a tuple, so that the import counts as used) and its tests ask for
``design`` and ``events``.
"""

from __future__ import annotations

import pytest

from etpo.benchmarks.inproc import RecordingSession
from etpo.demo import example_design
from etpo.observer_service.service import ObserverService
from etpo.shared.design_file import Design
from etpo.shared.event_law import Event
from etpo.shared.keys import PlantKeys
from etpo.shared.observer import BracketObserver, Estimate
from etpo.shared.sensor_core import SampleSource
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import SensorState, SensorStatus, encode_sample, encode_sensor_status

__all__ = ["design_fixture", "events_fixture", "offline_estimate", "sample_message", "status_message"]


@pytest.fixture(scope="module", name="design")
def design_fixture() -> Design:
    """The paper's Example 1 (``etpo demo academic``)."""
    return example_design("academic")


@pytest.fixture(scope="module", name="events")
def events_fixture(design: Design) -> list[Event]:
    """Every transmission of ``design``'s scenario, the one at ``t0`` first."""
    return list(SampleSource(design))


def status_message(
    design: Design, state: SensorState, sid: int, last_seq: int = -1, t: float = 0.0, *, certified: bool = True
) -> bytes:
    """A sensor status of session ``sid`` at plant time ``t`` (horizon of the scenario, no wall clock)."""
    status = SensorStatus(sid, state, last_seq, t, design.scenario.horizon, 0.0, 0.0, certified)
    return encode_sensor_status(design.design_id, status)


def sample_message(design: Design, sid: int, ev: Event) -> bytes:
    """The sample ``ev`` of session ``sid`` as the sensor publishes it."""
    return encode_sample(design.design_id, sid, ev)


def offline_estimate(design: Design, events: list[Event], t_end: float) -> Estimate:
    """The reference: a :class:`BracketObserver` fed ``events`` in one process, estimated at ``t_end``."""
    obs = BracketObserver(design)
    for ev in events:
        obs.apply(ev.t, ev.y)
    return obs.estimate(t_end)


def recorded_observer(design: Design, session: RecordingSession | None = None, **kw: object) -> ObserverService:
    """An observer service of ``etpo/*/y`` on a recording session (no network), no telemetry; ``kw``
    overrides the service's settings (default ``publish_rate=0``, ``gap_timeout=30``)."""
    settings: dict[str, object] = {"publish_rate": 0.0, "gap_timeout": 30.0, **kw}
    return ObserverService(
        RecordingSession() if session is None else session,  # type: ignore[arg-type]
        design,
        PlantKeys.for_pattern("etpo/*/y"),
        telemetry=NullTelemetry(),
        stop=StopFlag(),
        **settings,  # type: ignore[arg-type]
    )

"""Sensor-side pieces without a network: the lookahead and the periodic baseline count."""

from __future__ import annotations

import numpy as np
import pytest

from etpo.demo import example_design
from etpo.sensor_service.service import Lookahead, periodic_count
from etpo.shared.errors import InputError
from etpo.shared.event_law import TRIGGER_LOWER, Event
from etpo.shared.sensor_core import SampleSource


def _events(n: int, fail: bool = False):
    for k in range(n):
        yield Event(k, float(k), np.ones(1), TRIGGER_LOWER, 0)
    if fail:
        raise InputError("the event law is firing without bound")


def test_lookahead_yields_every_event_in_order() -> None:
    ahead = Lookahead(_events(1000), depth=8)
    ahead.prime(5.0)
    assert [ev.seq for ev in ahead] == list(range(1000))
    ahead.close()


def test_lookahead_reraises_the_source_error_after_the_events_before_it() -> None:
    ahead = Lookahead(_events(3, fail=True))
    seen = []
    with pytest.raises(InputError, match="without bound"):
        for ev in ahead:
            seen.append(ev.seq)
    assert seen == [0, 1, 2]
    ahead.close()


def test_lookahead_close_stops_a_blocked_producer() -> None:
    ahead = Lookahead(_events(10**9), depth=4)
    ahead.prime(5.0)
    ahead.close()
    assert not ahead._thread.is_alive()


@pytest.mark.parametrize(
    ("horizon", "period", "t", "count"),
    [(400.0, 1.0, None, 401), (10.0, 1.0, None, 11), (10.0, 0.3, None, 34), (10.0, 1.0, 2.5, 3), (10.0, 1.0, 3.0, 4)],
)
def test_periodic_count_matches_the_periodic_policy(horizon, period, t, count) -> None:
    # SampleSource's periodic policy sends at 0, P, 2P, ... <= horizon (the paper's 400 for 400 s
    # excludes t = 0; etpo counts the transmission at t = 0 for both policies).
    assert periodic_count(horizon, period, t) == count


@pytest.mark.parametrize("period", [1.0, 0.3, 0.7])
def test_periodic_count_is_what_the_periodic_sensor_sends(period: float) -> None:
    design = example_design("academic")
    sent = len(list(SampleSource(design, policy="periodic", period=period)))
    assert periodic_count(design.scenario.horizon, period) == sent

"""A lone sample's estimate is put before the turn's bookkeeping, and its bracket is summed as before.

The latency of a lone sample is the time from the channel's ``recv`` to the estimate's put, and the
put itself costs more the later it comes (docs/benchmarks.md, "The lone sample's path"): work that
does not change the estimate -- the plant table's last-heard time, the service's last-sample clock --
runs after the put, in the same single path. And the scalar bracket (plain loops since then) must give
the floats the ``sum``-of-products form gave, signed zeros included, so estimates stay byte-identical.
"""

from __future__ import annotations

import itertools
import math
import operator
import random
from typing import Any

import pytest
from stream_helpers import design_fixture, events_fixture, recorded_observer, sample_message, status_message

import etpo.observer_service.service as service_module
from etpo.benchmarks.cases import make_case
from etpo.benchmarks.inproc import CallbackSample, RecordingChannel
from etpo.observer_service.service import ObserverService
from etpo.shared.event_law import Event
from etpo.shared.law_dynamics import dynamics_for
from etpo.shared.wire import SensorState

SID = 0x80000001
SHARED_FIXTURES = (design_fixture, events_fixture)


class _Watch:
    """The service's outlet, noting at each put what the turn's bookkeeping had recorded by then."""

    def __init__(self, svc: ObserverService) -> None:
        self.svc = svc
        self.seen: list[tuple[float, float]] = []  # (the plant's last-heard time, the service's last sample)

    def put(self, state: Any, payloads: list[bytes]) -> None:
        tenant = self.svc.items.table.tenants[state.plant_id]
        self.seen.append((tenant.last_valid, self.svc._last_sample))
        self.svc.put(state, payloads)


def _watched_service(design, batched: bool, monkeypatch) -> tuple[ObserverService, _Watch, RecordingChannel]:
    wall = itertools.count(1000.0)  # every turn at a later wall time
    monkeypatch.setattr(service_module.time, "time", lambda: float(next(wall)))
    svc = recorded_observer(design, batched=batched)
    svc._serving = True
    watch = _Watch(svc)
    svc.items.outlet = watch
    ch = RecordingChannel().attach(svc)
    svc._on_status(CallbackSample("etpo/a/sensor/status", status_message(design, SensorState.START, SID)))
    return svc, watch, ch


def _lone_turns(svc: ObserverService, watch: _Watch, ch: RecordingChannel, design, events: list[Event]) -> list:
    """One turn per sample, each alone in the channel; per turn: what the put saw, and what was recorded after."""
    out = []
    for ev in events:
        ch.sample("etpo/a/y", sample_message(design, SID, ev))
        before = svc._last_sample
        svc._step(ch, ch.try_recv())
        assert not ch.items and svc._idle
        tenant = svc.items.table.tenants["a"]
        out.append((watch.seen[-1], before, (tenant.last_valid, svc._last_sample)))
    return out


def test_a_lone_samples_estimate_is_put_before_the_turns_bookkeeping(design, events: list[Event], monkeypatch) -> None:
    svc, watch, ch = _watched_service(design, True, monkeypatch)
    turns = _lone_turns(svc, watch, ch, design, events[:6])
    assert svc.items.batch is not None and svc.items.batch.bulk_samples == 5  # the first made the plant
    for (heard_at_put, last_at_put), before, (heard_after, last_after) in turns[1:]:
        assert heard_at_put < heard_after  # the plant table was touched after the put ...
        assert last_at_put == before < last_after  # ... and so was the service's last-sample clock
    assert len(svc.session.sent["etpo/a/estimate"]) >= 6  # type: ignore[attr-defined]


def test_the_full_path_records_the_sample_before_its_estimate(design, events: list[Event], monkeypatch) -> None:
    """The counter-case: the full path (``--engine sequential``) touches the plant table while it
    validates the sample, before it publishes, so the check above would see it -- it can fail."""
    svc, watch, ch = _watched_service(design, False, monkeypatch)
    turns = _lone_turns(svc, watch, ch, design, events[:4])
    assert svc.items.batch is None
    assert all(heard_at_put == heard_after for (heard_at_put, _), _b, (heard_after, _a) in turns[1:])


def _reference_bracket(rows: Any, q: list[float]) -> list[float]:
    """The form of the bracket before: ``sum`` of each row's products, from int 0, in column order."""
    return [sum(map(operator.mul, (m for _, m in row), (q[j] for j, _ in row))) for row in rows]


@pytest.mark.parametrize("seed", [0, 1])
def test_the_scalar_bracket_gives_the_floats_of_the_sum_of_products(seed: int) -> None:
    dyn = dynamics_for(make_case("three_tank", 0.5).design)
    rows = dyn._V_rows
    rng = random.Random(seed)
    choices = [0.0, -0.0, 1e-300, -1e-300, 1e300]
    for _ in range(2000):
        q = [rng.choice([rng.uniform(-50.0, 50.0), *choices]) for _ in range(len(rows))]
        got, want = dyn.bracket(q), _reference_bracket(rows, q)
        assert got == want
        assert [math.copysign(1.0, v) for v in got] == [math.copysign(1.0, v) for v in want]  # signed zeros too


def test_a_summation_that_differs_from_the_sum_of_products_is_caught() -> None:
    """The counter-case: a compensated sum (``math.fsum``) gives other floats for some state, which the
    comparison above sees."""
    dyn = dynamics_for(make_case("three_tank", 0.5).design)
    rows = dyn._V_rows
    rng = random.Random(3)
    differs = False
    for _ in range(2000):
        q = [rng.uniform(-50.0, 50.0) for _ in range(len(rows))]
        fsum = [math.fsum(m * q[j] for j, m in row) for row in rows]
        differs |= fsum != _reference_bracket(rows, q)
    assert differs

"""The observer's batch engine publishes what the full path publishes, message by message.

Equivalence is checked against the service without the engine (``batched=False``: every sample
through ``PlantState.on_sample``) fed the same queue items: same estimates (times, sequence
numbers, statuses exactly; vectors to 1e-12 relative), same counters and summaries, for in-order
streams of several plants, gaps, duplicates, garbage, new sessions and a real-time grid,
whatever the batch boundaries, and for samples alone in the sample channel (batches of one).
"""

from __future__ import annotations

import itertools
import queue
import time
import types
from typing import Any

import msgpack
import numpy as np
import pytest
from sim_helpers import example1, three_tank

from etpo.benchmarks.feed import encode_events, status_payload, synthetic_events
from etpo.benchmarks.inproc import RecordingChannel, RecordingSession
from etpo.observer_service import service as service_module
from etpo.observer_service.service import ObserverService
from etpo.shared.design_file import Design
from etpo.shared.event_law import TRIGGER_PERIODIC, Event
from etpo.shared.keys import PlantKeys
from etpo.shared.law_dynamics import dynamics_for
from etpo.shared.shutdown import StopFlag
from etpo.shared.telemetry import NullTelemetry
from etpo.shared.wire import SensorState, decode_estimate, encode_sample

_SAMPLE, _STATUS, _ALIVE = 0, 1, 2
SESSION = 0x80000001


BATCHED, FULL = True, False


def _service(batched: bool, design: Design, publish_rate: float = 0.0) -> tuple[ObserverService, RecordingSession]:
    session = RecordingSession()
    svc = ObserverService(
        session,
        design,
        PlantKeys.for_pattern("etpo/*/y"),
        publish_rate=publish_rate,
        gap_timeout=30.0,
        telemetry=NullTelemetry(),
        stop=StopFlag(),
        batched=batched,
    )
    return svc, session


def _tank() -> Design:
    return three_tank(L=[[0.0], [0.01152072], [0.0070921]])


def _items(design: Design, plants: int, count: int, seed: int) -> list[tuple[int, str, Any, float, Any]]:
    """START, interleaved samples of every plant, END at the horizon (as a sensor sends them)."""
    items: list[tuple[int, str, Any, float, Any]] = []
    streams = [synthetic_events(design, count, seed=seed + p) for p in range(plants)]
    horizon = max(ev[-1].t for ev in streams) + 1.0
    for p in range(plants):
        start = status_payload(design, SESSION + p, SensorState.START, -1, 0.0, horizon)
        items.append((_STATUS, f"etpo/p{p}/sensor/status", start, 0.0, None))
        items.append((_ALIVE, PlantKeys.for_plant(f"p{p}").alive_session(SESSION + p), True, 0.0, None))
    payloads = [encode_events(design, SESSION + p, evs) for p, evs in enumerate(streams)]
    for k in range(count):
        for p in range(plants):
            items.append((_SAMPLE, f"etpo/p{p}/y", payloads[p][k], 0.0, None))
    for p in range(plants):
        end = status_payload(design, SESSION + p, SensorState.END, count - 1, horizon, horizon)
        items.append((_STATUS, f"etpo/p{p}/sensor/status", end, 0.0, None))
    return items


def _run(
    batched: bool, design: Design, items: list, cuts: set[int], publish_rate: float = 0.0
) -> tuple[ObserverService, RecordingSession]:
    """Feed ``items`` as the service's loop does: arrived in chunks (split at ``cuts``), each handed on in one turn."""
    svc, session = _service(batched, design, publish_rate)
    bounds = [0, *sorted(c for c in cuts if 0 < c < len(items)), len(items)]
    q: queue.SimpleQueue[Any] = queue.SimpleQueue()
    for a, b in itertools.pairwise(bounds):
        for item in items[a:b]:
            q.put(item)
        _drain(q, lambda item: svc.items.handle(item, more=not q.empty()))
    return svc, session


def _drain(q: queue.SimpleQueue[Any], handle: Any) -> None:
    """Hand every item of ``q`` to ``handle``, as the main loop's turn does."""
    while True:
        try:
            item = q.get_nowait()
        except queue.Empty:
            return
        handle(item)


def _assert_same(design: Design, a: RecordingSession, b: RecordingSession) -> None:
    assert a.sent.keys() == b.sent.keys()
    for key, msgs in a.sent.items():
        other = b.sent[key]
        assert len(msgs) == len(other), key
        for x, y in zip(msgs, other, strict=True):
            mx = decode_estimate(x, design_id=design.design_id, n_states=design.system.n)
            my = decode_estimate(y, design_id=design.design_id, n_states=design.system.n)
            assert (mx.session, mx.seq, mx.t, mx.status) == (my.session, my.seq, my.t, my.status)
            for u, v in ((mx.upper, my.upper), (mx.lower, my.lower), (mx.midpoint, my.midpoint)):
                np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-15)


def _summaries_equal(slow: ObserverService, fast: ObserverService) -> None:
    a, b = slow.summary(), fast.summary()
    assert a.pop("batch") is None and b.pop("batch") is not None
    for s in (a, b):
        s.pop("wall_seconds")
    for plant in a["plants"].values():
        plant.pop("final")
    for plant in b["plants"].values():
        plant.pop("final")
    assert a == b


@pytest.mark.parametrize("plants", [1, 5])
def test_in_order_streams_are_applied_in_bulk_and_publish_what_the_full_path_publishes(plants: int) -> None:
    design = _tank()
    items = _items(design, plants, 200, seed=3)
    cuts = set(range(0, len(items), 37))
    slow, s_pub = _run(FULL, design, items, set())
    fast, f_pub = _run(BATCHED, design, items, cuts)
    assert fast.items.batch is not None
    _assert_same(design, s_pub, f_pub)
    _summaries_equal(slow, fast)
    # Everything after each plant's first sample was hot.
    assert fast.items.batch.bulk_samples == plants * 199 and fast.items.batch.full_samples == plants
    for plant in fast.summary()["plants"].values():
        assert plant["status"] == "ended" and plant["applied"] == 200


def _disturbed_items(design: Design) -> tuple[list[tuple[int, str, Any, float, Any]], list[int]]:
    """Three plants' streams (and the indices of their samples before the changes below): two
    samples of plant 0 swapped (a gap that the next one fills), one duplicated, garbage and a
    sample of another design for plant 1, and a new session replacing plant 2's."""
    items = _items(design, 3, 60, seed=11)
    samples = [i for i, it in enumerate(items) if it[0] == _SAMPLE]
    a, b = samples[30], samples[33]
    items[a], items[b] = items[b], items[a]
    items.insert(samples[40], items[samples[20]])
    items.insert(samples[45], (_SAMPLE, "etpo/p1/y", b"\x93\x01\x02", 0.0, None))
    foreign = encode_sample("0123456789abcdef", SESSION + 1, Event(7, 1.0, np.array([0.1]), TRIGGER_PERIODIC))
    items.insert(samples[50], (_SAMPLE, "etpo/p1/y", foreign, 0.0, None))
    fresh = encode_events(design, SESSION + 99, synthetic_events(design, 10, seed=5))
    at = samples[55]
    for k, payload in enumerate(fresh):
        items.insert(at + k, (_SAMPLE, "etpo/p2/y", payload, 0.0, None))
    return items, samples


def test_gaps_duplicates_garbage_and_a_new_session_fall_back_in_order() -> None:
    design = example1(0.3)
    items, _ = _disturbed_items(design)
    rng = np.random.default_rng(0)
    for trial in range(3):
        cuts = set(rng.choice(len(items), size=20 * trial + 1, replace=False).tolist())
        slow, s_pub = _run(FULL, design, items, set())
        fast, f_pub = _run(BATCHED, design, items, cuts)
        _assert_same(design, s_pub, f_pub)
        _summaries_equal(slow, fast)
        assert fast.items.batch.full_samples > 0 and fast.items.batch.bulk_samples > 0
    rejected = fast.summary()["plants"]["p1"]["received"]
    assert rejected["garbage"] == 1 and rejected["design"] == 1


def test_a_grid_of_estimates_is_published_exactly_as_the_service_does() -> None:
    design = example1(0.3)
    items = _items(design, 2, 80, seed=2)
    slow, s_pub = _run(FULL, design, items, set(), publish_rate=3.0)
    fast, f_pub = _run(BATCHED, design, items, set(range(0, len(items), 9)), publish_rate=3.0)
    _assert_same(design, s_pub, f_pub)
    _summaries_equal(slow, fast)
    assert (
        fast.items.batch.bulk_samples > 0 and fast.items.batch.full_samples > 0
    )  # samples with a grid point before them are slow


@pytest.fixture
def frozen_wall(monkeypatch: pytest.MonkeyPatch) -> None:
    """The main loop stamps the samples it takes with ``time.time()``; the reference items carry 0."""
    clock = types.SimpleNamespace(time=lambda: 0.0, perf_counter=time.perf_counter, monotonic=time.monotonic)
    monkeypatch.setattr(service_module, "time", clock)


def _run_alone(design: Design, items: list, publish_rate: float = 0.0) -> tuple[ObserverService, RecordingSession]:
    """Each sample alone in the sample channel, taken by the main loop's turn as ``recv`` returns it
    (a batch of one when its plant is followed); everything else through the main loop's handler."""
    svc, session = _service(BATCHED, design, publish_rate)
    channel = RecordingChannel().attach(svc)
    for item in items:
        if item[0] == _SAMPLE:
            channel.sample(item[1], item[2])
            svc._step(channel, channel.try_recv())
        else:
            svc.items.handle(item)
        svc.items.flush()
    return svc, session


def _summaries_equal_alone(slow: ObserverService, fast: ObserverService) -> None:
    a, b = slow.summary(), fast.summary()
    a.pop("batch"), b.pop("batch")
    for s in (a, b):
        s.pop("wall_seconds")
        # The main loop's turn asks the sensors' caches (the shell's count); the reference's drain does not.
        s.pop("history_queries")
    for plant in (*a["plants"].values(), *b["plants"].values()):
        plant.pop("final")
    assert a == b
    assert fast.items.internal_errors == 0


@pytest.mark.parametrize("plants", [1, 3])
@pytest.mark.usefixtures("frozen_wall")
def test_samples_alone_in_the_channel_are_batches_of_one_and_publish_what_the_full_path_publishes(plants: int) -> None:
    design = _tank()
    items = _items(design, plants, 150, seed=5)
    slow, s_pub = _run(FULL, design, items, set())
    fast, f_pub = _run_alone(design, items)
    _assert_same(design, s_pub, f_pub)
    _summaries_equal_alone(slow, fast)
    # Per plant: the first sample takes the full path (the plant is not followed yet), every
    # later one is a batch of one.
    assert fast.items.batch.full_samples == plants
    assert fast.items.batch.bulk_samples == plants * 149


@pytest.mark.usefixtures("frozen_wall")
def test_anything_the_main_loop_handles_in_between_is_seen_by_the_next_batch_of_one() -> None:
    """Gaps, duplicates, garbage, another design's sample, a new session, statuses between
    samples alone in the channel: each batch starts from the plant state as it is now."""
    design = example1(0.3)
    items, samples = _disturbed_items(design)
    # A status of plant 0 in the middle of its stream (a repeated START: handled by the main loop).
    start = next(it for it in items if it[0] == _STATUS and it[1].startswith("etpo/p0/"))
    items.insert(samples[25], start)
    slow, s_pub = _run(FULL, design, items, set())
    fast, f_pub = _run_alone(design, items)
    _assert_same(design, s_pub, f_pub)
    _summaries_equal_alone(slow, fast)
    assert fast.items.batch.bulk_samples > 0 and fast.items.batch.full_samples > 3
    rejected = fast.summary()["plants"]["p1"]["received"]
    assert rejected["garbage"] == 1 and rejected["design"] == 1


@pytest.mark.usefixtures("frozen_wall")
def test_batches_of_one_with_a_grid_of_estimates_publish_what_the_full_path_publishes() -> None:
    design = example1(0.3)
    items = _items(design, 2, 80, seed=2)
    slow, s_pub = _run(FULL, design, items, set(), publish_rate=3.0)
    fast, f_pub = _run_alone(design, items, publish_rate=3.0)
    _assert_same(design, s_pub, f_pub)
    _summaries_equal_alone(slow, fast)
    assert (
        fast.items.batch.bulk_samples > 0 and fast.items.batch.full_samples > 2
    )  # samples with a grid point before them are slow


def _cyclic_design() -> Design:
    """A Metzler ``A - L C`` with a complex pair of eigenvalues: the scan runs in complex modal coordinates."""
    from sim_helpers import design_of

    A = np.array([[-2.0, 0.0, 1.0], [1.0, -2.0, 0.0], [0.0, 1.0, -2.0]])
    return design_of(A, np.array([[1.0, 0.0, 0.0]]), np.array([[0.5], [0.0], [0.0]]), np.array([1.0, 0.5, 0.2]))


@pytest.mark.usefixtures("frozen_wall")
def test_batches_of_every_size_and_of_one_agree_for_a_complex_spectrum() -> None:
    """Batches of every size, then batches of one, for a design whose modal
    coordinates are complex."""
    design = _cyclic_design()
    assert np.iscomplexobj(dynamics_for(design).flow.modal[0])  # type: ignore[index]
    items = _items(design, 2, 120, seed=8)
    slow, s_pub = _run(FULL, design, items, set())
    cuts = {0, 5, 6, 7, 30, 31, 90, 91, 92, 93, 150}
    fast, f_pub = _run(BATCHED, design, items, cuts)
    _assert_same(design, s_pub, f_pub)
    _summaries_equal(slow, fast)
    assert fast.items.batch.bulk_samples > 0
    alone, i_pub = _run_alone(design, items)
    _assert_same(design, s_pub, i_pub)
    _summaries_equal_alone(slow, alone)
    assert alone.items.batch.bulk_samples > 200  # type: ignore[union-attr]


def _unstable_items(design: Design) -> list[tuple[int, str, Any, float, Any]]:
    """START and four samples, the third after a step long enough for e^{0.5 s} to overflow."""
    start = status_payload(design, SESSION, SensorState.START, -1, 0.0, 1e6)
    out: list[tuple[int, str, Any, float, Any]] = [(_STATUS, "etpo/p0/sensor/status", start, 0.0, None)]
    for seq, t in enumerate((0.0, 0.5, 2000.0, 2001.0)):
        payload = encode_sample(design.design_id, SESSION, Event(seq, t, np.array([1.0]), TRIGGER_PERIODIC))
        out.append((_SAMPLE, "etpo/p0/y", payload, 0.0, None))
    return out


@pytest.mark.usefixtures("frozen_wall")
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
def test_a_bound_that_overflows_in_a_batch_takes_the_full_path_and_is_labelled() -> None:
    """An unstable ``A - L C`` (an external gain nothing certified): the batch's bracket
    overflows; the sample must still be applied, and its estimate labelled, as the reference
    does -- in the callback and at the end of a main-loop turn alike."""
    from sim_helpers import design_of

    design = design_of(np.array([[0.5, 0.0], [1.0, -1.0]]), np.array([[0.0, 1.0]]), np.zeros((2, 1)), np.ones(2))
    items = _unstable_items(design)
    slow, s_pub = _run(FULL, design, items, set())
    assert slow.summary()["plants"]["p0"]["status"] == "unguaranteed"
    for fast, f_pub in (_run_alone(design, items), _run(BATCHED, design, items, {3, 4})):
        assert fast.items.internal_errors == 0
        # Statuses straight from the bytes: decode_estimate refuses the non-finite bound itself.
        statuses = [msgpack.unpackb(m)[5] for m in f_pub.sent["etpo/p0/estimate"]]
        assert statuses == [msgpack.unpackb(m)[5] for m in s_pub.sent["etpo/p0/estimate"]]
        assert fast.summary()["plants"]["p0"]["applied"] == 4


@pytest.mark.usefixtures("frozen_wall")
def test_negative_zero_time_is_published_as_the_reference_publishes_it() -> None:
    design = example1(0.3)
    start = status_payload(design, SESSION, SensorState.START, -1, 0.0, 10.0)
    items: list[tuple[int, str, Any, float, Any]] = [(_STATUS, "etpo/p0/sensor/status", start, 0.0, None)]
    for seq, t in enumerate((0.0, 0.0, -0.0, -0.0)):
        payload = encode_sample(design.design_id, SESSION, Event(seq, t, np.array([0.5]), TRIGGER_PERIODIC))
        items.append((_SAMPLE, "etpo/p0/y", payload, 0.0, None))
    _, s_pub = _run(FULL, design, items, set())
    fast, f_pub = _run_alone(design, items)
    assert fast.items.batch.bulk_samples > 0
    assert f_pub.sent == s_pub.sent  # byte for byte: no propagation happened (t does not move)


def test_a_design_beyond_the_fixarray_layouts_takes_the_service_s_path() -> None:
    """16 states: the batch encoder's ``0x90 | n`` header would be a msgpack fixstr."""
    from sim_helpers import design_of, random_metzler_hurwitz

    rng = np.random.default_rng(16)
    A = random_metzler_hurwitz(rng, 16)
    C = np.zeros((1, 16))
    C[0, 0] = 1.0
    design = design_of(A, C, np.zeros((16, 1)), rng.uniform(0.1, 1.0, 16))
    items = _items(design, 1, 30, seed=2)
    _, s_pub = _run(FULL, design, items, set())
    fast, f_pub = _run(BATCHED, design, items, {10, 20})
    assert fast.items.batch is None
    _assert_same(design, s_pub, f_pub)  # every estimate decodes, as the reference's


def test_a_failing_batch_is_counted_and_the_item_that_flushed_it_is_still_handled() -> None:
    design = _tank()
    items = _items(design, 2, 30, seed=3)
    svc, _ = _service(BATCHED, design)
    assert svc.items.batch is not None
    encode = svc.items.batch.encoder.encode
    calls = {"n": 0}

    def flaky(*args: Any, **kwargs: Any) -> list[bytes]:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("injected bug in the batch encoder")
        return encode(*args, **kwargs)

    svc.items.batch.encoder.encode = flaky  # type: ignore[method-assign]
    q: queue.SimpleQueue[Any] = queue.SimpleQueue()
    for item in items:  # everything arrived at once, then drained as the main loop does
        q.put(item)
    _drain(q, lambda item: svc.items.handle(item, more=not q.empty()))
    svc.items.flush()
    assert svc.items.internal_errors == 1
    # The samples of the failed batch are lost (a gap), but the END statuses that followed were
    # handled: without them the plants would still say "guaranteed".
    assert {p["status"] for p in svc.summary()["plants"].values()} == {"gap"}

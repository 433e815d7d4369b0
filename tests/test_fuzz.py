"""Fuzzing the observer's input: >= 100,000 random and mutated payloads in-process, a few
thousand more through a running ``etpo observer`` (issue 8).

In-process, every payload goes through :meth:`PlantState.on_sample` (decoder, stream checks and,
when it is valid, the observer itself) or :meth:`PlantState.on_status`; each must either be
accepted or be counted under exactly one reason of :data:`REJECT_REASONS`, and nothing may
raise. Hypothesis draws the structure of the messages (types, ranges, edge values) and a seed;
each example then derives a batch of mutations from the seed (see ``tests/fuzzing.py``), which
keeps 100,000 payloads well under a minute.
"""

from __future__ import annotations

import random
import time
from collections import Counter
from pathlib import Path

import msgpack
import pytest
import zenoh
from fault_lab import Lab
from fuzzing import mutations, random_value, sample_fields
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stream_helpers import offline_estimate

from etpo.demo import example_design
from etpo.observer_service.state import PlantState
from etpo.observer_service.validation import REJECT_REASONS
from etpo.shared.design_file import save_design
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import (
    PROTOCOL_VERSION,
    EstimateStatus,
    SensorState,
    SensorStatus,
    WireError,
    decode_estimate,
    design_id_bytes,
    encode_sample,
    encode_sensor_status,
)

SID = 0x80000001
#: Payloads per Hypothesis example, and examples: 2,100 x 48 = 100,800 sample payloads.
BATCH = 48
EXAMPLES = 2_100
_STATE: dict[str, object] = {}


@pytest.fixture(scope="module")
def design():
    return example_design("academic")


@pytest.fixture(scope="module")
def tally():
    """Totals over every Hypothesis example of the in-process test."""
    counts: Counter[str] = Counter()
    yield counts
    # Checked after all examples ran: the promised number of payloads, each under one reason.
    assert counts["payloads"] >= 100_000, counts
    print(f"\nfuzz: {counts['payloads']} sample payloads, outcomes {dict(counts)}")


def _plant(design) -> PlantState:
    plant = PlantState("fz", design, publish_rate=5.0, gap_timeout=0.5)
    st_ = SensorStatus(SID, SensorState.START, -1, 0.0, design.scenario.horizon, 0.0, 0.0, True)
    plant.on_status(encode_sensor_status(design.design_id, st_), 0.0)
    plant.on_alive(True, SID)
    return plant


_floats = st.one_of(
    st.floats(min_value=0.0, max_value=20.0),
    st.sampled_from([0.0, 1e-300, 5e-324, 10.0, 10.000000001, 1e308, float("inf"), float("nan"), -0.0, -1.0]),
)


@settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    seed=st.integers(0, 2**32 - 1),
    session=st.sampled_from([SID, SID + 1, 0, 2**32 - 1]),
    seq=st.one_of(st.integers(0, 40), st.integers(0, 2**64 - 1)),
    t=_floats,
    y=st.lists(_floats, min_size=0, max_size=3),
    reason=st.integers(-2, 8),
    output=st.integers(-3, 3),
)
def test_100k_random_and_mutated_samples_never_crash_and_are_all_counted(
    design, tally, seed, session, seq, t, y, reason, output
) -> None:
    plant = _STATE.get("plant")
    if plant is None or tally["payloads"] % 5_000 < BATCH:  # a fresh plant now and then
        plant = _STATE["plant"] = _plant(design)
    assert isinstance(plant, PlantState)
    rng = random.Random(seed)
    did = design_id_bytes(design.design_id)
    fields = sample_fields(did, session, seq, t, y)
    fields[6], fields[7] = reason, output
    valid = [
        sample_fields(did, SID, k, 0.37 * k, [abs(rng.gauss(1.0, 0.5))])
        for k in range(plant.counts["accepted"], plant.counts["accepted"] + 3)
    ]
    structs = [fields, *valid]
    base = [msgpack.packb(f, use_bin_type=True) for f in structs]
    payloads = [*base, *mutations(rng, base, structs, BATCH - len(base))]
    now = time.time()
    for p in payloads:
        before = sum(plant.counts.values())
        verdict, _ = plant.on_sample(p, now)
        after = sum(plant.counts.values())
        assert after == before + 1, (p, verdict)  # exactly one outcome per payload
        outcome = "accepted" if verdict.reason is None else verdict.reason
        assert outcome == "accepted" or outcome in REJECT_REASONS, outcome
        tally[outcome] += 1
        tally["payloads"] += 1
    plant.tick(now + 1.0)  # gives up gaps: the waiting samples go through the observer too
    assert set(plant.counts) <= {"accepted", *REJECT_REASONS}


def test_random_and_mutated_status_and_estimate_payloads_never_crash(design) -> None:
    """20,000 status payloads to the observer and 20,000 estimates to their decoder."""
    rng = random.Random(8)
    did = design_id_bytes(design.design_id)
    plant = _plant(design)
    events = list(SampleSource(design))
    status_fields = [
        [PROTOCOL_VERSION, did, SID + k, k % 3, k - 1, 0.5 * k, 10.0, 1.0, 1e9, True, b""] for k in range(5)
    ]
    status_base = [msgpack.packb(f, use_bin_type=True) for f in status_fields]
    outcomes: Counter[str] = Counter()
    for k, p in enumerate(mutations(rng, status_base, status_fields, 20_000)):
        rejected = sum(plant.status_rejected.values())
        plant.on_status(p, float(k))
        outcomes["rejected" if sum(plant.status_rejected.values()) == rejected + 1 else "accepted"] += 1
        if k % 50 == 0:  # samples in between, so statuses meet sessions in every state
            plant.on_sample(encode_sample(design.design_id, plant.session_id or SID, events[k % len(events)]), k)
        plant.tick(float(k))
    assert set(plant.status_rejected) <= set(REJECT_REASONS)
    assert outcomes["rejected"] > 15_000 and outcomes["accepted"] > 100, outcomes
    est_fields = [[PROTOCOL_VERSION, did, SID, k, 0.1 * k, 5, 0, [1.0, 2.0], [0.5, 1.0], [0.75, 1.5]] for k in range(4)]
    est_base = [msgpack.packb(f, use_bin_type=True) for f in est_fields]
    reasons: Counter[str] = Counter()
    for p in mutations(rng, est_base, est_fields, 20_000):
        try:
            decode_estimate(p, design_id=design.design_id, n_states=2)
            reasons["ok"] += 1
        except WireError as exc:
            reasons[exc.reason] += 1
    assert sum(reasons.values()) == 20_000 and reasons["ok"] > 100
    assert set(reasons) - {"ok"} <= set(REJECT_REASONS), reasons


# -- through the running service -------------------------------------------------------------

NETWORK_PAYLOADS = 3_000


@pytest.mark.network
def test_thousands_of_bad_payloads_through_a_running_observer(design, tmp_path: Path) -> None:
    """A sensor runs; a hostile publisher sends 3,000 fuzz payloads on its key and on other
    plants' keys. The observer survives, counts every one, and ends exactly as offline."""
    design_path = tmp_path / "academic.toml"
    save_design(design, design_path)
    lab = Lab(tmp_path, retry=False)
    try:
        observer = lab.observer("o", design_path, "--plants", "etpo/*/y", "--max-plants", "4")
        sensor = lab.sensor("s", design_path, "--plant-id", "fz", "--speed", "2")
        sensor.wait_for_line("publishing", 30)
        # The observer follows the sensor's session before the flood: without a key, a forged sample of an
        # invented session that came first would be followed instead, and the real START then raise the
        # conflict alarm (tests/test_attacks17.py); this test is about surviving garbage, not that race.
        lab.recorder.wait_for("fz", design, lambda m: m.status == EstimateStatus.GUARANTEED, 30)
        session = lab.session
        rng = random.Random(4)
        did = design_id_bytes(design.design_id)
        foreign = [sample_fields(did, SID + 7, k, 0.3 * k, [1.0]) for k in range(4)]  # never the sensor's session
        base = [msgpack.packb(f, use_bin_type=True) for f in foreign]
        keys = ["etpo/fz/y"] * 6 + ["etpo/other-1/y", "etpo/other-2/y", "etpo/other-3/y", "etpo/other-4/y"]
        keys += ["etpo/-bad/y"]  # the plant chunk is no plant id: counted under "key"
        pubs = {
            k: session.declare_publisher(
                k, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )
            for k in set(keys)
        }
        sent: Counter[str] = Counter()
        for p in mutations(rng, base, foreign, NETWORK_PAYLOADS - 1):
            key = rng.choice(keys)
            pubs[key].put(p)
            sent[key] += 1
        pubs["etpo/fz/y"].put(msgpack.packb(random_value(rng), use_bin_type=True))
        sent["etpo/fz/y"] += 1
        assert sensor.wait(60) == 0, sensor.output
        time.sleep(1.0)  # the last payloads are delivered
        assert observer.stop() == 0, observer.output
        for pub in pubs.values():
            pub.undeclare()
    finally:
        lab.close()
    summary = lab.summary("o")
    real = lab.summary("s")
    counted = sum(sum(p["received"].values()) for p in summary["plants"].values())
    counted += sum(summary["unrouted"].values())
    assert summary["internal_errors"] == 0
    assert counted == NETWORK_PAYLOADS + real["samples_sent"], summary
    fz = summary["plants"]["fz"]
    assert fz["received"]["accepted"] == real["samples_sent"]
    assert (fz["status"], fz["lost"]) == ("ended", 0)
    assert fz["session"] == real["session"] and fz["sessions"] == 1
    ref = offline_estimate(design, list(SampleSource(design)), design.scenario.horizon)
    assert fz["final"]["upper"] == pytest.approx(list(ref.upper), abs=1e-9)
    # Four plant ids fit under --max-plants 4 (fz and three others); the fourth other is refused.
    assert len(summary["plants"]) == 4 and summary["unrouted"].get("capacity", 0) > 0
    assert summary["unrouted"].get("key", 0) == sent["etpo/-bad/y"]
    reasons = {r for p in summary["plants"].values() for r in p["received"]} - {"accepted"}
    assert reasons <= set(REJECT_REASONS)
    print(f"\nnetwork fuzz: {NETWORK_PAYLOADS} payloads; observer counted {counted}; reasons {sorted(reasons)}")

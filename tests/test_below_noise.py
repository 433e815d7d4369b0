"""A reading below what the declared noise allows proves the noise bound wrong; clipping it to 0 (as a
positive output must be) would hide that. The trigger sends it at once as ``assumption``, the offline replay
lists it, and the observer service withdraws the guarantee at that sample. Also here: under the ``periodic``
law a ``late`` sample (an input departure the minimum inter-event time held back) withdraws it too."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from robust_helpers import one_tank_design
from stream_helpers import design_fixture, events_fixture

from etpo.design_tool.replay import replay
from etpo.observer_service.state import PlantState
from etpo.shared.event_law import REASON_NAMES, TRIGGER_ASSUMPTION, TRIGGER_LATE, TRIGGER_PERIODIC, Event
from etpo.shared.plant_file import InputSchedule
from etpo.shared.readings import Reading, ReadingTrigger
from etpo.shared.wire import SensorState, SensorStatus, encode_sample, encode_sensor_status

_FIXTURES = (design_fixture, events_fixture)

H, T_END = 0.5, 20.0


def _tank():
    """``x' = -x + u``, noise 0.01, no input: the level decays from the prior box towards 0."""
    return one_tank_design(0.0, H, T_END, InputSchedule.constant(np.array([0.0]), 1))


def _readings(at: float | None, value: float) -> list[Reading]:
    """The true level ``4 e^{-t}`` every ``H``, with the reading at ``t = at`` replaced by ``value``."""
    ts = np.arange(0.0, T_END + 1e-9, H)
    return [Reading(t, np.array([value if t == at else 4.0 * np.exp(-t)]), np.array([0.0])) for t in ts]


def _reasons(trigger: ReadingTrigger, ys: list[float]) -> list[str | None]:
    out = []
    for k, y in enumerate(ys):
        ev = trigger.offer(Reading(float(k), np.array([y]), None))
        out.append(None if ev is None else REASON_NAMES[ev.reason])
    return out


def test_a_reading_below_minus_v_abs_is_sent_as_an_assumption_and_one_within_the_noise_is_only_clipped() -> None:
    d = _tank()
    trig = ReadingTrigger(d.law, 1, 1, noise=d.uncertainty)
    assert _reasons(trig, [1.0, 0.5, -0.005, -0.3, 0.4]) == ["initial", None, None, "assumption", None]
    assert (trig.stats.clipped, trig.stats.below_noise, trig.stats.first_below_noise_at) == (2, 1, 3.0)
    # Without the declared noise the trigger cannot tell: the old behaviour, which hid it.
    plain = ReadingTrigger(d.law, 1, 1)
    assert _reasons(plain, [1.0, 0.5, -0.005, -0.3, 0.4]) == ["initial", None, None, None, None]
    # A reading at the sensor's bottom is a saturated one, not a noise violation; below it, it is.
    bottom = replace(d.uncertainty, y_min=np.array([-0.3]))
    assert _reasons(ReadingTrigger(d.law, 1, 1, noise=bottom), [1.0, -0.3, -0.2]) == ["initial", None, "assumption"]


def test_the_replay_withdraws_the_guarantee_where_the_clipped_reading_proves_nothing_wrong() -> None:
    """Near zero the clipped reading (0) fits the bracket, so nothing else would catch the violation."""
    d = _tank()
    clean = replay(d, _readings(None, 0.0), period=H)
    assert clean.guaranteed and clean.output_coverage == 1.0
    bad = replay(d, _readings(15.0, -0.2), period=H)
    names = [f["name"] for f in bad.failed_assumptions()]
    assert names == ["noise bound v_abs (a reading below -v_abs)"], names  # the only evidence
    assert not bad.guaranteed and bad.output_coverage == 1.0
    assert [ev.t for ev in bad.events if ev.reason == TRIGGER_ASSUMPTION] == [15.0]


def _status(design, sid: int, state: SensorState, last: int = -1) -> bytes:
    return encode_sensor_status(design.design_id, SensorStatus(sid, state, last, 0.0, design.scenario.horizon, 0.0,
                                                               1000.0, True))  # fmt: skip


def test_the_observer_service_withdraws_the_guarantee_at_an_assumption_sample(design, events: list[Event]) -> None:
    p = PlantState("p", design, publish_rate=0.0, gap_timeout=30.0)
    sid = 0x80000001
    p.on_status(_status(design, sid, SensorState.START), 0.0)
    for ev in events[:4]:
        p.on_sample(encode_sample(design.design_id, sid, ev), 0.0)
    assert p.summary()["guaranteed"]
    flag = events[4]
    p.on_sample(encode_sample(design.design_id, sid, Event(flag.seq, flag.t, flag.y, TRIGGER_ASSUMPTION, -1)), 0.0)
    assert not p.summary()["guaranteed"] and "assumption" in p.summary()["not_guaranteed_because"]


def test_under_the_periodic_law_a_late_sample_withdraws_the_guarantee(design, events: list[Event]) -> None:
    """The periodic law keeps no band, but its observer holds the input within its input band: a late sample
    (an input departure the minimum inter-event time held back) breaks that; a periodic sample does not."""
    periodic = replace(design, law=replace(design.law, kind="periodic", period=1.0))
    assert periodic.design_id != design.design_id
    sid = 0x80000001
    out = {}
    for reason in (TRIGGER_PERIODIC, TRIGGER_LATE):
        p = PlantState("p", periodic, publish_rate=0.0, gap_timeout=30.0)
        p.on_status(_status(periodic, sid, SensorState.START), 0.0)
        for ev in events[:4]:
            p.on_sample(
                encode_sample(periodic.design_id, sid, Event(ev.seq, ev.t, ev.y, reason if ev.seq else ev.reason, -1)),
                0.0,
            )
        out[REASON_NAMES[reason]] = p.summary()["guaranteed"]
    assert out == {"periodic": True, "late": False}

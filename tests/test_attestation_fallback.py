"""Past the sensor's last attestation, a law that carries the open-loop bracket publishes that bracket:
it needs no silence, so it stays guaranteed when the sensor stops checking, and the driven bracket it
replaces would not (shared/observer.py ``BracketObserver.estimate``)."""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm
from sim_helpers import example1

from etpo.shared.observer import BracketObserver
from etpo.shared.sensor_core import SampleSource


def _after_two_samples(law: dict) -> BracketObserver:
    d = example1().with_law(**law)
    obs = BracketObserver(d)
    src = SampleSource(d)
    events = list(src)[:2]
    for ev in events:
        obs.apply(ev.t, ev.y)
    return obs


def test_past_the_attestation_the_open_loop_bracket_holds_a_state_the_silent_band_would_exclude() -> None:
    obs = _after_two_samples({"kind": "predictive", "abs_threshold": 0.004})
    assert obs.guaranteed_without_attestation
    t_att, t = obs.t, obs.t + 2.0
    A = obs.design.system.dense_A()
    # A state consistent with everything the sensor proved up to t_att, whose output then leaves the band
    # while nobody checks: the upper edge of the attested bracket, run by the plant's own model.
    start = obs.estimate(t_att).upper
    x_t = expm(A * (t - t_att)) @ start
    obs.checked_until = t_att
    fallback = obs.estimate(t)
    assert np.all(fallback.lower <= x_t + 1e-12) and np.all(x_t <= fallback.upper + 1e-12)
    # The must-break case: the driven bracket, as if the silence had been checked, excludes it.
    obs.checked_until = math.inf
    driven = obs.estimate(t)
    assert not (np.all(driven.lower <= x_t + 1e-12) and np.all(x_t <= driven.upper + 1e-12))
    # Before the attestation the driven (tighter) bracket is published either way.
    obs.checked_until = t_att
    inside = obs.estimate(t_att)
    obs.checked_until = math.inf
    np.testing.assert_array_equal(inside.upper, obs.estimate(t_att).upper)


def test_the_papers_law_carries_no_open_loop_bracket_and_still_needs_its_attestations() -> None:
    obs = _after_two_samples({"kind": "relative", "alpha": 0.3, "beta": 1.5})
    assert not obs.guaranteed_without_attestation and not obs.beyond_attestation(obs.t + 1.0)

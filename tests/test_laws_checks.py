"""Every law under a sampled monitor goes through the one check-time path: a check that sent nothing cuts
the bracket to that law's band (the predictive band at the prediction the sensor's replica checked), the
periodic law (no band) is never cut, and the reading trigger's batch path keeps each law's own rule."""

from __future__ import annotations

import numpy as np
import pytest
from robust_helpers import interval_design
from scipy.linalg import expm

from etpo.shared.design_file import EventLawConfig
from etpo.shared.law_dynamics import check_period
from etpo.shared.observer import BracketObserver
from etpo.shared.predictive import replica_for
from etpo.shared.readings import Reading, ReadingTrigger
from etpo.shared.uncertainty import Uncertainty

pytestmark = pytest.mark.filterwarnings("ignore:.*not observable:UserWarning")

A = np.array([[-3.0, 0.0], [1.0, -1.0]])
C = np.array([[1.0, 0.0]])


def _design(law: dict, *, period: float = 1.0, w_hi: float = 1.0, a: np.ndarray = A, x0: tuple = (10.0, 3.0)):
    z, inf = np.zeros(2), np.full(1, np.inf)
    bounds = Uncertainty(a, a, np.zeros((2, 1)), np.zeros((2, 1)), z, np.array([w_hi, 0.0]), z[:1], z[:1], -inf, inf,
                         sample_period=period, x_max=np.full(2, 20.0))  # fmt: skip
    start = (np.array([0.0]), np.zeros(2), np.array([12.0, 4.0]), np.array(x0), 6.0)
    return interval_design(bounds, C, np.array([[2.0], [0.0]]), EventLawConfig(0.3, 1.5, **law), *start)


def test_a_silent_check_cuts_the_predictive_bracket_to_the_band_the_replica_checked() -> None:
    """After the first sample, the output bracket at each silent check lies inside what the band at the
    replica's prediction proves; with the disturbance bound the uncut bracket is wider than that band."""
    design = _design({"kind": "predictive", "abs_threshold": 0.05})
    assert check_period(design) == 1.0
    obs, replica = BracketObserver(design), replica_for(design)
    assert replica is not None
    y0 = C @ design.scenario.x0
    obs.apply(0.0, y0)
    replica.observer.apply(0.0, y0)
    wider = 0
    for t in (1.0, 2.0, 3.0):
        band = obs._band
        assert band is not None
        yhat = replica.prediction(t)
        assert np.array_equal(yhat, obs.prediction(t))
        lo, hi = band.checked(yhat)
        uncut = obs._flow(obs._q, obs._c, obs.t, t) if t == 1.0 else None
        e = obs.estimate(t)
        assert (C @ e.upper)[0] <= hi[0] + 1e-12 and (C @ e.lower)[0] >= lo[0] - 1e-12
        if uncut is not None:
            z = obs.dynamics.bracket(uncut)
            wider += int((C @ (np.array(z[:2]) - np.array(z[2:4])))[0] > hi[0] - lo[0] + 1e-9)
    assert wider == 1  # the cut did something


@pytest.mark.parametrize("open_loop", [False, None])
def test_a_check_cut_to_a_narrower_band_than_the_sensor_keeps_breaks(open_loop: bool | None) -> None:
    """The observer cuts at delta = 0.05 while the sensor keeps delta = 0.3 on a slow output (0.19 per
    check): without the open-loop bracket the true state leaves the bracket at the first silent check;
    with it (the default) the open-loop bracket of the exactly known ``x1`` excludes the narrow cut, and
    the observer reports the empty intersection instead of keeping a wrong bracket."""
    slow = np.array([[-0.1, 0.0], [1.0, -1.0]])
    sensor, observer = (
        _design({"kind": "absolute", "abs_threshold": d, "open_loop": open_loop}, w_hi=0.0, a=slow, x0=(2.0, 3.0))
        for d in (0.3, 0.05)
    )
    seen = []

    def violations(observed) -> int:
        trig, obs = ReadingTrigger(sensor.law, 1, 1), BracketObserver(observed)
        seen.append(obs.assumptions)
        x, dt, bad = sensor.scenario.x0.copy(), 0.05, 0
        Ad = expm(dt * slow)  # the exact flow: the open-loop bracket of the exactly known x1 is a point
        for j in range(int(6.0 / dt) + 1):
            t = j * dt
            if j:
                x = Ad @ x
            if abs(t - round(t)) < 1e-9:  # the sensor checks every second
                ev = trig.offer(Reading(float(round(t)), C @ x))
                if ev is not None:
                    obs.apply(ev.t, ev.y)
            if obs.samples_applied:
                e = obs.estimate(max(t, obs.t))
                bad += int(np.any(e.upper < x - 1e-2) or np.any(e.lower > x + 1e-2))
        return bad

    assert violations(sensor) == 0 and seen[0].guaranteed
    if open_loop is False:
        assert violations(observer) > 0
    else:
        assert violations(observer) == 0 and not seen[1].guaranteed
        assert any("empty intersection" in f.detail for f in seen[1].failures)


def test_the_periodic_law_is_not_cut_at_its_checks() -> None:
    """No band, so a check that sent nothing proves nothing: the bracket runs the open-loop model."""
    design = _design({"kind": "periodic", "period": 2.0})
    assert check_period(design) == 0.0
    obs = BracketObserver(design)
    obs.apply(0.0, C @ design.scenario.x0)
    e = obs.estimate(1.0)
    z = obs.dynamics.bracket(obs._flow(obs._q, obs._c, 0.0, 1.0))
    assert e.upper.tolist() == z[:2] and e.lower.tolist() == np.maximum(z[2:], 0.0).tolist()


def test_the_batch_path_keeps_the_periodic_trigger_and_the_predictive_band() -> None:
    """offer_batch sends what offer() sends one reading at a time, for the periodic and the predictive law."""
    ts = np.arange(0.0, 5.0, 0.25)
    for law in ({"kind": "periodic", "period": 1.0}, {"kind": "predictive", "abs_threshold": 0.05}):
        design = _design(law)
        Y = np.full((len(ts), 1), (C @ design.scenario.x0)[0]) * np.exp(-0.1 * ts)[:, None]
        one = ReadingTrigger(design.law, 1, 1, predictor=replica_for(design))
        singles = [ev.t for ev in one.events(Reading(float(t), y) for t, y in zip(ts, Y, strict=True))]
        batch = ReadingTrigger(design.law, 1, 1, predictor=replica_for(design))
        sent, i0 = [], 0
        while i0 < len(ts):
            found = batch.offer_batch(ts[i0:], Y[i0:])
            if found is None:
                break
            sent.append(found[1].t)
            i0 += found[0] + 1
        assert sent == singles and len(sent) > 1


def test_the_exact_monitor_cuts_on_its_own_grid_and_tightens_the_unmeasured_tanks() -> None:
    """The nonlinear three tanks under send-on-delta with the exact monitor: every instant is a silent
    check, so the observer cuts on the design's own grid (``cut_period``) and the published bracket of the
    measured tank is the band; the cuts feed the unmeasured tanks through the dynamics, so their bracket
    is nowhere wider than the periodic law's with 16 times more samples (both met with the declared state box),
    and the truth stays inside."""
    from etpo.design_tool.design import design_for_plant, make_design
    from etpo.design_tool.simulation import simulate
    from etpo.resources import example_plant
    from etpo.shared.law_dynamics import cut_period
    from etpo.shared.plant_file import load_plant_file

    pf = load_plant_file(example_plant("three_tank_interval.toml"), warn=False)
    law = EventLawConfig(0.3, 1.5)
    design = make_design(pf, law, design_for_plant(pf, law)).with_law(kind="absolute", abs_threshold=0.002)
    assert check_period(design) == 0.0 and 0 < cut_period(design) < design.scenario.horizon / 20
    sod = simulate(design, plant="nonlinear")
    per = simulate(design.with_law(kind="periodic", period=5.0, abs_threshold=0.0), plant="nonlinear")
    assert sod.metrics.guaranteed and sod.metrics.bracket_held and per.metrics.bracket_held
    late = sod.t >= sod.settings.horizon / 2
    half = lambda r: ((r.upper - r.lower)[late] / 2).max(axis=0)  # noqa: E731
    assert half(sod)[1] <= 0.002 + 1e-9  # the measured middle tank: the band itself
    # the box [x_min, x_max] bounds both laws' unmeasured tanks; send-on-delta is nowhere wider than periodic
    box_half = (design.uncertainty.state_max - design.uncertainty.state_min) / 2
    assert np.all(half(sod) <= half(per) + 1e-12) and half(sod).sum() < half(per).sum()
    assert np.all(half(per) <= box_half + 1e-12)
    assert sod.metrics.transmissions * 10 < per.metrics.transmissions

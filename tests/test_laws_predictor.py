"""The predictive law's point predictor and every law's meet with the open-loop bracket (docs/design.md, "Laws"):
the point state runs the nominal model exactly and starts at each sample, a sensor and an observer with
different predictors refuse each other (and the observer breaks if fed anyway), and a law met with the
open-loop interval bracket is never wider than the periodic bracket on the same samples."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm
from sim_helpers import example1
from test_laws import _drive_with

from etpo.shared.law_dynamics import dynamics_for, intersects
from etpo.shared.model import PositiveSystem
from etpo.shared.observer import BracketObserver, bracket_tolerance
from etpo.shared.predictive import Replica, predictive_events
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import WireError, decode_sample, encode_sample

pytestmark = pytest.mark.filterwarnings("ignore:.*not observable:UserWarning")


def _summed(L1: float = 0.5):
    """Example 1's dynamics measured as ``y = x1 + x2``: the bracket's midpoint and the running point differ."""
    base = example1()
    sysm = PositiveSystem(np.array([[-1.0, 3.0], [0.0, -1.0]]), np.array([[1.0, 1.0]]), name="summed")
    d = replace(base, system=sysm, L=np.array([[L1], [0.0]]))
    return d.with_scenario(d.scenario.with_overrides(x0=np.array([3.0, 1.0]), xhat0=np.array([6.0, 4.0])))


def test_the_point_state_runs_the_nominal_model_in_the_one_propagator() -> None:
    """``F = [[blockdiag(A - L C, A - L C), G], [0, A]]`` with ``G = [L C; L C]`` (absolute width), found
    exact (this ``A`` is a Jordan block: no modal form, the ``expm`` blocks); between samples the prediction is
    ``C expm(A s) zeta_k + e_k``, and it starts at the sample."""
    d = _summed().with_law(kind="predictive", abs_threshold=0.05)
    dyn = dynamics_for(d)
    n, A, LC = 2, d.system.dense_A(), d.L @ d.system.C
    F = dyn.flow.F
    assert dyn.p == n and F.shape == (3 * n, 3 * n)
    assert np.array_equal(F[2 * n :, 2 * n :], A) and not F[2 * n :, : 2 * n].any()
    assert np.allclose(F[:n, 2 * n :], LC) and np.allclose(F[n : 2 * n, 2 * n :], LC)
    assert not dyn.modal
    for s in (0.01, 0.7, 5.0):
        Phi, _ = dyn.flow.matrices(s)
        np.testing.assert_allclose(Phi, expm(F * s), rtol=1e-11, atol=1e-13)
    obs = BracketObserver(d)
    y0 = d.system.C @ d.scenario.x0
    obs.apply(0.0, y0)
    assert obs.prediction(0.0) == pytest.approx(y0, abs=1e-12)
    zeta = np.array(obs.dynamics.bracket(obs._q)[2 * n :])
    offset = y0 - d.system.C @ zeta
    for s in (0.3, 1.7):
        assert obs.prediction(s) == pytest.approx(d.system.C @ expm(A * s) @ zeta + offset, rel=1e-11, abs=1e-12)


def test_a_predictor_mismatch_is_refused_and_breaks_the_bracket_if_fed_anyway() -> None:
    """The sensor's replica runs the model predictor; an observer that centres the band on the bracket's
    midpoint holds another design id (the wire refuses its samples) and, fed the same events anyway,
    loses the truth; the observer with the sensor's predictor holds it."""
    kept = _summed(L1=0.1).with_law(kind="predictive", abs_threshold=0.01)  # a weak gain: the drive matters
    other = kept.with_law(predictor="midpoint")
    assert kept.design_id != other.design_id
    source = SampleSource(kept)
    events = list(predictive_events(source))
    with pytest.raises(WireError):
        decode_sample(encode_sample(kept.design_id, 1, events[1]), design_id=other.design_id, n_outputs=1)
    step = source.horizon / 2000
    assert _drive_with(events, BracketObserver(kept), source, step) == 0
    assert _drive_with(events, BracketObserver(other), source, step) > 0


def test_the_model_predictor_learns_the_unmeasured_state_from_each_innovation() -> None:
    """At a sample the point is the previous point, corrected in the unmeasured directions by the least-norm
    change at the previous sample that explains the innovation (``Phi P (C Phi P)^+ nu``), moved onto
    ``{C x = y_k}`` and clipped into the bracket: on this exactly known plant one innovation identifies the
    unmeasured state, and the exact monitor has nothing left to send (the midpoint predictor keeps sending)."""
    d = _summed().with_law(kind="predictive", abs_threshold=0.01)
    C = d.system.C
    replica = Replica(d)
    events = list(predictive_events(SampleSource(d)))
    replica.sent(events[0])
    obs = replica.observer
    for ev in events[1:]:
        before = np.array(obs.dynamics.bracket(obs._propagated(ev.t, at_t=False)[0])[4:])
        dt = ev.t - obs._t_sample
        replica.sent(ev)
        P = np.eye(2) - np.linalg.pinv(C) @ C
        G = expm(d.system.dense_A() * dt) @ P
        corrected = before + G @ np.linalg.pinv(C @ G) @ (ev.y - C @ before)
        moved = corrected + np.linalg.pinv(C) @ (ev.y - C @ corrected)
        assert np.allclose(obs.dynamics.bracket(obs._q)[4:], np.clip(moved, obs.lower, obs.upper), atol=1e-9)
    assert len(events) <= 3
    midpoint = list(predictive_events(SampleSource(d.with_law(predictor="midpoint"))))
    assert len(midpoint) > 10 * len(events)


@pytest.mark.parametrize(
    "law",
    [
        {"kind": "absolute", "abs_threshold": 0.05},
        {"kind": "mixed", "abs_threshold": 0.02, "rel": 0.05},
        {"kind": "predictive", "abs_threshold": 0.05},
        {"kind": "relative", "open_loop": True},
    ],
    ids=["absolute", "mixed", "predictive", "relative-opt-in"],
)
def test_a_law_met_with_the_open_loop_bracket_is_no_wider_than_periodic_on_the_same_samples(law: dict) -> None:
    """The law's events fed to its own observer and to the periodic law's (open loop + intersection at
    samples): with the meet, the law's bracket lies inside the periodic one at every grid point and
    holds the truth; without it (``open_loop = false``), it is wider somewhere."""
    base = _summed(L1=2.0)
    kept = base.with_law(**law)
    assert intersects(kept)
    source = SampleSource(kept)
    events = list(predictive_events(source) if law["kind"] == "predictive" else source)
    periodic = BracketObserver(base.with_law(kind="periodic", period=1.0))
    met, alone = BracketObserver(kept), BracketObserver(kept.with_law(open_loop=False))
    wider, bad, k = 0, 0, 0
    for t in np.linspace(0.0, source.horizon, 801).tolist():
        while k < len(events) and events[k].t <= t:
            for o in (periodic, met, alone):
                o.apply(events[k].t, events[k].y)
            k += 1
        p, m, a, x = periodic.estimate(t), met.estimate(t), alone.estimate(t), source.state_at(t)
        tol = float(bracket_tolerance(np.stack([x, p.upper])))
        assert np.all(m.upper <= p.upper + tol) and np.all(m.lower >= p.lower - tol)
        assert np.all(m.upper >= m.lower - tol)
        bad += int(np.any(m.upper < x - tol) or np.any(m.lower > x + tol))
        wider += int(np.any(a.upper > p.upper + 1e-6) or np.any(a.lower < p.lower - 1e-6))
    assert bad == 0 and met.assumptions.guaranteed
    assert wider > 0


def test_the_relative_law_keeps_the_paper_s_observer_unless_asked() -> None:
    """The paper's law is not met with the open-loop bracket by default (its observer, ids and bulk path
    are the paper's); ``open_loop = true`` opts in and changes the id."""
    d = example1()
    assert not intersects(d) and BracketObserver(d).bulk_ok
    opted = d.with_law(open_loop=True)
    assert intersects(opted) and opted.design_id != d.design_id
    assert "open_loop" in opted.law.to_dict() and "open_loop" not in d.law.to_dict()


def _record_sends(tanks, capsys, *law: str) -> dict:
    """``etpo simulate --replay --json`` of the cascaded-tanks record under ``law`` (the session's fit and design)."""
    import json

    from etpo.cli import main as etpo_main
    from etpo.resources import example_record

    plant, design = tanks
    record = example_record("cascaded_tanks") / "estimation.csv"
    capsys.readouterr()
    args = ["simulate", str(design), "--replay", str(record), "--plant-file", str(plant), "--json", *law]
    assert etpo_main(args) == 0
    return json.loads(capsys.readouterr().out)


def test_the_nominal_predictor_beats_send_on_delta_on_the_record_where_the_disturbance_midpoint_does_not(
    tanks, capsys
) -> None:
    """The fitted record's disturbance bounds are one-sided (the overflow may divert the whole pump flow), so
    their midpoint is a bias: the point state run under it (``model``) sends more than send-on-delta at the same
    median output bracket; under the nominal model alone (``nominal``, the default) it sends fewer. Both guaranteed."""
    runs = {
        name: _record_sends(tanks, capsys, "--law", kind, "--abs-threshold", "1", *extra)
        for name, kind, extra in [
            ("absolute", "absolute", ()),
            ("model", "predictive", ("--predictor", "model")),
            ("nominal", "predictive", ()),
        ]
    }
    for s in runs.values():
        assert s["guaranteed"] and s["output_coverage"] == 1.0, s
    widths = {name: s["output_bracket_width"]["median"] for name, s in runs.items()}
    assert widths["nominal"] == pytest.approx(widths["absolute"], rel=1e-6)
    sends = {name: s["transmissions"] for name, s in runs.items()}
    assert runs["nominal"]["law"]["summary"].startswith("predictive (nominal predictor")
    assert sends["nominal"] < sends["absolute"] < sends["model"], sends


def test_the_nominal_point_state_runs_without_the_disturbance_midpoint() -> None:
    """``predictor = "nominal"``: ``zeta' = A zeta + B u``; ``model`` adds ``(w_lo + w_hi) / 2`` (here one-sided)."""
    from etpo.shared.law_dynamics import point_model
    from etpo.shared.uncertainty import Uncertainty

    base = _summed().with_law(kind="predictive", abs_threshold=0.05)
    exact = Uncertainty.exact(base.system)
    bounds = replace(exact, w_lo=np.array([-0.4, 0.0]), w_hi=np.array([0.0, 0.2]))
    d = replace(base, uncertainty=bounds)
    assert d.law.predictor == "nominal"
    assert not point_model(d).w.any()
    np.testing.assert_array_equal(point_model(d.with_law(predictor="model")).w, [-0.2, 0.1])
    assert d.design_id != d.with_law(predictor="model").design_id


def test_the_record_s_replay_reports_the_late_half_width_within_the_state_box(tanks, capsys) -> None:
    """``--replay --json``: ``late_half_width`` per state and ``late_output_half_width`` per output from ``--settle``
    on; met with the declared box, the unmeasured upper tank's is at most half its declared range."""
    s = _record_sends(tanks, capsys, "--law", "absolute", "--abs-threshold", "1", "--settle", "2000")
    assert s["late_from"] == 2000.0 and len(s["late_half_width"]) == 2 and len(s["late_output_half_width"]) == 1
    assert s["late_half_width"][1] == pytest.approx(s["late_output_half_width"][0])  # y = x2
    import tomllib

    x_max = tomllib.loads(tanks[0].read_text())["uncertainty"]["x_max"]
    assert 0 < s["late_half_width"][0] <= x_max[0] / 2 + 1e-9  # the box [x_min = 0, x_max]
    early = _record_sends(tanks, capsys, "--law", "absolute", "--abs-threshold", "1", "--settle", "0")
    assert early["late_half_width"][1] >= s["late_half_width"][1]

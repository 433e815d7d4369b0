"""The event laws (etpo.shared.laws, docs/design.md "Laws"): each keeps its declared band, the observer
driven by exactly that band keeps the bracket, and an observer driven by another band breaks it."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from sim_helpers import example1, positive_designs

from etpo.cli import main as etpo_main
from etpo.design_tool.simulation import simulate
from etpo.shared import laws
from etpo.shared.design_file import EventLawConfig, load_design, save_design
from etpo.shared.errors import DesignError, InputError
from etpo.shared.event_law import band
from etpo.shared.law_dynamics import dynamics_for, intersects
from etpo.shared.observer import BracketObserver, bracket_tolerance
from etpo.shared.predictive import Replica, predictive_events
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import WireError, decode_sample, encode_sample

#: One law of each kind, as ``EventLawConfig`` overrides.
LAWS = {
    "absolute": {"kind": "absolute", "abs_threshold": 0.05},
    "mixed": {"kind": "mixed", "abs_threshold": 0.02, "rel": 0.1},
    "predictive": {"kind": "predictive", "abs_threshold": 0.05},
    "predictive-midpoint": {"kind": "predictive", "abs_threshold": 0.05, "predictor": "midpoint"},
    "predictive-relative": {"kind": "predictive", "width": "relative", "abs_threshold": 0.01},
    "periodic": {"kind": "periodic", "period": 0.5},
}


def _bracket_violations(result) -> int:
    """Grid points where the run's bracket misses the true state (round-off allowed)."""
    tol = bracket_tolerance(np.stack([result.x, result.upper]))
    return int(np.sum(np.any((result.upper < result.x - tol) | (result.lower > result.x + tol), axis=1)))


def _band_leaks(result) -> int:
    """Grid points where the noiseless output is outside the band the law keeps (after t0)."""
    design, events = result.design, result.events
    law = design.law
    if not laws.has_band(law):
        return 0
    replica = Replica(design) if laws.predictive(law) else None
    leaks, k = 0, 0
    if replica is not None:
        replica.sent(events[0])
    for t, y in zip(result.t.tolist(), result.y, strict=True):
        while k + 1 < len(events) and events[k + 1].t <= t:
            k += 1
            if replica is not None:
                replica.sent(events[k])
        lo, hi = band(law, events[k].y) if replica is None else replica.band(t)
        scale = 1e-9 * max(1.0, float(np.abs(y).max()))
        leaks += int(np.any(y < lo - scale) or np.any(y > hi + scale))
    return leaks


@pytest.mark.filterwarnings("ignore:.*not observable:UserWarning")
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(design=positive_designs(with_input=True, gains=(0.3, 0.9)), which=st.sampled_from(sorted(LAWS)))
def test_each_law_keeps_its_band_and_the_bracket_holds(design, which: str) -> None:
    """Random positive plants, each law: the output stays in the declared band between events, the
    bracket holds at every grid point and event time, and the run is guaranteed."""
    design = design.with_law(**LAWS[which])
    try:
        result = simulate(design, max_events=5000, grid=design.scenario.horizon / 600)
    except InputError as exc:  # a degenerate band firing without bound is refused, never silently run
        assume("firing without bound" not in str(exc))
        raise
    m = result.metrics
    assert _band_leaks(result) == 0
    assert _bracket_violations(result) == 0 and m.bracket_held, (m.min_upper_margin, m.min_lower_margin)
    assert m.guaranteed, m.guarantee_notes


def _drive_with(events, observer: BracketObserver, source: SampleSource, step: float) -> int:
    """Apply ``events`` to ``observer`` and count grid points where its bracket misses the truth."""
    bad, k, T = 0, 0, source.horizon
    for t in np.arange(0.0, T, step).tolist():
        while k < len(events) and events[k].t <= t:
            observer.apply(events[k].t, events[k].y)
            k += 1
        est, x = observer.estimate(t), source.state_at(t)
        tol = float(bracket_tolerance(np.stack([x, est.upper])))
        bad += int(np.any(est.upper < x - tol) or np.any(est.lower > x + tol))
    return bad


@pytest.mark.parametrize(
    ("sensor", "observer"),
    [
        ({"kind": "absolute", "abs_threshold": 0.2}, {"kind": "absolute", "abs_threshold": 0.01}),
        ({"kind": "mixed", "abs_threshold": 0.01, "rel": 0.4}, {"kind": "mixed", "abs_threshold": 0.01, "rel": 0.02}),
        ({"kind": "predictive", "abs_threshold": 0.3}, {"kind": "predictive", "abs_threshold": 0.01}),
        (  # a replica mismatch: the sensor's replica started from another bracket than the observer (the
            # midpoint predictor: the model predictor identifies x2 from one innovation, and then both agree)
            {"kind": "predictive", "abs_threshold": 0.01, "predictor": "midpoint"},
            {"kind": "predictive", "abs_threshold": 0.01, "predictor": "midpoint", "xhat0": [6.0, 12.0]},
        ),
        ({"kind": "periodic", "period": 1.0}, {}),  # periodic samples into an observer that assumes a band
    ],
    ids=["absolute", "mixed", "predictive", "predictor-mismatch", "periodic"],
)
def test_an_observer_driven_by_a_narrower_band_than_the_sensor_keeps_breaks(sensor: dict, observer: dict) -> None:
    """The must-break case of each law: the same events, an observer that assumes another band."""
    base = example1()
    base = base.with_scenario(base.scenario.with_overrides(x0=np.array([3.0, 1.0]), xhat0=np.array([6.0, 4.0])))
    observer = dict(observer)
    xhat0 = observer.pop("xhat0", None)
    kept, assumed = base.with_law(**sensor), base.with_law(**observer)
    if xhat0 is not None:
        assumed = assumed.with_scenario(assumed.scenario.with_overrides(xhat0=np.array(xhat0)))
    source = SampleSource(kept, policy="periodic" if sensor["kind"] == "periodic" else "event", period=1.0)
    events = list(predictive_events(source) if laws.predictive(kept.law) else source)
    step = source.horizon / 2000
    assert _drive_with(events, BracketObserver(kept), source, step) == 0  # the band it keeps: held
    assert _drive_with(events, BracketObserver(assumed), source, step) > 0  # another band: broken


@pytest.mark.parametrize("predictor", ["nominal", "model", "midpoint"])
@pytest.mark.parametrize("period", [0.0, 0.01], ids=["continuous", "held-at-checks"])
def test_the_replica_and_the_observer_predict_the_same_at_every_sample(period: float, predictor: str) -> None:
    """The sensor's replica, fed what it sent, and the observer, fed what it received over the wire
    format, give the same prediction at every reading and every sample (to round-off: here exactly),
    with the continuous prediction and with the one held from check to check (a sampled monitor)."""
    from etpo.shared.readings import ReadingTrigger, simulated_readings
    from etpo.shared.uncertainty import Uncertainty

    design = example1().with_law(kind="predictive", abs_threshold=0.01, predictor=predictor)
    design = design.with_scenario(design.scenario.with_overrides(x0=np.array([3.0, 1.0])))
    if period:
        exact = Uncertainty.exact(design.system)
        design = replace(design, uncertainty=replace(exact, sample_period=period, x_max=np.full(2, 10.0)))
    replica = Replica(design)
    trigger = ReadingTrigger(design.law, 1, design.system.m, predictor=replica)
    observer = BracketObserver(design)
    source = SampleSource(design, policy="event")
    worst, samples = 0.0, 0
    for rd in simulated_readings(source.trajectory(0.01)):
        ev = trigger.offer(rd)
        if ev is not None:
            wire = decode_sample(encode_sample(design.design_id, 1, ev), design_id=design.design_id, n_outputs=1)
            observer.apply(wire.event.t, wire.event.y, wire.event.u)
            samples += 1
        worst = max(worst, float(np.abs(replica.prediction(rd.t) - observer.prediction(rd.t)).max()))
    assert samples > 3
    assert worst <= 1e-12 * max(1.0, float(np.abs(observer.prediction()).max()))


def test_a_sensor_and_an_observer_with_different_laws_refuse_each_other() -> None:
    """The law and its parameters are in the design id: a sample of one law is refused by the other."""
    relative = example1()
    ids = {relative.design_id}
    for kw in LAWS.values():
        ids.add(relative.with_law(**kw).design_id)
    ids.add(relative.with_law(kind="predictive", abs_threshold=0.06).design_id)
    ids.add(relative.with_law(**LAWS["absolute"], open_loop=False).design_id)
    ids.add(relative.with_law(open_loop=True).design_id)
    assert len(ids) == len(LAWS) + 4
    # the law's own default written out is the same law, the same id
    assert (
        relative.with_law(**LAWS["absolute"], open_loop=True).design_id
        == relative.with_law(**LAWS["absolute"]).design_id
    )
    pred = relative.with_law(**LAWS["predictive"])
    ev = next(iter(SampleSource(relative)))
    with pytest.raises(WireError):
        decode_sample(encode_sample(pred.design_id, 1, ev), design_id=relative.design_id, n_outputs=1)


def test_the_relative_law_keeps_its_table_and_id(tmp_path) -> None:
    """Today's law writes the five keys it always wrote (so existing design ids stay); every kind
    round-trips through a design file, and an edited kind is refused by the id check."""
    d = example1()
    assert list(d.law.to_dict()) == ["alpha", "beta", "rule", "abs_threshold", "min_inter_event"]
    # The id this design has had since the id covers the initial bracket (issue 17); laws with kinds left it alone.
    assert d.design_id == "c98657e4f79ead48"
    for kw in LAWS.values():
        dk = d.with_law(**kw)
        save_design(dk, tmp_path / "d.toml")
        back = load_design(tmp_path / "d.toml")
        assert back.law == dk.law and back.design_id == dk.design_id
    text = (tmp_path / "d.toml").read_text().replace('kind = "periodic"', 'kind = "absolute"')
    (tmp_path / "e.toml").write_text(text)
    with pytest.raises((DesignError, InputError)):
        load_design(tmp_path / "e.toml")


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"kind": "absolute"}, "absolute law needs abs_threshold > 0"),
        ({"kind": "mixed", "abs_threshold": 0.1}, "mixed law needs rel > 0"),
        ({"kind": "periodic"}, "periodic law needs period > 0"),
        ({"kind": "predictive"}, "predictive law needs abs_threshold > 0"),
        ({"kind": "absolute", "abs_threshold": 0.1, "rel": 0.2}, "rel is not a parameter of the absolute law"),
        ({"kind": "sometimes"}, "kind must be one of"),
        ({"kind": "absolute", "abs_threshold": 0.1, "rule": "paper"}, "rule 'paper' belongs to the relative law"),
        ({"kind": "absolute", "abs_threshold": 0.1, "predictor": "midpoint"}, "predictor is not a parameter"),
        ({"kind": "predictive", "abs_threshold": 0.1, "predictor": "kalman"}, "predictor must be one of"),
        ({"kind": "periodic", "period": 1.0, "open_loop": True}, "open_loop is not a parameter of the periodic"),
        ({"kind": "absolute", "abs_threshold": 0.1, "open_loop": 1}, "open_loop must be true or false"),
    ],
)
def test_a_law_missing_its_parameter_is_refused(kw: dict, message: str) -> None:
    with pytest.raises(InputError, match=message):
        EventLawConfig(0.3, 1.5, **kw)


def test_the_predictive_coupling_is_metzler_and_the_midpoint_runs_the_model() -> None:
    """Absolute width, exact plant: the coupled ``F`` is Metzler; in midpoint/width coordinates it is
    ``blockdiag(A, A - L C)`` (docs/design.md, "Laws"); the periodic law runs ``blockdiag(A, A)``."""
    d = example1().with_law(**LAWS["predictive-midpoint"])
    F = dynamics_for(d).flow.F
    n = d.system.n
    off = F - np.diag(np.diag(F))
    assert np.all(off >= 0)
    A, LC = d.system.dense_A(), d.L @ d.system.C
    T = np.block([[0.5 * np.eye(n), 0.5 * np.eye(n)], [np.eye(n), -np.eye(n)]])  # (m, w) = T z
    G = T @ F @ np.linalg.inv(T)
    assert np.allclose(G, np.block([[A, np.zeros((n, n))], [np.zeros((n, n)), A - LC]]), atol=1e-12)
    P = dynamics_for(example1().with_law(**LAWS["periodic"])).flow.F
    assert np.allclose(P, np.block([[A, np.zeros((n, n))], [np.zeros((n, n)), A]]))
    assert intersects(d) and not intersects(example1())


def test_simulate_runs_each_law_from_the_command_line(tmp_path, capsys) -> None:
    path = tmp_path / "d.toml"
    save_design(example1(), path)
    for args in (
        ["--law", "absolute", "--abs-threshold", "0.05"],
        ["--law", "mixed", "--abs-threshold", "0.02", "--rel", "0.1"],
        ["--law", "predictive", "--abs-threshold", "0.05"],
        ["--law", "periodic", "--period", "0.5"],
    ):
        capsys.readouterr()
        assert etpo_main(["simulate", str(path), "--json", *args]) == 0, args
        s = json.loads(capsys.readouterr().out)
        assert s["event_law"]["kind"] == args[1] and s["bracket_held"] and s["guaranteed"]
    capsys.readouterr()
    assert etpo_main(["simulate", str(path), "--law", "absolute"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "abs_threshold > 0" in err[0]


def test_a_predictive_sensor_without_its_replica_is_refused() -> None:
    from etpo.shared.readings import ReadingTrigger

    law = replace(example1().law, kind="predictive", abs_threshold=0.1)
    with pytest.raises(ValueError, match="replica"):
        ReadingTrigger(law, 1, 0)


def test_the_coupled_certificate_reports_the_predictive_dynamics() -> None:
    """Absolute width: F is Metzler with the spectrum of A and A - L C; any width keeps it Metzler, and a
    gain whose A - L C is not Metzler is named; static laws have nothing to add."""
    from etpo.design_tool.coupled_certificate import coupled_checks
    from etpo.shared.model import spectral_abscissa

    d = example1()
    A, LC = d.system.dense_A(), d.L @ d.system.C
    c = coupled_checks(d.with_law(**LAWS["predictive"]))
    assert c["metzler"] and c["hurwitz"] and c["first_negative"] is None
    assert c["spectral_abscissa"] == pytest.approx(max(spectral_abscissa(A), spectral_abscissa(A - LC)), abs=1e-9)
    assert c["width_spectral_abscissa"] == pytest.approx(spectral_abscissa(A - LC), abs=1e-12)
    wide = coupled_checks(d.with_law(beta=3.0, kind="predictive", width="relative", abs_threshold=0.01))
    assert wide["metzler"]  # any slope a >= 0 keeps A - L C + a L C / 2 at least as Metzler as A - L C
    from sim_helpers import three_tank

    paper = coupled_checks(three_tank().with_law(**LAWS["predictive"]))  # the paper's L2: A - L C not Metzler
    assert not paper["metzler"] and paper["first_negative"]["entry"] == [0, 1]
    assert coupled_checks(d) == {}
    assert coupled_checks(d.with_law(**LAWS["periodic"]))["spectral_abscissa"] == pytest.approx(spectral_abscissa(A))


def test_a_predictive_observer_restored_from_its_snapshot_continues_bit_for_bit() -> None:
    """The prediction's offset belongs to the last sample: a snapshot taken later restores it exactly."""
    d = example1().with_law(**LAWS["predictive"])
    source = SampleSource(d)
    events = list(predictive_events(source))[:4]
    a = BracketObserver(d)
    for ev in events:
        a.apply(ev.t, ev.y)
    a.advance(events[-1].t + 0.3)
    b = BracketObserver.restored(d, json.loads(json.dumps(a.snapshot())))
    for t in (events[-1].t + 0.3, events[-1].t + 1.0):
        assert b.prediction(t).tolist() == a.prediction(t).tolist()
        assert b.estimate(t).upper.tolist() == a.estimate(t).upper.tolist()


def test_the_sensor_s_sample_source_keeps_every_law_under_its_default_policy() -> None:
    """What the sensor service iterates (SampleSource, policy 'event'): the periodic law sends every
    period, the predictive law follows its replica (the observer's bracket holds on those events)."""
    d = example1()
    periodic = [ev.t for ev in SampleSource(d.with_law(kind="periodic", period=2.5))]
    assert periodic == [0.0, 2.5, 5.0, 7.5, 10.0]
    pred = d.with_law(**LAWS["predictive"])
    source = SampleSource(pred)
    events = list(source)
    assert len(events) >= 2 and events[0].reason_name == "initial" and events[1].reason_name != "initial"
    assert _drive_with(events, BracketObserver(pred), source, source.horizon / 1000) == 0
    with pytest.raises(InputError, match="periodic law"):
        SampleSource(d.with_law(kind="periodic", period=1.0), policy="deadband", deadband=0.1)

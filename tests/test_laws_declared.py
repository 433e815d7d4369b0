"""The declared predictor model (``[predictor]``, ``predictor = "declared"``; docs/design.md, "Laws"): the point
state runs ``zeta' = J zeta + B u + c`` in the one propagator, the sensor's replica predicts what the observer
predicts, the bracket holds with a model far from the truth (validity does not depend on it), a sensor and an
observer with different models refuse each other by id and break if fed anyway, ``etpo fit`` writes the
tangent at the operating point, and on the cascaded-tanks record it sends fewer than the secant and than
send-on-delta at the same median output bracket."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from sim_helpers import example1
from test_laws import _drive_with
from test_laws_predictor import _record_sends, _summed

from etpo.design_tool.fit import calibrate, fit_two_tank, simulate_two_tank
from etpo.shared.design_file import load_design, save_design
from etpo.shared.errors import DesignError, ModelError
from etpo.shared.law_dynamics import dynamics_for, point_model
from etpo.shared.observer import BracketObserver
from etpo.shared.plant_file import load_plant_file, parse_plant
from etpo.shared.predictive import Replica, predictive_events
from etpo.shared.predictor_model import PredictorModel
from etpo.shared.record import Record, RecordColumns
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import WireError, decode_sample, encode_sample

pytestmark = pytest.mark.filterwarnings("ignore:.*not observable:UserWarning")

#: A prediction model far from Example 1's ``A = [[-1, 3], [0, -1]]``: not Metzler, another coupling, an offset.
FAR = {"J": [[-0.3, -1.0], [0.8, -2.0]], "c": [0.4, -0.2]}


def _declared(design, J, c=None, **law):
    """``design`` with a declared predictor model and a predictive law that runs it."""
    table = {"J": J, "c": c}
    model = PredictorModel.declare(design.system, table)
    return replace(design, predictor=model).with_law(kind="predictive", predictor="declared", **law)


def test_the_declared_model_runs_in_the_point_state_of_the_one_propagator() -> None:
    """The point block of ``F`` is ``J``, its constant forcing ``c``; between samples the prediction is
    ``C (expm(J s) zeta_k + int_0^s expm(J r) dr c) + e_k``, exact to round-off."""
    d = _declared(_summed(), FAR["J"], FAR["c"], abs_threshold=0.05)
    pm = point_model(d)
    np.testing.assert_array_equal(pm.A, FAR["J"])
    np.testing.assert_array_equal(pm.w, FAR["c"])
    dyn = dynamics_for(d)
    n = 2
    np.testing.assert_array_equal(dyn.flow.F[2 * n :, 2 * n :], FAR["J"])
    obs = BracketObserver(d)
    y0 = d.system.C @ d.scenario.x0
    obs.apply(0.0, y0)
    zeta = np.array(obs.dynamics.bracket(obs._q)[2 * n :])
    offset = y0 - d.system.C @ zeta
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n] = FAR["J"], FAR["c"]
    for s in (0.3, 1.7):
        z = (expm(aug * s) @ np.append(zeta, 1.0))[:n]
        assert obs.prediction(s) == pytest.approx(d.system.C @ z + offset, rel=1e-11, abs=1e-12)


@pytest.mark.parametrize("period", [0.0, 0.01], ids=["continuous", "held-at-checks"])
def test_the_replica_and_the_observer_predict_the_same_with_the_declared_model(period: float) -> None:
    """The sensor's replica, fed what it sent, and the observer, fed the wire format, give the same declared
    prediction at every reading (to round-off), continuous and held from check to check."""
    from etpo.shared.readings import ReadingTrigger, simulated_readings
    from etpo.shared.uncertainty import Uncertainty

    design = _declared(example1(), FAR["J"], FAR["c"], abs_threshold=0.01)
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


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    entries=st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4),
    c=st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2),
    delta=st.floats(0.01, 0.3),
    summed=st.booleans(),
)
# Found by hypothesis: a subnormal entry made the unseen correction divide by ~1e-309 (NaN bands, the root
# finder raised); a direction the output barely sees now explains nothing.
@example(entries=[0.0, 2.2e-309, 0.0, 1.0], c=[0.0, 0.0], delta=0.1, summed=False)
def test_the_bracket_holds_whatever_the_declared_model(entries: list, c: list, delta: float, summed: bool) -> None:
    """Validity does not depend on the prediction model: any ``J`` (shifted to a spectral abscissa <= 0.3, so the
    point state stays representable over the run), any ``c``, the bracket holds the truth at every grid point."""
    J = np.array(entries).reshape(2, 2)
    J -= max(0.0, float(np.max(np.linalg.eigvals(J).real)) - 0.3) * np.eye(2)
    d = _declared(_summed(L1=0.1) if summed else example1(), J.tolist(), c, abs_threshold=delta)
    source = SampleSource(d)
    events = list(predictive_events(source))
    assert _drive_with(events, BracketObserver(d), source, source.horizon / 1000) == 0


def test_a_declared_model_mismatch_is_refused_by_id_and_breaks_the_bracket_if_fed_anyway() -> None:
    """The sensor predicts with the plant's own ``A``; an observer declaring another model holds another design id
    (the wire refuses its samples) and, fed the same events anyway, centres the band elsewhere and loses the
    truth; the observer with the sensor's model holds it."""
    base = _summed(L1=0.1)  # a weak gain: the drive matters
    kept = _declared(base, base.system.dense_A().tolist(), abs_threshold=0.01)
    other = _declared(base, FAR["J"], FAR["c"], abs_threshold=0.01)
    assert kept.design_id != other.design_id
    assert kept.design_id != _declared(base, base.system.dense_A().tolist(), [0.0, 1e-9], abs_threshold=0.01).design_id
    source = SampleSource(kept)
    events = list(predictive_events(source))
    with pytest.raises(WireError):
        decode_sample(encode_sample(kept.design_id, 1, events[1]), design_id=other.design_id, n_outputs=1)
    step = source.horizon / 2000
    assert _drive_with(events, BracketObserver(kept), source, step) == 0
    assert _drive_with(events, BracketObserver(other), source, step) > 0


def test_declared_without_a_predictor_table_is_refused_and_the_table_round_trips(tmp_path: Path, capsys) -> None:
    """``predictor = "declared"`` needs the model (on the CLI: exit 2, one line); the design file carries it and
    its id covers it."""
    from etpo.cli import main as etpo_main

    with pytest.raises(DesignError, match=r"needs a \[predictor\] table"):
        example1().with_law(kind="predictive", predictor="declared", abs_threshold=0.05)
    save_design(example1(), tmp_path / "plain.toml")
    capsys.readouterr()
    args = ["simulate", str(tmp_path / "plain.toml"), "--law", "predictive", "--predictor", "declared"]
    assert etpo_main([*args, "--abs-threshold", "0.05"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "[predictor] table" in err[0], err
    d = _declared(example1(), FAR["J"], FAR["c"], abs_threshold=0.05)
    save_design(d, tmp_path / "d.toml")
    again = load_design(tmp_path / "d.toml")
    assert again.design_id == d.design_id
    np.testing.assert_array_equal(again.predictor.J, FAR["J"])
    np.testing.assert_array_equal(again.predictor.c, FAR["c"])
    text = (tmp_path / "d.toml").read_text().replace("-0.3", "-0.31")
    (tmp_path / "e.toml").write_text(text)
    with pytest.raises(DesignError, match="does not match its content"):
        load_design(tmp_path / "e.toml")


def test_the_plant_file_s_predictor_table_defaults_and_refuses_a_wrong_shape() -> None:
    """``B`` defaults to ``plant.B``, ``c`` to zeros; a wrong shape or an unknown key is one line naming it."""
    plant = {"A": [[-1.0, 0.0], [1.0, -2.0]], "B": [[0.5], [0.0]], "C": [[0.0, 1.0]], "name": "p"}
    pf = parse_plant({"plant": plant, "predictor": {"J": [[-0.5, 0.0], [0.5, -1.0]]}})
    np.testing.assert_array_equal(pf.predictor.B, plant["B"])
    np.testing.assert_array_equal(pf.predictor.c, [0.0, 0.0])
    assert parse_plant({"plant": plant}).predictor is None
    with pytest.raises(ModelError, match=r"predictor\.J must have 2 rows"):
        parse_plant({"plant": plant, "predictor": {"J": [[-0.5, 0.0]]}})
    with pytest.raises(ModelError, match=r"predictor\.c"):
        parse_plant({"plant": plant, "predictor": {"J": [[-0.5, 0.0], [0.5, -1.0]], "c": [1.0]}})
    with pytest.raises(Exception, match=r"predictor\.K"):
        parse_plant({"plant": plant, "predictor": {"J": [[-0.5, 0.0], [0.5, -1.0]], "K": 1}})


def test_the_fit_s_predictor_is_the_tangent_at_the_operating_point() -> None:
    """``etpo fit``'s ``[predictor]``: ``J x_op + B u_op + c`` is the fitted model's rate at the operating point
    and ``J`` its Jacobian there (half the secant ``A``)."""
    t = np.arange(300) * 4.0
    u = 3.0 + 2.0 * np.sin(t / 150.0)
    truth = simulate_two_tank((0.05, 0.06, 0.07, 0.04), (4.0, 5.0), 30.0, t, u)
    rec = Record(t, truth[:, 1:2], u[:, None], RecordColumns("t_s", ("y_V",), ("u_V",)), "synthetic")
    fit = fit_two_tank(rec)
    b = calibrate(fit, rec)
    k1, k2, k3, k4 = fit.k

    def f(x: np.ndarray) -> np.ndarray:
        return np.array([k4 * b.u_op - k1 * np.sqrt(x[0]), k2 * np.sqrt(x[0]) - k3 * np.sqrt(x[1])])

    np.testing.assert_allclose(b.J @ b.x_op + b.B[:, 0] * b.u_op + b.c, f(b.x_op), rtol=1e-12, atol=1e-12)
    steps = np.diag(1e-6 * b.x_op)
    jac = np.column_stack([(f(b.x_op + e) - f(b.x_op - e)) / (2 * e[i]) for i, e in enumerate(steps)])
    np.testing.assert_allclose(b.J, jac, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(b.J, 0.5 * b.A)


def test_the_declared_tangent_sends_fewer_than_the_secant_and_send_on_delta_on_the_record(tanks, capsys) -> None:
    """On the cascaded-tanks record (input band 1 V), at the same median output bracket: the fit's tangent
    (``declared``) sends fewer than the secant nominal model and than send-on-delta; all guaranteed."""
    plant, _ = tanks
    assert load_plant_file(plant).predictor is not None
    for delta in ("1", "0.5"):
        runs = {
            name: _record_sends(tanks, capsys, "--law", kind, "--abs-threshold", delta, *extra)
            for name, kind, extra in [
                ("absolute", "absolute", ()),
                ("nominal", "predictive", ()),
                ("declared", "predictive", ("--predictor", "declared")),
            ]
        }
        for s in runs.values():
            assert s["guaranteed"] and s["output_coverage"] == 1.0, s
        widths = {name: s["output_bracket_width"]["median"] for name, s in runs.items()}
        assert widths["declared"] == pytest.approx(widths["absolute"], rel=1e-6)
        sends = {name: s["transmissions"] for name, s in runs.items()}
        assert sends["declared"] < sends["nominal"] < sends["absolute"], sends

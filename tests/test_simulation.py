"""The offline runner: the paper's Table 1 counts, the bracket guarantee as a property over random
positive plants, the literal law's counterexample, and the metrics' definitions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, find, given, settings
from sim_helpers import PAPER_L2, example1, positive_designs, three_tank

from etpo.design_tool.simulation import simulate, zeno_bound
from etpo.shared.errors import InputError
from etpo.shared.sensor_core import SampleSource, ZenoError

# -- the paper's Table 1 -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("alpha", "events", "bound"), [(0.3, 26, 0.0699), (0.5, 17, 0.1009), (0.9, 11, 0.1434), (1.0, 10, 0.1514)]
)
def test_table1_counts_and_bounds_with_the_default_rule(alpha: float, events: int, bound: float) -> None:
    m = simulate(example1(alpha)).metrics
    assert m.events == events and m.transmissions == events + 1
    assert round(m.zeno_bound, 4) == bound
    assert m.min_inter_event_time >= m.zeno_bound
    assert m.bracket_held and m.guaranteed


@pytest.mark.parametrize(("alpha", "events"), [(0.3, 23), (0.5, 15), (0.9, 9), (1.0, 8)])
def test_literal_rule_counts_fewer_events(alpha: float, events: int) -> None:
    m = simulate(example1(alpha, rule="paper")).metrics
    assert m.events == events
    assert not m.guaranteed


# -- the guarantee as a property -----------------------------------------------------------------

_PROPERTY = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _check_bracket(result) -> None:
    m = result.metrics
    assert m.guaranteed, m.guarantee_notes
    scale = max(1.0, float(np.abs(result.x).max()))
    assert m.min_upper_margin >= -1e-9 * scale and m.min_lower_margin >= -1e-9 * scale
    assert m.bracket_held
    # The margins are the minima over the grid too, so re-derive them from the traces.
    assert np.all(result.upper - result.x >= -1e-9 * scale)
    assert np.all(result.x - result.lower >= -1e-9 * scale)
    assert np.all(result.lower >= -1e-12)  # positive observers


@_PROPERTY
@given(positive_designs())
def test_default_law_brackets_the_state_and_the_error_decays(design) -> None:
    result = simulate(design)
    _check_bracket(result)
    # At every event time as well (the margins include them, check explicitly).
    source = SampleSource(design)
    from etpo.shared.observer import BracketObserver

    obs = BracketObserver(design)
    for ev in result.events:
        obs.apply(ev.t, ev.y)
        est, x = obs.estimate(), source.state_at(ev.t)
        assert np.all(est.upper >= x - 1e-9) and np.all(est.lower <= x + 1e-9)
    # Autonomous plant: y -> 0, so the drive error vanishes and the bracket closes on the state.
    width0 = float(np.max(design.scenario.xhat0 - design.scenario.xlow0))
    assert result.metrics.final_width < 0.05 * width0 + 1e-9
    assert result.metrics.final_error <= result.metrics.max_error


@_PROPERTY
@given(positive_designs(with_input=True))
def test_default_law_brackets_the_state_with_known_inputs(design) -> None:
    _check_bracket(simulate(design))


def test_literal_law_loses_the_bracket_on_some_random_plant() -> None:
    """Hypothesis searches random plants (tight initial upper estimate) for a literal-law run whose
    upper estimate drops below the state; the explicit case below keeps one such plant."""

    def broken(design) -> bool:
        tight = design.with_scenario(design.scenario.with_overrides(xhat0=design.scenario.x0))
        return simulate(tight, grid=tight.scenario.horizon / 400).metrics.min_upper_margin < -1e-6

    # Generation only: the first counterexample is enough, shrinking it would cost minutes.
    search = settings(max_examples=100, deadline=None, phases=[Phase.generate], database=None, derandomize=True)
    # L = 0 cannot fail (no output injection), so search among non-zero gains and small beta.
    found = find(positive_designs(rule="paper", gains=(0.5, 0.9), betas=(1.1, 1.5)), broken, settings=search)
    assert broken(found)


def test_literal_law_counterexample_example1_tight_start() -> None:
    """Example 1 with xhat0 = x0: y rises from 1.2 to 2.48 > beta*y0 = 1.8 with no event under the
    literal law; the upper estimate, driven by beta*y0 = 1.8, falls below x1."""
    paper = simulate(example1(0.3, rule="paper"), xhat0=[1.2, 1.8])
    assert paper.metrics.min_upper_margin == pytest.approx(-0.2326, abs=5e-4)
    assert not paper.metrics.bracket_held
    assert paper.y.max() == pytest.approx(2.4809, abs=1e-3)
    default = simulate(example1(0.3), xhat0=[1.2, 1.8])
    assert default.metrics.bracket_held and default.metrics.guaranteed
    assert default.metrics.min_upper_margin > -1e-12


# -- metrics ---------------------------------------------------------------------------------


def test_metrics_are_consistent_with_the_traces() -> None:
    r = simulate(example1(0.5), grid=0.01)
    m = r.metrics
    assert len(r.t) == 1001 and r.t[-1] == pytest.approx(10.0)
    assert m.event_times == tuple(e.t for e in r.events[1:])
    assert m.min_inter_event_time == pytest.approx(np.diff(r.event_times).min())
    np.testing.assert_array_equal(r.mid, 0.5 * (r.upper + r.lower))
    src = SampleSource(example1(0.5))
    for j in (0, 137, 1000):
        np.testing.assert_allclose(r.x[j], src.state_at(r.t[j]), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(r.y, r.x @ r.design.system.C.T)
    err = np.linalg.norm(r.mid - r.x, axis=1)
    assert m.final_error == pytest.approx(err[-1], rel=1e-9)
    assert m.iae == pytest.approx(np.trapezoid(err, r.t), rel=1e-9)
    assert m.max_error >= err.max()
    assert m.min_upper_margin <= (r.upper - r.x).min() and m.min_lower_margin <= (r.x - r.lower).min()
    assert m.reasons == {"initial": 1, "upper": 1, "lower": 16}
    assert zeno_bound(r.design) == m.zeno_bound


def test_periodic_baseline_and_three_tank_findings() -> None:
    periodic = simulate(three_tank(), policy="periodic", period=1.0)
    assert periodic.metrics.transmissions == 401 and periodic.metrics.events == 400
    assert periodic.metrics.zeno_bound is None
    paper_gain = simulate(three_tank(L=PAPER_L2))
    assert paper_gain.metrics.events == 5
    assert any("not Metzler" in n for n in paper_gain.metrics.guarantee_notes)
    nonlinear = simulate(three_tank(L=[[0.0], [0.0], [0.0]]), plant="nonlinear")
    assert nonlinear.metrics.events == 5
    assert any("nonlinear" in n for n in nonlinear.metrics.guarantee_notes)


def test_late_events_void_the_guarantee() -> None:
    r = simulate(example1(0.3, min_inter_event=0.05), x0=[0.0, 1.8])
    assert r.metrics.reasons.get("late", 0) > 0
    assert not r.metrics.guaranteed and any("LATE" in n for n in r.metrics.guarantee_notes)
    assert r.metrics.min_inter_event_time >= 0.05 - 1e-12


def test_abs_threshold_keeps_the_guarantee_at_zero_output() -> None:
    r = simulate(example1(0.3, abs_threshold=1e-3), x0=[0.0, 1.8])
    assert r.metrics.guaranteed and r.metrics.bracket_held
    assert r.metrics.events < 45


def test_event_storm_is_stopped() -> None:
    with pytest.raises(ZenoError, match="firing without bound"):
        simulate(example1(0.3), x0=[0.0, 1.8], max_events=20)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"x0": [1.0, 2.0, 3.0]}, "--x0 must have 2 entries"),
        ({"x0": [-1.0, 2.0]}, "non-negative"),
        ({"x0": [np.nan, 2.0]}, "finite"),
        ({"xhat0": "1,inf"}, "finite"),
        ({"horizon": -1.0}, "horizon"),
        ({"grid": 0.0}, "grid step"),
        ({"h": 0.0, "monitor": "sampled"}, "h must be positive"),
        ({"policy": "sometimes"}, "policy"),
        ({"plant": "nonlinear"}, "three-tank"),
    ],
)
def test_bad_input_is_an_input_error(kwargs: dict, message: str) -> None:
    with pytest.raises(InputError, match=message):
        simulate(example1(0.3), **kwargs)


def test_event_in_the_last_grid_interval_with_a_rounded_up_grid() -> None:
    """Regression: 400 * (T / 400) > T by one ulp and the 6th event falls after the last grid point
    but one; the observer must not be advanced past T and then asked for T."""
    T = 3.8030232696162427
    assert 400 * (T / 400) > T
    r = simulate(example1(0.3), horizon=T, grid=T / 400)
    assert r.metrics.events == 6 and r.metrics.event_times[-1] > 399 * (T / 400)
    assert r.metrics.bracket_held


def test_event_columns_for_the_sweep() -> None:
    from etpo.design_tool.cli_sweep import sweep_rows
    from etpo.design_tool.simulation import event_columns
    from etpo.shared.plant_file import load_plant_file

    pf = load_plant_file("examples/academic.toml")
    rows = sweep_rows(pf, [0.3, 1.0], 1.5, "lmi", "feasible", extra=event_columns)
    assert [r["events"] for r in rows] == [26, 10]
    assert all(r["bracket_held"] and r["min_iet"] > r["zeno_bound"] for r in rows)


def test_late_half_width_is_the_largest_half_width_per_state_after_the_settling_time(tmp_path, capsys) -> None:
    """``late_half_width``: per state, the largest ``(upper - lower) / 2`` on the dense grid from ``late_from``
    on (default half the horizon); an earlier settling time sees the wider start; ``--json`` carries both."""
    import json

    from etpo.cli import main as etpo_main
    from etpo.shared.design_file import save_design

    design = example1().with_law(kind="absolute", abs_threshold=0.05)
    res = simulate(design)
    m = res.metrics
    late = res.t >= 0.5 * res.settings.horizon
    assert m.late_from == 0.5 * res.settings.horizon
    np.testing.assert_array_equal(m.late_half_width, ((res.upper - res.lower)[late] / 2).max(axis=0))
    early = simulate(design, settle=0.0).metrics
    assert np.all(np.array(early.late_half_width) >= m.late_half_width) and early.late_half_width != m.late_half_width
    with pytest.raises(InputError, match="settling time"):
        simulate(design, settle=float("nan"))
    path = tmp_path / "d.toml"
    save_design(design, path)
    capsys.readouterr()
    etpo_main(["simulate", str(path), "--json", "--settle", "1.5"])
    s = json.loads(capsys.readouterr().out)
    assert s["late_from"] == 1.5 and len(s["late_half_width"]) == design.system.n
    assert s["late_half_width"] == list(simulate(design, settle=1.5).metrics.late_half_width)

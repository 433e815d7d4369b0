"""The paper-reproduction helpers: Theorem 1's LMI at the paper's printed solution, the steady
bias of the observers, and the probe of Example 2's unstated settings."""

from __future__ import annotations

import numpy as np
import pytest
from sim_helpers import PAPER_L2, example1, three_tank

from etpo.design_tool.certificate import certify
from etpo.design_tool.paper_probe import count_sampled_events, three_tank_probe
from etpo.design_tool.reproduce import PAPER_L1, PAPER_P1, PAPER_Q1, steady_bias
from etpo.design_tool.simulation import simulate
from etpo.shared.design_file import EventLawConfig
from etpo.shared.plant_file import load_plant_file
from etpo.shared.sensor_core import SampleSource


def test_papers_lmi_solution_holds_at_alpha_03_only() -> None:
    """The paper's printed P, Q, L (for alpha = 0.3) fail Theorem 1 at Table 1's other alphas."""
    d = example1(0.3)
    certs = {a: certify(d.system, PAPER_L1, EventLawConfig(a, 1.5), P=PAPER_P1, Q=PAPER_Q1) for a in (0.3, 0.5, 0.9, 1)}
    assert certs[0.3].ok and certs[0.3].lmi_max_eig == pytest.approx(-0.0332, abs=1e-4)
    assert all(not certs[a].ok and certs[a].lmi_max_eig > 0.03 for a in (0.5, 0.9, 1))
    assert certs[0.3].lam == pytest.approx(1.9037)


def test_steady_bias_predicts_the_settled_bracket() -> None:
    """Absolute levels: y does not go to 0, so both observers keep the bias -(A - L C)^{-1} L (y_drive - y_inf)."""
    r = simulate(three_tank(L=PAPER_L2), horizon=3000.0)
    up, lo = steady_bias(r)
    np.testing.assert_allclose((r.upper - r.x)[-1], up, rtol=1e-6)
    np.testing.assert_allclose((r.x - r.lower)[-1], lo, rtol=1e-6)
    assert np.all(up > 1e-3) and np.all(lo > 1e-2)
    # Example 1 is autonomous: y -> 0 and the bias vanishes.
    up1, lo1 = steady_bias(simulate(example1(0.3), horizon=30.0))
    assert np.abs(up1).max() < 1e-8 and np.abs(lo1).max() < 1e-8


def test_probe_matches_the_sensor_on_the_positive_setting() -> None:
    """On the setting SampleSource accepts (absolute levels, constant inflow), the probe's sampled count
    is the sensor's sampled count; in deviation coordinates the output is negative and the literal law
    fires at every check (the count is the number of checks)."""
    pf = load_plant_file("examples/three_tank.toml", warn=False)
    law = EventLawConfig(0.5, 1.5)
    rows = three_tank_probe(pf.tank, pf.system.C, law, x0=pf.scenario.x0, horizon=400.0, steps=(1.0, 0.1))
    by = {(r.setting, r.rule): r.counts for r in rows}
    absolute = by[("absolute H, constant inflow (etpo)", "positive")]
    sensor = len(list(SampleSource(three_tank(), monitor="sampled", h=0.1))) - 1
    assert absolute[0.1] == sensor == 5
    assert by[("absolute H, constant inflow (etpo)", "paper")] == {1.0: 0, 0.1: 0}
    assert by[("deviation h = H - H0, constant inflow", "paper")] == {1.0: 400, 0.1: 4000}
    assert all(c != 85 for counts in by.values() for c in counts.values())


def test_count_sampled_events_rules() -> None:
    law = EventLawConfig(0.5, 2.0)
    Y = np.array([[1.0], [1.5], [2.1], [1.2], [1.3], [0.5]])
    # positive: 2.1 > 2*1 (upper); then band [1.4, 4.2]: 1.2 fires (lower); band [0.8, 2.4]: 0.5 fires.
    assert count_sampled_events(Y, law, "positive") == 3
    # paper: only lower edges: 1.0 -> band lo 0.667 ... 0.5 fires once.
    assert count_sampled_events(Y, law, "paper") == 1
    neg = -np.ones((10, 1))
    assert count_sampled_events(neg, law, "paper") == 9  # a negative sample violates its own band at once


def test_etpo_reproduce_writes_report_and_figures(tmp_path, capsys) -> None:
    from etpo.cli import main

    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    report = tmp_path / "paper_reproduction.md"
    assert out.strip() == str(report) and "etpo reproduce: Example 1" in err
    text = report.read_text()
    for row in (
        "| 0.3 | 2.6341 | 26 | **26** | 23 |",
        "| 0.5 | 2.8364 | 17 | **17** | 15 |",
        "| 1 | 2.5153 | 10 | **10** | 8 |",
    ):
        assert row in text
    assert "A - L C is not Metzler: entry [0,1] = -0.0176" in text and "No combination gives 85" in text
    pngs = sorted((tmp_path / "img" / "reproduction").glob("*.png"))
    assert len(pngs) == 8 and all(10_000 < p.stat().st_size < 250_000 for p in pngs)
    for link in [line for line in text.splitlines() if line.startswith("![")]:
        assert (tmp_path / link[link.rindex("(") + 1 : -1]).is_file()

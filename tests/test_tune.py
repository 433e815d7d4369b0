"""``etpo tune``: the accuracy SPEC, the per-law search and its CLI.

The search's answer is checked against an independent re-simulation: the reported point meets the
SPEC (half-widths recomputed here from :func:`simulate`), and no parameter of a small grid the test
runs itself meets it with fewer transmissions. A deliberately crippled search (two grid points, no
bisection) must fail that same check, so the check can fail.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from etpo.benchmarks.cases import make_case
from etpo.cli import main
from etpo.design_tool.accuracy_spec import AccuracySpec
from etpo.design_tool.simulation import simulate
from etpo.design_tool.tune import FAMILIES, Point, Simulated, law_design, tune
from etpo.shared.design_file import Design, load_design, save_design
from etpo.shared.errors import InputError

SPEC = "x1<=0.05@T/2"


@pytest.fixture(scope="module")
def ex1() -> Design:
    return make_case("academic", 0.3).design


def _half_width_after(design: Design, kind: str, value: float, settle: float) -> tuple[int, float, bool]:
    """Transmissions, worst half-width of x1 for t >= settle, guaranteed-and-held: from simulate() alone."""
    r = simulate(law_design(design, kind, value))
    half = 0.5 * (r.upper[:, 0] - r.lower[:, 0])
    ok = r.metrics.guaranteed and r.metrics.bracket_held
    return r.metrics.transmissions, float(np.max(half[r.t >= settle])), ok


def _cheaper_on_grid(
    design: Design, kind: str, best: Point, grid: np.ndarray, *, first: bool = False
) -> list[tuple[float, int, float]]:
    """Grid values that meet x1 <= 0.05 after T/2 with fewer transmissions than ``best`` (``first``: the
    cheapest end first, stopping at the first found)."""
    out = []
    for v in grid[::-1] if first else grid:
        sends, half, ok = _half_width_after(design, kind, float(v), 5.0)
        if ok and half <= 0.05 and sends < best.sends:
            out.append((float(v), sends, half))
            if first:
                break
    return out


def _point(design: Design, spec: AccuracySpec, value: float) -> Point:
    """One evaluated ``absolute`` point, as the search makes it."""
    sends, half, ok = _half_width_after(design, "absolute", value, 5.0)
    return Point("absolute", "delta", value, sends, (half,), ok, 0, ok and half <= 0.05, "")


@pytest.mark.parametrize("kind", ["absolute", "periodic"])
def test_tune_finds_a_parameter_meeting_the_accuracy_and_no_cheaper_one_on_a_grid(ex1: Design, kind: str) -> None:
    spec = AccuracySpec.parse(SPEC, n=2, r=1)
    res = tune(ex1, spec, Simulated(), [kind])
    best = res.laws[kind].best
    assert best is not None and res.winner == best and res.laws[kind].verified
    sends, half, ok = _half_width_after(ex1, kind, best.value, 5.0)  # the reported point, re-simulated here
    assert ok and half <= 0.05 and sends == best.sends
    np.testing.assert_allclose(best.achieved[0], half, rtol=1e-12)
    lo, hi = FAMILIES[kind].range(ex1, Simulated())
    assert _cheaper_on_grid(ex1, kind, best, np.geomspace(lo, hi, 14)[6:]) == []
    assert res.tuned is not None and res.tuned.law.kind == kind and res.tuned.design_id == best.design_id


def test_a_crippled_search_is_caught_by_the_grid_check(ex1: Design) -> None:
    """Two coarse points and no bisection land far from the cheapest parameter: the same check finds cheaper."""
    spec = AccuracySpec.parse(SPEC, n=2, r=1)
    lo, hi = FAMILIES["absolute"].range(ex1, Simulated())
    grid = np.geomspace(lo, hi, 14)[6:]
    # What a search with two coarse points and no bisection reports: the first of hi, ..., lo that meets.
    crippled = np.geomspace(hi, lo, 2 + 3)[1:]
    best = next(p for v in crippled if (p := _point(ex1, spec, float(v))).meets)
    assert _cheaper_on_grid(ex1, "absolute", best, grid, first=True) != []


def test_no_law_meets_an_accuracy_below_what_the_dynamics_allow(ex1: Design) -> None:
    """x2 is unmeasured: its half-width after T/2 is fixed near 0.0084 by the dynamics, whatever is sent
    (periodic down to a sample every 5 ms, 2001 samples; the absolute law's grid reaches 15,153 events
    at its finest threshold, which costs 15 s and shows nothing more)."""
    spec = AccuracySpec.parse("x2<=0.004@T/2", n=2, r=1)
    res = tune(ex1, spec, Simulated(), ["periodic"], coarse=4, refine=0)
    assert max(p.sends for lr in res.laws.values() for p in lr.points) >= 2000
    assert res.winner is None and res.tuned is None
    assert all(p.achieved[0] > 0.008 for lr in res.laws.values() for p in lr.points)


def test_an_unguaranteed_run_never_meets(ex1: Design) -> None:
    """The sampled monitor without a declared margin withdraws the guarantee: however tight, no point meets."""
    spec = AccuracySpec.parse("x1<=10", n=2, r=1)
    res = tune(ex1, spec, Simulated(monitor="sampled", h=0.01), ["absolute"], coarse=3, refine=0)
    pts = res.laws["absolute"].points
    assert pts and all(not p.valid and not p.meets and p.note for p in pts) and res.winner is None
    assert tune(ex1, spec, Simulated(), ["absolute"], coarse=3, refine=0).winner is not None  # exact monitor: met


def test_the_spec_parses_names_settling_times_and_the_mean_form() -> None:
    spec = AccuracySpec.parse("x1<=0.01,H2<=0.02,mean:y1<=3@T/4", n=2, r=1, state_names=("H1", "H2"))
    a, b, c = spec.requirements
    assert (a.target, a.index, a.settle, a.of_horizon, a.mean) == ("x", 0, 0.25, True, False)  # took the last @
    assert (b.target, b.index, b.bound) == ("x", 1, 0.02)
    assert (c.target, c.index, c.mean, c.settle_time(400.0)) == ("y", 0, True, 100.0)
    t = np.array([0.0, 1.0, 2.0, 3.0])
    up = np.array([[4.0, 2.0], [2.0, 2.0], [1.0, 1.0], [1.0, 1.0]])
    lo = np.zeros((4, 2))
    # x1 worst after 1 s = 1.0; x2 = 1.0; y = x1: mean of 1, 0.5, 0.5 over [1, 3] by the trapezoid = 0.625
    vals = spec.achieved(t, up, lo, np.array([[1.0, 0.0]]), 4.0)
    assert vals == pytest.approx((1.0, 1.0, 0.625))
    assert not spec.met(vals) and spec.with_bound(1.0).met(vals)
    assert spec.template() == "x1<=B@T/4,H2<=B@T/4,mean:y1<=B@T/4"
    assert spec.text == "x1<=0.01@T/4,H2<=0.02@T/4,mean:y1<=3@T/4"
    assert AccuracySpec.parse("y1<=1.5@100", n=2, r=1).requirements[0].settle_time(400.0) == 100.0


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("x3<=0.1", "x3 is not a state of this plant (x1..x2)"),
        ("y1<=abc", "bound 'abc' is not a number"),
        ("x1<=0", "the bound must be > 0"),
        ("x1<0.1", "expected [mean:]NAME<=BOUND[@TIME]"),
        ("x1<=0.1@T/0.5", "T/k needs k >= 1"),
        ("x1<=0.1@-3", "the settling time must be >= 0 s"),
        ("x1<=0.1,x1<=0.2", "names x1 twice"),
        ("z1<=0.1", "unknown name 'z1'"),
        ("x1<=0.1@20", "settling time 20 s is after the last time"),
    ],
)
def test_a_bad_spec_is_one_line_and_exit_2(tmp_path: Path, capsys: Any, ex1: Design, spec: str, message: str) -> None:
    path = tmp_path / "d.toml"
    save_design(ex1, path)
    assert main(["tune", str(path), "--accuracy", spec, "--laws", "periodic", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("etpo tune: error:") and message in err[0]
    assert not (tmp_path / "d-tuned.toml").exists()


def test_the_cli_reports_winner_and_runner_up_writes_the_design_and_the_plot(
    tmp_path: Path, capsys: Any, ex1: Design
) -> None:
    path, out, png = tmp_path / "d.toml", tmp_path / "t.toml", tmp_path / "t.png"
    save_design(ex1, path)
    argv = ["tune", str(path), "--accuracy", SPEC, "--laws", "periodic,relative", "--out", str(out)]
    assert main([*argv, "--plot", str(png)]) == 0
    cap = capsys.readouterr()
    assert "winner:" in cap.out and "runner-up:" in cap.out and f"written to {out}" in cap.out
    assert "etpo tune: periodic period" in cap.err  # progress on stderr
    tuned = load_design(out)
    assert tuned.law.kind in ("periodic", "relative") and tuned.design_id != ex1.design_id
    assert png.stat().st_size > 10_000
    assert main([*argv, "--json", "--quiet"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["winner"]["design_id"] == tuned.design_id == s["tuned_design_id"] and s["runner_up"]["meets"]
    assert s["winner"]["sends"] <= s["runner_up"]["sends"]


def test_tune_on_the_record_replays_it_and_exits_1_when_nothing_meets(
    tmp_path: Path, capsys: Any, tune_record: list[str]
) -> None:
    base = [*tune_record, "--input-bands", "declared"]  # the band search is test_input_band's
    out = tmp_path / "t.toml"
    assert main([*base, "--accuracy", "mean:y1<=3@T/2", "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["winner"]["law"] == "absolute" and s["winner"]["violations"] == 0 and s["winner"]["valid"]
    assert load_design(out).law.kind == "absolute"
    # Below the declared noise bound (v_abs 0.54 V) no bracket of the output can go.
    assert main([*base, "--accuracy", "mean:y1<=0.3@T/2", "--out", str(tmp_path / "u.toml")]) == 1
    assert "no law met the accuracy" in capsys.readouterr().out
    assert main([*base, "--accuracy", "y1<=3", "--plant", "nonlinear"]) == 2
    assert "--plant is for the simulator" in capsys.readouterr().err


def test_unknown_law_in_the_api_is_an_input_error(ex1: Design) -> None:
    with pytest.raises(InputError, match="unknown law 'bogus'"):
        tune(ex1, AccuracySpec.parse(SPEC, n=2, r=1), Simulated(), ["bogus"])


def test_the_descent_stops_on_a_plateau_but_not_before_the_law_sends() -> None:
    """A law whose accuracy no longer improves (mixed's relative floor) stops; one that has sent only its initial
    sample so far (the band not reached yet) goes on down the grid."""
    from etpo.design_tool.tune import PLATEAU, search_scalar

    spec = AccuracySpec.parse("x1<=0.01", n=1, r=1)

    def run(curve: Any) -> list[Point]:
        return search_scalar(lambda v: Point("mixed", "delta", v, *curve(v)), 1e-4, 1.0, 12, 0, spec)

    def point(sends: int, acc: float) -> tuple[int, tuple[float, ...], bool, int, bool, str]:
        return sends, (acc,), True, 0, acc <= 0.01, "id"

    def plateau(v: float) -> Any:
        return point(12, 0.05) if v < 0.3 else point(1, 1.0)

    def cheap_end(v: float) -> Any:
        return point(1, 1.0) if v > 1e-3 else point(500, 0.005)

    assert len(run(plateau)) == 2 + PLATEAU + 1  # 2 one-sample points, then PLATEAU + 1 at 12 sends: stop
    assert run(cheap_end)[-1].meets  # ten one-sample points in a row did not stop it


def test_scenario_takes_another_files_scenario_table(tmp_path: Path, capsys: Any, ex1: Design) -> None:
    path, out = tmp_path / "d.toml", tmp_path / "t.toml"
    save_design(ex1, path)
    other = tmp_path / "s.toml"
    other.write_text("[scenario]\nx0 = [1.0, 1.0]\nhorizon = 20.0\n")
    argv = ["tune", str(path), "--accuracy", "x1<=0.05@T/2", "--laws", "periodic", "--quiet", "--out", str(out)]
    assert main([*argv, "--scenario", str(other), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    tuned = load_design(out)
    assert tuned.scenario.horizon == 20.0 and list(tuned.scenario.x0) == [1.0, 1.0]
    np.testing.assert_array_equal(tuned.scenario.xhat0, ex1.scenario.xhat0)  # the design's own initial bracket
    assert s["winner"]["sends"] == simulate(tuned).metrics.transmissions
    other.write_text("[plant]\nA = [[-1.0]]\n")
    assert main([*argv, "--scenario", str(other)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no [scenario] table" in err[0]

"""The held input's band as a design parameter (etpo.shared.input_band, docs/design.md "The held input's band").

The disturbance bound re-declared for another band keeps the bracket valid (a small exact plant, and the
cascaded-tanks record: 0 violations, output coverage 1.0); a sensor holding the input twice as wide as the
design's band, forced past the check, breaks it; a design with another band has another id, so the wire
refuses its samples; ``etpo tune --replay`` picks a wider band when it is cheaper, and no point of a grid
the test runs itself (law parameter x band) meets the accuracy with fewer transmissions.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from robust_helpers import one_tank_design

from etpo.cli import main
from etpo.design_tool.accuracy_spec import AccuracySpec
from etpo.design_tool.replay import replay
from etpo.design_tool.tune import Recorded, default_bands, law_design, tune
from etpo.shared.design_file import Design, load_design, save_design
from etpo.shared.errors import InputError
from etpo.shared.input_band import band_grid, input_range, reband, with_input_band
from etpo.shared.plant_file import InputSchedule, load_plant_file
from etpo.shared.readings import Reading
from etpo.shared.uncertainty import Uncertainty
from etpo.shared.wire import WireError, decode_sample, encode_sample

#: The small plant: x' = -x + u + w, y = x, readings every H s; the design's w covers a held input within BAND.
H, BAND, STEP_AT, T_END = 0.1, 0.5, 5.0, 20.0


def _one_tank(band: float = BAND) -> Design:
    """``x' = -x + u + w`` with ``w`` covering exactly a held input within ``band`` (no other disturbance),
    inputs up to 2 (the scenario's, which the sampled margin covers), noise 0.01, no gain, and send-on-delta
    with a delta so wide that only the input makes it send."""
    return one_tank_design(band, H, T_END, InputSchedule.constant(np.array([2.0]), 1))


def _one_tank_readings(jump: float) -> list[Reading]:
    """The exact plant (w = 0) from its equilibrium x = 1 at u = 1; at STEP_AT the input jumps by ``jump``."""
    t = np.arange(round(T_END / H) + 1) * H
    u = np.where(t < STEP_AT, 1.0, 1.0 + jump)
    x, out = 1.0, []
    for k, tk in enumerate(t):
        out.append(Reading(float(tk), np.array([x]), np.array([u[k]])))
        x = u[k] + (x - u[k]) * np.exp(-H)  # exact zero-order hold step
    return out


def test_reband_widens_and_narrows_w_by_the_input_gain_and_nothing_else() -> None:
    d = _one_tank()
    b = d.uncertainty
    assert b is not None
    wide = reband(b, 2.0)
    np.testing.assert_allclose(wide.w_lo, [-2.0])
    np.testing.assert_allclose(wide.w_hi, [2.0])
    assert wide.input_band == 2.0 and wide.v_abs == b.v_abs and wide.sample_period == b.sample_period
    back = reband(wide, BAND)
    np.testing.assert_allclose([back.w_lo[0], back.w_hi[0]], [-BAND, BAND])
    zero = reband(b, 0.0)  # never below what the declared w minus |B| * declared band leaves (here 0)
    np.testing.assert_allclose([zero.w_lo[0], zero.w_hi[0]], [0.0, 0.0])
    # An uncertain B: widen with B_hi (the most the held error can add), narrow with B_lo (the least it added).
    ub = Uncertainty(**{**_fields(b), "B_lo": np.array([[0.5]]), "B_hi": np.array([[2.0]])})
    np.testing.assert_allclose(reband(ub, 1.5).w_hi, [BAND + 2.0 * 1.0])
    np.testing.assert_allclose(reband(ub, 0.25).w_hi, [BAND - 0.5 * 0.25])
    ids = {with_input_band(d, v).design_id for v in (BAND, 1.0, 2.0)}
    assert len(ids) == 3 and with_input_band(d, BAND) is d
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="input band must be a finite number >= 0"):
            reband(b, bad)
    exact = Design(d.system, d.scenario, d.law, d.L)
    with pytest.raises(InputError, match=r"declares no \[uncertainty\] bounds"):
        with_input_band(exact, 1.0)


def _fields(b: Uncertainty) -> dict[str, Any]:
    return {k: getattr(b, k) for k in b.__dataclass_fields__ if k != "source"}


def test_band_grid_and_the_input_range() -> None:
    assert band_grid(1.0, 6.0) == (1.0, 2.0, 4.0, 6.0)
    assert band_grid(1.0, 20.0) == (1.0, 2.0, 4.0, 8.0, 20.0)
    assert band_grid(0.0, 3.0) == (0.0, 3.0)
    assert input_range([np.array([1.0, 4.0]), None, np.array([3.0, 0.5])]) == 3.5
    assert input_range([None]) == 0.0


def test_a_sensor_holding_the_input_twice_the_design_band_breaks_the_bracket_the_widened_design_holds() -> None:
    """The input jumps by 0.95 (above the design's band 0.5, below twice it). The sensor that keeps the
    design's band sends the input and the bracket covers every reading; one holding it within 1.0, forced
    past the check, sends nothing after t0: the observer assumes u = 1 + w within 0.5, the plant settles at
    1.95, and the bracket loses it. The same sensor with the design re-declared for 1.0 is covered again."""
    d = _one_tank()
    readings = _one_tank_readings(0.95)
    kept = replay(d, readings, period=H)
    assert kept.stats.sent["input"] == 1 and kept.output_coverage == 1.0 and kept.guaranteed
    forced = replay(d, readings, period=H, input_band=2 * BAND)
    assert forced.stats.sent["input"] == 0
    assert forced.output_coverage < 0.9 and int((~forced.covered).sum()) > 50  # violations, loudly:
    assert any("held up to 1 off, the design's disturbance bound covers 0.5" in n for n in forced.notes)
    assert not forced.guaranteed
    widened = with_input_band(d, 2 * BAND)
    held = replay(widened, readings, period=H)
    assert held.stats.sent["input"] == 0 and held.output_coverage == 1.0 and held.guaranteed and not held.notes


def test_a_design_with_another_band_is_refused_by_id_between_sensor_and_observer() -> None:
    d = _one_tank()
    other = with_input_band(d, 2 * BAND)
    ev = replay(other, _one_tank_readings(0.0), period=H).events[0]
    assert other.design_id != d.design_id
    decode_sample(encode_sample(other.design_id, 1, ev), design_id=other.design_id, n_outputs=1)
    with pytest.raises(WireError):
        decode_sample(encode_sample(other.design_id, 1, ev), design_id=d.design_id, n_outputs=1)


def test_the_band_is_in_the_design_file_and_its_id(tmp_path: Path, tanks: tuple[Path, Path]) -> None:
    """``etpo fit --input-band 1`` declares the band its w covers; a re-declared design saves and loads with it."""
    plant, design = tanks
    d = load_design(design)
    assert d.uncertainty is not None and d.uncertainty.input_band == 1.0
    assert load_plant_file(plant, warn=False).uncertainty.input_band == 1.0  # type: ignore[union-attr]
    wide = with_input_band(d, 4.0)
    save_design(wide, tmp_path / "wide.toml")
    back = load_design(tmp_path / "wide.toml")
    assert back.design_id == wide.design_id != d.design_id and back.uncertainty.input_band == 4.0  # type: ignore[union-attr]
    np.testing.assert_allclose(back.uncertainty.w_hi - d.uncertainty.w_hi, d.system.B[:, 0] * 3.0)  # type: ignore[union-attr]


def _record(tanks: tuple[Path, Path]) -> tuple[Design, Recorded]:
    from etpo.resources import example_record

    plant, design = tanks
    rec = example_record("cascaded_tanks") / "estimation.csv"
    d = load_design(design)
    return d, Recorded.from_files(rec, d, plant)


def test_widened_designs_keep_the_bracket_on_the_record(tanks: tuple[Path, Path]) -> None:
    """Every band of the tuner's grid, for a law of each kind: guaranteed, 0 readings uncovered; the whole
    range sends the input once (with the first reading), and a wider band never sends the input more often."""
    d, runner = _record(tanks)
    bands = default_bands(d, runner)
    assert bands is not None and bands[0] == 1.0 and bands[-1] == pytest.approx(runner.input_range())
    plant = load_plant_file(tanks[0], warn=False).uncertainty
    for kind, value in (("relative", 0.3), ("absolute", 1.5), ("periodic", 40.0)):
        by_input = []
        for b in bands:
            r = runner.replay(law_design(d, kind, value, input_band=b))
            assert r.guaranteed and r.output_coverage == 1.0 and int((~r.covered).sum()) == 0, (kind, b, r.notes)
            by_input.append(r.stats.sent["input"])
        assert by_input == sorted(by_input, reverse=True) and by_input[-1] == 0, (kind, by_input)
        assert by_input[0] > 10  # the declared 1 V band: the pump input alone forces many sends
    assert plant is not None and plant.input_band == 1.0


def test_the_tuner_picks_a_wider_band_when_cheaper_and_no_grid_point_is_cheaper(tanks: tuple[Path, Path]) -> None:
    """Send-on-delta at 3 V: its best point uses a band wider than the declared 1 V, it meets the accuracy
    re-run from the tuned design alone, and no (delta, band) of a grid run here meets it with fewer sends."""
    d, runner = _record(tanks)
    spec = AccuracySpec.parse("mean:y1<=3@T/2", n=d.system.n, r=d.system.r)
    bands = default_bands(d, runner)
    res = tune(d, spec, runner, ["absolute"], coarse=8, refine=3, bands=bands)
    best = res.laws["absolute"].best
    declared = tune(d, spec, runner, ["absolute"], coarse=8, refine=3).laws["absolute"].best
    assert best is not None and declared is not None and res.laws["absolute"].verified
    assert best.input_band is not None and best.input_band > 1.0 and best.sends < declared.sends
    assert res.tuned is not None and res.tuned.uncertainty.input_band == best.input_band  # type: ignore[union-attr]
    assert res.tuned.design_id == best.design_id
    again = runner.run(res.tuned)
    assert again.valid and again.sends == best.sends and again.violations == 0
    ys = runner.output_scale(d)
    for b in bands:  # type: ignore[union-attr]
        for v in np.geomspace(0.05 * ys, 2.0 * ys, 10):
            o = runner.run(law_design(d, "absolute", float(v), input_band=b))
            if o.valid and o.sends < best.sends:
                got = spec.achieved(o.t - o.t[0], o.upper, o.lower, d.system.C, runner.horizon(d))
                assert not spec.met(got), (b, v, o.sends, got)


def test_tune_cli_reports_the_band_per_law_and_refuses_bad_bands(
    tmp_path: Path, capsys: Any, tune_record: list[str]
) -> None:
    base = tune_record
    rec, plant = base[base.index("--replay") + 1], base[base.index("--plant-file") + 1]
    out = tmp_path / "t.toml"
    png = tmp_path / "t.png"
    argv = [*base, "--accuracy", "mean:y1<=3@T/2", "--out", str(out), "--input-bands", "1,4", "--plot", str(png)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "absolute: " in text and "at input band 4" in text and "input band 4:" in text
    assert png.stat().st_size > 10_000
    assert main([*argv, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["winner"]["input_band"] == 4.0 and {p["input_band"] for p in s["laws"]["absolute"]["evaluated"]} == {
        1.0,
        4.0,
    }
    tuned = load_design(out)
    assert tuned.uncertainty is not None and tuned.uncertainty.input_band == 4.0
    # The tuned design replays against the plant file it came from (its bounds re-declared for the band).
    assert main(["simulate", str(out), "--replay", str(rec), "--plant-file", str(plant), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["guaranteed"] and s["output_coverage"] == 1.0 and s["design_id"] == tuned.design_id
    for extra, msg in (
        (["--input-bands", "1,-2"], "--input-bands: every band must be a finite number >= 0"),
        (["--input-bands", "wide"], "--input-bands: expected auto, declared or numbers"),
        (["--input-band", "2"], "--input-band: the design's bounds cover an input band of 1"),
    ):
        assert main([*base, "--accuracy", "mean:y1<=3@T/2", "--out", str(out), *extra]) == 2
        assert msg in capsys.readouterr().err


def test_a_design_without_a_declared_band_falls_back_to_the_plant_files() -> None:
    """A design whose bounds do not say which band they cover is checked against the plant file's [record] band."""
    from dataclasses import replace

    d = _one_tank()
    legacy = replace(d, uncertainty=replace(d.uncertainty, input_band=None))
    r = replay(legacy, _one_tank_readings(0.0), period=H, input_band=1.0, covered_band=0.5)
    assert r.notes == [
        "the input is held up to 1 off, the plant file's disturbance bound covers 0.5 (etpo fit --input-band; "
        "etpo tune --replay re-declares it)"
    ]
    assert replay(legacy, _one_tank_readings(0.0), period=H, input_band=0.5, covered_band=0.5).notes == []


def test_every_sensor_source_holds_the_input_to_the_design_band_unless_told(tanks: tuple[Path, Path]) -> None:
    """The live source and the record replay take their band from one place: the flag, else the design's, else the
    plant file's [record] band, else 0 (a design without a declared band: today's behaviour)."""
    import argparse

    from etpo.shared.readings_cli import input_band

    d = load_design(tanks[1])
    wide = with_input_band(d, 4.0)
    no_flag = argparse.Namespace(input_band=None, plant_file=None)
    assert input_band(no_flag, design=wide) == 4.0 and input_band(no_flag, design=d) == 1.0
    assert input_band(argparse.Namespace(input_band=0.5, plant_file=None), design=wide) == 0.5  # the flag wins
    assert input_band(no_flag) == 0.0  # no design, no plant file
    with pytest.raises(InputError, match="--input-band"):
        input_band(argparse.Namespace(input_band=-1.0, plant_file=None), design=wide)


def test_a_w_thinner_than_its_own_input_band_is_refused_and_never_re_declared() -> None:
    """A declaration saying its w covers a held input within 0.5 (B = 1) must hold -/+ 0.5 at least: w = +-0.1
    contradicts it (found by an outside review: narrowing it for band 0 gave w = [0.4, -0.4], an empty set)."""
    from dataclasses import replace

    from etpo.shared.errors import ModelError

    d = _one_tank()
    thin = replace(d.uncertainty, w_lo=np.array([-0.1]), w_hi=np.array([0.1]))
    with pytest.raises(ModelError, match=r"narrower than the held input alone .*input_band = 0\.5"):
        thin.check(d.system)
    with pytest.raises(InputError, match=r"narrower than its band 0\.5 allows"):
        with_input_band(replace(d, uncertainty=thin), 0.0)  # not checked (made in code): refused all the same
    exact = replace(d.uncertainty, w_lo=np.array([-0.5]), w_hi=np.array([0.5]))  # just wide enough: accepted
    exact.check(d.system)
    narrowed = reband(exact, 0.0)
    assert narrowed.w_lo[0] == pytest.approx(0.0) and narrowed.w_hi[0] == pytest.approx(0.0)

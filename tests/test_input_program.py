"""A known input program (``[uncertainty] input_reference = "program"``, etpo.shared.input_band).

The input band is kept around the scenario's input schedule, which both sides know, instead of the last
sent input: a plant that follows its program sends no input at all, and the bracket covers every reading;
a plant that leaves it is sent at once, both sides end the program at that sample and hold the input; a
sensor that ignores the departure while the observer follows the program breaks the bracket (asserted).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from robust_helpers import one_tank_design

from etpo.cli import main
from etpo.design_tool.replay import replay
from etpo.resources import example_record
from etpo.shared.design_file import Design, load_design
from etpo.shared.errors import InputError
from etpo.shared.input_band import off_program, program_of, sensor_program
from etpo.shared.measurement import reading_interval
from etpo.shared.observer import BracketObserver
from etpo.shared.plant_file import InputSchedule
from etpo.shared.readings import Reading, ReadingTrigger

#: x' = -x + u + w, y = x, readings every H s; the program moves the input at every reading.
H, BAND, LEAVE_AT, T_END = 0.1, 0.05, 5.0, 20.0
GRID = np.arange(round(T_END / H) + 1) * H
PROGRAM = 1.0 + 0.4 * np.sin(0.5 * GRID)


def _design(reference: str = "program") -> Design:
    """``x' = -x + u + w``, ``w`` covering exactly an input within BAND of its reference; send-on-delta with a
    delta so wide that only the input makes it send; the scenario's input is the program."""
    return one_tank_design(BAND, H, T_END, InputSchedule(GRID, PROGRAM[:, None]), reference=reference)


def _readings(jump: float) -> list[Reading]:
    """The exact plant (w = 0) from x = 1 driven by the program, ``+ jump`` from LEAVE_AT on."""
    u = PROGRAM + np.where(GRID < LEAVE_AT, 0.0, jump)
    x, out = 1.0, []
    for k, tk in enumerate(GRID):
        out.append(Reading(float(tk), np.array([x]), np.array([u[k]])))
        x = u[k] + (x - u[k]) * np.exp(-H)  # exact zero-order hold step
    return out


def test_a_plant_on_its_program_sends_no_input_and_the_bracket_holds() -> None:
    """Held, the moving input is sent dozens of times; on the program, never, with every reading covered."""
    readings = _readings(0.0)
    held = replay(_design("held"), readings, period=H)
    on = replay(_design(), readings, period=H)
    assert held.stats.sent["input"] > 40 and held.output_coverage == 1.0 and held.guaranteed
    assert on.stats.sent.get("input", 0) == 0 and len(on.events) == 1
    assert on.output_coverage == 1.0 and on.guaranteed and not on.notes
    assert _design().design_id != _design("held").design_id  # the reference is in the id


def test_leaving_the_program_is_sent_at_once_and_both_sides_hold_the_input_from_there() -> None:
    d = _design()
    readings = _readings(-0.5)
    r = replay(d, readings, period=H)
    inputs = [ev for ev in r.events if ev.reason_name == "input"]
    assert inputs and inputs[0].t == pytest.approx(LEAVE_AT)  # then held: the moving input is sent as it moves
    assert r.output_coverage == 1.0 and r.guaranteed
    program = program_of(d)
    assert program is not None and off_program(program, BAND, inputs[0].t, inputs[0].u)
    obs = BracketObserver(d)  # the observer fed the events ends the program at the same sample
    for ev in r.events:
        obs.apply(ev.t, ev.y, ev.u)
        assert obs.on_program == (ev.t < LEAVE_AT - H / 2)
    back = BracketObserver.restored(d, obs.snapshot())  # a restart keeps the held input, not the program
    assert not back.on_program and back.estimate(T_END).upper == pytest.approx(obs.estimate(T_END).upper)


def test_a_sensor_that_ignores_a_departure_breaks_the_bracket_of_an_observer_on_the_program() -> None:
    """The must-break case: the observer follows the program, the sensor (forced) never sends the input."""
    d = _design()
    readings = _readings(-0.5)
    trigger = ReadingTrigger(d.law, 1, 1, input_band=1e9)  # no program, no input ever sent after t0
    obs = BracketObserver(d)
    bad = 0
    for rd in readings:
        ev = trigger.offer(rd)
        if ev is not None:
            obs.apply(ev.t, ev.y, ev.u)
        est = obs.estimate(rd.t)
        lo, hi = reading_interval(rd.y[None, :], d.uncertainty.v_abs, d.uncertainty.v_rel, d.uncertainty.y_min,
                                  d.uncertainty.y_max)  # fmt: skip
        bad += int(est.upper[0] < lo[0, 0] or est.lower[0] > hi[0, 0])
    assert trigger.stats.sent.get("input", 0) == 0 and bad > 100  # 149 of 201 (2026-12-17)


def test_a_sensor_under_a_program_must_keep_the_designs_band() -> None:
    d = _design()
    assert sensor_program(d, BAND) is program_of(d)
    with pytest.raises(InputError, match="must keep the design's own"):
        replay(d, _readings(0.0), period=H, input_band=2 * BAND)
    assert sensor_program(_design("held"), 2 * BAND) is None
    with pytest.raises(Exception, match="input_reference"):
        replace(d.uncertainty, input_reference="future").check(d.system)
    with pytest.raises(Exception, match="needs the band"):
        replace(d.uncertainty, input_band=None).check(d.system)


def test_the_record_with_its_input_as_a_program_sends_the_output_alone(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``etpo fit --input-program``: the plant file's scenario input is the record's, the band is kept
    around it; replayed (the CLI, as docs/real_data.md shows), no input is sent, every reading is covered,
    and the predictive law needs at most 1/2.5 of send-on-delta's transmissions at the same delta."""
    record = example_record("cascaded_tanks") / "estimation.csv"
    plant, design = tmp_path / "tp.toml", tmp_path / "tpd.toml"
    assert main(["fit", str(record), "-o", str(plant), "--input-band", "0", "--input-program"]) == 0
    assert main(["design", str(plant), "--alpha", "0.1", "--beta", "1.1", "-o", str(design)]) == 0
    d = load_design(design)
    assert d.uncertainty is not None and d.uncertainty.input_reference == "program"
    assert len(d.scenario.input.times) == 1024
    capsys.readouterr()
    sent = {}
    for law in (["absolute"], ["predictive", "--predictor", "declared"]):
        argv = ["simulate", str(design), "--replay", str(record), "--plant-file", str(plant), "--law", *law,
                "--abs-threshold", "1", "--json"]  # fmt: skip
        assert main(argv) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["guaranteed"] and out["output_coverage"] == 1.0 and "input" not in out["by_reason"]
        sent[law[0]] = out["transmissions"]
    assert sent["predictive"] * 2.5 <= sent["absolute"], sent  # 12 vs 34 (2026-12-17)
    assert main([*argv[:-1], "--input-band", "1"]) == 2  # a sensor under a program keeps the design's band
    assert "must keep the design's own (0)" in capsys.readouterr().err

"""Outside review 16p of the known input program (``[uncertainty] input_reference = "program"``).

Two ways an observer published "guaranteed" while the true state left its bracket, both on a cascade
``x1' = -x1 + u + w``, ``x2' = x1 - x2``, ``y = x2`` (the input's error reaches the reading only
through ``x2``, so the readings do not expose it):

- a program that switches between two readings: the sensor checks the input at the readings only,
  while the observer switches to the program's new value at once (the record's input is held from
  one reading to the next);
- an input departure held back by ``min_inter_event``: the trigger marked a held-back *output*
  crossing ``late`` (uncertified on both sides) but forgot a held-back *input* one, so a departure
  shorter than ``tau`` was never sent at all (the held band had the same gap).

Each has its control: the same departure sent at once (``tau = 0``), the same switch on a reading.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm

from etpo.design_tool.replay import ReplayResult, replay
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.model import PositiveSystem
from etpo.shared.plant_file import InputSchedule, Scenario
from etpo.shared.readings import Reading
from etpo.shared.uncertainty import Uncertainty

H, BAND, T_END = 0.1, 0.05, 20.0
GRID = np.arange(round(T_END / H) + 1) * H
A = np.array([[-1.0, 0.0], [1.0, -1.0]])
B = np.array([[1.0], [0.0]])
C = np.array([[0.0, 1.0]])


def _design(program: InputSchedule, *, reference: str = "program", tau: float = 0.0, delta: float = 100.0) -> Design:
    """The cascade with ``w1`` covering exactly an input within BAND of its reference; the scenario's
    input is ``program``; send-on-delta with ``delta`` and ``min_inter_event = tau``."""
    bounds = Uncertainty(
        A_lo=A, A_hi=A, B_lo=B, B_hi=B, w_lo=np.array([-BAND, 0.0]), w_hi=np.array([BAND, 0.0]),
        v_abs=np.array([0.01]), v_rel=np.zeros(1), y_min=np.array([-np.inf]), y_max=np.array([np.inf]),
        x0_lo=np.zeros(2), x0_hi=np.array([5.0, 5.0]), sample_period=H, x_max=np.array([10.0, 10.0]),
        input_band=BAND, input_reference=reference,
    )  # fmt: skip
    system = PositiveSystem(A, C, B, name="cascade")
    scenario = Scenario(np.array([1.0, 1.0]), np.array([5.0, 5.0]), np.zeros(2), T_END, program)
    law = EventLawConfig(alpha=0.1, beta=1.1, kind="absolute", abs_threshold=delta, min_inter_event=tau)
    bounds.check(system)
    return Design(system, scenario, law, np.zeros((2, 1)), method="lp", uncertainty=bounds)


def _readings(u_of_t: Callable[[float], float]) -> tuple[list[Reading], np.ndarray]:
    """The exact plant (w = 0, x0 = 1) under the input ``u_of_t(t_k)`` held from each reading to the
    next (as a record holds it), and its true states at the readings."""
    M = expm(np.block([[A, B], [np.zeros((1, 3))]]) * H)
    x, out, states = np.array([1.0, 1.0]), [], []
    for tk in GRID:
        u = u_of_t(float(tk))
        out.append(Reading(float(tk), C @ x, np.array([u])))
        states.append(x.copy())
        x = M[:2, :2] @ x + M[:2, 2] * u
    return out, np.array(states)


def _misses(r: ReplayResult, states: np.ndarray) -> int:
    """Readings at which the true state is outside the published bracket."""
    return int(np.sum(np.any((states > r.upper + 1e-9) | (states < r.lower - 1e-9), axis=1)))


STEP = InputSchedule(np.array([0.0, 10.0]), np.array([[1.0], [2.0]]))


def _on_step(t: float) -> float:
    return 1.0 if t < 10.0 - 1e-9 else 2.0


@pytest.mark.parametrize("reference", ["program", "held"])
def test_an_input_departure_held_back_by_the_minimum_inter_event_time_is_not_guaranteed(reference: str) -> None:
    """An output event at 11.1 s, then the input 0.3 (6 bands) under the program for 0.4 s, back on it
    before ``tau = 0.5`` s ran out: never sent, the bracket misses x1, and it must not be "guaranteed"."""
    first = [ev.t for ev in replay(_design(STEP, delta=0.3), _readings(_on_step)[0], period=H).events if ev.t > 10]
    assert first and first[0] == pytest.approx(11.1)
    t_e = first[0]

    def departing(t: float) -> float:
        return _on_step(t) - (0.3 if t_e + 0.05 < t < t_e + 0.45 else 0.0)

    readings, states = _readings(departing)
    sent_at_once = replay(_design(STEP, reference=reference, delta=0.3), readings, period=H)
    assert sent_at_once.stats.sent["input"] >= 1 and _misses(sent_at_once, states) == 0 and sent_at_once.guaranteed
    held_back = replay(_design(STEP, reference=reference, tau=0.5, delta=0.3), readings, period=H)
    assert _misses(held_back, states) > 0  # 14 of 201 (2026-12-17)
    assert not held_back.guaranteed, held_back.failed_assumptions()


def test_a_program_that_switches_between_readings_is_not_guaranteed() -> None:
    """The program steps 1 -> 3 at 10.05 s, the plant's input (read at the readings, held between them)
    at 10.1 s: every reading is on the program, the bracket misses x1, and it must say so."""
    readings, states = _readings(lambda t: 1.0 if t < 10.1 - 1e-9 else 3.0)
    on_grid = replay(_design(InputSchedule(np.array([0.0, 10.1]), np.array([[1.0], [3.0]]))), readings, period=H)
    assert on_grid.stats.sent.get("input", 0) == 0 and _misses(on_grid, states) == 0 and on_grid.guaranteed
    off = _design(InputSchedule(np.array([0.0, 10.05]), np.array([[1.0], [3.0]])))
    between = replay(off, readings, period=H)
    assert between.stats.sent.get("input", 0) == 0 and _misses(between, states) > 0  # 7 of 201 (2026-12-17)
    assert not between.guaranteed
    assert any("10.05" in note for note in between.notes), between.notes
    held = replay(replace(off, uncertainty=replace(off.uncertainty, input_reference="held")), readings, period=H)
    assert not any("10.05" in note for note in held.notes)  # the held band never looks at the program

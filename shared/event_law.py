"""The event law: when the sensor transmits, and what the observer may assume in between.

The paper's law (its eqs. 2-5) keeps the weighted sampling error
``eps(t) = beta y(t_k) - y(t)`` below ``(alpha beta + beta - 1) y(t)`` componentwise. Solving
that inequality for ``y``

.. math::

    \\beta y_i(t_k) - y_i(t) \\le (\\alpha\\beta + \\beta - 1) y_i(t)
    \\iff y_i(t) \\ge \\frac{y_i(t_k)}{1 + \\alpha},

shows it only bounds ``y`` from **below**. The observer's upper estimate, however, rests on
``eps(t) >= 0``, i.e. ``y_i(t) <= beta y_i(t_k)``, which the paper assumes ("a sufficiently large
beta") and never enforces. etpo's default rule ``"positive"`` fires on either edge of the band

.. math::

    \\underline{y}_i = \\frac{y_i(t_k)}{1 + \\alpha} - \\delta, \\qquad
    \\overline{y}_i = \\beta\\, y_i(t_k) + \\delta,

so ``lower <= x <= upper`` holds by construction. ``rule = "paper"`` drops the upper edge (the
literal law). ``delta`` (``abs_threshold``, default 0) widens the band so that outputs at or
near zero, or noisy ones, cannot cause an event storm; the observer is driven by the same
widened edges, so the bracket still holds, but the estimates converge only to a neighbourhood
of size ``O(delta)`` of the truth. ``tau_min`` (``min_inter_event``) forbids events closer than
``tau_min``; if the output leaves the band during that dead time the next event carries reason
``LATE`` and the observer stops calling its estimate guaranteed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from etpo.shared import laws

__all__ = [
    "REASON_NAMES",
    "TRIGGER_ASSUMPTION",
    "TRIGGER_DEADBAND",
    "TRIGGER_INITIAL",
    "TRIGGER_INPUT",
    "TRIGGER_LATE",
    "TRIGGER_LOWER",
    "TRIGGER_PERIODIC",
    "TRIGGER_UPPER",
    "Event",
    "band",
    "drive_values",
    "violation",
]

TRIGGER_INITIAL = 0
TRIGGER_LOWER = 1
TRIGGER_UPPER = 2
TRIGGER_PERIODIC = 3
TRIGGER_DEADBAND = 4
TRIGGER_LATE = 5
#: The known input changed (or left its band): sent so the observer never assumes an input it has not received.
TRIGGER_INPUT = 6
#: A declared assumption failed (a simulating sensor saw the true state leave the declared range): the
#: observer's bracket is not guaranteed from this sample on.
TRIGGER_ASSUMPTION = 7

REASON_NAMES: dict[int, str] = {
    TRIGGER_INITIAL: "initial",
    TRIGGER_LOWER: "lower",
    TRIGGER_UPPER: "upper",
    TRIGGER_PERIODIC: "periodic",
    TRIGGER_DEADBAND: "deadband",
    TRIGGER_LATE: "late",
    TRIGGER_INPUT: "input",
    TRIGGER_ASSUMPTION: "assumption",
}


@dataclass(frozen=True)
class Event:
    """One transmission of the sensor.

    Attributes
    ----------
    seq : int
        Sequence number, 0 for the initial transmission at ``t0``.
    t : float
        Plant time ``t_k`` in seconds.
    y : (r,) ndarray
        The transmitted output ``y(t_k)``.
    reason : int
        ``TRIGGER_*`` code: which rule made the sensor send.
    output : int
        Index of the output that crossed its band edge, ``-1`` when none did (initial, periodic, input).
    u : (m,) ndarray or None
        The known input ``u(t_k)`` the sensor measured, held by the observer from ``t_k`` on;
        ``None`` (sent as an empty array) means "the design's scenario input".
    """

    seq: int
    t: float
    y: np.ndarray
    reason: int
    output: int = -1
    u: np.ndarray | None = None

    @property
    def reason_name(self) -> str:
        return REASON_NAMES.get(self.reason, f"reason-{self.reason}")


class BandLaw(Protocol):
    """What the band's edges need of an event law (``etpo.shared.design_file.EventLawConfig`` is
    one): this module is math, and does not depend on the design file's format."""

    alpha: float
    beta: float
    abs_threshold: float
    rule: str
    #: One of :data:`etpo.shared.laws.KINDS` (a law without it is ``relative``).
    kind: str
    rel: float
    width: str


def band(law: BandLaw, y_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges ``(lo, hi)`` of the interval the law keeps ``y`` in after sending ``y_k``.

    ``hi`` is ``+inf`` under the paper's literal rule, which has no upper edge. The edges of every
    law are declared in :func:`etpo.shared.laws.edges`; a ``predictive`` band follows the
    prediction, not ``y_k`` (:mod:`etpo.shared.predictive`), so it has no band of ``y_k`` alone.

    Raises
    ------
    ValueError
        For a ``predictive`` law.
    """
    if laws.predictive(law):
        raise ValueError("a predictive law's band follows the prediction yhat(t), not the last sample")
    return laws.edges(law, y_k)


def drive_values(law: BandLaw, y_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Held outputs ``(y_up, y_lo)`` that drive the upper and lower observers.

    ``y_up`` is the band's upper edge (``beta y_k + delta``, the paper's ``beta y(t_k)`` plus the
    guard, under the default law); ``y_lo`` is the lower band edge, clipped at 0 because ``y >= 0``
    is known anyway. A static law only (``relative``, ``absolute``, ``mixed``); a ``relative`` law's
    upper drive is ``beta y_k + delta`` under either rule, as the paper's observer has it.
    """
    y_k = np.asarray(y_k, dtype=float)
    if getattr(law, "kind", "relative") == "relative":
        return law.beta * y_k + law.abs_threshold, np.maximum(y_k / (1.0 + law.alpha) - law.abs_threshold, 0.0)
    lo, hi = band(law, y_k)
    return hi, np.maximum(lo, 0.0)


def drive_edges(law: BandLaw, y_k: Sequence[float]) -> list[float]:
    """:func:`drive_values` of one sample in plain floats, ``[y_up..., y_lo...]``: the same
    operations element by element (``tests/test_event_law.py`` checks they agree bit for bit),
    for the observer's path of a lone sample, where a numpy call costs more than the arithmetic."""
    if getattr(law, "kind", "relative") != "relative":
        up, lo = drive_values(law, np.asarray(y_k, dtype=float))
        return [*up.tolist(), *lo.tolist()]
    a, beta, scale = law.abs_threshold, law.beta, 1.0 + law.alpha
    return [beta * v + a for v in y_k] + [max(v / scale - a, 0.0) for v in y_k]


def violation(y: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[int, int] | None:
    """``(reason, output)`` if ``y`` is outside ``[lo, hi]``, else ``None``.

    The output furthest outside its band (relative to the band's width) is named, so the
    reason is deterministic when several cross at once.
    """
    below = lo - y
    above = y - hi
    worst = np.maximum(below, above)
    i = int(np.argmax(worst))
    if worst[i] <= 0:
        return None
    return (TRIGGER_LOWER if below[i] >= above[i] else TRIGGER_UPPER), i

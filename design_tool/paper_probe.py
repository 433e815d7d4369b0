"""Which setting could have produced the paper's 85 packets in Example 2? A probe.

The paper states neither the coordinates (absolute levels ``H`` or deviations ``h = H - H0``),
nor whether its plant runs under the feedback ``u = -K h`` it lists, nor how often its event
generator checks the law. Some of these settings are not positive systems at all (deviations
from the paper's initial levels are negative; ``A - B K`` is not Metzler), so
:class:`~etpo.shared.sensor_core.SampleSource` rightly refuses them. This module counts the events
of the law on such trajectories anyway -- checked every ``h`` seconds on the exact linear
solution, with the law's band from :func:`etpo.shared.event_law.band` -- so that the reproduction
report can show what each setting gives.

Three forms of the trigger are counted: ``paper`` (``eps_i > (alpha beta + beta - 1) y_i``),
``positive`` (that, or ``eps_i < 0``) and ``norm`` (``||eps|| > (alpha beta + beta - 1) ||y||``,
the form Theorem 2's proof works with).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from etpo.shared.design_file import EventLawConfig
from etpo.shared.event_law import band
from etpo.shared.propagation import AffineFlow
from etpo.shared.three_tank import TankParameters, linearise

__all__ = ["PROBE_RULES", "ProbeRow", "count_sampled_events", "three_tank_probe"]

PROBE_RULES = ("paper", "positive", "norm")

#: First look-ahead of the scan for the next event; it doubles while nothing fires.
_FIRST_CHUNK = 16


@dataclass(frozen=True)
class ProbeRow:
    """Event counts of one setting and trigger form, per check interval."""

    setting: str
    rule: str
    counts: dict[float, int]


def _trigger(law: EventLawConfig, rule: str) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``fires(Y, y_k)``: which rows of ``Y`` violate the law after sending ``y_k``."""
    if rule == "norm":
        g = law.gamma

        def fires(Y: np.ndarray, y_k: np.ndarray) -> np.ndarray:
            return np.linalg.norm(law.beta * y_k - Y, axis=1) > g * np.linalg.norm(Y, axis=1)

        return fires
    lw = EventLawConfig(law.alpha, law.beta, rule=rule)

    def fires_band(Y: np.ndarray, y_k: np.ndarray) -> np.ndarray:
        # The band's edges are the paper's inequality solved for y, valid for either sign of y.
        lo, hi = band(lw, y_k)
        return np.any((lo > Y) | (hi < Y), axis=1)

    return fires_band


def count_sampled_events(Y: np.ndarray, law: EventLawConfig, rule: str) -> int:
    """Events of ``rule`` on the outputs ``Y[j] = y(j h)`` checked at every row (row 0 is ``t0``)."""
    fires = _trigger(law, rule)
    y_k = Y[0]
    j, count, N = 1, 0, len(Y)
    while j < N:
        width = _FIRST_CHUNK
        hit = None
        while j < N:
            block = np.flatnonzero(fires(Y[j : j + width], y_k))
            if block.size:
                hit = j + int(block[0])
                break
            j += width
            width *= 2
        if hit is None:
            return count
        count += 1
        y_k = Y[hit]
        j = hit + 1
    return count


def _outputs(F: np.ndarray, g: np.ndarray, z0: np.ndarray, C: np.ndarray, h: float, horizon: float) -> np.ndarray:
    k = round(horizon / h)
    return AffineFlow(F).march(z0, h, k, g) @ C.T


def three_tank_probe(
    params: TankParameters,
    C: np.ndarray,
    law: EventLawConfig,
    *,
    x0: np.ndarray,
    horizon: float,
    steps: tuple[float, ...] = (1.0, 0.1, 0.01),
) -> list[ProbeRow]:
    """Event counts of the three-tank under the settings the paper leaves open.

    Settings: absolute levels or deviations ``h = H - H0``; constant inflow (open loop) or the
    paper's ``u = -K h`` (closed loop); initial state the paper's ``H(0) = x0`` or, read as a
    deviation, ``h(0) = x0``.
    """
    A, B, u0 = linearise(params)
    K = np.asarray(params.K, dtype=float).reshape(1, 3)
    H0 = params.H0
    Acl = A - B @ K
    zero = np.zeros(3)
    settings = [
        ("absolute H, constant inflow (etpo)", A, B[:, 0] * u0, x0),
        ("absolute H, closed loop u = u0 - K (H - H0)", Acl, B[:, 0] * u0 + (B @ K @ H0), x0),
        ("deviation h = H - H0, constant inflow", A, zero, x0 - H0),
        ("deviation h = H - H0, closed loop u = -K h", Acl, zero, x0 - H0),
        ("deviation, h(0) = +0.01 (H(0) read as h(0)), constant inflow", A, zero, x0.copy()),
        ("deviation, h(0) = +0.01 (H(0) read as h(0)), closed loop", Acl, zero, x0.copy()),
    ]
    rows = []
    for label, F, g, z0 in settings:
        outs = {h: _outputs(F, g, z0, C, h, horizon) for h in steps}
        for rule in PROBE_RULES:
            rows.append(ProbeRow(label, rule, {h: count_sampled_events(Y, law, rule) for h, Y in outs.items()}))
    return rows

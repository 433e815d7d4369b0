"""Legal but dangerous plant files: findings with the remedy, for ``design``, ``check`` and ``simulate``.

Pure functions of the system, the scenario and the event law (no I/O):

* an output that is 0 at the start with no absolute threshold in the event law: a Zeno cascade
  (docs/event_law.md, "Zeno analysis"). For a positive linear plant ``x_i(t) >= e^{A_ii t} x_i(0)``,
  so an output is 0 at some ``t >= 0`` exactly when it is 0 at ``t = 0``: checking ``C x0`` suffices.
* a state no output sees (structurally: no path in ``A``'s graph from it to a measured state; or
  numerically: an unobservable mode of ``(A, C)``) whose bracket does not shrink within the run:
  the observer cannot correct it, so its error decays only at the plant's own rate.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from etpo.shared.model import DENSE_REPORT_LIMIT, PositiveSystem
from etpo.shared.plant_file import Scenario

__all__ = ["hazard_warnings", "unseen_decay_rate", "unseen_states", "zero_outputs"]


#: An output starting below this fraction of its scale climbs through many relative bands.
NEAR_ZERO = 1e-3


def zero_outputs(system: PositiveSystem, x0: np.ndarray, scale: np.ndarray | None = None) -> list[int]:
    """Indices of the outputs with ``(C x0)_j = 0``, or below ``NEAR_ZERO`` times ``scale_j`` when given.

    A relative band ``[y_k / (1 + alpha), beta y_k]`` grows by a factor ``beta`` per event, so an
    output that starts at ``y0`` and reaches ``scale`` costs about ``log(scale / y0) / log(beta)``
    events on the way: 68 from 1e-12 to 1 at ``beta = 1.5``.
    """
    y0 = system.C @ np.asarray(x0, dtype=float)
    if scale is None:
        return [int(j) for j in np.flatnonzero(y0 == 0)]
    return [int(j) for j in np.flatnonzero(y0 <= NEAR_ZERO * np.asarray(scale, dtype=float))]


def unseen_states(system: PositiveSystem) -> list[int]:
    """States that no output sees through ``A``'s graph (state ``i`` feeds ``k`` when ``A[k, i] != 0``)."""
    A = system.dense_A()
    seen = set(np.flatnonzero(np.any(system.C != 0, axis=0)).tolist())
    frontier = list(seen)
    while frontier:
        k = frontier.pop()
        for i in np.flatnonzero(A[k] != 0).tolist():
            if i not in seen:
                seen.add(i)
                frontier.append(i)
    return [i for i in range(system.n) if i not in seen]


def unseen_decay_rate(system: PositiveSystem, states: list[int]) -> float | None:
    """The slowest rate (``max Re eig``) of what the outputs cannot see, or None if everything is observable.

    For structurally unseen ``states`` it is the spectral abscissa of ``A`` restricted to them (they
    feed only each other); otherwise that of ``A`` on the unobservable subspace of ``(A, C)``.
    """
    A = system.dense_A()
    if states:
        return float(np.max(np.linalg.eigvals(A[np.ix_(states, states)]).real))
    if system.report().observable is not False:
        return None
    blocks = [system.C]
    for _ in range(system.n - 1):
        blocks.append(blocks[-1] @ A)
    O = np.vstack(blocks)
    O = O / np.maximum(np.linalg.norm(O, axis=1, keepdims=True), 1e-300)
    N = sla.null_space(O, rcond=1e-9)
    if N.shape[1] == 0:
        return None
    return float(np.max(np.linalg.eigvals(N.T @ A @ N).real))


def hazard_warnings(
    system: PositiveSystem, scenario: Scenario, abs_threshold: float | None, *, structure: bool = True
) -> list[str]:
    """One line per hazard, each naming its remedy.

    Parameters
    ----------
    system, scenario
        The plant and the run's initial state and horizon.
    abs_threshold : float or None
        The event law's ``abs_threshold``; None when no law is known (``etpo check`` without one),
        which skips the Zeno finding.
    structure : bool
        Also report states no output sees (the design's business; a sensor skips it).
    """
    found: list[str] = []
    if abs_threshold is not None and abs_threshold <= 0:
        # The output's scale: what the observer's upper estimate starts at (at least the output itself).
        scale_vec = np.maximum(system.C @ scenario.xhat0, system.C @ scenario.x0)
        zeros = zero_outputs(system, scenario.x0, scale_vec)
        if zeros:
            names = ", ".join(system.output_names[j] for j in zeros)
            y0 = system.C @ scenario.x0
            scale = float(np.max(scale_vec[zeros])) or 1.0
            start = "is 0" if all(y0[j] == 0 for j in zeros) else f"starts at {min(y0[j] for j in zeros):.3g}, near 0,"
            found.append(
                f"output {names} {start} at the start (C x0) and the event law has no abs_threshold: a Zeno cascade "
                "(events pile up at the start, down to 1e-12 s apart); use "
                f"--abs-threshold {1e-3 * scale:.2g} (event_law.abs_threshold in a design file), or start the state "
                "where the output is well above 0"
            )
    if not structure or system.n > DENSE_REPORT_LIMIT:
        return found
    states = unseen_states(system)
    rate = unseen_decay_rate(system, states)
    if rate is not None and rate > -1.0 / scenario.horizon:
        what = (
            "state " + ", ".join(system.state_names[i] for i in states) + " is seen by no output (no path in A's graph "
            "to a measured state)"
            if states
            else "(A, C) is not observable"
        )
        pace = (
            "never shrinks (its mode does not decay)"
            if rate >= 0
            else f"shrinks only with time constant {-1.0 / rate:.3g} s, longer than the horizon "
            f"({scenario.horizon:g} s)"
        )
        found.append(f"{what}: its bracket {pace}; measure it or a state it feeds (add a row to C)")
    return found

"""A gain for an interval model ``A_lo <= A <= A_hi``: the copositive LP (or the LMI), the certificate decides.

The LP of :mod:`etpo.design_tool.lp` with its Metzler rows on ``A_lo`` and its Lyapunov rows on
``A_hi`` (:mod:`etpo.design_tool.interval_certificate` shows these two matrices decide for the whole
interval). ``objective="decay"`` bisects the certified decay rate of ``A_hi - L C``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from etpo.design_tool.interval_certificate import IntervalCertificate, certify_interval
from etpo.design_tool.lp import LpProblem
from etpo.design_tool.structure import gain_structure, polish_gain
from etpo.shared.errors import DesignError, InputError

__all__ = ["IntervalDesign", "design_interval_gain"]


@dataclass(frozen=True)
class IntervalDesign:
    """A certified gain for the interval model, its decay rate, the certificate and the solver's status."""

    L: np.ndarray
    sigma: float
    certificate: IntervalCertificate
    solves: int
    status: str = "optimal"


def design_interval_gain(
    A_lo: np.ndarray,
    A_hi: np.ndarray,
    C: np.ndarray,
    *,
    objective: str = "feasible",
    steps: int = 12,
    method: str = "lp",
    gamma: float | None = None,
    solver: str | None = None,
) -> IntervalDesign:
    """Design ``L >= 0`` with ``A_lo - L C`` Metzler and ``A_hi - L C`` Hurwitz (LP, HiGHS).

    ``method = "lmi"`` solves Theorem 1's SDP on ``A_hi`` (event law ``gamma``) with its Metzler
    rows on ``A_lo`` instead (cvxpy; ``solver`` as for the nominal LMI); the same certificate decides.

    Raises
    ------
    InputError
        For an unknown objective or an interval that is not ordered.
    DesignError
        When no solve passes :func:`~etpo.design_tool.interval_certificate.certify_interval`; the
        message names the failed check (for example a non-Hurwitz ``A_hi``, which no output
        injection through ``C`` can fix when the unstable part is unobserved).
    """
    if objective not in ("feasible", "decay"):
        raise InputError(f"objective must be 'feasible' or 'decay', got {objective!r}")
    if method not in ("lp", "lmi") or (method == "lmi" and gamma is None):
        raise InputError(f"method must be 'lp' or 'lmi' (with the event law's gamma), got {method!r}")
    A_lo, A_hi, C = (np.asarray(M, dtype=float) for M in (A_lo, A_hi, C))
    if np.any(A_lo > A_hi):
        i, j = (int(k) for k in np.argwhere(A_lo > A_hi)[0])
        raise InputError(f"the interval is not ordered: A_lo[{i},{j}] = {A_lo[i, j]:g} > A_hi[{i},{j}]")
    structure = gain_structure(A_lo, C)
    problem: Any
    if method == "lmi":
        from etpo.design_tool.lmi import LmiProblem  # cvxpy takes a second to import

        problem = LmiProblem(A_hi, C, float(gamma), structure, solver, A_metzler=A_lo)  # type: ignore[arg-type]
    else:
        problem = LpProblem(A_hi, C, structure, A_metzler=A_lo)
    solves = 0
    last = "no solve"

    def attempt(sigma: float) -> IntervalDesign | None:
        nonlocal solves, last
        step = problem.solve(sigma)
        solves += 1
        if not step.usable or step.L is None:
            last = f"{method.upper()} status {step.status}"
            return None
        L = polish_gain(A_lo, C, step.L, structure)
        cert = certify_interval(A_lo, A_hi, C, L, sigma=sigma)
        if not cert.ok:
            last = "; ".join(cert.failures)
            return None
        return IntervalDesign(L, sigma, cert, solves, step.status)

    best = attempt(0.0)
    if best is None:
        raise DesignError(f"no gain for the interval model: {last}{_why_none(A_lo, A_hi, C, structure.size)}")
    if objective == "decay":
        lo, hi = 0.0, float(np.max(np.abs(np.diag(A_hi)))) * 10 + 1.0
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            found = attempt(mid)
            if found is None:
                hi = mid
            else:
                best, lo = found, mid
    return IntervalDesign(best.L, best.sigma, best.certificate, solves, best.status)


def _why_none(A_lo: np.ndarray, A_hi: np.ndarray, C: np.ndarray, free: int) -> str:
    """What an infeasible solve leaves unsaid: the matrix and the check that fail with no gain at all
    (``L = 0`` is Metzler-safe, so a failure there is the Hurwitz check of ``A_hi``), and how many gain
    entries the Metzler rows of ``A_lo - L C`` leave free to fix it."""
    zero = certify_interval(A_lo, A_hi, C, np.zeros((A_lo.shape[0], C.shape[0])), sigma=0.0)
    if zero.ok:
        return ""
    return (
        f"; with L = 0: {'; '.join(zero.failures)}, and none of the {free} gain entries that keep "
        "A_lo - L C Metzler makes it Hurwitz"
    )

"""The certificate of a gain for an interval model ``A_lo <= A <= A_hi`` (both Metzler).

The upper observer runs ``A_hi``, the lower one ``A_lo``; their errors obey
``e_u' = (A_hi - L C) e_u + (A_hi - A) x + ...`` and ``e_l' = (A_lo - L C) e_l + (A - A_lo) x + ...``
with non-negative forcing (``x >= 0``). Both stay non-negative for every admissible ``A`` iff both
error matrices are Metzler, and since ``A_lo - L C <= A_hi - L C`` entrywise, that is
``A_lo - L C`` Metzler. A Metzler matrix's spectral abscissa is monotone in its entries, so every
``A - L C`` in the interval (and ``A_lo - L C``) is Hurwitz iff ``A_hi - L C`` is. So exactly two
matrices decide: ``A_lo - L C`` Metzler and ``A_hi - L C`` Hurwitz, checked here with margins and
nothing a solver reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etpo.design_tool.certificate import DEFAULT_TOLERANCES, Tolerances, copositive_vector
from etpo.shared.model import metzler_violations, spectral_abscissa

__all__ = ["IntervalCertificate", "certify_interval"]


@dataclass(frozen=True)
class IntervalCertificate:
    """Verdict of :func:`certify_interval`.

    Attributes
    ----------
    ok : bool
    failures : tuple of str
        One line per failed check, naming the matrix and the entry.
    spectral_abscissa : float
        Of ``A_hi - L C`` (the slowest error mode over the whole interval).
    checks : dict
        Which matrix passed which check: ``"L >= 0"``, ``"A_lo - L C Metzler"``,
        ``"A_hi - L C Hurwitz"`` (the last with its copositive proof).
    metzler_margin : float
        The smallest off-diagonal entry of ``A_lo - L C`` (``>= -tol`` passes; ``inf`` for ``n = 1``).
    """

    ok: bool
    failures: tuple[str, ...]
    spectral_abscissa: float
    checks: dict[str, bool] = field(default_factory=dict)
    metzler_margin: float = float("inf")

    def as_dict(self) -> dict[str, Any]:
        """JSON- and TOML-ready form (what the design file records)."""
        return {
            "ok": self.ok,
            "checks": dict(self.checks),
            "failures": list(self.failures),
            "spectral_abscissa_A_hi_LC": self.spectral_abscissa,
            "metzler_margin_A_lo_LC": self.metzler_margin,
        }


def certify_interval(
    A_lo: np.ndarray,
    A_hi: np.ndarray,
    C: np.ndarray,
    L: np.ndarray,
    *,
    sigma: float = 0.0,
    tol: Tolerances = DEFAULT_TOLERANCES,
) -> IntervalCertificate:
    """Check ``L >= 0``, ``A_lo - L C`` Metzler and ``A_hi - L C + sigma I`` Hurwitz, with margins."""
    failures: list[str] = []
    L = np.asarray(L, dtype=float)
    negative = L < -tol.gain  # noqa: SIM300
    if np.any(negative):
        i, j = (int(k) for k in np.argwhere(negative)[0])
        failures.append(f"L is not non-negative: entry [{i},{j}] = {L[i, j]:.6g}")
    F_lo = np.asarray(A_lo, dtype=float) - L @ C
    F_hi = np.asarray(A_hi, dtype=float) - L @ C
    bad = metzler_violations(F_lo, tol.metzler)
    if bad:
        i, j, v = bad[0]
        failures.append(f"A_lo - L C is not Metzler: entry [{i},{j}] = {v:.6g} < -{tol.metzler:g}")
    abscissa = spectral_abscissa(F_hi)
    hurwitz = bool(abscissa < -sigma - tol.hurwitz)
    if not hurwitz:
        failures.append(f"A_hi - L C is not Hurwitz with margin {sigma:g}: spectral abscissa {abscissa:.6g}")
    elif not bad:
        # The independent proof: a copositive q with q^T (A_hi - L C + sigma I) < 0.
        M = F_hi + sigma * np.eye(F_hi.shape[0])
        q = copositive_vector(M)
        if q is None or not (np.all(q > 0) and np.all(q @ M < -tol.hurwitz * np.max(q))):
            failures.append("A_hi - L C: no copositive Lyapunov vector passed the check")
            hurwitz = False
    off = F_lo[~np.eye(F_lo.shape[0], dtype=bool)]
    checks = {"L >= 0": not bool(np.any(negative)), "A_lo - L C Metzler": not bad, "A_hi - L C Hurwitz": hurwitz}
    margin = float(off.min()) if off.size else float("inf")
    return IntervalCertificate(not failures, tuple(failures), float(abscissa), checks, margin)

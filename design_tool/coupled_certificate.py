"""The checks a predictive law's coupled bracket dynamics need (docs/design.md, "Laws").

A predictive band couples the two halves of the bracket through its midpoint: the bracket runs
``F = blockdiag(A_hi - L C, A_lo - L C) + coupling`` (:func:`etpo.shared.law_dynamics.dynamics_for`).
Validity needs only what the gain's certificate already proves (``L >= 0``, ``A_lo - L C``
Metzler); what the coupling adds is whether the bracket stays bounded, i.e. whether ``F`` is Hurwitz,
and whether it is Metzler (non-negative estimates from a non-negative start). This module reports
both, naming the first entry that fails, next to the width dynamics ``A_hi - L C``.
"""

from __future__ import annotations

from typing import Any

from etpo.shared import laws
from etpo.shared.design_file import Design
from etpo.shared.law_dynamics import dynamics_for
from etpo.shared.model import metzler_violations, spectral_abscissa

__all__ = ["coupled_checks"]


def coupled_checks(design: Design) -> dict[str, Any]:
    """``{"metzler", "first_negative", "spectral_abscissa", "hurwitz", "width_spectral_abscissa"}``
    of the bracket dynamics of a predictive or periodic law (an empty dict for a static law, whose
    halves are the gain's own certified matrices)."""
    law = design.law
    if laws.has_band(law) and not laws.predictive(law):
        return {}
    F = dynamics_for(design).flow.F
    bad = metzler_violations(F, tol=1e-12)
    sa = float(spectral_abscissa(F))
    n = design.system.n
    return {
        "metzler": not bad,
        "first_negative": None if not bad else {"entry": [int(bad[0][0]), int(bad[0][1])], "value": float(bad[0][2])},
        "spectral_abscissa": sa,
        "hurwitz": sa < 0,
        "width_spectral_abscissa": float(spectral_abscissa(F[:n, :n] - F[:n, n : 2 * n])),
    }

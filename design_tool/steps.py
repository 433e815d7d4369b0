"""The result of one solver call at a fixed decay rate, shared by the LMI and LP designs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SolverStep"]


@dataclass(frozen=True)
class SolverStep:
    """One solve at a fixed ``sigma``, in the plant's own units (not time-scaled).

    ``L``, ``W`` are raw solver output (before :func:`etpo.design_tool.structure.polish_gain`); ``P`` is
    ``None`` for the LP, whose ``Q`` holds the copositive vector ``q``. ``usable`` is the
    solver's own claim of success, which the design never trusts alone: it certifies the result.
    """

    sigma: float
    status: str
    usable: bool
    L: np.ndarray | None
    P: np.ndarray | None
    Q: np.ndarray | None
    W: np.ndarray | None
    seconds: float

"""The declared predictor model of a plant: ``zeta' = J zeta + B u + c``, what a ``predictive`` law's point
state runs under ``predictor = "declared"`` (docs/design.md, "Laws").

It only centres the band: the bracket's validity never depends on it (the band is checked against the
readings, and the bracket's dynamics contain the plant whatever the band's centre), so ``J`` need not be
Metzler nor lie inside the interval model, and ``c`` may be any constant (a tangent linearisation's offset).
It is part of the design id: a sensor and an observer that predict differently must not talk.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from etpo.shared.model import PositiveSystem, as_matrix

__all__ = ["PredictorModel"]


@dataclass(frozen=True, eq=False)
class PredictorModel:
    """``zeta' = J zeta + B u + c`` (arrays are copies).

    Attributes
    ----------
    J : (n, n) ndarray
    B : (n, m) ndarray
    c : (n,) ndarray
    """

    J: np.ndarray
    B: np.ndarray
    c: np.ndarray

    @classmethod
    def declare(cls, system: PositiveSystem, table: dict[str, Any], where: str = "predictor") -> PredictorModel:
        """The model of a ``[predictor]`` table (keys checked by its schema): ``B`` defaults to the plant's,
        ``c`` to zero.

        Raises
        ------
        ModelError
            Naming the key: a shape that does not match the plant (``n`` states, ``m`` inputs) or a number
            that is not finite.
        """
        n, m = system.n, system.m
        J = as_matrix(table["J"], f"{where}.J", rows=n, cols=n)
        if table.get("B") is None:
            B = np.asarray(system.B, dtype=float).reshape(n, m)
        else:
            B = as_matrix(table["B"], f"{where}.B", rows=n, cols=m) if m else np.zeros((n, 0))
        c = np.zeros(n) if table.get("c") is None else as_matrix(table["c"], f"{where}.c", rows=1, cols=n)[0]
        return cls(J.copy(), B.copy(), c.copy())

    def to_dict(self) -> dict[str, Any]:
        """The ``[predictor]`` table (all three keys explicit, as the design id hashes them)."""
        return {"J": self.J.tolist(), "B": self.B.tolist(), "c": self.c.tolist()}

"""Theorem 1 of the paper as a semidefinite program (cvxpy).

Unknowns: diagonal ``P = diag(p)``, ``Q = diag(q)``, and ``W = Q L >= 0`` restricted to the free
entries of :func:`etpo.design_tool.structure.gain_structure` (the others are forced to zero by the
Metzler condition). Constraints, with ``gamma = alpha beta + beta - 1``:

.. math::

    \\begin{bmatrix} P A + A^T P & \\gamma C^T W^T \\\\
    \\gamma W C & Q A + A^T Q - W C - C^T W^T + 2 \\sigma Q \\end{bmatrix} \\preceq -I,
    \\qquad q \\ge 1, \\qquad (Q A - W C)_{ij} \\ge 0 \\ (i \\ne j).

Every condition is homogeneous in ``(P, Q, W)``, so ``<= -I`` and ``q >= 1`` are normalisations
of the strict inequalities, not extra restrictions. The paper's ``Q A - W C + lambda Q >= 0`` is
bilinear in ``(lambda, Q)``; with ``Q`` diagonal its off-diagonal entries do not involve
``lambda`` (they are the Metzler constraints above, linear in ``Q, W``) and its diagonal entries
hold for every ``lambda >= max_i -(A - L C)_ii``, which the certificate reports after the solve.

``sigma`` is a cvxpy ``Parameter``: ``sigma * Q`` is parameter-times-variable, which cvxpy's DPP
rules compile once, so a bisection over ``sigma`` re-solves without re-compiling.

The plant is time-scaled by ``s = max_i |A_ii|`` before solving (``A' = A / s``, ``W' = W / s``,
``sigma' = sigma / s``: the matrix above scales by ``1 / s``), which keeps slow plants such as
the three tanks (rates about 1e-2 / s) well conditioned for the solver.
"""

from __future__ import annotations

import time
import warnings

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from etpo.design_tool.steps import SolverStep
from etpo.design_tool.structure import GainStructure, offdiag_values, time_scale
from etpo.shared.errors import DesignError
from etpo.shared.model import Matrix

__all__ = ["CLARABEL_MAX_STATES", "LMI_MAX_STATES", "LmiProblem", "solver_label"]

#: Up to this many states the interior-point solver Clarabel is used; above, the first-order SCS.
#: Clarabel's cost grows with the cube of the number of LMI entries, (2n)^2 / 2.
CLARABEL_MAX_STATES = 25
#: The dense 2n x 2n LMI is refused above this size (use the LP design).
LMI_MAX_STATES = 400


def solver_label(name: str) -> str:
    """``"CLARABEL 0.11.1"`` etc.: solver name and installed version."""
    import importlib

    module = {"CLARABEL": "clarabel", "SCS": "scs"}.get(name)
    version = getattr(importlib.import_module(module), "__version__", "?") if module else "?"
    return f"{name} {version}"


class LmiProblem:
    """The Theorem 1 SDP for one plant and event law, compiled once, solved at any ``sigma``.

    Parameters
    ----------
    A : (n, n) array or sparse
    C : (r, n) array
    gamma : float
        ``alpha beta + beta - 1``.
    structure : GainStructure
    solver : {"CLARABEL", "SCS"}, optional
        Default: Clarabel up to :data:`CLARABEL_MAX_STATES` states, SCS above.
    A_metzler : (n, n) array or sparse, optional
        The matrix whose ``A - L C`` must be Metzler, when it differs from the one in the LMI: for an
        interval model pass ``A = A_hi`` and ``A_metzler = A_lo`` (as :class:`~etpo.design_tool.lp.LpProblem`).
    """

    def __init__(
        self,
        A: Matrix,
        C: np.ndarray,
        gamma: float,
        structure: GainStructure,
        solver: str | None = None,
        A_metzler: Matrix | None = None,
    ) -> None:
        n = A.shape[0]
        if n > LMI_MAX_STATES:
            raise DesignError(
                f"the LMI design is a dense {2 * n} x {2 * n} SDP, too large above {LMI_MAX_STATES} states; "
                "use --method lp"
            )
        self.n, self.r = n, C.shape[0]
        self.scale = time_scale(A)
        Ad = _dense(A) / self.scale
        self.structure = structure
        self.solver = solver or ("CLARABEL" if n <= CLARABEL_MAX_STATES else "SCS")
        if self.solver not in ("CLARABEL", "SCS"):
            raise DesignError(f"unknown SDP solver {self.solver!r} (use CLARABEL or SCS)")
        self.label = solver_label(self.solver)

        p = cp.Variable(n, name="p")
        q = cp.Variable(n, name="q")
        self._p, self._q = p, q
        self._sigma = cp.Parameter(nonneg=True, name="sigma")
        f = structure.size
        constraints = [p >= 0, q >= 1]
        if f:
            w = cp.Variable(f, nonneg=True, name="w")
            self._w: cp.Variable | None = w
            W = cp.reshape(structure.selector() @ w, (n, self.r), order="F")
            WC = W @ C
            if structure.G.shape[0]:
                Am = Ad if A_metzler is None else _dense(A_metzler) / self.scale
                a = offdiag_values(Am, structure.pair_i, structure.pair_j)
                constraints.append(cp.multiply(a, q[structure.pair_i]) - structure.G @ w >= 0)
        else:
            self._w = None
            WC = np.zeros((n, n))
        X = cp.diag(p) @ Ad + Ad.T @ cp.diag(p)
        Z = cp.diag(q) @ Ad + Ad.T @ cp.diag(q) - WC - WC.T + 2 * self._sigma * cp.diag(q)
        Y = gamma * WC.T
        T = cp.bmat([[X, Y], [Y.T, Z]])
        constraints.append(0.5 * (T + T.T) << -np.eye(2 * n))
        self._feasibility = cp.Problem(cp.Minimize(0), constraints)
        self._weights = cp.Parameter(f, nonneg=True, name="weights") if f else None
        self._min_gain = cp.Problem(cp.Minimize(self._weights @ self._w), constraints) if f else self._feasibility

    def solve(self, sigma: float, gain_weights: np.ndarray | None = None) -> SolverStep:
        """Solve at decay rate ``sigma`` (plant units) and return the rescaled solution.

        With ``gain_weights`` (one per free entry) minimise ``sum_e weights_e W_e``; weights
        ``1 / q_i`` from a previous solution make this ``sum L`` to first order (see
        :mod:`etpo.design_tool.design`). Without, return whatever feasible point the solver reaches
        (the paper's feasibility problem).
        """
        problem = self._feasibility
        if gain_weights is not None and self._weights is not None:
            self._weights.value = np.asarray(gain_weights, dtype=float)
            problem = self._min_gain
        self._sigma.value = sigma / self.scale
        opts: dict = {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iters": 5000} if self.solver == "SCS" else {}
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                # "Solution may be inaccurate": the status says so and the certificate decides.
                warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                problem.solve(solver=self.solver, warm_start=True, **opts)
            status = str(problem.status)
        except cp.error.SolverError as exc:
            status = f"solver error: {exc}"
        seconds = time.perf_counter() - t0
        usable = status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and self._q.value is not None
        if not usable:
            return SolverStep(sigma, status, False, None, None, None, None, seconds)
        p = np.asarray(self._p.value, dtype=float)
        q = np.asarray(self._q.value, dtype=float)
        w = np.zeros(0) if self._w is None else np.asarray(self._w.value, dtype=float)
        W = self.structure.scatter(w) * self.scale
        with np.errstate(divide="ignore", invalid="ignore"):
            L = W / q[:, None]
        # (P, Q, W) is only defined up to a common factor: report it with max(P, Q) = 1.
        c = max(float(np.max(np.abs(p))), float(np.max(np.abs(q))))
        return SolverStep(sigma, status, True, L, p / c, q / c, W / c, seconds)


def _dense(A: Matrix) -> np.ndarray:
    return A.toarray() if sp.issparse(A) else np.asarray(A, dtype=float)

"""Observer design by linear programming with a linear copositive Lyapunov function (HiGHS).

For a positive error system ``e' = (A - L C) e``, ``e >= 0``, the function ``V(e) = q^T e`` with
``q > 0`` decreases at rate ``sigma`` iff ``q^T (A - L C + sigma I) <= 0``. With ``W = diag(q) L``
(the LP analogue of the LMI's ``W = Q L``) every condition is linear in ``(q, W)``:

.. math::

    \\min_{q, W} \\ 1^T q \\quad \\text{s.t.} \\quad
    A^T q + \\sigma q - C^T W^T 1 \\le -1, \\qquad
    A_{ij} q_i - (W C)_{ij} \\ge 0 \\ (i \\ne j), \\qquad q \\ge 1, \\ W \\ge 0,

the first row being the column sums of ``Q A - W C + sigma Q``. The right-hand side ``-1`` and
``q >= 1`` are normalisations of the strict inequalities (the conditions are homogeneous). The
objective only picks one point of the feasible set: ``1^T q`` for the feasibility design, a
weighted ``sum(W)`` with ``omega_e = 1 / q_i`` from the previous solve (so ``sum(L)`` to first
order: a small gain that meets ``sigma``) for the decay design.

Only the free gain entries are unknowns (:mod:`etpo.design_tool.structure`) and the constraint matrix is
assembled sparse, so a 5000-state sparse plant is an LP of about 5000 columns and 5000 rows.
"""

from __future__ import annotations

import time

import numpy as np
import scipy
import scipy.sparse as sp
from scipy.optimize import linprog

from etpo.design_tool.steps import SolverStep
from etpo.design_tool.structure import GainStructure, offdiag_values, time_scale
from etpo.shared.model import Matrix

__all__ = ["LP_METHOD", "LpProblem"]

#: HiGHS algorithm (scipy's ``method``): dual simplex is the fastest on these sparse LPs.
LP_METHOD = "highs-ds"


class LpProblem:
    """The copositive LP for one plant, assembled once, solved at any ``sigma``.

    Parameters
    ----------
    A : (n, n) array or sparse
    C : (r, n) array
    structure : GainStructure
    A_metzler : (n, n) array or sparse, optional
        The matrix whose ``A - L C`` must be Metzler, when it differs from the one that must be
        Hurwitz: for an interval model ``A_lo <= A <= A_hi`` pass ``A = A_hi`` and
        ``A_metzler = A_lo`` (:mod:`etpo.design_tool.interval_certificate` says why these two decide).
    """

    def __init__(self, A: Matrix, C: np.ndarray, structure: GainStructure, A_metzler: Matrix | None = None) -> None:
        n = A.shape[0]
        self.n, self.r = n, C.shape[0]
        self.scale = time_scale(A)
        As = sp.csr_array(A, dtype=float) / self.scale
        Am = As if A_metzler is None else sp.csr_array(A_metzler, dtype=float) / self.scale
        self.structure = structure
        self.label = f"HiGHS ({LP_METHOD}, scipy {scipy.__version__})"
        f = structure.size
        Cs = sp.csr_array(np.asarray(C, dtype=float))
        # Column sums of W C: sum_e w_e C[k_e, j] -> block (n x f) with entries C[k_e, j].
        Csel = sp.csr_array(Cs[structure.cols]) if f else sp.csr_array((0, n))
        colsum_w = -sp.csr_array(Csel.T)
        self._colsum_q = sp.csr_array(As.T)
        self._colsum_w = colsum_w
        self._eye = sp.identity(n, format="csr")
        pairs = structure.G.shape[0]
        if pairs:
            a = offdiag_values(Am, structure.pair_i, structure.pair_j)
            metz_q = sp.csr_array((-a, (np.arange(pairs), structure.pair_i)), shape=(pairs, n))
            self._metzler = sp.hstack([metz_q, structure.G], format="csr")
        else:
            self._metzler = sp.csr_array((0, n + f))
        self._b = np.concatenate([-np.ones(n), np.zeros(pairs)])
        self._c = np.concatenate([np.ones(n), np.zeros(f)])
        self._bounds = np.array([[1.0, np.inf]] * n + [[0.0, np.inf]] * f)

    def solve(self, sigma: float, gain_weights: np.ndarray | None = None) -> SolverStep:
        """Solve at decay rate ``sigma`` (plant units) and return the rescaled solution.

        With ``gain_weights`` (one per free entry) minimise ``sum_e weights_e W_e`` instead of
        ``1^T q``; weights ``1 / q_i`` from a previous solution make it ``sum L`` to first order.
        """
        n = self.n
        t0 = time.perf_counter()
        colsum = sp.hstack([self._colsum_q + (sigma / self.scale) * self._eye, self._colsum_w], format="csr")
        A_ub = sp.vstack([colsum, self._metzler], format="csc")
        c = self._c if gain_weights is None else np.concatenate([np.zeros(n), np.asarray(gain_weights, dtype=float)])
        res = linprog(c, A_ub=A_ub, b_ub=self._b, bounds=self._bounds, method=LP_METHOD)
        seconds = time.perf_counter() - t0
        status = {0: "optimal", 1: "iteration limit", 2: "infeasible", 3: "unbounded", 4: "numerical difficulties"}
        label = status.get(res.status, f"status {res.status}")
        if res.status != 0 or res.x is None:
            return SolverStep(sigma, label, False, None, None, None, None, seconds)
        q = np.asarray(res.x[:n], dtype=float)
        W = self.structure.scatter(np.asarray(res.x[n:], dtype=float)) * self.scale
        L = W / q[:, None]
        c = float(np.max(q))
        return SolverStep(sigma, label, True, L, None, q / c, W / c, seconds)

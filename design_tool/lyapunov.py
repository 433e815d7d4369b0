"""Diagonal Lyapunov matrices built in closed form, and a Theorem 1 certificate for any gain.

For a Metzler Hurwitz ``M`` let ``v = -M^{-1} 1 > 0`` and ``w = -M^{-T} 1 > 0``. Then
``D = diag(w_i / v_i)`` satisfies ``D M + M^T D < 0``: the symmetric matrix ``S = D M + M^T D``
is Metzler and ``S v = D M v + M^T w = -(w / v) - 1 < 0`` with ``v > 0``, which makes it
Hurwitz, hence negative definite.

Theorem 1's matrix is ``[[X, Y], [Y^T, Z]]`` with ``X = P A + A^T P``, ``Y = gamma C^T W^T`` and
``Z = Q (A - L C) + (A - L C)^T Q``. Take ``P = s P_0`` with ``P_0`` the diagonal Lyapunov matrix
of ``A`` and ``Q`` that of ``A - L C``. By the Schur complement it is negative definite iff
``Z - Y^T (s X_0)^{-1} Y < 0``, which holds for every ``s > mu = lambda_max(Y^T (-X_0)^{-1} Y, -Z)``
(generalised eigenvalue). So Theorem 1 is feasible for *every* ``alpha > 0, beta > 1`` as soon as
``A`` is Hurwitz and ``A - L C`` is Metzler and Hurwitz; :func:`theorem1_certificate` builds
the matrices (with ``s = 2 mu``, which leaves half of ``Z``'s margin) for ``etpo check``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from etpo.shared.model import Matrix, metzler_violations

__all__ = ["diagonal_lyapunov", "theorem1_certificate"]


def diagonal_lyapunov(M: Matrix) -> np.ndarray | None:
    """Diagonal ``d > 0`` with ``diag(d) M + M^T diag(d) < 0``, or ``None`` if ``M`` is not Metzler Hurwitz.

    The result is scaled to ``max(d) = 1``; the caller verifies it (this is a construction,
    not a proof).
    """
    Md = np.asarray(M.toarray() if hasattr(M, "toarray") else M, dtype=float)
    if metzler_violations(Md):
        return None
    n = Md.shape[0]
    try:
        v = -np.linalg.solve(Md, np.ones(n))
        w = -np.linalg.solve(Md.T, np.ones(n))
    except np.linalg.LinAlgError:
        return None
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(w)) and np.min(v) > 0 and np.min(w) > 0):
        return None
    d = w / v
    return d / np.max(d)


def theorem1_certificate(
    A: Matrix, C: np.ndarray, L: np.ndarray, gamma: float, sigma: float = 0.0
) -> tuple[np.ndarray, np.ndarray] | None:
    """Diagonals ``(P, Q)`` that make Theorem 1's matrix negative definite for this ``L``.

    Returns ``None`` when ``A`` or ``A - L C + sigma I`` is not Metzler Hurwitz (then no
    construction applies; the certificate reports why).
    """
    Ad = np.asarray(A.toarray() if hasattr(A, "toarray") else A, dtype=float)
    n = Ad.shape[0]
    M = Ad - L @ C + sigma * np.eye(n)
    p0 = diagonal_lyapunov(Ad)
    q = diagonal_lyapunov(M)
    if p0 is None or q is None:
        return None
    X0 = p0[:, None] * Ad + (p0[:, None] * Ad).T
    Z = q[:, None] * M + (q[:, None] * M).T
    W = q[:, None] * L
    Y = gamma * (W @ C).T
    try:
        K = Y.T @ np.linalg.solve(-X0, Y)
        mu = float(np.max(sla.eigh(0.5 * (K + K.T), -Z, eigvals_only=True)))
    except (np.linalg.LinAlgError, sla.LinAlgError):
        return None
    s = 2.0 * mu if mu > 0 else 1.0
    P = s * p0
    scale = max(float(np.max(P)), float(np.max(q)))
    return P / scale, q / scale

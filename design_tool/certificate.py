"""The independent certificate of an observer gain, computed with numpy and scipy only.

Whatever produced ``L`` (the LMI, the LP, a paper, a colleague), :func:`certify` checks what the
event-based positive observer needs, each with an explicit tolerance (:class:`Tolerances`):

``nonnegative_gain``
    ``L >= 0`` elementwise: the observer input ``beta L y(t_k)`` must be non-negative.
``metzler``
    every off-diagonal entry of ``A - L C`` is ``>= -tol.metzler``: the error system is positive.
    Given ``Q`` diagonal positive definite this is exactly the off-diagonal part of Theorem 1's
    condition ``Q A - W C + lambda Q >= 0``; its diagonal part holds for every
    ``lambda >= max_i -(A - L C)_ii``, the value reported as ``lambda``.
``hurwitz``
    ``A - L C + sigma I`` is Hurwitz (``sigma = 0`` unless a decay rate is being certified).
    Up to :data:`DENSE_LIMIT` states: the spectral abscissa from a dense eigen-decomposition is
    below ``-sigma - tol.hurwitz``. Larger plants (sparse): a linear copositive Lyapunov function
    ``q > 0`` with ``q^T (A - L C) <= -(sigma + tol.hurwitz) q^T`` entrywise, checked by one sparse
    product; for a Metzler matrix such a ``q`` exists if and only if it is Hurwitz, and
    ``q = -(A - L C)^{-T} 1`` is one (found by a positivity-preserving Jacobi iteration, or a
    sparse LU when that is slow). The decay rate is then tightened by bisection inside the
    Collatz-Wielandt bracket, again only through copositive vectors that pass the product check.
``lmi``
    only when ``P`` and ``Q`` are given: both diagonal with positive entries, ``W = Q L``, and the
    largest eigenvalue of Theorem 1's ``2n x 2n`` matrix (with ``2 sigma Q`` added to its error
    block) is below ``-tol.lmi`` times the largest entry of ``P, Q``. ``None`` when no ``P, Q``
    were given (LP designs).

Nothing reported by a solver enters the verdict: only ``A, C, L`` (and ``P, Q, W, q``) do.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from etpo.shared.design_file import EventLawConfig
from etpo.shared.errors import ModelError
from etpo.shared.model import Matrix, PositiveSystem, as_matrix, metzler_violations

__all__ = [
    "DEFAULT_TOLERANCES",
    "DENSE_LIMIT",
    "Certificate",
    "Tolerances",
    "certify",
    "copositive_vector",
    "error_matrix",
    "matrix_two_norm",
    "theorem1_matrix",
]

#: Above this many states the Hurwitz check uses a copositive function instead of eigenvalues.
DENSE_LIMIT = 400


@dataclass(frozen=True)
class Tolerances:
    """Explicit margins of every check (absolute, in the plant's units of 1/s).

    Attributes
    ----------
    metzler : float
        Off-diagonal entries of ``A - L C`` must be ``>= -metzler``.
    gain : float
        Entries of ``L`` must be ``>= -gain``.
    hurwitz : float
        Required margin: spectral abscissa of ``A - L C + sigma I`` ``< -hurwitz``.
    lmi : float
        Largest eigenvalue of the Theorem 1 matrix ``< -lmi * max(P, Q)``: the matrix is
        homogeneous in ``(P, Q, W)``, so the margin is relative to the largest diagonal entry.
    definite : float
        Diagonal entries of ``P`` and ``Q`` must exceed ``definite * max(entry)``.
    consistency : float
        A given ``W`` must equal ``Q L`` to ``consistency * max(1, max |W|)``.
    """

    metzler: float = 1e-9
    gain: float = 1e-12
    hurwitz: float = 1e-9
    lmi: float = 1e-9
    definite: float = 1e-12
    consistency: float = 1e-9


DEFAULT_TOLERANCES = Tolerances()


@dataclass(frozen=True)
class Certificate:
    """The verdict on one gain and the numbers behind it.

    Attributes
    ----------
    ok : bool
        Every check that was run passed (``lmi`` counts only when it was run).
    checks : dict
        ``metzler``, ``nonnegative_gain``, ``hurwitz``: bool; ``lmi``: bool or None.
    failures : list of str
        One line per failed check, naming the offending entry or eigenvalue.
    spectral_abscissa : float or None
        ``max Re eig(A - L C)``; for copositive checks the upper bound ``-decay_rate``.
    hurwitz_method : str
        ``"eigenvalues"`` or ``"copositive"``.
    decay_rate : float or None
        The largest rate the check proves for the unforced error ``e' = (A - L C) e``: the
        negated spectral abscissa (dense) or ``min_j -(q^T (A - L C))_j / q_j`` for the
        copositive vector ``q`` (a proven lower bound). ``None`` when ``A - L C`` is not Metzler
        and too large for eigenvalues.
    sigma : float
        The decay rate the ``hurwitz`` and ``lmi`` checks were asked to certify.
    lmi_max_eig : float or None
        Largest eigenvalue of Theorem 1's matrix (``None`` when not checked).
    lam : float
        Smallest ``lambda >= 0`` with ``A - L C + lambda I >= 0`` on the diagonal:
        ``max(0, max_i -(A - L C)_ii)``.
    zeno_bound : float or None
        Theorem 2's ``alpha / ((alpha + 1) ||A||_2)`` (``None`` without an event law).
    plant_norm : float
        ``||A||_2``.
    lmi_source : str or None
        ``"given"`` (P, Q passed in), ``"constructed"`` (closed form, see
        :mod:`etpo.design_tool.lyapunov`) or ``None`` (not checked).
    tolerances : Tolerances
    """

    ok: bool
    checks: dict[str, bool | None]
    failures: list[str]
    spectral_abscissa: float | None
    hurwitz_method: str
    decay_rate: float | None
    sigma: float
    lmi_max_eig: float | None
    lam: float
    zeno_bound: float | None
    plant_norm: float
    lmi_source: str | None = None
    tolerances: Tolerances = field(default=DEFAULT_TOLERANCES)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (``lam`` is reported as ``lambda``)."""
        return {
            "ok": self.ok,
            "checks": dict(self.checks),
            "failures": list(self.failures),
            "spectral_abscissa": self.spectral_abscissa,
            "hurwitz_method": self.hurwitz_method,
            "decay_rate": self.decay_rate,
            "sigma": self.sigma,
            "lmi_max_eig": self.lmi_max_eig,
            "lambda": self.lam,
            "zeno_bound": self.zeno_bound,
            "norm_A": self.plant_norm,
            "lmi_source": self.lmi_source,
            "tolerances": asdict(self.tolerances),
        }


def matrix_two_norm(A: Matrix) -> float:
    """``||A||_2``, the largest singular value (sparse: one ``svds`` triplet)."""
    if sp.issparse(A) and A.shape[0] > DENSE_LIMIT:
        from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, svds

        As = sp.csr_array(A, dtype=float)
        try:
            return float(svds(As, k=1, return_singular_vectors=False, tol=1e-10, rng=0)[0])
        except (ArpackError, ArpackNoConvergence):
            # ARPACK fails on matrices with one repeated singular value (a scaled identity):
            # power iteration on A^T A converges at once there.
            x = np.ones(As.shape[1]) / np.sqrt(As.shape[1])
            sigma = 0.0
            for _ in range(1000):
                y = As.T @ (As @ x)
                new = float(np.sqrt(np.linalg.norm(y)))
                x = y / max(np.linalg.norm(y), 1e-300)
                if abs(new - sigma) <= 1e-12 * max(new, 1e-300):
                    break
                sigma = new
            return new
    dense = A.toarray() if sp.issparse(A) else np.asarray(A, dtype=float)
    return float(np.linalg.norm(dense, 2))


def error_matrix(A: Matrix, C: np.ndarray, L: np.ndarray) -> Matrix:
    """``A - L C``; sparse when ``A`` is (``L C`` is as sparse as the sensors are)."""
    if sp.issparse(A):
        return sp.csr_array(A - sp.csr_array(L) @ sp.csr_array(C))
    return np.asarray(A) - L @ C


def theorem1_matrix(
    A: Matrix, C: np.ndarray, gamma: float, P: np.ndarray, Q: np.ndarray, W: np.ndarray, sigma: float = 0.0
) -> np.ndarray:
    """Theorem 1's symmetric ``2n x 2n`` matrix, dense, for diagonals ``P, Q`` and ``W``.

    .. math::

        \\begin{bmatrix} P A + A^T P & \\gamma C^T W^T \\\\
        \\gamma W C & Q A + A^T Q - W C - C^T W^T + 2 \\sigma Q \\end{bmatrix},
        \\qquad \\gamma = \\alpha\\beta + \\beta - 1.

    ``sigma > 0`` certifies ``e^T Q e`` decaying at rate ``2 sigma`` for the unforced error.
    """
    Ad = A.toarray() if sp.issparse(A) else np.asarray(A, dtype=float)
    p = np.asarray(P, dtype=float).ravel()
    q = np.asarray(Q, dtype=float).ravel()
    X = p[:, None] * Ad + (p[:, None] * Ad).T
    WC = W @ C
    Z = q[:, None] * Ad + (q[:, None] * Ad).T - WC - WC.T + 2.0 * sigma * np.diag(q)
    Y = gamma * WC.T
    return np.block([[X, Y], [Y.T, Z]])


def copositive_vector(M: Matrix, *, iterations: int = 2000, use_lu: bool = True) -> np.ndarray | None:
    """A ``q > 0`` with ``q^T M < 0`` (so a proof that the Metzler ``M`` is Hurwitz), or ``None``.

    Solves ``M^T q = -1``, whose solution is positive exactly when the Metzler ``M`` is Hurwitz
    (then ``-M^{-1} >= 0`` is nonsingular). First by the Jacobi iteration of the regular
    splitting ``M = D + N`` (``D`` diagonal, ``N >= 0``),

    .. math::  q_{k+1} = (-D)^{-1} (1 + N^T q_k), \\qquad q_0 = (-D)^{-1} 1,

    which increases monotonically to the solution when ``M`` is Hurwitz and keeps every iterate
    positive, at the cost of one sparse product per step; then, if ``iterations`` were not
    enough, by a sparse LU factorisation (``use_lu``). Only the caller's check of ``q^T M < 0``
    turns the vector into a certificate.
    """
    Ms = sp.csr_array(M, dtype=float)
    d = Ms.diagonal()
    if np.any(d >= 0):
        return None  # a Metzler matrix with a non-negative diagonal entry is not Hurwitz
    NT = sp.csr_array((Ms - sp.diags_array(d)).T)
    inv = 1.0 / (-d)
    q = inv.copy()
    MT = sp.csr_array(Ms.T)
    for k in range(iterations):
        nxt = inv * (1.0 + NT @ q)
        if not np.all(np.isfinite(nxt)):
            break
        q = nxt
        if k % 10 == 9 and np.max(MT @ q) < 0:
            return q / np.max(q)
    if np.all(np.isfinite(q)) and np.max(MT @ q) < 0:
        return q / np.max(q)
    if not use_lu:
        return None
    from scipy.sparse.linalg import splu

    try:
        q = -splu(sp.csc_array(MT)).solve(np.ones(Ms.shape[0]))
    except RuntimeError:  # exactly singular
        return None
    if not np.all(np.isfinite(q)) or np.min(q) <= 0:
        return None
    return q / np.max(q)


def _tight_decay(M: Matrix, known_q: np.ndarray | None, known: float, steps: int = 8) -> float:
    """Improve a proven decay rate ``known`` of the Metzler ``M`` towards ``-abscissa(M)``.

    For any ``q > 0`` the Collatz-Wielandt values ``r_j = -(q^T M)_j / q_j`` bracket the rate,
    ``min_j r_j <= -abscissa(M) <= max_j r_j``. Candidates are Jacobi solutions of
    ``q^T (M + s I) = -1^T`` for ``s`` bisected inside the bracket (a success proves at least
    ``s``; a failure within the iteration budget lowers the trial point). Only the lower
    Collatz-Wielandt value of a positive candidate is ever reported, so every step is a proof.
    It can stay conservative where Jacobi mixes slowly (long weakly damped chains: within 2 %
    on the 600-state chain of the tests); ARPACK is not used, it stalls on clustered spectra.
    """
    lo = known
    hi = float(np.min(-M.diagonal()))  # abscissa >= max_i M_ii for a Metzler matrix
    if known_q is not None:
        lo = max(lo, _copositive_rate(M, known_q))
        hi = min(hi, _copositive_upper(M, known_q))
    n = M.shape[0]
    eye = sp.identity(n, format="csr")
    Ms = sp.csr_array(M)
    for _ in range(steps):
        if hi - lo <= 1e-6 * max(abs(hi), 1e-300):
            break
        trial = lo + 0.5 * (hi - lo)
        q = copositive_vector(Ms + trial * eye, iterations=1000, use_lu=False)
        if q is None:
            hi = trial  # no proof found at this rate (not a proof of the opposite)
            continue
        lo = max(lo, _copositive_rate(M, q))
        hi = min(hi, _copositive_upper(M, q))
    return lo


def _copositive_upper(M: Matrix, q: np.ndarray) -> float:
    """``max_j -(q^T M)_j / q_j``: an upper bound of the decay rate of a Metzler ``M`` (``inf`` if invalid)."""
    q = np.asarray(q, dtype=float).ravel()
    if q.size != M.shape[0] or not np.all(np.isfinite(q)) or np.min(q) <= 0:
        return np.inf
    qm = (M.T @ q) if sp.issparse(M) else np.asarray(M).T @ q
    return float(np.max(-qm / q))


def _copositive_rate(M: Matrix, q: np.ndarray) -> float:
    """``min_j -(q^T M)_j / q_j``: the decay rate ``q`` proves (``-inf`` if ``q`` is not positive)."""
    q = np.asarray(q, dtype=float).ravel()
    if q.size != M.shape[0] or not np.all(np.isfinite(q)) or np.min(q) <= 0:
        return -np.inf
    qm = (M.T @ q) if sp.issparse(M) else np.asarray(M).T @ q
    return float(np.min(-qm / q))


def _diagonal(D: Any, name: str, n: int) -> np.ndarray:
    """Accept a length-n vector or an n x n diagonal matrix; raise ModelError otherwise."""
    arr = np.asarray(D, dtype=float)
    if arr.ndim == 2:
        arr = as_matrix(arr, name, rows=n, cols=n)
        off = arr - np.diag(np.diag(arr))
        if np.any(off != 0):
            i, j = np.argwhere(off != 0)[0]
            raise ModelError(f"{name} must be diagonal, but {name}[{i},{j}] = {arr[i, j]:g}")
        return np.diag(arr).copy()
    vec = as_matrix(arr.reshape(1, -1), name).ravel()
    if vec.size != n:
        raise ModelError(f"{name} must have {n} diagonal entries, got {vec.size}")
    return vec


def certify(
    system: PositiveSystem,
    L: Any,
    law: EventLawConfig | None = None,
    *,
    P: Any | None = None,
    Q: Any | None = None,
    W: Any | None = None,
    q: Any | None = None,
    sigma: float = 0.0,
    construct: bool = False,
    tol: Tolerances = DEFAULT_TOLERANCES,
) -> Certificate:
    """Certify the observer gain ``L`` for ``system`` (and the event law ``law``).

    Parameters
    ----------
    system : PositiveSystem
    L : (n, r) array_like
        The gain; a flat list of ``n`` numbers is accepted when ``r = 1``.
    law : EventLawConfig, optional
        Needed for the LMI (``gamma = alpha beta + beta - 1``) and the Theorem 2 bound.
    P, Q : array_like, optional
        Diagonals (vectors or diagonal matrices) for the LMI check; both or neither.
    W : (n, r) array_like, optional
        Checked against ``Q L``; defaults to ``Q L``.
    q : (n,) array_like, optional
        A copositive vector to try first on large plants (the LP design's).
    sigma : float
        Decay rate to certify (``A - L C + sigma I`` Hurwitz, shifted LMI).
    construct : bool
        Without ``P, Q`` but with ``law``: build them in closed form
        (:func:`etpo.design_tool.lyapunov.theorem1_certificate`) and check the LMI with them. When
        ``A`` is not Hurwitz no ``P`` exists and the LMI check fails; when ``A - L C`` is not
        Metzler Hurwitz the construction does not apply and the LMI stays unchecked.
    tol : Tolerances

    Returns
    -------
    Certificate

    Raises
    ------
    ModelError
        When ``L`` (or ``P``, ``Q``, ``W``) has the wrong shape or a non-finite entry, or only
        one of ``P`` and ``Q`` is given. A gain that merely fails a check is *not* an error.
    """
    n, r = system.n, system.r
    L_arr = np.asarray(L, dtype=float) if not isinstance(L, np.ndarray) else L.astype(float)
    if L_arr.ndim == 1 and r == 1:
        L_arr = L_arr.reshape(-1, 1)
    L_ = as_matrix(L_arr, "L", rows=n, cols=r)
    if (P is None) != (Q is None):
        raise ModelError("give both P and Q for the LMI check, or neither")
    if not np.isfinite(sigma) or sigma < 0:
        raise ModelError(f"sigma must be a finite number >= 0, got {sigma}")
    A, C = system.A, system.C
    M = error_matrix(A, C, L_)
    failures: list[str] = []
    checks: dict[str, bool | None] = {}

    neg = np.argwhere(-tol.gain > L_)
    checks["nonnegative_gain"] = not neg.size
    if neg.size:
        i, j = min(map(tuple, neg), key=lambda ij: L_[ij])
        more = f" (and {len(neg) - 1} more)" if len(neg) > 1 else ""
        failures.append(f"L has a negative entry: L[{i},{j}] = {L_[i, j]:.6g} < -{tol.gain:g}{more}")

    bad = metzler_violations(M, tol.metzler)
    checks["metzler"] = not bad
    if bad:
        i, j, v = bad[0]
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        failures.append(f"A - L C is not Metzler: entry [{i},{j}] = {v:.6g} < -{tol.metzler:g}{more}")

    shifted = "A - L C" if sigma == 0 else f"A - L C + {sigma:.6g} I"
    if n <= DENSE_LIMIT:
        Md = M.toarray() if sp.issparse(M) else M
        abscissa = float(np.max(np.linalg.eigvals(Md).real))
        decay: float | None = -abscissa
        method = "eigenvalues"
        checks["hurwitz"] = abscissa + sigma < -tol.hurwitz
        if not checks["hurwitz"]:
            limit = f"-{sigma:.6g} - {tol.hurwitz:g}" if sigma else f"-{tol.hurwitz:g}"
            failures.append(
                f"{shifted} is not Hurwitz: spectral abscissa of A - L C is {abscissa:.6g}, not below {limit}"
            )
    else:
        method = "copositive"
        rate = -np.inf
        if checks["metzler"]:
            if q is not None:
                rate = _copositive_rate(M, q)
            if rate <= sigma + tol.hurwitz:
                shifted_M = sp.csr_array(M) + sigma * sp.identity(n, format="csr")
                found = copositive_vector(shifted_M)
                if found is not None:
                    rate = max(rate, _copositive_rate(M, found))
            if np.isfinite(rate) and rate > 0:
                rate = _tight_decay(M, q, rate)
        decay = float(rate) if np.isfinite(rate) else None
        abscissa = -decay if decay is not None else None
        checks["hurwitz"] = bool(checks["metzler"] and rate > sigma + tol.hurwitz)
        if not checks["metzler"]:
            failures.append(f"{shifted} has no copositive certificate: it is not Metzler")
        elif not checks["hurwitz"]:
            shown = f"{rate:.6g}" if np.isfinite(rate) else "none (no q > 0 with q^T (A - L C) < 0)"
            failures.append(
                f"{shifted} is not Hurwitz: the best copositive certificate proves decay rate {shown}, "
                f"not above {sigma + tol.hurwitz:.6g}"
            )

    norm_A = matrix_two_norm(A)
    gamma = law.gamma if law is not None else None
    zeno = law.alpha / ((law.alpha + 1.0) * norm_A) if law is not None and norm_A > 0 else None

    lmi_eig: float | None = None
    source: str | None = "given" if P is not None else None
    if P is None and construct and law is not None and n <= DENSE_LIMIT:
        from etpo.design_tool.lyapunov import diagonal_lyapunov, theorem1_certificate

        built = theorem1_certificate(A, C, L_, law.gamma, sigma)
        if built is not None:
            P, Q = built
            source = "constructed"
        elif diagonal_lyapunov(A) is None:
            checks["lmi"] = False
            failures.append(
                "the Theorem 1 LMI has no solution: A is not Hurwitz, so no diagonal P > 0 makes "
                "P A + A^T P negative definite"
            )
    if P is None:
        checks.setdefault("lmi", None)
    elif gamma is None:
        raise ModelError("the LMI check needs the event law (alpha and beta)")
    else:
        p = _diagonal(P, "P", n)
        qd = _diagonal(Q, "Q", n)
        W_ = qd[:, None] * L_ if W is None else as_matrix(W, "W", rows=n, cols=r)
        lmi_ok = True
        for name, d in (("P", p), ("Q", qd)):
            small = np.flatnonzero(d <= tol.definite * max(float(np.max(d)), 0.0))
            if small.size:
                k = int(small[np.argmin(d[small])])
                failures.append(f"{name} is not positive definite: {name}[{k},{k}] = {d[k]:.6g}")
                lmi_ok = False
        gap = np.abs(W_ - qd[:, None] * L_)
        if np.max(gap) > tol.consistency * max(1.0, float(np.max(np.abs(W_)))):
            i, j = np.unravel_index(int(np.argmax(gap)), gap.shape)
            failures.append(f"W is not Q L: W[{i},{j}] = {W_[i, j]:.6g} but (Q L)[{i},{j}] = {qd[i] * L_[i, j]:.6g}")
            lmi_ok = False
        T = theorem1_matrix(A, C, gamma, p, qd, W_, sigma)
        lmi_eig = float(np.max(np.linalg.eigvalsh(0.5 * (T + T.T))))
        margin = tol.lmi * max(float(np.max(p)), float(np.max(qd)))
        if lmi_eig >= -margin:
            what = "Theorem 1 LMI" if sigma == 0 else f"Theorem 1 LMI shifted by sigma = {sigma:.6g}"
            failures.append(
                f"the {what} is not negative definite: largest eigenvalue {lmi_eig:.6g} >= -{margin:.3g} "
                f"({tol.lmi:g} x the largest entry of P, Q)"
            )
            lmi_ok = False
        checks["lmi"] = lmi_ok

    diag = M.diagonal() if sp.issparse(M) else np.diag(M)
    lam = float(max(0.0, float(np.max(-diag))))
    ok = all(v for v in checks.values() if v is not None)
    return Certificate(
        ok=ok,
        checks={k: checks[k] for k in ("metzler", "nonnegative_gain", "hurwitz", "lmi")},
        failures=failures,
        spectral_abscissa=abscissa,
        hurwitz_method=method,
        decay_rate=decay,
        sigma=float(sigma),
        lmi_max_eig=lmi_eig,
        lam=lam,
        zeno_bound=zeno,
        plant_norm=norm_A,
        lmi_source=source if checks["lmi"] is not None else None,
        tolerances=tol,
    )

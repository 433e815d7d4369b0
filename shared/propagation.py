"""Exact propagation of ``zdot = F z + g`` with a constant forcing ``g``.

Over a step of length ``s``

.. math::

    z(s) = \\Phi(s) z(0) + \\Gamma(s) g, \\qquad
    \\Phi(s) = e^{F s}, \\quad \\Gamma(s) = \\int_0^s e^{F \\tau} d\\tau,

and both blocks come from one matrix exponential of the augmented matrix
``[[F, I], [0, 0]]`` (Van Loan), or from ``F``'s modal form when it reproduces that exponential,
so no quadrature or Euler step is involved. The plant (``F = A``, ``g = B u``) and the observer's
bracket (one system of ``2 n`` states, :class:`etpo.shared.observer.BracketObserver`) share this code.

:meth:`AffineFlow.scan` is the one kernel that steps a system over held forcings: one step
(:meth:`AffineFlow.step`), many steps of one run, or the runs of many systems sharing ``F`` at
once (a batch of one is the same kernel).
"""

from __future__ import annotations

import cmath
import itertools
import math
from collections import OrderedDict
from typing import Any, NamedTuple

import numpy as np
from scipy.linalg import expm

__all__ = ["AffineFlow", "BracketDynamics", "PointModel", "block_sizes_of"]

#: Systems up to this many states march dense grids with cached powers of the step matrix.
_POWER_STACK_MAX_N = 16
_POWER_STACK_LEN = 4096


class AffineFlow:
    """Transition matrices of ``zdot = F z + g`` with an LRU cache keyed by the step length.

    Steps repeat (a fixed publish rate, a fixed scan grid), so the cache turns most calls
    into a lookup.

    Parameters
    ----------
    F : (n, n) array_like
    cache_size : int
        Number of distinct step lengths kept.
    """

    def __init__(self, F: np.ndarray, cache_size: int = 64, blocks: tuple[int, ...] | None = None) -> None:
        self.F = np.array(F, dtype=float)
        n = self.F.shape[0]
        self._aug = np.zeros((2 * n, 2 * n))
        self._aug[:n, :n] = self.F
        self._aug[:n, n:] = np.eye(n)
        self._cache: OrderedDict[float, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._cache_size = cache_size
        self._modal = _modal_form(self.F, self._expm_blocks, block_sizes_of(self.F, blocks))
        self._powers_cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def n(self) -> int:
        return int(self.F.shape[0])

    def matrices(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi(s), Gamma(s))`` for ``s >= 0``."""
        if s < 0:
            raise ValueError(f"cannot propagate backwards in time (step {s})")
        hit = self._cache.get(s)
        if hit is not None:
            self._cache.move_to_end(s)
            return hit
        out = self._modal_blocks(s) if self._modal is not None else self._expm_blocks(s)
        self._cache[s] = out
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return out

    def _expm_blocks(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        n = self.n
        E = expm(self._aug * s)
        return E[:n, :n].copy(), E[:n, n:].copy()

    def _modal_blocks(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        return self._modal.blocks(s)  # type: ignore[union-attr]

    @property
    def modal(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(lambda, V, V^{-1})`` if ``F``'s modal form reproduces ``expm`` to 1e-12, else ``None``
        (real arrays when the spectrum is real)."""
        return None if self._modal is None else self._modal.as_tuple()

    def propagate(self, z: np.ndarray, s: float, g: np.ndarray) -> np.ndarray:
        """``z(s)`` from ``z(0) = z`` under the constant forcing ``g`` (``(n,)`` or ``(n, c)``:
        ``c`` systems sharing ``F`` at once)."""
        if s == 0:
            return np.array(z, dtype=float)
        Phi, Gamma = self.matrices(s)
        return Phi @ z + Gamma @ g

    def scan(
        self,
        z0: np.ndarray,
        g0: np.ndarray,
        steps: np.ndarray,
        g_after: np.ndarray | None = None,
        starts: np.ndarray | None = None,
    ) -> np.ndarray:
        """States after each step of several runs of ``z' = F z + g`` with piecewise-constant ``g``.

        Run ``p`` starts at ``z0[p]`` holding ``g0[p]``; its ``k``-th step lasts ``steps[i]`` and
        then holds ``g_after[i]`` (the forcing a sample sets, used from the next step on).

        In modal coordinates ``w = V^{-1} z``, ``c = V^{-1} g`` a step is diagonal,
        ``w_k = e^{lambda s_k} w_{k-1} + phi(s_k) c_{k-1}`` with ``phi(s) = (e^{lambda s} - 1) / lambda``
        (``s`` for ``lambda = 0``); the recurrence of the maps ``w -> a w + c`` is composed by an
        inclusive prefix scan (Hillis-Steele doubling, ``log2 M`` elementwise steps), restarted at
        each run's first step. Without a validated modal form, the steps are taken one by one with
        ``(Phi(s), Gamma(s))``.

        Parameters
        ----------
        z0, g0 : (P, N) ndarray
        steps : (M,) ndarray
            Step lengths ``>= 0``; runs are contiguous, in order.
        g_after : (M, N) ndarray, optional
            Needed when a run has more than one step.
        starts : (P,) int ndarray, optional
            Index of each run's first step (default: one run, ``[0]``).

        Returns
        -------
        (M, N) ndarray
            The state after every step.
        """
        M = len(steps)
        one_run = starts is None
        first: Any = slice(0, 1) if one_run else starts
        if (1 if one_run else len(starts)) < M and g_after is None:  # type: ignore[arg-type]
            raise ValueError("a run of several steps needs the forcing held after each (g_after)")
        if self._modal is None:
            return self._scan_direct(z0, g0, steps, g_after, np.zeros(1, np.int64) if one_run else starts)
        m = self._modal
        c_after = None if g_after is None or M == 1 else g_after[:-1] @ m.VinvT
        W = m.recurrence(z0 @ m.VinvT, g0 @ m.VinvT, steps, c_after, first)
        out = W @ m.VT
        return out if m.real else out.real.copy()

    def _scan_direct(
        self, z0: np.ndarray, g0: np.ndarray, steps: np.ndarray, g_after: np.ndarray | None, starts: np.ndarray
    ) -> np.ndarray:
        out = np.empty((len(steps), self.n))
        begin = set(starts.tolist())
        run = -1
        for i, s in enumerate(steps.tolist()):
            if i in begin:
                run += 1
                z, g = z0[run], g0[run]
            else:
                z, g = out[i - 1], g_after[i - 1]  # type: ignore[index]
            Phi, Gamma = self.matrices(s)
            out[i] = Phi @ z + Gamma @ g
        return out

    def march(self, z: np.ndarray, h: float, k: int, g: np.ndarray) -> np.ndarray:
        """States at offsets ``0, h, ..., k h`` as a ``(k + 1, n)`` array.

        Dense traces reuse one step ``(Phi(h), Gamma(h))``: ``z_j = Phi^j z + (sum_{i<j} Phi^i) Gamma g``.
        For small systems both stacks are cached per ``h``, so a batch of points is two tensor
        products instead of a Python loop of matrix-vector products.
        """
        z = np.asarray(z, dtype=float)
        out = np.empty((k + 1, self.n))
        if k == 0:
            out[0] = z
            return out
        if self.n <= _POWER_STACK_MAX_N:
            powers, sums = self._powers(h)
            drift = self.matrices(h)[1] @ g
            done = 0
            out[0] = z
            while done < k:
                m = min(_POWER_STACK_LEN - 1, k - done)
                out[done + 1 : done + m + 1] = powers[1 : m + 1] @ out[done] + sums[1 : m + 1] @ drift
                done += m
            return out
        Phi, Gamma = self.matrices(h)
        drift = Gamma @ g
        out[0] = z
        for j in range(k):
            out[j + 1] = Phi @ out[j] + drift
        return out

    def _powers(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Stacks ``Phi(h)^j`` and ``sum_{i<j} Phi(h)^i`` for ``j < _POWER_STACK_LEN`` (cached per ``h``)."""
        hit = self._powers_cache.get(h)
        if hit is not None:
            return hit
        Phi, _ = self.matrices(h)
        n = self.n
        powers = np.empty((_POWER_STACK_LEN, n, n))
        sums = np.empty((_POWER_STACK_LEN, n, n))
        powers[0], sums[0] = np.eye(n), np.zeros((n, n))
        for j in range(1, _POWER_STACK_LEN):
            powers[j] = powers[j - 1] @ Phi
            sums[j] = sums[j - 1] + powers[j - 1]
        if len(self._powers_cache) >= 8:
            self._powers_cache.pop(next(iter(self._powers_cache)))
        self._powers_cache[h] = (powers, sums)
        return powers, sums


class _Modal:
    """``F = V diag(lambda) V^{-1}``, with what every step evaluation reuses precomputed.

    Real spectra (the usual case for a Metzler ``A - L C``) are evaluated in real arithmetic:
    a complex 3x3 product costs about twice a real one, and this runs once per sample.
    """

    def __init__(self, lam: np.ndarray, V: np.ndarray, Vinv: np.ndarray) -> None:
        real = bool(np.all(lam.imag == 0))
        self.lam = lam.real.copy() if real else lam
        self.V = V.real.copy() if real else V
        self.Vinv = Vinv.real.copy() if real else Vinv
        self.real = real
        self.small = np.abs(lam) < 1e-12
        self.any_small = bool(self.small.any())
        self.lam_safe = np.where(self.small, 1.0, self.lam)
        # Transposed copies: the scan multiplies row stacks, ``Z @ V^T``.
        self.VT = self.V.T.copy()
        self.VinvT = self.Vinv.T.copy()

    def as_tuple(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.lam, self.V, self.Vinv

    def recurrence(
        self, w0: np.ndarray, c0: np.ndarray, steps: np.ndarray, c_prev: np.ndarray | None, first: Any
    ) -> np.ndarray:
        """The kernel: modal states after each step, ``w_k = e^{lambda s_k} w_{k-1} + phi(s_k) c_{k-1}``.

        ``w0, c0`` ``(P, N)``: each run's state and held forcing before its first step (at rows
        ``first``); ``c_prev`` ``(M - 1, N)``: the forcing held after each step but the last. The
        maps ``w -> a w + c`` are composed by an inclusive prefix scan (Hillis-Steele doubling,
        ``log2 M`` elementwise steps), restarted at each run's first step by ``a = 0``.
        """
        M = len(steps)
        ls = steps[:, None] * self.lam
        a = np.exp(ls)
        phi = np.expm1(ls) / self.lam_safe  # expm1: no cancellation of e^x - 1 for short steps
        if self.any_small:
            phi = np.where(self.small, steps[:, None], phi)
        prev = np.empty((M, len(self.lam)), dtype=np.result_type(phi, c0))
        if M > 1:
            prev[1:] = c_prev  # type: ignore[assignment]
        prev[first] = c0
        c = phi * prev
        c[first] += a[first] * w0
        if M > 1:
            a[first] = 0.0  # a run's first step does not depend on the previous run's states
            d = 1
            while d < M:
                c[d:] = a[d:] * c[:-d] + c[d:]
                a[d:] = a[d:] * a[:-d]
                d *= 2
        return c

    def weights(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """``e^{lambda s}`` and ``phi(s) = (e^{lambda s} - 1) / lambda`` (``s`` for ``lambda = 0``)."""
        ls = self.lam * s
        # expm1 avoids the cancellation of exp(ls) - 1 for small steps.
        phi = np.expm1(ls) / self.lam_safe
        if self.any_small:
            phi = np.where(self.small, s, phi)
        return np.exp(ls), phi

    def blocks(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        e, phi = self.weights(s)
        Phi = (self.V * e) @ self.Vinv
        Gamma = (self.V * phi) @ self.Vinv
        if self.real:
            return Phi, Gamma
        return Phi.real.copy(), Gamma.real.copy()


def block_sizes_of(F: np.ndarray, blocks: tuple[int, ...] | None) -> tuple[int, ...] | None:
    """``blocks`` if ``F`` is block upper triangular with these diagonal block sizes (block diagonal
    included), else ``None``."""
    if blocks is None or sum(blocks) != F.shape[0]:
        return None
    edges = np.cumsum((0, *blocks))
    for a, b in itertools.pairwise(edges):
        if np.any(F[a:b, :a]):
            return None
    return blocks


def _eig_blocks(F: np.ndarray, blocks: tuple[int, ...] | None) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues and eigenvectors of ``F``, block by block when it is block upper triangular: the
    bracket's ``blockdiag(A - L C, A - L C)`` repeats every eigenvalue, and the eigenvectors of a
    repeated eigenvalue computed from the whole matrix can be nearly parallel.

    An eigenpair ``(mu, w)`` of diagonal block ``j`` is one of ``F`` with the components of the
    blocks ``i < j`` solved upwards, ``v_i = (mu I - F_ii)^{-1} sum_{i < l <= j} F_il v_l`` (zero
    for a block diagonal ``F``); a ``mu`` that is also an eigenvalue of an earlier block makes that
    solve singular, and the caller's check against ``expm`` then refuses the modal form."""
    if blocks is None or len(blocks) == 1:
        return np.linalg.eig(F)
    parts = []
    edges = np.cumsum((0, *blocks))
    for a, b in itertools.pairwise(edges):
        parts.append(np.linalg.eig(F[a:b, a:b]))
    lam = np.concatenate([p[0] for p in parts])
    cplx = any(np.iscomplexobj(p[0]) or np.iscomplexobj(p[1]) for p in parts)
    V = np.zeros(F.shape, dtype=complex if cplx else float)
    spans = list(itertools.pairwise(edges))
    for j, ((a, b), (lam_j, Vb)) in enumerate(zip(spans, parts, strict=True)):
        V[a:b, a:b] = Vb
        if not np.any(F[:a, a:]):
            continue
        for col in range(a, b):
            mu = lam_j[col - a]
            for i in range(j - 1, -1, -1):
                ia, ib = spans[i]
                rhs = F[ia:ib, ib:b] @ V[ib:b, col]
                with np.errstate(all="ignore"):
                    try:
                        V[ia:ib, col] = np.linalg.solve(mu * np.eye(ib - ia) - F[ia:ib, ia:ib], rhs)
                    except np.linalg.LinAlgError:
                        V[ia:ib, col] = np.nan
    if not np.all(np.isfinite(V)):
        return np.linalg.eig(F)
    return lam, V


def _modal_form(F: np.ndarray, reference, blocks: tuple[int, ...] | None = None) -> _Modal | None:
    """Eigen-decomposition of ``F`` if it reproduces the matrix exponential to 1e-12, else None.

    A per-sample matrix exponential costs tens of microseconds; the modal form turns an
    arbitrary step into two small products, which is what lets one observer process keep up
    with many plants. Defective or ill-conditioned ``F`` falls back to ``expm``, and so does any
    ``F`` for which the check below fails, so exactness never depends on the shortcut.
    """
    if max(blocks or F.shape[:1]) > 64 or not np.all(np.isfinite(F)):
        return None
    lam, V = _eig_blocks(F, blocks)
    # Written as "not (ok)" so that a NaN (a subnormal entry can make one) refuses the form, never passes.
    if not np.all(np.isfinite(lam)) or not np.linalg.cond(V) <= 1e6:
        return None
    Vinv = np.linalg.inv(V)
    rate = max(float(np.max(np.abs(lam))), 1e-9)
    modal = _Modal(lam, V, Vinv)
    for s in (0.01 / rate, 1.0 / rate, 5.0 / rate):
        Phi, Gamma = modal.blocks(s)
        Phi_ref, Gamma_ref = reference(s)
        scale = 1.0 + np.abs(Phi_ref).max() + np.abs(Gamma_ref).max()
        if not max(np.abs(Phi - Phi_ref).max(), np.abs(Gamma - Gamma_ref).max()) <= 1e-12 * scale:
            return None
    return modal


class PointModel(NamedTuple):
    """A point state's model ``zeta' = A zeta + B u + w`` and its drive ``G zeta`` of a :class:`BracketDynamics`.

    Attributes
    ----------
    A : (p, p) ndarray
    B : (p, m) ndarray
    w : (p,) ndarray
    drive : (2n, p) ndarray
        ``G``: how ``zeta`` enters ``[upper'; lower']``.
    """

    A: np.ndarray
    B: np.ndarray
    w: np.ndarray
    drive: np.ndarray


class BracketDynamics:
    """The bracket ``z = [upper; lower]`` of an observer pair as one linear system of ``N = 2 n`` states.

    .. math::

        \\dot z = F z + E u(t) + K d + g_0, \\qquad
        F = \\begin{bmatrix} F_u & 0 \\\\ 0 & F_l \\end{bmatrix}, \\;
        E = \\begin{bmatrix} B_u \\\\ B_l \\end{bmatrix}, \\;
        K = \\begin{bmatrix} K_u & 0 \\\\ 0 & K_l \\end{bmatrix},

    with ``d = [d_u; d_l]`` the band edges held since the last sample and ``g_0 = [w_u; w_l]`` a
    constant forcing (the disturbance bounds of an interval model; absent for the exact observer). Each half has its own
    system matrix, input gain and drive gain, so an interval model (upper and lower bounds of the
    plant) is data, not another code path; ``coupling`` (``N x N``, added to ``F``) expresses
    edges that follow a prediction both halves share. The positive observer of the paper is the
    case ``F_u = F_l = A - L C``, ``B_u = B_l = B``, ``K_u = K_l = L``.

    State coordinates. A bracket is held in this object's coordinates ``q``: the modal
    coordinates ``q = V^{-1} z`` of ``F`` when its modal form reproduces ``expm`` (a step is then
    ``N`` independent scalar recurrences), else ``q = z``; its held forcing likewise, ``c``.
    :meth:`coords` and :meth:`bracket` convert.

    Entries. The scalar entry :meth:`step` (one step of one bracket, in plain floats: a few
    dozen float operations, no array calls, which is what a lone sample costs) and the batch entry
    :meth:`scan` (many steps of many brackets, one vectorised call) evaluate the same recurrence,
    ``q_k = e^{lambda s_k} q_{k-1} + phi(s_k) c_{k-1}``, from the same precomputed data; without a
    modal form both take ``(Phi(s), Gamma(s))`` from ``expm``.

    A point state. ``point`` adds ``p`` states ``zeta`` that run a model of their own,
    ``zeta' = A_p zeta + B_p u + w_p``, and drive the halves through ``G zeta`` (a predictive band
    centred on a point predictor, ``G = [L A'_hi C; L A'_lo C]``): the state is then
    ``z = [upper; lower; zeta]`` (``N = 2 n + p``), ``F = [[blockdiag(F_u, F_l), G], [0, A_p]]`` is
    block upper triangular, and its modal form is found block by block (:func:`_eig_blocks`). The
    drive ``K d`` does not reach ``zeta``.

    Parameters
    ----------
    F_upper, F_lower : (n, n) array_like
    B_upper, B_lower : (n, m) array_like
    K_upper, K_lower : (n, r) array_like
    coupling : (2n, 2n) array_like, optional
    constant : (2n,) array_like, optional
        ``g_0``, added to :meth:`input_forcing` (so every held forcing carries it).
    point : PointModel, optional
        The point state's model and how it drives the halves.
    """

    def __init__(
        self,
        F_upper: np.ndarray,
        F_lower: np.ndarray,
        B_upper: np.ndarray,
        B_lower: np.ndarray,
        K_upper: np.ndarray,
        K_lower: np.ndarray,
        coupling: np.ndarray | None = None,
        constant: np.ndarray | None = None,
        point: PointModel | None = None,
    ) -> None:
        Fu, Fl = np.asarray(F_upper, dtype=float), np.asarray(F_lower, dtype=float)
        n = Fu.shape[0]
        p = 0 if point is None else point.A.shape[0]
        N = 2 * n + p
        F = np.zeros((N, N))
        F[:n, :n], F[n : 2 * n, n : 2 * n] = Fu, Fl
        if coupling is not None:
            F[: 2 * n, : 2 * n] += np.asarray(coupling, dtype=float)
        E = np.vstack([np.asarray(B_upper, dtype=float), np.asarray(B_lower, dtype=float)])
        g0 = None if constant is None else np.asarray(constant, dtype=float).reshape(2 * n)
        if point is not None:
            F[2 * n :, 2 * n :], F[: 2 * n, 2 * n :] = point.A, point.drive
            E = np.vstack([E, point.B])
            if g0 is not None or np.any(point.w):
                g0 = np.concatenate([np.zeros(2 * n) if g0 is None else g0, point.w])
        self.n = n
        #: Point states after the bracket (0: none).
        self.p = p
        self.flow = AffineFlow(F, blocks=(n, n) if p == 0 else (n, n, p))
        Ku, Kl = np.asarray(K_upper, dtype=float), np.asarray(K_lower, dtype=float)
        r = Ku.shape[1]
        K = np.zeros((N, 2 * r))
        K[:n, :r], K[n : 2 * n, r:] = Ku, Kl
        m = self.flow._modal
        self._m = m
        # Gains in state coordinates: c = E_q u + K_q d.
        self._Eq = E if m is None else m.Vinv @ E
        self._Kq = K if m is None else m.Vinv @ K
        self._KqT = self._Kq.T.copy()
        self._g0q = None if g0 is None else (g0 if m is None else m.Vinv @ g0)
        self.r = r
        if m is not None:
            cplx = not m.real
            self._exp, self._expm1 = (cmath.exp, _cexpm1) if cplx else (math.exp, math.expm1)
            self._modes = tuple(
                (v, 0.0 if sm else 1.0 / v, sm) for v, sm in zip(m.lam.tolist(), m.small.tolist(), strict=True)
            )
            # The upper and lower blocks share their eigenvalues: each distinct mode's step is computed once.
            # Modes are the same when their reprs are (0.0 and -0.0, or 1+0j and 1-0j, stay apart).
            first: dict[str, int] = {}
            self._mode_of = tuple(first.setdefault(repr(md), len(first)) for md in self._modes)
            self._distinct_modes = tuple(self._modes[self._mode_of.index(k)] for k in range(len(first)))
            self._V_rows = _sparse_rows(m.V, cplx)
            self._Kq_rows = _sparse_rows(self._Kq, cplx)
            self._real = not cplx

    @property
    def modal(self) -> bool:
        """Steps are evaluated in the validated modal form of ``F`` (else with ``expm`` blocks)."""
        return self._m is not None

    # -- coordinates ------------------------------------------------------------------------
    def coords(self, z: np.ndarray) -> list[Any]:
        """``q`` of a bracket or forcing ``z`` (``(N,)``), as a list."""
        return (z if self._m is None else self._m.Vinv @ z).tolist()

    def bracket(self, q: list[Any]) -> list[float]:
        """``z = [upper; lower]`` of the state ``q`` (plain floats; ``[upper; lower; zeta]`` with a point state)."""
        if self._m is None:
            return [float(v) for v in q]
        z = _sparse_dot(self._V_rows, q)
        return z if self._real else [v.real for v in z]

    def brackets(self, Q: np.ndarray) -> np.ndarray:
        """``z`` of every row of ``Q`` (``(M, N)``), real."""
        if self._m is None:
            return Q
        Z = Q @ self._m.VT
        return Z if self._m.real else Z.real.copy()

    # -- forcing ----------------------------------------------------------------------------
    def input_forcing(self, u: np.ndarray) -> list[Any]:
        """``E u`` (plus the constant forcing ``g_0``, if any) in state coordinates, as a list."""
        if self._g0q is not None:
            return ((self._Eq @ u if self._Eq.shape[1] else 0.0) + self._g0q).tolist()
        return (self._Eq @ u).tolist() if self._Eq.shape[1] else [0.0] * (2 * self.n + self.p)

    def drive_forcing(self, d_upper: np.ndarray, d_lower: np.ndarray) -> np.ndarray:
        """``K d`` in state coordinates for held band edges ``(r,)`` each, or ``(M, r)`` each for
        ``M`` samples: ``(N,)`` or ``(M, N)``."""
        return np.concatenate([d_upper, d_lower], axis=-1) @ self._KqT

    def drive_forcing_floats(self, d: list[float]) -> list[Any]:
        """:meth:`drive_forcing` of ``d = [d_u; d_l]`` (``2 r`` floats), in plain floats."""
        if self._m is None:
            return (self._Kq @ np.array(d)).tolist()
        return _sparse_dot(self._Kq_rows, d)

    # -- propagation ------------------------------------------------------------------------
    def step(self, q: list[Any], c: list[Any], s: float) -> list[Any]:
        """The scalar entry: the state ``s >= 0`` later under the held forcing ``c``."""
        if self._m is None:
            Phi, Gamma = self.flow.matrices(s)
            return (Phi @ np.array(q) + Gamma @ np.array(c)).tolist()
        exp, expm1 = self._exp, self._expm1
        flows = []  # per distinct mode: e^(lam s) and the forcing's factor (e^(lam s) - 1) / lam
        try:
            for lam, inv, small in self._distinct_modes:
                x = lam * s
                flows.append((exp(x), s if small else expm1(x) * inv))
        except OverflowError:  # math raises where numpy gives inf: the same step through the batch kernel
            return self.scan(np.array([q]), np.array([c]), np.array([float(s)]))[0].tolist()
        out = []
        for k, qi, ci in zip(self._mode_of, q, c, strict=True):
            e, phi = flows[k]
            out.append(e * qi + phi * ci)
        return out

    def scan(
        self,
        q0: np.ndarray,
        c0: np.ndarray,
        steps: np.ndarray,
        c_after: np.ndarray | None = None,
        starts: np.ndarray | None = None,
    ) -> np.ndarray:
        """The batch entry: states after each step of several runs (see :meth:`AffineFlow.scan`;
        here in state coordinates, ``q0, c0`` ``(P, N)``, ``c_after`` ``(M, N)``)."""
        M = len(steps)
        first: Any = slice(0, 1) if starts is None else starts
        if self._m is None:
            return self.flow.scan(q0, c0, steps, c_after, starts)
        c_prev = None if c_after is None or M == 1 else c_after[:-1]
        return self._m.recurrence(q0, c0, steps, c_prev, first)


def _sparse_rows(M: np.ndarray, cplx: bool) -> tuple[tuple[tuple[int, Any], ...], ...]:
    """The nonzero entries ``(column, value)`` of each row of ``M`` (block-diagonal matrices are half zeros)."""
    M = M if cplx else M.real
    return tuple(tuple((j, v) for j, v in enumerate(row) if v != 0) for row in M.tolist())


def _sparse_dot(rows: tuple[tuple[tuple[int, Any], ...], ...], v: list[Any]) -> list[Any]:
    """``M v`` for the :func:`_sparse_rows` of ``M``, each entry summed in column order from 0 as
    ``sum`` does. Plain loops: for these few entries (a lone sample's bracket) they cost a third of
    ``sum(map(...))`` per row, which builds two iterators and a bound method for each."""
    out = []
    for row in rows:
        acc = 0
        for j, m in row:
            acc += m * v[j]
        out.append(acc)
    return out


def _cexpm1(x: complex) -> complex:
    """``e^x - 1`` without cancellation for small ``|x|`` (``cmath`` has no ``expm1``):
    ``e^a cos b - 1 = expm1(a) cos b - 2 sin^2(b / 2)``."""
    a, b = x.real, x.imag
    return complex(math.expm1(a) * math.cos(b) - 2.0 * math.sin(0.5 * b) ** 2, math.exp(a) * math.sin(b))

"""Exact propagation of ``zdot = F z + g`` with a constant forcing ``g``.

Over a step of length ``s``

.. math::

    z(s) = \\Phi(s) z(0) + \\Gamma(s) g, \\qquad
    \\Phi(s) = e^{F s}, \\quad \\Gamma(s) = \\int_0^s e^{F \\tau} d\\tau,

and both blocks come from one matrix exponential of the augmented matrix
``[[F, I], [0, 0]]`` (Van Loan), so no quadrature or Euler step is involved. The plant (``F = A``,
``g = B u``) and the observer (``F = A - L C``, ``g = B u + L y_drive``) share this code.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from scipy.linalg import expm

__all__ = ["AffineFlow"]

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

    def __init__(self, F: np.ndarray, cache_size: int = 64) -> None:
        self.F = np.array(F, dtype=float)
        n = self.F.shape[0]
        self._aug = np.zeros((2 * n, 2 * n))
        self._aug[:n, :n] = self.F
        self._aug[:n, n:] = np.eye(n)
        self._cache: OrderedDict[float, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._cache_size = cache_size
        self._modal = _modal_form(self.F, self._expm_blocks)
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

    def as_tuple(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.lam, self.V, self.Vinv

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


def _modal_form(F: np.ndarray, reference) -> _Modal | None:
    """Eigen-decomposition of ``F`` if it reproduces the matrix exponential to 1e-12, else None.

    A per-sample matrix exponential costs tens of microseconds; the modal form turns an
    arbitrary step into two small products, which is what lets one observer process keep up
    with many plants. Defective or ill-conditioned ``F`` falls back to ``expm``, and so does any
    ``F`` for which the check below fails, so exactness never depends on the shortcut.
    """
    n = F.shape[0]
    if n > 64 or not np.all(np.isfinite(F)):
        return None
    lam, V = np.linalg.eig(F)
    if np.linalg.cond(V) > 1e6:
        return None
    Vinv = np.linalg.inv(V)
    rate = max(float(np.max(np.abs(lam))), 1e-9)
    modal = _Modal(lam, V, Vinv)
    for s in (0.01 / rate, 1.0 / rate, 5.0 / rate):
        Phi, Gamma = modal.blocks(s)
        Phi_ref, Gamma_ref = reference(s)
        scale = 1.0 + np.abs(Phi_ref).max() + np.abs(Gamma_ref).max()
        if max(np.abs(Phi - Phi_ref).max(), np.abs(Gamma - Gamma_ref).max()) > 1e-12 * scale:
            return None
    return modal

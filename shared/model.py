"""Positive linear systems.

A continuous-time linear system

.. math::

    \\dot x = A x + B u, \\qquad y = C x

is *positive* (``x(0) >= 0`` and ``u >= 0`` imply ``x(t) >= 0`` and ``y(t) >= 0``) if and only
if ``A`` is Metzler (non-negative off-diagonal entries), ``B >= 0`` and ``C >= 0`` elementwise.
:class:`PositiveSystem` enforces these conditions on construction and reports, without failing,
the properties an observer design needs: Hurwitz stability of ``A`` and observability or
detectability of ``(A, C)``.

``A`` may be a dense array or a SciPy sparse matrix (large compartmental networks); the dense
reports (eigenvalues, observability) are only computed on demand.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from etpo.shared.errors import ModelError

__all__ = [
    "PositiveSystem",
    "SystemReport",
    "as_matrix",
    "default_names",
    "metzler_violations",
    "spectral_abscissa",
]

Matrix = np.ndarray | sp.sparray | sp.spmatrix

#: Above this many states the dense reports (eigenvalues, rank tests) are skipped.
DENSE_REPORT_LIMIT = 400


def as_matrix(value: Any, name: str, *, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    """Convert ``value`` to a finite 2-D float array, or raise :class:`ModelError` naming it.

    A 1-D input becomes a single row, so ``C = [1, 0]`` is the 1 x 2 output matrix.
    """
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{name} must be a matrix of numbers ({exc})") from None
    if arr.ndim == 1:
        arr = arr.reshape(1, -1) if arr.size else arr.reshape(0, 0)
    if arr.ndim != 2:
        raise ModelError(f"{name} must be 2-D, got an array with {arr.ndim} dimensions")
    if rows is not None and arr.shape[0] != rows:
        raise ModelError(f"{name} must have {rows} rows, got shape {arr.shape[0]}x{arr.shape[1]}")
    if cols is not None and arr.shape[1] != cols:
        raise ModelError(f"{name} must have {cols} columns, got shape {arr.shape[0]}x{arr.shape[1]}")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        i, j = bad[0]
        raise ModelError(f"{name}[{i},{j}] = {arr[i, j]} is not a finite number")
    return arr


def metzler_violations(M: Matrix, tol: float = 0.0) -> list[tuple[int, int, float]]:
    """Off-diagonal entries of ``M`` below ``-tol``, as ``(row, col, value)``, worst first."""
    if sp.issparse(M):
        coo = sp.coo_array(M)
        mask = (coo.row != coo.col) & (coo.data < -tol)
        found = list(zip(coo.row[mask].tolist(), coo.col[mask].tolist(), coo.data[mask].tolist(), strict=True))
    else:
        dense = np.asarray(M)
        off = dense.copy()
        np.fill_diagonal(off, 0.0)
        idx = np.argwhere(off < -tol)
        found = [(int(i), int(j), float(dense[i, j])) for i, j in idx]
    return sorted(found, key=lambda t: t[2])


def spectral_abscissa(M: Matrix) -> float:
    """Largest real part of the eigenvalues of ``M``.

    For a Metzler matrix this is its (real) Perron-Frobenius eigenvalue, which sparse
    Arnoldi finds reliably, so large sparse Metzler matrices are handled without densifying.
    """
    n = M.shape[0]
    if sp.issparse(M) and n > DENSE_REPORT_LIMIT:
        from scipy.sparse.linalg import eigs

        vals = eigs(sp.csr_array(M, dtype=float), k=1, which="LR", return_eigenvectors=False, tol=1e-10)
        return float(np.max(vals.real))
    dense = M.toarray() if sp.issparse(M) else np.asarray(M)
    return float(np.max(np.linalg.eigvals(dense).real)) if n else -np.inf


@dataclass(frozen=True)
class SystemReport:
    """Properties of a positive system that are reported, not enforced.

    Attributes
    ----------
    spectral_abscissa : float
        ``max Re(eig(A))``; ``A`` is Hurwitz when it is negative.
    hurwitz : bool
    observable : bool or None
        Rank of the observability matrix equals ``n`` (None when ``n`` is too large to test).
    detectable : bool or None
        Every eigenvalue with ``Re >= 0`` passes the PBH rank test.
    warnings : list of str
        Human-readable findings (an unobservable but detectable pair, an unstable plant).
    """

    spectral_abscissa: float
    hurwitz: bool
    observable: bool | None
    detectable: bool | None
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "spectral_abscissa": self.spectral_abscissa,
            "hurwitz": self.hurwitz,
            "observable": self.observable,
            "detectable": self.detectable,
            "warnings": list(self.warnings),
        }


@dataclass(frozen=True, eq=False)
class PositiveSystem:
    """A validated positive linear system ``xdot = A x + B u, y = C x``.

    Parameters
    ----------
    A : (n, n) array_like or sparse matrix
        Metzler state matrix.
    C : (r, n) array_like
        Non-negative output matrix.
    B : (n, m) array_like, optional
        Non-negative input matrix; ``m = 0`` when omitted.
    state_names, output_names, input_names : sequence of str, optional
        Defaults ``x1..xn``, ``y1..yr``, ``u1..um``.
    state_units, output_units, input_units : sequence of str, optional
        Units shown in reports and dashboards (default empty).
    name : str
        Short identifier of the plant.

    Raises
    ------
    ModelError
        On a shape mismatch, a non-finite entry, a non-Metzler ``A``, or a negative entry of
        ``B`` or ``C``. The message names the offending entry.

    Notes
    -----
    Hurwitz stability and observability are reported by :meth:`report`, not enforced: the
    design tool decides what it needs. An unobservable but detectable pair emits a
    :class:`UserWarning` on construction.
    """

    A: Matrix
    C: np.ndarray
    B: np.ndarray
    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    input_names: tuple[str, ...]
    state_units: tuple[str, ...]
    output_units: tuple[str, ...]
    input_units: tuple[str, ...]
    name: str

    def __init__(
        self,
        A: Any,
        C: Any,
        B: Any | None = None,
        *,
        state_names: Sequence[str] | None = None,
        output_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        state_units: Sequence[str] | None = None,
        output_units: Sequence[str] | None = None,
        input_units: Sequence[str] | None = None,
        name: str = "plant",
        warn: bool = True,
    ) -> None:
        if sp.issparse(A):
            A_ = sp.csr_array(A, dtype=float)
            if A_.ndim != 2 or A_.shape[0] != A_.shape[1]:
                raise ModelError(f"A must be square, got shape {A_.shape[0]}x{A_.shape[1]}")
            if not np.all(np.isfinite(A_.data)):
                raise ModelError("A has an entry that is not a finite number")
        else:
            A_ = as_matrix(A, "A")
            if A_.shape[0] != A_.shape[1]:
                raise ModelError(f"A must be square, got shape {A_.shape[0]}x{A_.shape[1]}")
        n = A_.shape[0]
        if n == 0:
            raise ModelError("A must have at least one state")
        C_ = as_matrix(C, "C", cols=n)
        if C_.shape[0] == 0:
            raise ModelError("C must have at least one output row")
        if B is None:
            B_ = np.zeros((n, 0))
        elif np.ndim(B) == 1 and n > 1:
            # A 1-D B lists one input's column, not a row (reshaped before validation, which reads 1-D as a row).
            B_ = as_matrix(np.reshape(np.asarray(B, dtype=object), (-1, 1)), "B", rows=n)
        else:
            B_ = as_matrix(B, "B", rows=n)
        bad = metzler_violations(A_)
        if bad:
            i, j, v = bad[0]
            raise ModelError(f"A is not Metzler: A[{i},{j}] = {v:g} < 0 (off-diagonal entries must be >= 0)")
        for label, M in (("C", C_), ("B", B_)):
            neg = np.argwhere(M < 0)
            if neg.size:
                i, j = neg[0]
                raise ModelError(f"{label} must be non-negative: {label}[{i},{j}] = {M[i, j]:g} < 0")
        r, m = C_.shape[0], B_.shape[1]
        object.__setattr__(self, "A", A_)
        object.__setattr__(self, "C", C_)
        object.__setattr__(self, "B", B_)
        object.__setattr__(self, "state_names", _names(state_names, "x", n, "state_names"))
        object.__setattr__(self, "output_names", _names(output_names, "y", r, "output_names"))
        object.__setattr__(self, "input_names", _names(input_names, "u", m, "input_names"))
        object.__setattr__(self, "state_units", _units(state_units, n, "state_units"))
        object.__setattr__(self, "output_units", _units(output_units, r, "output_units"))
        object.__setattr__(self, "input_units", _units(input_units, m, "input_units"))
        object.__setattr__(self, "name", str(name))
        object.__setattr__(self, "_report", None)
        if warn and n <= DENSE_REPORT_LIMIT:
            for msg in self.report().warnings:
                warnings.warn(msg, UserWarning, stacklevel=2)

    @property
    def n(self) -> int:
        """Number of states."""
        return int(self.A.shape[0])

    @property
    def r(self) -> int:
        """Number of outputs."""
        return int(self.C.shape[0])

    @property
    def m(self) -> int:
        """Number of inputs (0 for an autonomous system)."""
        return int(self.B.shape[1])

    @property
    def is_sparse(self) -> bool:
        return sp.issparse(self.A)

    def dense_A(self) -> np.ndarray:
        """``A`` as a dense array (copy for sparse models)."""
        return self.A.toarray() if sp.issparse(self.A) else np.asarray(self.A)

    def report(self) -> SystemReport:
        """Hurwitz, observability and detectability findings (cached)."""
        cached = object.__getattribute__(self, "_report")
        if cached is not None:
            return cached
        alpha = spectral_abscissa(self.A)
        notes: list[str] = []
        observable: bool | None = None
        detectable: bool | None = None
        if self.n <= DENSE_REPORT_LIMIT:
            A = self.dense_A()
            observable = _observable(A, self.C)
            detectable = _detectable(A, self.C)
            if not observable and detectable:
                notes.append(
                    f"(A, C) of {self.name!r} is not observable but is detectable: the unobservable modes "
                    "are stable, so the estimate converges, but only as fast as those modes"
                )
            elif not detectable:
                notes.append(f"(A, C) of {self.name!r} is not detectable: no observer gain can make the error converge")
        if alpha >= 0:
            notes.append(
                f"A of {self.name!r} is not Hurwitz (spectral abscissa {alpha:.6g} >= 0): the paper's Assumption 1 "
                "does not hold"
            )
        rep = SystemReport(alpha, bool(alpha < 0), observable, detectable, notes)
        object.__setattr__(self, "_report", rep)
        return rep

    def to_dict(self) -> dict[str, Any]:
        """A plain, TOML/JSON-serialisable description (dense matrices)."""
        return {
            "name": self.name,
            "A": self.dense_A().tolist(),
            "B": self.B.tolist(),
            "C": self.C.tolist(),
            "state_names": list(self.state_names),
            "output_names": list(self.output_names),
            "input_names": list(self.input_names),
            "state_units": list(self.state_units),
            "output_units": list(self.output_units),
            "input_units": list(self.input_units),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, warn: bool = True) -> PositiveSystem:
        """Inverse of :meth:`to_dict`; missing names and units take their defaults."""
        if "A" not in d or "C" not in d:
            raise ModelError("a matrix model needs both 'A' and 'C'")
        B = d.get("B")
        if B is not None and np.size(B) == 0:
            B = None  # an autonomous plant serialises B as n empty rows
        return cls(
            d["A"],
            d["C"],
            B,
            state_names=d.get("state_names"),
            output_names=d.get("output_names"),
            input_names=d.get("input_names"),
            state_units=d.get("state_units"),
            output_units=d.get("output_units"),
            input_units=d.get("input_units"),
            name=d.get("name", "plant"),
            warn=warn,
        )

    def __repr__(self) -> str:
        return f"PositiveSystem(name={self.name!r}, n={self.n}, r={self.r}, m={self.m})"


def default_names(prefix: str, k: int) -> tuple[str, ...]:
    """``PREFIX1 .. PREFIXk`` (1-based): the names of states, outputs or inputs a model does not name."""
    return tuple(f"{prefix}{i + 1}" for i in range(k))


def _names(given: Sequence[str] | None, prefix: str, k: int, label: str) -> tuple[str, ...]:
    if given is None:
        return default_names(prefix, k)
    names = tuple(str(s) for s in given)
    if len(names) != k:
        raise ModelError(f"{label} must list {k} names, got {len(names)}")
    if len(set(names)) != k:
        raise ModelError(f"{label} must be distinct, got {list(names)}")
    return names


def _units(given: Sequence[str] | None, k: int, label: str) -> tuple[str, ...]:
    if given is None:
        return ("",) * k
    units = tuple(str(s) for s in given)
    if len(units) != k:
        raise ModelError(f"{label} must list {k} units, got {len(units)}")
    return units


def _rank_tol(M: np.ndarray) -> float:
    return max(M.shape) * np.finfo(float).eps * max(1.0, float(np.linalg.norm(M, 2)))


def _observable(A: np.ndarray, C: np.ndarray) -> bool:
    n = A.shape[0]
    blocks = [C]
    for _ in range(n - 1):
        blocks.append(blocks[-1] @ A)
    O = np.vstack(blocks)
    # Scale rows: powers of A can differ by many orders of magnitude (three-tank rates ~1e-2).
    norms = np.linalg.norm(O, axis=1, keepdims=True)
    O = O / np.where(norms > 0, norms, 1.0)
    return int(np.linalg.matrix_rank(O, tol=1e-9 * max(1.0, np.linalg.norm(O, 2)))) == n


def _detectable(A: np.ndarray, C: np.ndarray) -> bool:
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if lam.real >= -1e-12:
            M = np.vstack([lam * np.eye(n) - A, C])
            if np.linalg.matrix_rank(M, tol=1e-9 * max(1.0, np.linalg.norm(M, 2))) < n:
                return False
    return True

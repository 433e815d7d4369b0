"""Which gain entries can be non-zero without breaking the Metzler property of ``A - L C``.

With ``L >= 0`` and ``C >= 0`` the product ``L C`` is non-negative, so the off-diagonal entry

.. math::

    (A - L C)_{ij} = A_{ij} - \\sum_k L_{ik} C_{kj} \\ge 0, \\qquad i \\ne j,

caps every gain entry ``L_{ik}`` by ``A_{ij} / C_{kj}`` over the states ``j \\ne i`` that output
``k`` measures. Where ``A_{ij} = 0`` the cap is zero: ``L_{ik}`` is *structurally zero*. Both
designs (LMI and LP) therefore only carry the free entries as unknowns, and only the pairs
``(i, j)`` that a free entry touches as Metzler constraints. On sparse plants this keeps the LP
small: a 5000-state chain with 50 sensors has a few hundred unknown gains, not 250 000.

The same bounds give an upper limit for any decay rate a gain can certify: for a Metzler matrix
the spectral abscissa is at least its largest diagonal entry, so
``sigma <= min_i (-A_ii + max (L C)_ii)``; see :func:`decay_upper_bound`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from etpo.shared.model import Matrix

__all__ = [
    "GainStructure",
    "decay_upper_bound",
    "gain_caps",
    "gain_structure",
    "offdiag_values",
    "polish_gain",
    "time_scale",
]


@dataclass(frozen=True)
class GainStructure:
    """The free entries of an ``n x r`` gain and the Metzler constraints they enter.

    Attributes
    ----------
    n, r : int
    rows, cols : (f,) int arrays
        Free entry ``e`` is ``L[rows[e], cols[e]]``.
    pair_i, pair_j : (p,) int arrays
        Off-diagonal positions ``(i, j)`` of ``A - L C`` that some free entry changes.
    G : (p, f) sparse array
        ``G[pair, e] = C[cols[e], j]`` when ``rows[e] = i``: the Metzler constraint of pair
        ``(i, j)`` reads ``A_ij q_i - (G w)_pair >= 0`` with ``w_e = q_i L_e`` (``W = Q L``).
    """

    n: int
    r: int
    rows: np.ndarray
    cols: np.ndarray
    pair_i: np.ndarray
    pair_j: np.ndarray
    G: sp.csr_array

    @property
    def size(self) -> int:
        """Number of free gain entries."""
        return int(self.rows.size)

    def scatter(self, values: np.ndarray) -> np.ndarray:
        """The dense ``n x r`` matrix with ``values`` at the free entries and zeros elsewhere."""
        out = np.zeros((self.n, self.r))
        out[self.rows, self.cols] = values
        return out

    def selector(self) -> sp.csr_array:
        """``S`` with ``vec(L) = S @ values`` (column-major ``vec``), for solver modelling layers."""
        return sp.csr_array(
            (np.ones(self.size), (self.cols * self.n + self.rows, np.arange(self.size))),
            shape=(self.n * self.r, self.size),
        )


def _offdiag_positive(A: Matrix) -> sp.csr_array:
    """0/1 pattern of the strictly positive off-diagonal entries of ``A``."""
    coo = sp.coo_array(A)
    keep = (coo.row != coo.col) & (coo.data > 0)
    n = A.shape[0]
    return sp.csr_array((np.ones(int(keep.sum())), (coo.row[keep], coo.col[keep])), shape=(n, n))


def gain_structure(A: Matrix, C: np.ndarray) -> GainStructure:
    """Free gain entries of ``(A, C)`` and their Metzler constraints.

    ``L_ik`` is free when every state ``j != i`` that output ``k`` measures has ``A_ij > 0``.
    An output that measures state ``i`` alone (``C_k = c e_i^T``) leaves ``L_ik`` unbounded.
    """
    n = A.shape[0]
    Cs = sp.csr_array(np.asarray(C, dtype=float))
    r = Cs.shape[0]
    Cpos = sp.csr_array((Cs > 0).astype(float))
    support = np.asarray(Cpos.sum(axis=1)).ravel()  # |S_k|
    pos = _offdiag_positive(A)
    # hits[i, k] = #{j in S_k, j != i, A_ij > 0}; needed[i, k] = |S_k| - [i in S_k]
    hits = sp.coo_array(pos @ Cpos.T)
    cand_i = hits.row
    cand_k = hits.col
    cand_hits = hits.data
    cp_coo = sp.coo_array(Cpos)
    in_support = np.isin(cand_k * n + cand_i, cp_coo.row * n + cp_coo.col).astype(float)
    ok = np.isclose(cand_hits, support[cand_k] - in_support)
    rows = [cand_i[ok]]
    cols = [cand_k[ok]]
    # Outputs that measure one state only: that state's gain has no off-diagonal cap at all.
    single = np.flatnonzero(support == 1)
    if single.size:
        only = sp.coo_array(Cpos[single])
        rows.append(only.col)
        cols.append(single[only.row])
    rows_a = np.concatenate(rows).astype(np.int64) if rows else np.zeros(0, np.int64)
    cols_a = np.concatenate(cols).astype(np.int64) if cols else np.zeros(0, np.int64)
    order = np.lexsort((cols_a, rows_a))
    rows_a, cols_a = rows_a[order], cols_a[order]
    # Metzler constraints: one per (i, j) with j in S_k \ {i} for a free (i, k).
    Ccsr = sp.csr_array(Cs)
    ent_idx, pr_i, pr_j, coef = [], [], [], []
    for e, (i, k) in enumerate(zip(rows_a.tolist(), cols_a.tolist(), strict=True)):
        lo, hi = Ccsr.indptr[k], Ccsr.indptr[k + 1]
        js = Ccsr.indices[lo:hi]
        vs = Ccsr.data[lo:hi]
        mask = (js != i) & (vs > 0)
        ent_idx.append(np.full(int(mask.sum()), e))
        pr_i.append(np.full(int(mask.sum()), i))
        pr_j.append(js[mask])
        coef.append(vs[mask])
    if ent_idx:
        ent = np.concatenate(ent_idx)
        pi = np.concatenate(pr_i)
        pj = np.concatenate(pr_j)
        cv = np.concatenate(coef)
    else:
        ent = pi = pj = np.zeros(0, np.int64)
        cv = np.zeros(0)
    keys = pi * n + pj
    uniq, pair_of = np.unique(keys, return_inverse=True)
    G = sp.csr_array((cv, (pair_of, ent)), shape=(uniq.size, rows_a.size))
    return GainStructure(n, r, rows_a, cols_a, (uniq // n).astype(np.int64), (uniq % n).astype(np.int64), G)


def offdiag_values(A: Matrix, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """``A[i, j]`` elementwise, for dense or sparse ``A``."""
    if not sp.issparse(A):
        return np.asarray(A)[i, j]
    coo = sp.coo_array(A)
    n = A.shape[0]
    keys = coo.row.astype(np.int64) * n + coo.col
    order = np.argsort(keys)
    keys, data = keys[order], coo.data[order]
    want = np.asarray(i, dtype=np.int64) * n + np.asarray(j, dtype=np.int64)
    out = np.zeros(want.size)
    if keys.size:
        pos = np.minimum(np.searchsorted(keys, want), keys.size - 1)
        hit = keys[pos] == want
        out[hit] = data[pos[hit]]
    return out


def gain_caps(A: Matrix, C: np.ndarray, s: GainStructure) -> np.ndarray:
    """Largest value of each free entry alone: ``min_j A_ij / C_kj`` (``inf`` when uncapped)."""
    caps = np.full(s.size, np.inf)
    if s.G.nnz:
        G = sp.coo_array(s.G)
        a = offdiag_values(A, s.pair_i[G.row], s.pair_j[G.row])
        np.minimum.at(caps, G.col, a / G.data)
    return caps


def decay_upper_bound(A: Matrix, C: np.ndarray, s: GainStructure) -> float:
    """An upper bound on the decay rate any admissible gain certifies.

    For Metzler ``M = A - L C`` the spectral abscissa is at least ``max_i M_ii``, so
    ``sigma <= min_i (-A_ii + sum_k L_ik C_ki)``; each ``L_ik`` is at most its cap
    (:func:`gain_caps`). Returns ``inf`` when every state can be made arbitrarily fast.
    """
    diag = np.asarray(A.diagonal() if sp.issparse(A) else np.diag(np.asarray(A)), dtype=float)
    Cd = np.asarray(C, dtype=float)
    caps = gain_caps(A, C, s)
    own = Cd[s.cols, s.rows]  # C_ki: how much L_ik adds to the diagonal entry i
    boost = np.zeros(s.n)
    with np.errstate(invalid="ignore"):
        np.add.at(boost, s.rows, np.where(own > 0, caps * own, 0.0))
    return float(np.min(-diag + boost))


def polish_gain(A: Matrix, C: np.ndarray, L: np.ndarray, s: GainStructure) -> np.ndarray:
    """Project a solver's gain onto the admissible set: free entries only, ``L >= 0``, ``A - L C`` Metzler.

    Solvers meet ``L >= 0`` and the Metzler constraints only to their tolerance (``-1e-10`` where
    the exact value is ``0``). Zeroing entries below ``1e-9 max(1, max L)`` and then shrinking
    each row of ``L`` by the largest factor in ``[0, 1]`` that restores ``A_ij - (L C)_ij >= 0``
    changes ``L`` by that tolerance only; the certificate is computed afterwards on the polished
    gain.
    """
    vals = np.maximum(np.asarray(L, dtype=float)[s.rows, s.cols], 0.0)
    if vals.size:
        vals[vals < 1e-9 * max(1.0, float(np.max(vals)))] = 0.0  # solver noise around an exact zero
    if s.G.nnz:
        a = offdiag_values(A, s.pair_i, s.pair_j)
        lc = s.G @ vals  # (L C)_ij at each constrained pair
        with np.errstate(divide="ignore", invalid="ignore"):
            factor = np.where(lc > a, np.maximum(a, 0.0) / lc, 1.0)
        row_factor = np.ones(s.n)
        np.minimum.at(row_factor, s.pair_i, factor)
        vals = vals * row_factor[s.rows]
    return s.scatter(vals)


def time_scale(A: Matrix) -> float:
    """``max_i |A_ii|``: dividing ``A`` by it brings the fastest rate to 1 for the solvers."""
    diag = A.diagonal() if sp.issparse(A) else np.diag(np.asarray(A))
    s = float(np.max(np.abs(diag))) if diag.size else 1.0
    return s if s > 0 and np.isfinite(s) else 1.0

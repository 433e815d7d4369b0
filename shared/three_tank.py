"""The paper's Example 2: three cascaded tanks with variable cross-sections (INTECO multitank).

Physics, in SI units (levels ``H`` in m, flows in m^3/s)::

    outflow of tank i        q_i(H_i)  = C_i * H_i ** alpha_i
    cross-section, tank 1    beta_1    = a * w
    cross-section, tank 2    beta_2(H) = w * (c + b * H / H2max)
    cross-section, tank 3    beta_3(H) = w * sqrt(R**2 - (H3max - H)**2)

    dH1/dt = (Q  - q1(H1)) / beta_1
    dH2/dt = (q1 - q2(H2)) / beta_2(H2)
    dH3/dt = (q2 - q3(H3)) / beta_3(H3)

with ``Q`` the pump inflow. The linearisation at the operating point ``(H0, Q0)`` gives ``A``
(lower bidiagonal, negative diagonal, non-negative sub-diagonal: Metzler) and
``B = [1/beta_1, 0, 0]^T``; the paper measures the middle tank, ``C = [0, 1, 0]``.

etpo estimates the *absolute* levels, which are non-negative, with the linear model
``Hdot = A H + B u``: the affine term of the tangent model at ``(H0, Q0)`` is absorbed into the
known constant input ``u = Q - Q0 + alpha_1 q1(H1_0)`` (for alpha_1 = 1/2 the pump flow minus half
the nominal flow). The deviation coordinates the paper writes, ``h = H - H0``, are negative at the
paper's initial levels (0.01 m below 0.14 m), so they are not a positive system.

The paper's state feedback ``u = -K h`` makes the first row of ``A - B K`` negative off the
diagonal, so the closed loop is not Metzler and Theorem 1 does not apply to it;
:func:`closed_loop_matrix` exists to show exactly that (see ``docs/design.md``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from etpo.shared.errors import ModelError

__all__ = [
    "TankParameters",
    "closed_loop_matrix",
    "linearise",
    "nonlinear_rhs",
    "numerical_jacobian",
    "sector_bounds",
]

_CM = 0.01


@dataclass(frozen=True)
class TankParameters:
    """Table 2 of the paper, stored in SI units (metres, m^3/s, m^2.5/s)."""

    a: float
    b: float
    c: float
    w: float
    R: float
    H2max: float
    H3max: float
    C1: float
    C2: float
    C3: float
    alpha1: float
    alpha2: float
    alpha3: float
    H10: float
    H20: float
    H30: float
    Q0: float
    K: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def from_table(cls, table: Mapping[str, Any]) -> TankParameters:
        """Read a ``[three_tank]`` TOML table in the paper's units.

        Geometry (``a, b, c, w, R, H2max, H3max``) is in centimetres, the equilibrium levels
        ``H10..H30`` in metres, valve coefficients ``C1..C3`` in m^2.5/s, ``Q0`` in m^3/s and
        the feedback gain ``K`` in m^2/s. An entry ``units = {a = "cm", H10 = "m", ...}`` may
        override the length unit of any geometric or level entry (``"cm"``, ``"m"``, ``"mm"``).
        """
        scale = {"cm": _CM, "m": 1.0, "mm": 1e-3}
        units = dict(table.get("units", {}))
        default_unit = {k: "cm" for k in ("a", "b", "c", "w", "R", "H2max", "H3max")}
        default_unit.update({k: "m" for k in ("H10", "H20", "H30")})
        values: dict[str, Any] = {}
        for f in fields(cls):
            if f.name == "K":
                continue
            if f.name not in table:
                raise ModelError(f"three_tank table is missing {f.name!r}")
            try:
                v = float(table[f.name])
            except (TypeError, ValueError):
                raise ModelError(f"three_tank.{f.name} must be a number, got {table[f.name]!r}") from None
            if not np.isfinite(v):
                raise ModelError(f"three_tank.{f.name} = {v} is not finite")
            if f.name in default_unit:
                unit = units.get(f.name, default_unit[f.name])
                if unit not in scale:
                    raise ModelError(f"three_tank.units.{f.name} = {unit!r}: use one of {sorted(scale)}")
                v *= scale[unit]
            values[f.name] = v
        K = table.get("K", [0.0, 0.0, 0.0])
        if len(K) != 3:
            raise ModelError(f"three_tank.K must have 3 entries, got {len(K)}")
        values["K"] = tuple(float(k) for k in K)
        p = cls(**values)
        p.validate()
        return p

    def validate(self) -> None:
        for name in ("a", "b", "c", "w", "R", "H2max", "H3max", "C1", "C2", "C3", "Q0"):
            if getattr(self, name) <= 0:
                raise ModelError(f"three_tank.{name} must be positive, got {getattr(self, name)}")
        for name in ("alpha1", "alpha2", "alpha3"):
            if not 0 < getattr(self, name) <= 1:
                raise ModelError(f"three_tank.{name} must lie in (0, 1], got {getattr(self, name)}")
        for name, top in (("H10", None), ("H20", self.H2max), ("H30", self.H3max)):
            v = getattr(self, name)
            if v <= 0 or (top is not None and v > top):
                raise ModelError(f"three_tank.{name} = {v} m is outside the tank (0, {top or 'inf'}] m")
        if self.H3max > self.R:
            raise ModelError(f"three_tank.R = {self.R} m must be at least H3max = {self.H3max} m")

    @property
    def H0(self) -> np.ndarray:
        return np.array([self.H10, self.H20, self.H30])

    def cross_sections(self, H: np.ndarray) -> np.ndarray:
        """``[beta_1, beta_2(H2), beta_3(H3)]`` in m^2."""
        H = np.asarray(H, dtype=float)
        b2 = self.w * (self.c + self.b * H[1] / self.H2max)
        b3 = self.w * np.sqrt(np.maximum(self.R**2 - (self.H3max - H[2]) ** 2, 0.0))
        return np.array([self.a * self.w, b2, b3])

    def outflows(self, H: np.ndarray) -> np.ndarray:
        """``[q1, q2, q3]`` in m^3/s; an empty tank has no outflow."""
        H = np.maximum(np.asarray(H, dtype=float), 0.0)
        return np.array([self.C1, self.C2, self.C3]) * H ** np.array([self.alpha1, self.alpha2, self.alpha3])


def nonlinear_rhs(p: TankParameters, H: np.ndarray, Q: float) -> np.ndarray:
    """``dH/dt`` of the nonlinear tank model for pump inflow ``Q`` (m^3/s)."""
    q = p.outflows(H)
    beta = p.cross_sections(H)
    return np.array([Q - q[0], q[0] - q[1], q[1] - q[2]]) / beta


def numerical_jacobian(
    p: TankParameters, H: np.ndarray, Q: float, rel_step: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference ``(df/dH, df/dQ)``: the independent check of :func:`linearise`."""
    H = np.asarray(H, dtype=float)
    J = np.zeros((3, 3))
    for j in range(3):
        h = rel_step * max(abs(H[j]), 1e-3)
        e = np.zeros(3)
        e[j] = h
        J[:, j] = (nonlinear_rhs(p, H + e, Q) - nonlinear_rhs(p, H - e, Q)) / (2 * h)
    hq = rel_step * max(abs(Q), 1e-9)
    Bq = (nonlinear_rhs(p, H, Q + hq) - nonlinear_rhs(p, H, Q - hq)) / (2 * hq)
    return J, Bq.reshape(3, 1)


def linearise(p: TankParameters) -> tuple[np.ndarray, np.ndarray, float]:
    """Analytic tangent model at ``(H0, Q0)``.

    Returns
    -------
    A : (3, 3) ndarray
        Exact Jacobian ``df/dH`` at ``(H0, Q0)``, including the ``d beta / dH`` terms, which
        vanish only where inflow equals outflow (the paper's formula drops them; with Table 2's
        rounded values they change ``A`` by about 1e-4 relative).
    B : (3, 1) ndarray
        ``df/dQ = [1/beta_1, 0, 0]^T``.
    u0 : float
        The constant input of the absolute-level model ``Hdot = A H + B u`` that carries the
        first row of the tangent model's affine term at the paper's inflow ``Q0`` (for exact
        balance ``u0 = Q0 - alpha_1 q1(H1_0)``). Rows 2 and 3 of that term are what Table 2's
        rounding leaves unbalanced (about 3e-7 m/s); dropping them moves the model's equilibrium
        by 0.03 % from ``H0``, which ``tests/test_three_tank.py`` checks.
    """
    H0 = p.H0
    q = p.outflows(H0)
    alphas = np.array([p.alpha1, p.alpha2, p.alpha3])
    dq = alphas * q / H0  # dq_i/dH_i
    beta = p.cross_sections(H0)
    dbeta = np.array(
        [
            0.0,
            p.w * p.b / p.H2max,
            p.w * (p.H3max - H0[2]) / np.sqrt(p.R**2 - (p.H3max - H0[2]) ** 2),
        ]
    )
    net = np.array([p.Q0 - q[0], q[0] - q[1], q[1] - q[2]])
    A = np.zeros((3, 3))
    for i in range(3):
        A[i, i] = -dq[i] / beta[i] - net[i] * dbeta[i] / beta[i] ** 2
        if i > 0:
            A[i, i - 1] = dq[i - 1] / beta[i]
    B = np.array([[1.0 / beta[0]], [0.0], [0.0]])
    # Tangent model: Hdot = f0 + A (H - H0) + B (Q - Q0). Its first row's affine part is carried by u.
    f0 = nonlinear_rhs(p, H0, p.Q0)
    affine = f0 - A @ H0 - B[:, 0] * p.Q0
    u0 = float(p.Q0 + affine[0] / B[0, 0])
    return A, B, u0


def sector_bounds(
    p: TankParameters, H_lo: np.ndarray, H_hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Metzler bounds of the nonlinear tanks on a level box: ``A_lo H + B Q <= f(H, Q) <= A_hi H + B Q``.

    Each outflow is written ``q_i = s_i(H_i) H_i`` with ``s_i = C_i H_i^(alpha_i - 1)``, so
    ``f(H, Q) = A(H) H + B Q`` with ``A(H)_ii = -s_i / beta_i(H_i)``,
    ``A(H)_(i,i-1) = s_(i-1) / beta_i(H_i)`` and ``B = [1/beta_1, 0, 0]^T`` (the pump flow ``Q``
    itself, not a shifted input). On ``H_lo <= H <= H_hi`` every ``s_i`` is non-increasing and
    every cross-section non-decreasing in its level, so each entry of ``A(H)`` is monotone in
    the levels it depends on and its extremes sit at the box's corners. Because ``H >= 0``,
    ``A_lo <= A(H) <= A_hi`` gives ``A_lo H <= A(H) H <= A_hi H`` entry by entry: the comparison
    systems an interval observer runs (``docs/design.md``).

    Raises
    ------
    ModelError
        If the box is empty, starts at a level <= 0 (the sector is unbounded there when
        ``alpha < 1``), or leaves a tank.
    """
    lo = np.asarray(H_lo, dtype=float)
    hi = np.asarray(H_hi, dtype=float)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(lo <= 0) or np.any(lo >= hi):
        raise ModelError(f"the level box needs 0 < H_lo < H_hi for each tank, got {lo.tolist()} and {hi.tolist()}")
    for i, top in ((1, p.H2max), (2, p.H3max)):
        if hi[i] > top:
            raise ModelError(f"the level box's H{i + 1} = {hi[i]:g} m is above the tank's height {top:g} m")
    coeff = np.array([p.C1, p.C2, p.C3])
    alphas = np.array([p.alpha1, p.alpha2, p.alpha3])
    s_at_lo, s_at_hi = coeff * lo ** (alphas - 1), coeff * hi ** (alphas - 1)  # s_i is largest at lo
    beta_lo, beta_hi = p.cross_sections(lo), p.cross_sections(hi)  # beta_i is smallest at lo
    A_lo, A_hi = np.zeros((3, 3)), np.zeros((3, 3))
    for i in range(3):
        A_lo[i, i] = -s_at_lo[i] / beta_lo[i]
        A_hi[i, i] = -s_at_hi[i] / beta_hi[i]
        if i > 0:
            A_lo[i, i - 1] = s_at_hi[i - 1] / beta_hi[i]
            A_hi[i, i - 1] = s_at_lo[i - 1] / beta_lo[i]
    B = np.array([[1.0 / beta_lo[0]], [0.0], [0.0]])
    return A_lo, A_hi, B


def closed_loop_matrix(p: TankParameters) -> np.ndarray:
    """``A - B K`` for the paper's state feedback ``u = -K h`` (not Metzler for Table 2's K)."""
    A, B, _ = linearise(p)
    return A - B @ np.asarray(p.K, dtype=float).reshape(1, 3)

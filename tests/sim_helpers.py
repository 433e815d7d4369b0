"""Plants, gains and designs shared by the event-law, observer and simulation tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from etpo.resources import example_plant
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.model import PositiveSystem, metzler_violations, spectral_abscissa
from etpo.shared.plant_file import InputSchedule, Scenario, load_plant_file

__all__ = [
    "EXAMPLES",
    "PAPER_L1",
    "PAPER_L2",
    "design_of",
    "example1",
    "positive_designs",
    "random_metzler_hurwitz",
    "simple_certified_gain",
    "three_tank",
]

EXAMPLES = example_plant("academic.toml").parent
#: The paper's gains: Example 1 (alpha = 0.3, beta = 1.5) and Example 2 (alpha = 0.5, beta = 1.5).
PAPER_L1 = [[0.9037], [0.0]]
PAPER_L2 = [[0.0176], [0.0104], [0.0]]


def example1(alpha: float = 0.3, *, rule: str = "positive", L=PAPER_L1, **law) -> Design:
    """The paper's Example 1 with its gain and ``beta = 1.5``."""
    pf = load_plant_file(EXAMPLES / "academic.toml")
    return Design(pf.system, pf.scenario, EventLawConfig(alpha, 1.5, rule=rule, **law), L=L)


def three_tank(L=PAPER_L2, alpha: float = 0.5, **law) -> Design:
    """The paper's Example 2 (absolute levels, constant inflow), with the physical table for the nonlinear plant."""
    pf = load_plant_file(EXAMPLES / "three_tank.toml", warn=False)
    return Design(
        pf.system, pf.scenario, EventLawConfig(alpha, 1.5, **law), L=L, physical={"three_tank": pf.raw["three_tank"]}
    )


def random_metzler_hurwitz(rng: np.random.Generator, n: int) -> np.ndarray:
    """A Metzler matrix with sparse non-negative off-diagonals and a diagonally dominant negative diagonal."""
    A = rng.uniform(0.0, 2.0, (n, n)) * (rng.uniform(size=(n, n)) < 0.6)
    np.fill_diagonal(A, 0.0)
    np.fill_diagonal(A, -(A.sum(axis=1) + rng.uniform(0.2, 1.5, n)))
    return A


def simple_certified_gain(A: np.ndarray, C: np.ndarray, frac: float) -> np.ndarray:
    """A gain ``L >= 0`` that keeps ``A - L C`` Metzler (hence Hurwitz, as ``A - L C <= A``).

    Each output ``k`` takes at most a ``1/r`` share of every off-diagonal ``A[i, j]`` it would
    lower; ``frac`` in ``[0, 1]`` scales the largest such gain. Rows with no constraint get ``frac``.
    """
    n, r = A.shape[0], C.shape[0]
    L = np.zeros((n, r))
    for i in range(n):
        for k in range(r):
            caps = [A[i, j] / (r * C[k, j]) for j in range(n) if j != i and C[k, j] > 0]
            L[i, k] = frac * (min(caps) if caps else 1.0)
    M = A - L @ C
    assert not metzler_violations(M, tol=1e-12), "gain construction broke Metzler"
    assert spectral_abscissa(M) < 0
    return L


def design_of(
    A: np.ndarray,
    C: np.ndarray,
    L: np.ndarray,
    x0: np.ndarray,
    *,
    B: np.ndarray | None = None,
    inputs: InputSchedule | None = None,
    alpha: float = 0.5,
    beta: float = 1.5,
    rule: str = "positive",
    horizon: float = 5.0,
    xhat0: np.ndarray | None = None,
) -> Design:
    n = A.shape[0]
    sysm = PositiveSystem(A, C, B, warn=False)
    sched = inputs if inputs is not None else InputSchedule.constant(np.zeros(sysm.m), sysm.m)
    xh = 1.5 * x0 + 0.2 if xhat0 is None else xhat0
    scen = Scenario(np.asarray(x0, float), np.asarray(xh, float), np.zeros(n), float(horizon), sched)
    return Design(sysm, scen, EventLawConfig(alpha, beta, rule=rule), L=L)


@st.composite
def positive_designs(
    draw,
    *,
    rule: str = "positive",
    with_input: bool = False,
    gains: tuple[float, ...] = (0.0, 0.3, 0.9),
    betas: tuple[float, ...] = (1.1, 1.5, 3.0),
):
    """Random Metzler Hurwitz plant, ``C >= 0``, ``x0 >= 0``, certified gain, law parameters.

    ``gains`` are the fractions of the largest Metzler-preserving gain to draw from (0 is ``L = 0``).
    """
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    n = draw(st.integers(1, 4))
    r = draw(st.integers(1, min(n, 2)))
    A = random_metzler_hurwitz(rng, n)
    C = rng.uniform(0.0, 1.0, (r, n)) * (rng.uniform(size=(r, n)) < 0.7)
    for k in range(r):
        if not C[k].any():
            C[k, rng.integers(n)] = 1.0
    x0 = rng.uniform(0.0, 2.0, n) * (rng.uniform(size=n) < 0.85)
    if not (C @ x0).all():
        x0 = x0 + 0.1  # keep every output positive at t0 (an output at 0 is the Zeno case, tested apart)
    frac = draw(st.sampled_from(gains))
    L = simple_certified_gain(A, C, frac)
    alpha = draw(st.sampled_from([0.1, 0.3, 0.5, 1.0, 2.0]))
    beta = draw(st.sampled_from(betas))
    B, inputs = None, None
    if with_input:
        B = rng.uniform(0.0, 1.0, (n, 1))
        inputs = InputSchedule(np.array([0.0, 1.3, 2.9]), rng.uniform(0.0, 1.0, (3, 1)))
    # Long enough for both the observer error (A - L C) and the output (A, which sets the drive
    # error eps) to decay by e^-12; the diagonal margins keep both rates above 0.2.
    slowest = min(-spectral_abscissa(A - L @ C), -spectral_abscissa(A))
    horizon = float(min(12.0 / slowest, 60.0))
    return design_of(
        A, C, L, x0, B=B, inputs=inputs, alpha=alpha, beta=beta, rule=rule, horizon=horizon, xhat0=1.3 * x0 + 0.5
    )

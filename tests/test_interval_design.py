"""Gains for interval models (design_tool/interval_design.py, interval_certificate.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etpo.design_tool.interval_certificate import certify_interval
from etpo.design_tool.interval_design import design_interval_gain
from etpo.shared.errors import DesignError
from etpo.shared.model import spectral_abscissa

A = np.array([[-1.0, 3.0], [0.0, -1.0]])
C = np.array([[1.0, 0.0]])


def test_the_paper_plant_with_a_5_percent_interval_gets_a_certified_gain() -> None:
    A_lo, A_hi = A - 0.05 * np.abs(A), A + 0.05 * np.abs(A)
    d = design_interval_gain(A_lo, A_hi, C, objective="decay")
    assert d.certificate.ok and d.sigma > 0 and np.all(d.L >= 0)
    # Every matrix in the interval (corners and random points) then has a Metzler, Hurwitz error matrix.
    rng = np.random.default_rng(3)
    for _ in range(200):
        M = rng.uniform(A_lo, A_hi) - d.L @ C
        off = M - np.diag(np.diag(M))
        assert np.all(off >= -1e-12) and spectral_abscissa(M) < -d.sigma + 1e-9


def test_the_certificate_names_the_matrix_and_the_entry_that_fails() -> None:
    A_lo, A_hi = A - 0.05 * np.abs(A), A + 0.05 * np.abs(A)
    # A gain that is fine for A_hi's Metzler part but not A_lo's: (A_lo - L C)[1,0] = -L[1] < 0.
    cert = certify_interval(A_lo, A_hi, C, np.array([[0.5], [0.2]]))
    assert not cert.ok and any(f.startswith("A_lo - L C is not Metzler: entry [1,0]") for f in cert.failures)
    unstable_hi = A_hi + np.diag([0.0, 1.5])  # x2 unobserved through C and unstable at the upper bound
    cert = certify_interval(A_lo, unstable_hi, C, np.array([[0.5], [0.0]]))
    assert not cert.ok and any(f.startswith("A_hi - L C is not Hurwitz") for f in cert.failures)
    with pytest.raises(DesignError, match=r"A_hi - L C is not Hurwitz|LP status"):
        design_interval_gain(A_lo, unstable_hi, C)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_random_interval_plants_either_get_a_certified_gain_or_a_named_refusal(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 5))
    A0 = rng.uniform(0, 1, (n, n)) * (rng.uniform(0, 1, (n, n)) < 0.5)
    np.fill_diagonal(A0, -rng.uniform(0.5, 3, n))
    Cm = (rng.uniform(0, 1, (1, n)) < 0.5).astype(float)
    Cm[0, 0] = 1.0
    rel = rng.uniform(0, 0.2)
    A_lo, A_hi = A0 - rel * np.abs(A0), A0 + rel * np.abs(A0)
    off = ~np.eye(n, dtype=bool)
    A_lo[off] = np.maximum(A_lo[off], 0.0)
    try:
        d = design_interval_gain(A_lo, A_hi, Cm)
    except DesignError as exc:
        assert "not Hurwitz" in str(exc) or "LP status" in str(exc)
        assert spectral_abscissa(A_hi) >= -1e-6 or "LP status" in str(exc)
        return
    corner = rng.uniform(A_lo, A_hi) - d.L @ Cm
    assert np.all(corner[off] >= -1e-9) and spectral_abscissa(corner) < 0

"""What the event law's band proves about the true output between two events, under declared bounds.

The sensor keeps its *measured* reading inside the band of the last transmitted reading ``y_k``,
``y_k / (1 + alpha) - delta <= y_meas <= beta y_k + delta`` (:mod:`etpo.shared.event_law`), at
every instant (exact monitor) or at every check ``t_j = j h`` (sampled monitor). With the noise
bound ``|y_meas - y| <= v_abs + v_rel y`` each edge is turned into a bound on the true output
``y = C x`` by :func:`~etpo.shared.measurement.reading_interval`, and the sampled monitor's proven
excursion between two checks (:func:`~etpo.shared.sampling_margin.sampled_margin`) widens it:

.. math::

    \\underline y_b = \\max\\Big(0, \\frac{y_k / (1 + \\alpha) - \\delta - v_{abs}}{1 + v_{rel}} - m\\Big)
    \\le y(t) \\le
    \\frac{\\beta y_k + \\delta + v_{abs}}{1 - v_{rel}} + m = \\overline y_b,
    \\qquad t \\in [t_k, t_{k+1}).

These are the held outputs that drive the robust bracket's upper and lower halves. With no noise
and the exact monitor they are the band's own edges (rounded outward by a few ulps).

Every law's band is declared in :mod:`etpo.shared.laws`. A ``predictive`` band is affine in the
prediction, ``hi = a_hi yhat + b_hi``, ``lo = a_lo yhat + b_lo``, and so is the bound it proves:
:meth:`ProvenBand.affine` gives its slopes and offsets on the true output (the observer puts the
slopes in its coupling matrix and holds the offsets as its drive). ``periodic`` keeps no band: its
drive is zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from etpo.shared import laws
from etpo.shared.event_law import BandLaw, drive_values
from etpo.shared.measurement import reading_interval
from etpo.shared.sampling_margin import sampled_margin
from etpo.shared.uncertainty import Uncertainty

__all__ = ["ProvenAffine", "ProvenBand"]


class ProvenAffine(NamedTuple):
    """What a predictive band proves, per output: ``a_lo yhat + b_lo <= y <= a_hi yhat + b_hi``."""

    a_hi: np.ndarray
    b_hi: np.ndarray
    a_lo: np.ndarray
    b_lo: np.ndarray


class ProvenBand:
    """The drive edges ``[y_b_hi..., y_b_lo...]`` of the robust bracket for one design.

    Parameters
    ----------
    law : BandLaw
    bounds : Uncertainty
        Noise bound, sample period and (for the margin) the model bounds and the state range.
    C : (r, n) ndarray
    u_max : (m,) ndarray
        The largest input the plant receives (the margin's input term).
    """

    def __init__(self, law: BandLaw, bounds: Uncertainty, C: np.ndarray, u_max: np.ndarray) -> None:
        self.law = law
        self.bounds = bounds
        period = bounds.sample_period
        x_max = bounds.state_max if period > 0 else np.zeros(bounds.A_lo.shape[0])
        #: The largest input the margin covers.
        self.u_max = np.asarray(u_max, dtype=float)
        #: The sampled monitor's proven excursion per output (zeros for the exact monitor).
        self.margin = sampled_margin(C, bounds, x_max, self.u_max, period)
        r = np.asarray(C).shape[0]
        self._open = np.full(r, -np.inf), np.full(r, np.inf)

    def band_edges(self, y_k: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """The band's edges on the *measured* reading, ``(beta y_k + delta, max(y_k / (1 + alpha) - delta, 0))``:
        the exact observer's drive (:func:`~etpo.shared.event_law.drive_values`)."""
        return drive_values(self.law, np.asarray(y_k, dtype=float))

    def edges(self, y_k: Sequence[float]) -> list[float]:
        """``[y_b_hi..., y_b_lo...]`` for the transmitted reading ``y_k`` (plain floats).

        The sensor's range is not applied here: a band that reaches it is reported by
        :class:`~etpo.shared.assumptions.AssumptionMonitor`, not silently turned into an infinite drive.
        """
        if laws.predictive(self.law):
            raise ValueError("a predictive band's drive depends on the prediction offset: use affine_edges")
        if not laws.has_band(self.law):
            return [0.0] * (2 * len(self.margin))
        b = self.bounds
        hi_band, lo_band = self.band_edges(y_k)
        lo, _ = reading_interval(lo_band, b.v_abs, b.v_rel, *self._open)  # clipped at 0: y >= 0 anyway
        _, hi = reading_interval(hi_band, b.v_abs, b.v_rel, *self._open)
        return [*(hi + self.margin).tolist(), *np.maximum(lo - self.margin, 0.0).tolist()]

    def affine_edges(self, v: np.ndarray) -> list[float]:
        """``[a_hi v + b_hi..., a_lo v + b_lo...]``: the proven predictive band at ``v``. With ``v`` the
        prediction ``yhat`` it is the drive of a band held from check to check; with ``v`` the offset
        ``e_k`` it is the held part of the continuous drive (the slopes on ``C m`` then act through the
        observer's coupling)."""
        p = self.affine()
        v = np.asarray(v, dtype=float)
        return [*(p.a_hi * v + p.b_hi).tolist(), *(p.a_lo * v + p.b_lo).tolist()]

    def affine(self) -> ProvenAffine:
        """The predictive band's proven bound on the true output (slopes and offsets, ``(r,)`` each).

        From ``|y_meas - y| <= v_abs + v_rel y`` and the band on ``y_meas``:
        ``y <= (a_hi yhat + b_hi + v_abs) / (1 - v_rel) + m`` and
        ``y >= (a_lo yhat + b_lo - v_abs) / (1 + v_rel) - m`` (the offsets rounded outward; no clip
        at 0, which would make the drive nonlinear in ``yhat``).
        """
        f = laws.affine(self.law)
        b, m = self.bounds, self.margin
        up, down = 1.0 / (1.0 - b.v_rel), 1.0 / (1.0 + b.v_rel)
        b_hi = (f.b_hi + b.v_abs) * up + m
        b_lo = (f.b_lo - b.v_abs) * down - m
        eps = 8 * np.finfo(float).eps
        return ProvenAffine(
            f.a_hi * up, b_hi + eps * np.abs(b_hi) + eps, f.a_lo * down, b_lo - eps * np.abs(b_lo) - eps
        )

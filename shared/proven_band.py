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

A band edge at or beyond the sensor's range proves nothing on that side (a saturated sensor cannot
see the output leave the band). There the drive falls back to what the declared state range
proves, ``y = C x <= C x_max`` (``C >= 0``), and ``y >= 0`` below; only where no finite range is
declared is the side left unproven (:meth:`ProvenBand.unproven_edges`, reported by the monitor).

Every law's band is declared in :mod:`etpo.shared.laws`. A ``predictive`` band is affine in the
prediction, ``hi = a_hi yhat + b_hi``, ``lo = a_lo yhat + b_lo``, and so is the bound it proves:
:meth:`ProvenBand.affine` gives its slopes and offsets on the true output (the observer puts the
slopes in its coupling matrix and holds the offsets as its drive); a predictive band checked every
``sample_period`` is the band at the prediction ``yhat(t_j)``, held to the next check, and goes
through the same :meth:`ProvenBand.edges` and :meth:`ProvenBand.checked` as a static law's with
``yhat`` for ``y_k``. ``periodic`` keeps no band: its drive is zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from etpo.shared import laws
from etpo.shared.event_law import BandLaw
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
        C = np.asarray(C, dtype=float)
        r = C.shape[0]
        self._open = np.full(r, -np.inf), np.full(r, np.inf)
        #: ``C x_max`` per output: the drive above a band that reaches ``y_max`` (``inf``: no range declared).
        with np.errstate(invalid="ignore"):  # 0 * inf where a state does not enter an output
            self.range_top = np.where(C > 0, C * bounds.state_max, 0.0).sum(axis=1)
        self._top_covered = np.isfinite(self.range_top)

    def band_edges(self, y_k: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """The band's edges on the *measured* reading, ``(hi, max(lo, 0))`` of the band the sensor's
        trigger checks (:func:`~etpo.shared.laws.edges`, the one law on both sides; ``hi`` is
        ``inf`` under the paper's rule, which keeps no upper edge). ``y_k`` is the band's reference:
        the last transmitted reading, or the prediction ``yhat`` of a ``predictive`` law."""
        lo, hi = laws.edges(self.law, np.asarray(y_k, dtype=float))
        return hi, np.maximum(lo, 0.0)

    def checked(self, y_k: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``: what a check that sent nothing proves about the true output at that instant.

        The reading lay in the band, so the true output lies in the band widened by the noise bound
        (no sampled margin: this is *at* the check). Beyond the sensor's range a side proves nothing
        (``0`` below, ``inf`` above)."""
        b = self.bounds
        hi_band, lo_band = self.band_edges(y_k)
        lo, _ = reading_interval(lo_band, b.v_abs, b.v_rel, *self._open)
        _, hi = reading_interval(hi_band, b.v_abs, b.v_rel, *self._open)
        return np.where(lo_band <= b.y_min, 0.0, lo), np.where(hi_band >= b.y_max, np.inf, hi)

    def edges(self, y_k: Sequence[float]) -> list[float]:
        """``[y_b_hi..., y_b_lo...]`` for the transmitted reading ``y_k`` (plain floats), or for the
        prediction ``yhat`` a predictive law holds from check to check.

        The sensor's range is not applied here: a band that reaches it is reported by
        :class:`~etpo.shared.assumptions.AssumptionMonitor`, not silently turned into an infinite drive.
        """
        if not laws.has_band(self.law):
            return [0.0] * (2 * len(self.margin))
        b = self.bounds
        hi_band, lo_band = self.band_edges(y_k)
        lo, _ = reading_interval(lo_band, b.v_abs, b.v_rel, *self._open)  # clipped at 0: y >= 0 anyway
        _, hi = reading_interval(hi_band, b.v_abs, b.v_rel, *self._open)
        hi = np.where((hi_band >= b.y_max) & self._top_covered, self.range_top, hi + self.margin)
        lo = np.where(lo_band <= b.y_min, 0.0, np.maximum(lo - self.margin, 0.0))
        return [*hi.tolist(), *lo.tolist()]

    def unproven_edges(self, y_k: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """The band's edges (as :meth:`band_edges`) with the sides :meth:`edges` does prove masked
        out (``-inf`` above, ``inf`` below): what is left beyond the sensor's range proves nothing,
        for :meth:`AssumptionMonitor.check_band <etpo.shared.assumptions.AssumptionMonitor.check_band>`."""
        hi_band, lo_band = self.band_edges(y_k)
        return np.where(self._top_covered, -np.inf, hi_band), np.full_like(lo_band, np.inf)

    def affine_edges(self, v: np.ndarray) -> list[float]:
        """``[a_hi v + b_hi..., a_lo v + b_lo...]``: the proven predictive band at ``v``, linear in it. With
        ``v`` the offset ``e_k`` it is the held part of the continuous drive (the slopes on ``C m`` act
        through the observer's coupling). A band held from check to check needs no linearity: it is
        :meth:`edges` at ``yhat`` (clipped at 0, and ``C x_max`` at the sensor's range)."""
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

"""The event laws as data: the band each law keeps between events, declared once.

Every law keeps the *measured* output inside a band ``[lo, hi]`` around a reference value ``ref``
until it transmits; the sensor's trigger fires when a reading leaves that band, and the observer
drives its bracket with exactly the same edges (turned into bounds on the true output by
:class:`~etpo.shared.proven_band.ProvenBand`). The one declaration per law is :func:`edges`:

``relative`` (default; the paper's band, rule ``positive``)
    ``ref = y_k``: ``[y_k / (1 + alpha) - delta, beta y_k + delta]`` (rule ``paper``: no upper edge).
``absolute`` (send-on-delta)
    ``ref = y_k``: ``[y_k - delta, y_k + delta]``.
``mixed``
    ``ref = y_k``: ``[y_k - w, y_k + w]`` with ``w = max(delta, rel |y_k|)``.
``predictive``
    ``ref = yhat(t)``, a prediction the sensor computes with a replica observer fed what it sent:
    ``predictor = "nominal"`` (default) ``yhat = C zeta(t) + e_k``, a point state running the nominal
    model, corrected at each sample by the innovation (its unmeasured directions too) and moved onto ``y_k``
    (``predictor = "model"``: the same with the disturbance bounds' midpoint as a forcing; ``"declared"``:
    the same under the design's declared ``[predictor]`` model ``J, B, c``);
    ``predictor = "midpoint"``, ``yhat = C (upper(t) + lower(t)) / 2 + e_k``. The width is
    ``absolute`` (``yhat -/+ delta``) or ``relative`` (``[yhat / (1 + alpha) - delta, beta yhat + delta]``).
    Both are affine in ``yhat`` (:func:`affine`), which keeps the observer linear: the prediction
    enters its dynamics as a coupling matrix (docs/design.md, "Laws").
``periodic``
    No band (every ``period`` seconds): the observer runs the open-loop interval model between
    samples and intersects at samples.

Every law but ``relative`` (opt-in there, ``open_loop = true``) also carries the open-loop interval
bracket alongside its driven one and meets the two at every sample and check (:func:`encloses`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = [
    "KINDS",
    "POINT_PREDICTORS",
    "PREDICTORS",
    "STATIC_KINDS",
    "WIDTHS",
    "Affine",
    "LawParams",
    "affine",
    "edges",
    "encloses",
    "has_band",
    "point_predictor",
    "predictive",
]

#: Every law kind; ``relative`` is the default (today's law, its design ids unchanged).
KINDS = ("relative", "absolute", "mixed", "predictive", "periodic")
#: Laws whose band is fixed by the last transmitted reading.
STATIC_KINDS = ("relative", "absolute", "mixed")
#: Widths of the predictive band (both affine in the prediction).
WIDTHS = ("absolute", "relative")
#: The predictive law's predictors: ``nominal``, a point state running the nominal model, corrected at each
#: sample (default); ``model``, the same point state under the nominal model and the midpoint of declared
#: disturbance bounds (a bias where the bounds are wide on one side only, such as a fitted record's
#: overflow); ``declared``, the same point state under the design's declared ``[predictor]`` model
#: ``J, B, c`` (a tangent linearisation from ``etpo fit``); ``midpoint``, the bracket's own midpoint.
PREDICTORS = ("nominal", "model", "declared", "midpoint")
#: The predictors with a point state of their own.
POINT_PREDICTORS = ("nominal", "model", "declared")


class LawParams(Protocol):
    """What a law's band needs (``etpo.shared.design_file.EventLawConfig`` is one)."""

    kind: str
    alpha: float
    beta: float
    abs_threshold: float
    rel: float
    width: str
    rule: str
    predictor: str
    open_loop: bool | None


@dataclass(frozen=True)
class Affine:
    """Band edges affine in the reference: ``hi = a_hi ref + b_hi``, ``lo = a_lo ref + b_lo`` (scalars)."""

    a_hi: float
    b_hi: float
    a_lo: float
    b_lo: float


def has_band(law: LawParams) -> bool:
    """Whether the law keeps a band between transmissions (every law but ``periodic``)."""
    return _kind(law) != "periodic"


def predictive(law: LawParams) -> bool:
    """Whether the band follows the observer's prediction instead of the last sample."""
    return _kind(law) == "predictive"


def point_predictor(law: LawParams) -> bool:
    """Whether a predictive band is centred on a point state of its own (``nominal``, ``model``, ``declared``)."""
    return predictive(law) and getattr(law, "predictor", "nominal") in POINT_PREDICTORS


def encloses(law: LawParams) -> bool:
    """Whether the observer carries the open-loop interval bracket alongside the driven one and meets the
    two at every sample and check (``open_loop``; default on for every law but ``relative``, whose
    observer stays the paper's, and meaningless for ``periodic``, whose driven bracket is the open-loop one)."""
    kind = _kind(law)
    if kind == "periodic":
        return False
    flag = getattr(law, "open_loop", None)
    return kind != "relative" if flag is None else bool(flag)


def _kind(law: LawParams) -> str:
    return getattr(law, "kind", "relative")


def affine(law: LawParams) -> Affine:
    """The edges of an affine band (``relative``, ``absolute``, and ``predictive`` with either width).

    Raises
    ------
    ValueError
        For ``mixed`` (the maximum of two widths is not affine) and ``periodic`` (no band).
    """
    kind = _kind(law)
    shape = getattr(law, "width", "absolute") if kind == "predictive" else kind
    d = float(law.abs_threshold)
    if shape == "relative":
        return Affine(float(law.beta), d, 1.0 / (1.0 + float(law.alpha)), -d)
    if shape == "absolute":
        return Affine(1.0, d, 1.0, -d)
    raise ValueError(f"the {kind} law's band is not affine in its reference")


def edges(law: LawParams, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``: the band on the measured reading around ``ref`` (``y_k``, or ``yhat`` for ``predictive``).

    Not clipped at 0 (the sensor's trigger compares readings with it; the observer clips the lower
    drive of a static law, since ``y >= 0`` is known anyway). ``periodic`` has no band:
    ``(-inf, inf)``; the ``paper`` rule of ``relative`` has no upper edge.
    """
    ref = np.asarray(ref, dtype=float)
    kind = _kind(law)
    if kind == "periodic":
        return np.full_like(ref, -np.inf), np.full_like(ref, np.inf)
    if kind == "mixed":
        w = np.maximum(float(law.abs_threshold), float(law.rel) * np.abs(ref))
        return ref - w, ref + w
    if kind == "relative":  # today's operations, in today's order (bit for bit)
        lo = ref / (1.0 + law.alpha) - law.abs_threshold
        hi = law.beta * ref + law.abs_threshold if law.rule == "positive" else np.full_like(ref, np.inf)
        return lo, hi
    f = affine(law)
    return f.a_lo * ref + f.b_lo, f.a_hi * ref + f.b_hi

"""What dynamics a design's observer runs: the bracket's propagator, its law's coupling or point state, the
open-loop bracket carried alongside, and the grid of its cuts (docs/design.md, "Laws").

Pure functions of a :class:`~etpo.shared.design_file.Design`, shared by every observer of the same design
(:class:`~etpo.shared.observer.BracketObserver`, the observer service's batch engine) and by the checks
that certify them (``design_tool/coupled_certificate.py``); the propagators are cached by design id.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import TYPE_CHECKING

import numpy as np

from etpo.shared import laws
from etpo.shared.errors import DesignError
from etpo.shared.propagation import BracketDynamics, PointModel
from etpo.shared.proven_band import ProvenBand
from etpo.shared.uncertainty import Uncertainty

if TYPE_CHECKING:
    from etpo.shared.design_file import Design

__all__ = [
    "bounds_of",
    "check_period",
    "cut_period",
    "dynamics_for",
    "intersects",
    "open_loop_dynamics",
    "point_model",
    "prediction_coupling",
    "proven_band",
]


#: Dynamics by design id (a content hash of A, B, C, L and the law): building them validates the
#: modal form against ``expm`` (~0.5 ms), which a new session must not pay again.
_DYNAMICS: OrderedDict[str, BracketDynamics] = OrderedDict()
_DYNAMICS_MAX = 32


def intersects(design: Design) -> bool:
    """Whether ``design`` needs the robust observer: it declares bounds (interval model, disturbance,
    noise, sensor range or a sampled monitor), or its law is ``predictive`` or ``periodic``, whose
    bracket is corrected by intersecting with every sample (docs/design.md, "Laws"). It then cannot
    be applied in bulk (the observer service's batch engine asks this)."""
    if not laws.has_band(design.law) or laws.predictive(design.law) or laws.encloses(design.law):
        return True
    return design.uncertainty is not None and design.uncertainty.needs_robust_observer


def check_period(design: Design) -> float:
    """The declared check period of a law with a band under a sampled monitor (0: exact monitor,
    an exact plant, or ``periodic``, which keeps no band). A check that sent nothing proves the
    output in the band then; a ``predictive`` law's prediction is held from check to check, not
    coupled continuously."""
    b = design.uncertainty
    if b is None or not laws.has_band(design.law) or not intersects(design):
        return 0.0
    return float(b.sample_period)


#: The exact monitor's cut grid, in units of the fastest time constant of the plant's interval model and
#: of the bracket (:func:`cut_period`).
_CUT_FRACTION = 0.1


def cut_period(design: Design) -> float:
    """The period of the observer's cuts at silent checks: the sensor's declared check period
    (:func:`check_period`), or under the exact monitor (the sensor watches every instant, so every instant
    is a silent check) a grid of the design's own, ``_CUT_FRACTION`` of the fastest time constant of
    ``A_hi``, ``A_lo`` and ``A_hi - L C`` -- a function of the design, so a predictive sensor's replica cuts
    on the same grid. 0 for a law without a band, ``min_inter_event > 0`` (the band is not kept in the
    dead time) and the paper's observer (:func:`intersects` false)."""
    sampled = check_period(design)
    if sampled > 0:
        return sampled
    if not laws.has_band(design.law) or design.law.min_inter_event > 0 or not intersects(design):
        return 0.0
    b = bounds_of(design)
    LC = design.L @ design.system.C
    rate = max(float(np.max(np.abs(np.linalg.eigvals(M)))) for M in (b.A_hi, b.A_lo, b.A_hi - LC))
    return _CUT_FRACTION / max(rate, 1e-9)


def bounds_of(design: Design) -> Uncertainty:
    """The bounds the robust path runs: the declared ones, or zero width for an exactly known plant."""
    return design.uncertainty if design.uncertainty is not None else Uncertainty.exact(design.system)


def proven_band(design: Design) -> ProvenBand:
    """The :class:`ProvenBand` of ``design``'s law under its bounds (the margin covers the scenario's largest input)."""
    inputs = design.scenario.input
    u_max = inputs.values.max(axis=0) if inputs.m else np.zeros(0)
    return ProvenBand(design.law, bounds_of(design), design.system.C, u_max)


def dynamics_for(design: Design) -> BracketDynamics:
    """The shared :class:`BracketDynamics` of ``design``'s observer pair.

    The upper half runs ``A_hi - L C`` with input gain ``B_hi`` and constant forcing ``w_hi``, the
    lower half ``A_lo - L C``, ``B_lo``, ``w_lo``; both have drive gain ``L``. An exactly known plant
    is the case ``A_lo = A_hi = A``, ``B_lo = B_hi = B``, ``w = 0``: the paper's observer, with the
    same matrices as before bounds existed.

    The law shapes the drive (docs/design.md, "Laws"): a ``predictive`` band ``a yhat + b`` with
    ``yhat = C (upper + lower) / 2`` adds the coupling ``(1/2) [[L a_hi C, L a_hi C], [L a_lo C, L a_lo C]]``
    (``a`` diagonal per output) and holds the offsets ``b`` as the drive; ``periodic`` has no band, so
    its halves run the open-loop interval model ``A_hi``, ``A_lo`` with zero drive gain.
    """
    key = design.design_id
    dyn = _DYNAMICS.get(key)
    if dyn is None:
        sysm = design.system
        b = design.uncertainty
        if b is not None and intersects(design):
            A_hi, A_lo, B_hi, B_lo = b.A_hi, b.A_lo, b.B_hi, b.B_lo
            w = np.concatenate([b.w_hi, b.w_lo])
        else:
            A_hi = A_lo = sysm.dense_A()
            B_hi = B_lo = sysm.B
            w = np.zeros(2 * sysm.n)
        LC = design.L @ sysm.C
        coupling, K, point = None, design.L, None
        if not laws.has_band(design.law):
            LC, K = np.zeros_like(LC), np.zeros_like(design.L)
        elif laws.point_predictor(design.law):
            point = point_model(design)
        elif laws.predictive(design.law) and not check_period(design):
            coupling = prediction_coupling(design)
        dyn = _DYNAMICS[key] = BracketDynamics(
            A_hi - LC, A_lo - LC, B_hi, B_lo, K, K, coupling=coupling, constant=w if np.any(w) else None, point=point
        )
        if len(_DYNAMICS) > _DYNAMICS_MAX:
            _DYNAMICS.popitem(last=False)
    else:
        _DYNAMICS.move_to_end(key)
    return dyn


def point_model(design: Design) -> PointModel:
    """The point predictor's state: the nominal model ``zeta' = A zeta + B u + w_mid`` (the design's ``A``, ``B``;
    ``w_mid = (w_lo + w_hi) / 2`` of declared disturbance bounds for ``predictor = "model"``, 0 for the default
    ``nominal``, whose one-sided bounds would make it a bias), or for ``predictor = "declared"`` the design's
    declared model ``zeta' = J zeta + B u + c`` (:class:`~etpo.shared.predictor_model.PredictorModel`), driving
    the halves with ``L A'_hi C zeta`` and ``L A'_lo C zeta`` (the proven band's slopes,
    :meth:`ProvenBand.affine`) under the exact monitor; checked every ``sample_period`` the band is held from
    check to check, so the point state runs alone (zero drive)."""
    sysm, b = design.system, design.uncertainty
    drive = np.zeros((2 * sysm.n, sysm.n))
    if not check_period(design):
        p = proven_band(design).affine()
        L, C = design.L, sysm.C
        drive = np.vstack([L @ (p.a_hi[:, None] * C), L @ (p.a_lo[:, None] * C)])
    if design.law.predictor == "declared":
        if design.predictor is None:  # Design refuses this; a hand-built law must not fall back silently
            raise DesignError('predictor = "declared" but the design declares no [predictor] model')
        pm = design.predictor
        return PointModel(pm.J, pm.B, pm.c, drive)
    w = np.zeros(sysm.n) if b is None or design.law.predictor == "nominal" else 0.5 * (b.w_lo + b.w_hi)
    return PointModel(sysm.dense_A(), np.asarray(sysm.B, dtype=float).reshape(sysm.n, -1), w, drive)


_OPEN: OrderedDict[str, BracketDynamics] = OrderedDict()


def open_loop_dynamics(design: Design) -> BracketDynamics:
    """The open-loop interval bracket carried alongside a driven one (:func:`~etpo.shared.laws.encloses`):
    ``xu' = A_hi xu + B_hi u + w_hi``, ``xl' = A_lo xl + B_lo u + w_lo`` (the ``periodic`` law's halves,
    no drive); an exactly known plant runs ``A``, ``B`` in both."""
    key = design.design_id
    dyn = _OPEN.get(key)
    if dyn is None:
        b = bounds_of(design)
        K = np.zeros_like(design.L)
        w = np.concatenate([b.w_hi, b.w_lo])
        dyn = _OPEN[key] = BracketDynamics(b.A_hi, b.A_lo, b.B_hi, b.B_lo, K, K, constant=w if np.any(w) else None)
        if len(_OPEN) > _DYNAMICS_MAX:
            _OPEN.popitem(last=False)
    else:
        _OPEN.move_to_end(key)
    return dyn


def prediction_coupling(design: Design) -> np.ndarray:
    """The ``2 n x 2 n`` coupling of a predictive law: the drive ``L (a yhat + b)`` with
    ``yhat = C (upper + lower) / 2``, less the offsets ``b`` (held as the drive)."""
    p = proven_band(design).affine()
    L, C = design.L, design.system.C
    up, lo = 0.5 * L @ (p.a_hi[:, None] * C), 0.5 * L @ (p.a_lo[:, None] * C)
    return np.block([[up, up], [lo, lo]])

"""The start check of a recorded source: its first reading must be possible under the declared bounds.

A record whose first reading lies outside the sensor's declared range, or proves an output no state
of the initial bracket (the prior box) can give, contradicts the bounds before anything runs: a bad
declaration, refused in one line. ``etpo simulate --replay`` and ``etpo sensor --source replay`` run
the same check, so the two refuse the same records (a live source is never refused: its readings are
judged one by one by the observer's :class:`~etpo.shared.assumptions.AssumptionMonitor`).
"""

from __future__ import annotations

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.law_dynamics import bounds_of
from etpo.shared.measurement import reading_interval
from etpo.shared.uncertainty import Uncertainty

__all__ = ["check_first_reading"]


def check_first_reading(design: Design, bounds: Uncertainty | None, t0: float, y0: np.ndarray) -> None:
    """Refuse a first reading ``y0`` at ``t0`` (negative outputs clipped to 0, as the trigger uses them)
    that contradicts ``bounds`` (default: the design's, else an exactly known plant) or the design's
    initial bracket.

    Raises
    ------
    InputError
        Naming the output, the reading and the declared range or bracket it contradicts (one line).
    """
    unc = bounds or bounds_of(design)
    y0 = np.maximum(np.asarray(y0, dtype=float).ravel(), 0.0)
    outside = np.flatnonzero((y0 > unc.y_max) | (y0 < unc.y_min))
    if outside.size:
        i = int(outside[0])
        raise InputError(
            f"the first reading (t = {t0:g} s) y[{i}] = {y0[i]:g} is outside the sensor's declared range "
            f"[{unc.y_min[i]:g}, {unc.y_max[i]:g}]: the sensor range contradicts the data"
        )
    lo, hi = reading_interval(y0, unc.v_abs, unc.v_rel, unc.y_min, unc.y_max)
    C, sc = design.system.C, design.scenario
    out_lo, out_hi = C @ sc.xlow0, C @ sc.xhat0
    bad = np.flatnonzero((hi < out_lo) | (lo > out_hi))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"the first reading (t = {t0:g} s) y[{i}] = {y0[i]:g} (true output in [{lo[i]:g}, {hi[i]:g}] by the noise "
            f"bound) is outside what the initial bracket allows, C x0 in [{out_lo[i]:g}, {out_hi[i]:g}]: the prior box "
            "or the noise bound contradicts the data"
        )

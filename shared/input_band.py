"""The held input's band: re-declaring the disturbance bound for another band (pure math, no I/O).

The sensor transmits the input only when it moved more than a band ``b`` from the last sent one
(:class:`~etpo.shared.readings.ReadingTrigger`), and the observer holds the sent input ``u_h``. The
true plant ``x' = A x + B u + w`` is then ``x' = A x + B u_h + (B (u - u_h) + w)`` with
``|u - u_h| <= b`` entrywise, and ``B >= 0`` in ``[B_lo, B_hi]``: the held input's error adds at most
``-/+ B_hi 1 b`` to ``w``. So a declaration whose ``[w_lo, w_hi]`` covers band ``b0``
(:attr:`~etpo.shared.uncertainty.Uncertainty.input_band`) covers band ``b`` once ``w`` is widened by
``B_hi 1 (b - b0)`` each way (``b > b0``), or narrowed by ``B_lo 1 (b0 - b)`` (``b < b0``: a ``w`` that
covers band ``b0`` holds ``-/+ B_lo 1 b0`` at least -- :meth:`Uncertainty.check
<etpo.shared.uncertainty.Uncertainty.check>` refuses a thinner one -- so what is left still covers the
rest of the disturbance and the smaller band). Everything else (model interval, noise, range, prior
box) is unchanged; the design id hashes the bounds, so another band is another design.

A band at least the input's whole range (:func:`input_range`) means the input is sent once.

**A known program** (``[uncertainty] input_reference = "program"``): the band is kept around the
scenario's input schedule ``u_p(t)``, which both sides know, instead of the last sent input: the same
argument with ``u_h = u_p(t)``. The sensor sends when ``|u - u_p(t)| > b``; a sample whose input is off
the program by more than ``b`` (:func:`off_program`, the one rule both sides apply to the transmitted
values) ends it, and the input is held from then on (:func:`program_of` is ``None`` for a held band).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from etpo.shared.errors import InputError
from etpo.shared.uncertainty import Uncertainty

if TYPE_CHECKING:
    from etpo.shared.design_file import Design
    from etpo.shared.plant_file import InputSchedule

__all__ = [
    "BAND_FACTORS",
    "band_grid",
    "covered_band",
    "input_range",
    "off_program",
    "program_of",
    "reband",
    "sensor_program",
    "with_input_band",
]

#: The factors of the declared band ``etpo tune --replay`` tries (plus the input's whole range).
BAND_FACTORS = (1.0, 2.0, 4.0, 8.0)


def covered_band(bounds: Uncertainty | None) -> float | None:
    """The held input's band the declared disturbance bound covers (``None``: not declared)."""
    return None if bounds is None else bounds.input_band


def reband(bounds: Uncertainty, band: float) -> Uncertainty:
    """``bounds`` re-declared for a held input within ``band`` (module docstring).

    Parameters
    ----------
    bounds : Uncertainty
        A declaration; its ``input_band`` (``None``: 0, a ``w`` that covers no held-input error)
        is the band its ``w_lo``/``w_hi`` cover.
    band : float
        The new band, finite and ``>= 0``.

    Returns
    -------
    Uncertainty
        ``w`` widened by ``B_hi 1 (band - b0)`` each way (or narrowed by ``B_lo 1 (b0 - band)``),
        ``input_band = band``; every other bound is the same.

    Raises
    ------
    InputError
        A negative or non-finite band.
    """
    if not (isinstance(band, int | float) and math.isfinite(band) and band >= 0):
        raise InputError(f"the input band must be a finite number >= 0, got {band!r}")
    b0 = bounds.input_band or 0.0
    step = float(band) - b0
    gain = bounds.B_hi if step >= 0 else bounds.B_lo
    shift = gain.sum(axis=1) * step
    out = replace(
        bounds, w_lo=bounds.w_lo - shift, w_hi=bounds.w_hi + shift, input_band=float(band), source=bounds.source
    )
    if np.any(out.w_lo > out.w_hi):  # a declaration too thin for its own band (Uncertainty.check refuses it)
        i = int(np.flatnonzero(out.w_lo > out.w_hi)[0])
        raise InputError(
            f"cannot re-declare the bounds for input band {band:g}: w[{i}] would be "
            f"[{out.w_lo[i]:g}, {out.w_hi[i]:g}]; the declared w is narrower than its band {b0:g} allows"
        )
    return out


def with_input_band(design: Design, band: float) -> Design:
    """``design`` with its declared bounds re-declared for ``band`` (:func:`reband`): a new design id.

    The gain's certificate does not involve ``w`` (the observer's error dynamics are ``A - L C``
    on the interval model), so the gain is kept.

    Raises
    ------
    InputError
        The design declares no bounds (an exactly known plant's ``w`` is 0, it holds no input error),
        or a bad band.
    """
    if design.uncertainty is None:
        raise InputError("the design declares no [uncertainty] bounds: there is no disturbance bound to hold the input")
    if design.uncertainty.input_band == band:
        return design
    return replace(design, uncertainty=reband(design.uncertainty, band))


def input_range(inputs: Iterable[np.ndarray | None]) -> float:
    """The input's whole range over ``inputs``: the largest ``max - min`` of an entry (0 without inputs).

    A sensor whose band is at least this sends the input once (every later input is within it of the first).
    """
    rows = [np.asarray(u, dtype=float).ravel() for u in inputs if u is not None]
    if not rows:
        return 0.0
    U = np.vstack(rows)
    return float(np.max(U.max(axis=0) - U.min(axis=0)))


def band_grid(declared: float, whole: float, factors: Sequence[float] = BAND_FACTORS) -> tuple[float, ...]:
    """The bands to search: ``declared`` times each factor, then the whole range, sorted, none above ``whole``.

    A band above the whole range sends exactly what the whole range sends, so those are left out;
    a declared band of 0 gives only ``0`` and the whole range.
    """
    cand = {float(declared) * float(f) for f in factors} | ({float(whole)} if whole > 0 else set())
    return tuple(sorted(b for b in cand if b <= whole or b == float(declared)))


def program_of(design: Design) -> InputSchedule | None:
    """The input program ``design``'s band is kept around (its scenario's input schedule), or ``None``
    for a band around the held input (the default, ``input_reference = "held"``)."""
    bounds = design.uncertainty
    if bounds is None or bounds.input_reference != "program" or not design.system.m:
        return None
    return design.scenario.input


def off_program(program: InputSchedule, band: float, t: float, u: np.ndarray) -> bool:
    """``u``, read at ``t``, is more than ``band`` from the program's ``u_p(t)`` in some entry.

    The sensor's trigger and the observer apply this to the same transmitted ``(t, u)``, so both leave
    the program at the same sample.
    """
    return bool(np.any(np.abs(np.asarray(u, dtype=float).ravel() - program.at(t)) > band))


def sensor_program(design: Design, band: float) -> InputSchedule | None:
    """:func:`program_of` for a sensor that keeps the input within ``band``: under a program the band
    must be the design's own, since both sides end the program at the first sample off it by that band.

    Raises
    ------
    InputError
        A program with another band.
    """
    program = program_of(design)
    held = None if design.uncertainty is None else design.uncertainty.input_band
    if program is not None and float(band) != held:
        raise InputError(
            f"input band {band:g}: the design keeps its input band around its input program, so the sensor "
            f"must keep the design's own ({held:g})"
        )
    return program

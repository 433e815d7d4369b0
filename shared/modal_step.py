"""One step of the bracket observer in modal coordinates, as straight-line Python for one design.

The single-sample hot path of the observer service (``etpo.observer_service.fast_path``) spends its
time on per-call overhead, not on arithmetic: a ``3 x 3`` step through numpy is a dozen calls of
about a microsecond each, and more when the caches are cold (one sample every few hundred
microseconds). Here the same step is a few dozen float operations.

With ``F = A - L C = V \\operatorname{diag}(\\lambda) V^{-1}`` (the modal form
:class:`~etpo.shared.propagation.AffineFlow` validated against ``expm``), the bracket
``Z = [\\bar x, \\underline x]`` in modal coordinates ``W = V^{-1} Z`` under the held forcing
``G`` (``C = V^{-1} G``) evolves diagonally:

.. math::

    W(t_0 + s) = \\operatorname{diag}(e^{\\lambda s})\\, W(t_0)
                + \\operatorname{diag}(\\varphi(s))\\, C, \\qquad
    \\varphi_i(s) = \\frac{e^{\\lambda_i s} - 1}{\\lambda_i} \\;(s \\text{ if } \\lambda_i = 0),

    Z(t_0 + s) = V\\, W(t_0 + s),

and holding a new sample ``y_k`` sets ``C = V^{-1} B u + (V^{-1} L) [y_{up}, y_{lo}]`` with the
drive values of :func:`etpo.shared.event_law.drive_values`. This is the formula
:func:`etpo.observer_service.fast_path.modal_scan` evaluates for batches; the result equals
:meth:`BracketObserver.advance <etpo.shared.observer.BracketObserver.advance>` up to round-off (the
order of the operations differs; ``tests/test_modal_step.py`` checks 1e-12 relative).

Speed. For a given design the two functions are generated as unrolled Python with the design's
numbers as literals (the way :mod:`dataclasses` generates methods): a loop over modes with
``zip`` and ``sum(map(...))`` measured 8.1 us for ``n = 3`` on the benchmark machine, the
unrolled form 2.5 us. The chain of modal states is kept between samples, so a step never goes
back through ``V^{-1}``; :meth:`ModalBracket.reset` starts a chain from an observer's state.
"""

from __future__ import annotations

import cmath
import copy
import math
from typing import Any

import numpy as np

from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.observer import BracketObserver, flow_for

__all__ = ["ModalBracket"]

#: An eigenvalue this small is treated as zero (``phi(s) = s``), as in ``etpo.shared.propagation``.
_SMALL = 1e-12
#: Generated code grows with ``n^2``; beyond this the service's numpy path is as fast.
MAX_STATES = 15


def _cexpm1(x: complex) -> complex:
    """``e^x - 1`` without cancellation for small ``|x|`` (``cmath`` has no ``expm1``):
    ``e^a cos b - 1 = expm1(a) cos b - 2 sin^2(b / 2)``."""
    a, b = x.real, x.imag
    return complex(math.expm1(a) * math.cos(b) - 2.0 * math.sin(0.5 * b) ** 2, math.exp(a) * math.sin(b))


def _literal(v: complex) -> str:
    """An exact Python literal of a finite float or complex (``repr`` round-trips)."""
    if isinstance(v, complex):
        if not (math.isfinite(v.real) and math.isfinite(v.imag)):
            raise ValueError(f"non-finite modal coefficient {v!r}")
        return f"complex({v.real!r}, {v.imag!r})"
    if not math.isfinite(v):
        raise ValueError(f"non-finite modal coefficient {v!r}")
    return repr(float(v))


def _dot(coeffs: list[Any], names: list[str]) -> str:
    """``sum(c * x)`` without the terms whose coefficient is exactly zero (structural zeros of a
    compartment model; a term left out would only have turned an overflow into NaN)."""
    return " + ".join(f"{_literal(c)} * {x}" for c, x in zip(coeffs, names, strict=True) if c != 0) or "0.0"


def _at_source(lam: list[Any], V: list[list[Any]], cplx: bool) -> list[str]:
    """``at(t, st) -> (upper, lower, mid, w)``; ``st = (t0, wu, wl, cu, cl)`` flattened."""
    n = len(lam)
    w = [f"a{i}" for i in range(n)] + [f"b{i}" for i in range(n)]
    c = [f"c{i}" for i in range(n)] + [f"d{i}" for i in range(n)]
    real = ".real" if cplx else ""
    out = ["def at(t, st):", f"    t0, {', '.join(w + c)} = st", "    s = t - t0"]
    for i, li in enumerate(lam):
        # expm1 avoids the cancellation of exp(x) - 1 for short steps.
        phi = "s" if abs(li) < _SMALL else f"expm1(x) * {_literal(1.0 / li)}"
        out += [f"    x = {_literal(li)} * s", "    e = exp(x)", f"    p = {phi}"]
        out += [f"    u{i} = e * a{i} + p * c{i}", f"    l{i} = e * b{i} + p * d{i}"]
    us, ls = [f"u{i}" for i in range(n)], [f"l{i}" for i in range(n)]
    for i, row in enumerate(V):
        out += [f"    U{i} = ({_dot(row, us)}){real}", f"    L{i} = ({_dot(row, ls)}){real}"]
    upper, lower = ", ".join(f"U{i}" for i in range(n)), ", ".join(f"L{i}" for i in range(n))
    mid = ", ".join(f"0.5 * (U{i} + L{i})" for i in range(n))
    out.append(f"    return [{upper}], [{lower}], [{mid}], ({', '.join(us + ls)},)")
    return out


def _hold_source(law: EventLawConfig, cbu: list[Any], VL: list[list[Any]]) -> list[str]:
    """``hold(t, w, y) -> st``: the chain at ``t`` holding ``y``, with the drive values exactly
    as :func:`etpo.shared.event_law.drive_values` computes them."""
    r = len(VL[0]) if VL else 0
    ys = [f"y{j}" for j in range(r)]
    out = ["def hold(t, w, y):", f"    ({''.join(v + ', ' for v in ys)}) = y"]
    for j in range(r):
        out.append(f"    up{j} = {law.beta!r} * y{j} + {law.abs_threshold!r}")
        out.append(f"    lo{j} = max(y{j} / {1.0 + law.alpha!r} - {law.abs_threshold!r}, 0.0)")
    ups, los = [f"up{j}" for j in range(r)], [f"lo{j}" for j in range(r)]
    cu = [f"{_literal(cb)} + {_dot(row, ups)}" for cb, row in zip(cbu, VL, strict=True)]
    cl = [f"{_literal(cb)} + {_dot(row, los)}" for cb, row in zip(cbu, VL, strict=True)]
    out.append(f"    return (t, *w, {', '.join(cu + cl)})")
    return out


class ModalBracket:
    """The bracket of one observer as a chain of modal states (constant known input).

    Parameters
    ----------
    design : Design
        Its known input must be constant.
    lam, V, Vinv : ndarray
        The validated modal form of its ``A - L C`` (:attr:`AffineFlow.modal
        <etpo.shared.propagation.AffineFlow.modal>`); see :meth:`for_design`.

    Attributes
    ----------
    source : str
        The generated code (for reading and debugging).
    """

    def __init__(self, design: Design, lam: np.ndarray, V: np.ndarray, Vinv: np.ndarray) -> None:
        sysm = design.system
        law = design.law
        n = sysm.n
        if not 1 <= n <= MAX_STATES:
            raise ValueError(f"ModalBracket takes 1..{MAX_STATES} states, got {n}")
        bu = sysm.B @ design.scenario.input.at(0.0) if sysm.B.shape[1] else np.zeros(n)
        # A complex spectrum (conjugate pairs) runs the same code in complex arithmetic; the
        # bracket is the real part (the imaginary parts cancel to round-off).
        cplx = bool(np.iscomplexobj(lam) or np.iscomplexobj(V) or np.iscomplexobj(Vinv))
        self.n, self._Vinv = n, Vinv
        at = _at_source(lam.tolist(), V.tolist(), cplx)
        hold = _hold_source(law, (Vinv @ bu).tolist(), (Vinv @ design.L).tolist())
        self.source = "\n".join([*at, "", *hold]) + "\n"
        namespace: dict[str, Any] = {"exp": cmath.exp if cplx else math.exp, "expm1": _cexpm1 if cplx else math.expm1}
        exec(compile(self.source, f"<ModalBracket {design.design_id}>", "exec"), namespace)
        self._at, self._hold = namespace["at"], namespace["hold"]
        self._state: tuple[Any, ...] = (0.0,) + (0.0,) * (4 * n)

    @classmethod
    def for_design(cls, design: Design) -> ModalBracket | None:
        """A chain for ``design``, or ``None`` if its flow has no validated modal form, its input
        varies, or it has more than :data:`MAX_STATES` states."""
        modal = flow_for(design).modal
        if modal is None or len(design.scenario.input.times) != 1 or design.system.n > MAX_STATES:
            return None
        return cls(design, *modal)

    def fork(self) -> ModalBracket:
        """Another chain of the same design (sharing the generated code), with this one's state."""
        return copy.copy(self)

    @property
    def state(self) -> tuple[Any, ...]:
        """``(t, wu, wl, cu, cl)`` flattened: the time, the modal bracket ``W = V^{-1} Z`` and the
        modal forcing ``C = V^{-1} G`` it holds (columns upper, lower); set it to continue a chain
        propagated elsewhere (the batched path)."""
        return self._state

    @state.setter
    def state(self, value: tuple[Any, ...]) -> None:
        if len(value) != 1 + 4 * self.n:
            raise ValueError(f"a chain state has {1 + 4 * self.n} entries, got {len(value)}")
        self._state = tuple(value)

    def reset(self, observer: BracketObserver) -> None:
        """Start the chain from ``observer``'s bracket and held forcing at its time."""
        W = self._Vinv @ observer.bracket
        C = self._Vinv @ observer.forcing(observer.t)
        self._state = (observer.t, *W[:, 0].tolist(), *W[:, 1].tolist(), *C[:, 0].tolist(), *C[:, 1].tolist())

    def at(self, t: float) -> tuple[list[float], list[float], list[float], tuple[Any, ...]]:
        """``(upper, lower, midpoint, w)`` at ``t >= self.t``: the bracket, its midpoint (as
        :class:`~etpo.shared.observer.Estimate` computes it) and its modal coordinates ``w``.

        Does not move the chain (see :meth:`hold`).
        """
        return self._at(t, self._state)  # type: ignore[no-any-return]

    def hold(self, t: float, w: tuple[Any, ...], y: tuple[float, ...]) -> None:
        """Move the chain to ``t`` (modal state ``w`` from :meth:`at`) and hold the sample ``y``."""
        self._state = self._hold(t, w, y)

"""Fit the two-tank mass-balance model to a measured record (scipy ``least_squares``).

The cascaded-tanks benchmark's physics (Schoukens et al., 2016)::

    x1' = -k1 sqrt(x1) + k4 u          (upper tank; it overflows at x1_max)
    x2' =  k2 sqrt(x1) - k3 sqrt(x2)    (lower tank, measured: y = x2 up to the sensor's range)

The parameters ``k1..k4``, the overflow level and the unknown initial levels are fitted to the
simulated output (a free-run simulation, not one-step prediction: the observer runs the model
open-loop between samples). A reading at the top of the sensor's range proves only ``y >= y_max``,
so it contributes a one-sided residual. Only ``x2`` is measured, so ``x1`` is determined up to a
scale ``c`` (``x1 -> c x1`` maps ``k1, k2, k4`` to ``k1 sqrt(c), k2 / sqrt(c), c k4`` with the same
output): the fitted upper level is in the unit that scale fixes, not in volts of the sensor.
The outflows ``k sqrt(h) = (k / sqrt(h)) h`` are sector-bounded on a level range ``[h_lo, h_hi]``
with ``h_lo > 0``; :meth:`TwoTankFit.interval_model` turns that into Metzler bounds
``A_lo <= A(x) <= A_hi`` for a robust observer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from etpo.shared.errors import InputError
from etpo.shared.record import Record

__all__ = ["SAFETY", "TwoTankBounds", "TwoTankFit", "calibrate", "check_safety", "fit_two_tank", "simulate_two_tank"]

#: Runge-Kutta substeps per record sample in the free-run simulation.
_SUBSTEPS = 4
_P0 = (0.05, 0.05, 0.05, 0.03)


def simulate_two_tank(
    k: tuple[float, float, float, float],
    x0: tuple[float, float],
    x1_max: float,
    t: np.ndarray,
    u: np.ndarray,
    substeps: int = _SUBSTEPS,
) -> np.ndarray:
    """Free-run simulation at the record's times, input held between samples (zero-order hold).

    Returns
    -------
    ndarray, shape (N, 2)
        The levels ``(x1, x2)`` at each sample time, before that sample's input acts.
    """
    k1, k2, k3, k4 = k
    x1, x2 = float(x0[0]), float(x0[1])
    out = np.empty((t.size, 2))
    dts = np.diff(t, append=t[-1]).tolist()
    inputs = u.tolist()
    for i, (dt, uk) in enumerate(zip(dts, inputs, strict=True)):
        out[i] = x1, x2
        h = dt / substeps
        q = k4 * uk
        for _ in range(substeps):
            a1, a2 = _rhs(k1, k2, k3, q, x1, x2)
            b1, b2 = _rhs(k1, k2, k3, q, x1 + 0.5 * h * a1, x2 + 0.5 * h * a2)
            c1, c2 = _rhs(k1, k2, k3, q, x1 + 0.5 * h * b1, x2 + 0.5 * h * b2)
            d1, d2 = _rhs(k1, k2, k3, q, x1 + h * c1, x2 + h * c2)
            x1 = min(max(x1 + h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1), 0.0), x1_max)
            x2 = max(x2 + h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2), 0.0)
    return out


def _rhs(k1: float, k2: float, k3: float, q: float, x1: float, x2: float) -> tuple[float, float]:
    s1 = math.sqrt(x1) if x1 > 0.0 else 0.0
    s2 = math.sqrt(x2) if x2 > 0.0 else 0.0
    return q - k1 * s1, k2 * s1 - k3 * s2


@dataclass(frozen=True)
class TwoTankFit:
    """The fitted two-tank model and how well it reproduces the record.

    Attributes
    ----------
    k : tuple of 4 floats
        ``k1..k4`` (outflow of tank 1, inflow of tank 2, outflow of tank 2, pump gain).
    x0 : tuple of 2 floats
        Fitted initial levels ``(x1(0), x2(0))``, in the sensor's unit.
    x1_max : float
        Fitted overflow level of the upper tank.
    y_max : float
        The sensor's upper limit; readings at or above it count as saturated.
    states : ndarray, shape (N, 2)
        The simulated levels at the record's times.
    residuals : ndarray, shape (N,)
        ``x2 - y`` on unsaturated readings; on saturated ones ``min(x2 - y, 0)``.
    saturated : ndarray of bool, shape (N,)
        Which readings were saturated.
    nfev : int
        Model simulations the solver used.
    """

    k: tuple[float, float, float, float]
    x0: tuple[float, float]
    x1_max: float
    y_max: float
    states: np.ndarray
    residuals: np.ndarray
    saturated: np.ndarray
    nfev: int

    @property
    def rms(self) -> float:
        """Root mean square of the simulated output's error on the unsaturated readings."""
        r = self.residuals[~self.saturated]
        return float(np.sqrt(np.mean(r**2)))

    @property
    def max_abs_residual(self) -> float:
        """The largest output error of the simulation on the unsaturated readings."""
        return float(np.max(np.abs(self.residuals[~self.saturated])))

    def interval_model(self, lo: tuple[float, float], hi: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Metzler bounds ``A_lo <= A(x) <= A_hi`` of the sector form on ``lo <= x <= hi``.

        With ``s_i(x_i) = 1/sqrt(x_i)`` the model is ``x' = A(x) x + B u``,
        ``A(x) = [[-k1 s1, 0], [k2 s1, -k3 s2]]``; on the box each ``s_i`` lies in
        ``[1/sqrt(hi_i), 1/sqrt(lo_i)]``, and every entry of ``A(x)`` is monotone in one ``s_i``.

        Raises
        ------
        InputError
            If a lower level is not positive or a range is empty (the sector is unbounded at 0).
        """
        if min(lo) <= 0.0 or lo[0] >= hi[0] or lo[1] >= hi[1]:
            raise InputError(f"the level range must satisfy 0 < lo < hi, got lo={list(lo)}, hi={list(hi)}")
        k1, k2, k3, _ = self.k
        s_lo = (1.0 / math.sqrt(hi[0]), 1.0 / math.sqrt(hi[1]))
        s_hi = (1.0 / math.sqrt(lo[0]), 1.0 / math.sqrt(lo[1]))
        A_lo = np.array([[-k1 * s_hi[0], 0.0], [k2 * s_lo[0], -k3 * s_hi[1]]])
        A_hi = np.array([[-k1 * s_lo[0], 0.0], [k2 * s_hi[0], -k3 * s_lo[1]]])
        return A_lo, A_hi


def fit_two_tank(
    record: Record,
    *,
    y_max: float | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> TwoTankFit:
    """Fit ``k1..k4``, the overflow level and the initial levels to a one-input, one-output record.

    Parameters
    ----------
    record : Record
        Time, one output column (the lower tank's level) and one input column (the pump).
    y_max : float, optional
        The sensor's upper limit (default: the largest reading, if at least 1 % of the readings
        sit there; otherwise no saturation).
    progress : callable, optional
        Called as ``progress(simulations, rms)`` after each simulation.

    Raises
    ------
    InputError
        If the record does not have exactly one output and one input column, ``y_max`` is not a
        number > 0, every reading is saturated, or no unsaturated reading is positive.
    """
    if record.y.shape[1] != 1 or record.u.shape[1] != 1:
        raise InputError(
            f"the two-tank model needs one output and one input column, the record has "
            f"{record.y.shape[1]} and {record.u.shape[1]}"
        )
    y = record.y[:, 0]
    u = record.u[:, 0]
    detected = y_max is None
    if y_max is None:
        top = float(np.max(y))
        y_max = top if np.mean(y >= top) >= 0.01 else math.inf
    elif not y_max > 0:  # NaN too
        raise InputError(f"the sensor's top y_max must be a number > 0, got {y_max}")
    sat = y >= y_max
    if np.all(sat):
        how = " (detected as the largest reading: pass --y-max)" if detected else ""
        raise InputError(
            f"every reading is at or above the sensor's top y_max = {y_max:g}{how}: a saturated reading proves "
            "only a lower bound, so there is nothing to fit"
        )
    if not np.max(y[~sat]) > 0:
        raise InputError("every unsaturated reading is <= 0: the two-tank model needs a positive level to fit")
    calls = [0]

    def residuals(p: np.ndarray) -> np.ndarray:
        states = simulate_two_tank(tuple(p[:4]), (p[4], p[5]), p[6], record.t, u)  # type: ignore[arg-type]
        r = states[:, 1] - y
        r[sat] = np.minimum(r[sat], 0.0)
        calls[0] += 1
        if progress is not None:
            progress(calls[0], float(np.sqrt(np.mean(r[~sat] ** 2))))
        return r

    y0 = float(y[0])
    top = float(np.max(y[~sat])) if np.any(~sat) else y0
    p0 = np.array([*_P0, y0, y0, 1.2 * max(top, y0)])
    lower = np.array([1e-6] * 4 + [0.0, 0.0, 0.5 * top])
    upper = np.array([10.0] * 4 + [4.0 * top, 4.0 * top, 10.0 * top])
    sol = least_squares(residuals, np.clip(p0, lower, upper), bounds=(lower, upper), x_scale="jac")
    p = sol.x
    states = simulate_two_tank(tuple(p[:4]), (p[4], p[5]), p[6], record.t, u)  # type: ignore[arg-type]
    r = states[:, 1] - y
    r[sat] = np.minimum(r[sat], 0.0)
    return TwoTankFit(
        k=(float(p[0]), float(p[1]), float(p[2]), float(p[3])),
        x0=(float(p[4]), float(p[5])),
        x1_max=float(p[6]),
        y_max=float(y_max),
        states=states,
        residuals=r,
        saturated=sat,
        nfev=int(sol.nfev),
    )


#: Default safety factor on every bound calibrated from the residuals (documented in docs/real_data.md).
SAFETY = 2.0
#: Samples of the centred moving average whose residual estimates the measurement noise.
_NOISE_WINDOW = 5
#: The sector bounds' level range is the simulated range widened by this fraction each way.
_RANGE_MARGIN = 0.2


@dataclass(frozen=True)
class TwoTankBounds:
    """A fitted two-tank model as a positive system with declared bounds (all in the fit's units).

    Attributes
    ----------
    x_op, u_op : the operating point (mean simulated levels, mean input)
    A, B, C : the nominal model ``x' = A x + B u``, ``y = x2``; ``A`` is the sector matrix at the
        operating point (see :func:`calibrate`)
    J, c : the tangent (affine) model ``x' = J x + B u + c`` at the operating point, the declared
        ``[predictor]`` of the ``predictive`` law (see :func:`calibrate`)
    A_lo, A_hi : sector bounds over the level range ``[x_lo, x_hi]``
    x_lo, x_hi : the level range (also the state range ``x_max = x_hi``)
    w_lo, w_hi : disturbance bounds
    v_abs : noise bound of the reading
    x0_lo, x0_hi : the prior box of the initial levels: the level range, the only place where the
        declared sector model holds (below ``x_lo`` the outflow ``k sqrt(h)`` leaves its sector)
    safety : the factor every calibrated bound was multiplied by
    w2_raw, noise_raw : the largest residuals before the factor (equation error of the lower tank,
        deviation of a reading from its moving average)
    """

    x_op: np.ndarray
    u_op: float
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    J: np.ndarray
    c: np.ndarray
    A_lo: np.ndarray
    A_hi: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    w_lo: np.ndarray
    w_hi: np.ndarray
    v_abs: float
    x0_lo: np.ndarray
    x0_hi: np.ndarray
    safety: float
    w2_raw: tuple[float, float]
    noise_raw: float


def check_safety(safety: float) -> float:
    """``safety`` if it is a usable safety factor (finite, >= 1), else :class:`InputError`."""
    if not math.isfinite(safety) or safety < 1.0:
        raise InputError(f"the safety factor must be a number >= 1, got {safety}")
    return float(safety)


def calibrate(fit: TwoTankFit, record: Record, *, safety: float = SAFETY, input_band: float = 0.0) -> TwoTankBounds:
    """Bounds of a fitted two-tank model, calibrated from its residuals on ``record``.

    - **Nominal model.** ``x' = A(x) x + B u`` with the sector matrix ``A(x)`` of
      :meth:`TwoTankFit.interval_model`, evaluated at the operating point (the mean simulated
      levels). It is the secant linearisation: at an equilibrium ``x*`` it gives ``x*' = 0``
      exactly, with no offset, so the model stays a positive system in absolute levels (the
      tangent linearisation needs an affine term that ``x' = A x + B u`` does not have).
    - **Predictor model.** The tangent ``x' = J x + B u + c`` at the same operating point ``(x_op, u_op)``:
      ``J = [[-k1 s1 / 2, 0], [k2 s1 / 2, -k3 s2 / 2]]`` with ``s_i = 1 / sqrt(x_op_i)`` (the outflow's slope,
      half the secant's) and ``c = f(x_op, u_op) - J x_op - B u_op`` (so it agrees with the fitted model at
      the operating point to first order). It only centres the ``predictive`` law's band (``predictor =
      "declared"``): validity does not depend on it, so it need not lie in the interval model.
    - **Model interval.** The sector bounds over the simulated level range widened by 20 % each
      way (kept above 0, where the sector is unbounded).
    - **Disturbance.** Lower tank: the equation error ``w2 = dy/dt - k2 sqrt(x1) + k3 sqrt(y)`` on
      the smoothed readings with the simulated ``x1`` (unsaturated readings), its extremes times
      ``safety``. Upper tank (not measured, nothing to calibrate against): the overflow can divert
      the whole pump flow, ``w1 >= -k4 max u``, and ``w1 <= safety max |w2|``. An input band
      ``du`` adds ``-/+ B du`` (the held input's error).
    - **Noise.** ``safety`` times the largest deviation of an unsaturated reading from its centred
      5-sample moving average.

    Raises
    ------
    InputError
        If ``safety < 1`` or ``input_band < 0``, or no unsaturated reading has the moving average's
        window around it (a record too short, or saturated nearly everywhere).
    """
    check_safety(safety)
    if not math.isfinite(input_band) or input_band < 0:
        raise InputError(f"the input band must be finite and >= 0, got {input_band}")
    k1, k2, k3, k4 = fit.k
    y, u, t = record.y[:, 0], record.u[:, 0], record.t
    X = fit.states
    x_lo = np.maximum((1.0 - _RANGE_MARGIN) * X.min(axis=0), 1e-3 * X.max(axis=0))
    x_hi = (1.0 + _RANGE_MARGIN) * X.max(axis=0)
    x_hi[1] = max(x_hi[1], fit.y_max if math.isfinite(fit.y_max) else 0.0)
    A_lo, A_hi = fit.interval_model((float(x_lo[0]), float(x_lo[1])), (float(x_hi[0]), float(x_hi[1])))
    x_op = np.clip(X.mean(axis=0), x_lo, x_hi)
    s1, s2 = 1.0 / math.sqrt(x_op[0]), 1.0 / math.sqrt(x_op[1])
    A = np.array([[-k1 * s1, 0.0], [k2 * s1, -k3 * s2]])
    B = np.array([[k4], [0.0]])
    J = 0.5 * A
    u_op = float(np.mean(u))
    f_op = np.array([k4 * u_op - k1 * math.sqrt(x_op[0]), k2 * math.sqrt(x_op[0]) - k3 * math.sqrt(x_op[1])])
    c = f_op - J @ x_op - B[:, 0] * u_op
    kernel = np.ones(_NOISE_WINDOW) / _NOISE_WINDOW
    smooth = np.convolve(y, kernel, mode="same")
    half = _NOISE_WINDOW // 2
    inner = np.zeros(y.size, bool)
    inner[half : y.size - half] = True
    ok = inner & ~fit.saturated
    if y.size < _NOISE_WINDOW or not np.any(ok):
        raise InputError(
            f"calibrating the noise bound needs an unsaturated reading with {half} readings on each side; the record "
            f"has {y.size} readings, {int(fit.saturated.sum())} of them saturated"
        )
    noise_raw = float(np.max(np.abs(y - smooth)[ok]))
    dy = np.gradient(smooth, t)
    w2 = dy - (k2 * np.sqrt(np.maximum(X[:, 0], 0.0)) - k3 * np.sqrt(np.maximum(smooth, 0.0)))
    w2_ok = w2[ok]
    w2_raw = (float(w2_ok.min()), float(w2_ok.max()))
    band = B[:, 0] * input_band
    w_lo = np.array([-k4 * float(np.max(u)), safety * min(w2_raw[0], 0.0)]) - band
    w_hi = np.array([safety * max(abs(w2_raw[0]), abs(w2_raw[1])), safety * max(w2_raw[1], 0.0)]) + band
    return TwoTankBounds(
        x_op=x_op,
        u_op=u_op,
        A=A,
        B=B,
        C=np.array([[0.0, 1.0]]),
        J=J,
        c=c,
        A_lo=A_lo,
        A_hi=A_hi,
        x_lo=x_lo,
        x_hi=x_hi,
        w_lo=w_lo,
        w_hi=w_hi,
        v_abs=safety * noise_raw,
        x0_lo=x_lo.copy(),
        x0_hi=x_hi.copy(),
        safety=float(safety),
        w2_raw=w2_raw,
        noise_raw=noise_raw,
    )

"""The sensor's transmissions in plant time: plant simulation plus a sampling policy.

:class:`SampleSource` is the single implementation of "when does the sensor send, and what":
``etpo simulate`` iterates it in-process, the sensor service iterates it and publishes each
event over Zenoh, and the benchmarks iterate it for every policy. Results are in plant time,
so they do not depend on how fast anyone consumes them.

Policies
--------
``event``
    The event law of :mod:`etpo.shared.event_law` (``design.law``).
``periodic``
    Every ``period`` seconds (the paper's baseline).
``deadband``
    Send-on-delta: whenever ``|y_i - y_i(t_k)| > deadband`` for some ``i``.

Monitors (for ``event`` and ``deadband``)
-----------------------------------------
``exact``
    Event times are roots of the band margins on the plant's exact (linear) or
    tightly-integrated (nonlinear) trajectory: a scan at a step well below the fastest time
    constant, a cubic-Hermite test for a margin dipping below zero between scan points, then
    Brent's method to 1e-12 s. Counts are the mathematical ones.
``sampled``
    The law is checked at ``t = j h`` (default ``h = 1 ms``), as a real sensor does, optionally
    on noisy measurements ``y + N(0, noise_std^2)`` clipped at 0. With ``clip_noise`` the noise is
    also clipped to the design's declared bound ``|v| <= v_abs + v_rel y`` (a bounded noise model,
    which the robust observer's guarantee covers; a Gaussian is unbounded).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from etpo.shared import laws
from etpo.shared.assumptions import AssumptionMonitor, Failure
from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.event_law import (
    TRIGGER_DEADBAND,
    TRIGGER_INITIAL,
    TRIGGER_LATE,
    TRIGGER_LOWER,
    TRIGGER_PERIODIC,
    TRIGGER_UPPER,
    Event,
    band,
)
from etpo.shared.law_guarantee import law_notes
from etpo.shared.model import metzler_violations
from etpo.shared.plant_sim import LinearPlant, NonlinearTankPlant, Plant, Segment
from etpo.shared.readings import Reading, ReadingTrigger
from etpo.shared.three_tank import TankParameters, tank_model

__all__ = ["DEFAULT_GRID_POINTS", "POLICIES", "SampleSource", "ZenoError", "bracket_guarantee", "tank_interval"]

#: The dense trace of the truth has this many intervals over the horizon (``etpo simulate``'s grid,
#: also where a simulating sensor looks for the state leaving its declared range).
DEFAULT_GRID_POINTS = 2000

POLICIES = ("event", "periodic", "deadband")
MONITORS = ("exact", "sampled")

#: Scan points examined per batch while looking for the next event.
_CHUNK = 256
#: Check instants examined per batch by the sampled monitor (vectorised).
_SAMPLED_CHUNK = 8192
#: Scan step of the exact monitor, in units of the fastest time constant 1/||A||.
_SCAN_FRACTION = 0.02


class ZenoError(InputError):
    """More events than ``max_events``: the law is firing without bound (a degenerate band)."""


@dataclass
class _Piece:
    t0: float
    t1: float
    seg: Segment


class SampleSource:
    """Iterate the sensor's transmissions (:class:`~etpo.shared.event_law.Event`) in plant-time order.

    Parameters
    ----------
    design : Design
        Plant, event law and scenario.
    policy : {"event", "periodic", "deadband"}
    period : float
        Period of the ``periodic`` policy in seconds.
    deadband : float
        Threshold of the ``deadband`` policy, in output units.
    monitor : {"exact", "sampled"}
    h : float
        Check interval of the ``sampled`` monitor in seconds.
    plant : {"linear", "nonlinear"}
        ``nonlinear`` runs the three-tank model the design's plant was linearised from.
    noise_std : float
        Standard deviation of additive measurement noise (``sampled`` monitor only).
    seed : int
        Seed of the noise generator.
    clip_noise : bool
        Clip the noise to the design's declared bound (needs ``[uncertainty]`` with ``v_abs``/``v_rel``).
    x0, horizon : optional
        Overrides of the scenario's initial state and horizon.
    max_events : int
        Guard against a degenerate law firing without bound (raises :class:`ZenoError`).

    Notes
    -----
    The first event (``seq = 0``, reason ``initial``) is the transmission at ``t = 0`` that
    the paper takes as ``t_0``; it is not counted as a triggered event.
    """

    def __init__(
        self,
        design: Design,
        *,
        policy: str = "event",
        period: float = 1.0,
        deadband: float = 0.0,
        monitor: str = "exact",
        h: float = 1e-3,
        plant: str = "linear",
        noise_std: float = 0.0,
        seed: int = 0,
        x0: np.ndarray | None = None,
        horizon: float | None = None,
        max_events: int = 1_000_000,
        clip_noise: bool = False,
    ) -> None:
        if policy not in POLICIES:
            raise InputError(f"policy must be one of {', '.join(POLICIES)}, got {policy!r}")
        if not laws.has_band(design.law):  # the periodic law is the periodic policy at the law's period
            if policy == "deadband":
                raise InputError(f"the periodic law sends every {design.law.period:g} s; policy 'deadband' is another")
            policy, period = "periodic", design.law.period
        if monitor not in MONITORS:
            raise InputError(f"monitor must be one of {', '.join(MONITORS)}, got {monitor!r}")
        for name, v, strict in (
            ("period", period, True),
            ("h", h, True),
            ("noise_std", noise_std, False),
            ("deadband", deadband, False),
        ):
            if not np.isfinite(v) or v < 0 or (strict and v == 0):
                raise InputError(f"{name} must be {'positive' if strict else 'non-negative'}, got {v}")
        if policy == "deadband" and deadband <= 0:
            raise InputError("the deadband policy needs a positive --deadband")
        if noise_std > 0 and monitor == "exact":
            raise InputError("measurement noise needs monitor = 'sampled' (exact event times are for noiseless plants)")
        if clip_noise and (design.uncertainty is None or not np.any(design.uncertainty.noise_bound(np.ones(1)))):
            raise InputError("clip_noise needs a design whose [uncertainty] declares a noise bound (v_abs, v_rel)")
        self.clip_noise = bool(clip_noise)
        self.design = design
        self.policy = policy
        self.period = float(period)
        self.deadband = float(deadband)
        self.monitor = monitor
        self.h = float(h)
        self.noise_std = float(noise_std)
        self.max_events = int(max_events)
        self.scenario = design.scenario.with_overrides(x0=x0, horizon=horizon)
        self.horizon = self.scenario.horizon
        self.plant: Plant = self._make_plant(plant)
        self._rng = np.random.default_rng(seed)
        self.C = design.system.C
        self._pieces = self._build_pieces()
        scale = self.plant.rate_scale()
        self._scan = min(_SCAN_FRACTION / scale, self.horizon / 50.0)

    # -- plant ----------------------------------------------------------------------------
    def _make_plant(self, kind: str) -> Plant:
        sysm = self.design.system
        if kind == "linear":
            return LinearPlant(sysm.dense_A(), sysm.B, self.scenario.input)
        if kind == "nonlinear":
            table = self.design.physical.get("three_tank")
            if table is None:
                raise InputError("the nonlinear plant needs a design made from a three-tank plant file")
            params = TankParameters.from_table(table)
            _, _, u0 = tank_model(params, interval=tank_interval(self.design))
            return NonlinearTankPlant(params, self.scenario.input, u0)
        raise InputError(f"plant must be 'linear' or 'nonlinear', got {kind!r}")

    def _build_pieces(self) -> list[_Piece]:
        cuts = [0.0, *self.scenario.input.switch_times(0.0, self.horizon), self.horizon]
        pieces: list[_Piece] = []
        x = self.scenario.x0
        for a, b in itertools.pairwise(cuts):
            seg = self.plant.segment(a, x, b)
            pieces.append(_Piece(a, b, seg))
            x = seg.x(b)
        return pieces

    def _piece(self, t: float) -> _Piece:
        for p in self._pieces:
            if t <= p.t1:
                return p
        return self._pieces[-1]

    def state_at(self, t: float) -> np.ndarray:
        """True state ``x(t)`` for ``0 <= t <= horizon``."""
        return self._piece(t).seg.x(t)

    def output_at(self, t: float) -> np.ndarray:
        """Noiseless output ``y(t) = C x(t)``."""
        return self.C @ self.state_at(t)

    def trajectory(self, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ts, X, Y)`` on the uniform grid ``0, h, 2h, ... <= horizon`` (exact per piece)."""
        ts_all, xs = [], []
        for p in self._pieces:
            j0 = int(np.ceil(p.t0 / h - 1e-9))
            j1 = int(np.floor(p.t1 / h + 1e-9))
            if p is not self._pieces[-1]:
                j1 = min(j1, int(np.ceil(p.t1 / h - 1e-9)) - 1)
            if j1 < j0:
                continue
            ts_all.append(h * np.arange(j0, j1 + 1))
            xs.append(p.seg.states(j0 * h, h, j1 - j0))
        ts = np.concatenate(ts_all)
        X = np.vstack(xs)
        return ts, X, X @ self.C.T

    @property
    def final_state(self) -> np.ndarray:
        return self.state_at(self.horizon)

    def range_exit(self, step: float | None = None) -> Failure | None:
        """The first time the true state leaves the declared range ``[x_min, x_max]``, if it does.

        Checked on the grid ``0, step, 2 step, ...`` (default ``horizon / DEFAULT_GRID_POINTS``,
        ``etpo simulate``'s, so both report the same time); ``None`` without a declared range.
        """
        monitor = AssumptionMonitor(self.design.uncertainty)
        ts, X, _ = self.trajectory(self.horizon / DEFAULT_GRID_POINTS if step is None else float(step))
        monitor.check_states(ts, X)
        failed = monitor.failed
        return failed[0] if failed else None

    # -- events ---------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Event]:
        predictive = self.policy == "event" and laws.predictive(self.design.law)
        if predictive and self.design.law.min_inter_event > 0:
            raise InputError("the predictive law does not support min_inter_event yet")
        if predictive and self.monitor != "sampled":  # the band follows the sensor's replica: its own scan
            from etpo.shared.predictive import predictive_events

            yield from predictive_events(self)
            return
        y0 = self._measure(self.state_at(0.0))
        yield Event(0, 0.0, y0, TRIGGER_INITIAL, -1)
        if self.policy == "periodic":
            k = int(np.floor(self.horizon / self.period + 1e-9))
            for j in range(1, k + 1):
                t = j * self.period
                yield Event(j, t, self._measure(self.state_at(t)), TRIGGER_PERIODIC, -1)
            return
        if self.monitor == "sampled":
            yield from self._sampled_events(y0, predictive=predictive)
            return
        t_k, y_k, seq = 0.0, y0, 0
        tau = self.design.law.min_inter_event if self.policy == "event" else 0.0
        while True:
            lo, hi = self._visible(*self._band(y_k))
            found = None
            if tau > 0:
                t_free = min(t_k + tau, self.horizon)
                early = self._first_violation(t_k, t_free, lo, hi)
                if early is not None:
                    found = (t_free, TRIGGER_LATE, early[1])
                t_search = t_free
            else:
                t_search = t_k
            if found is None:
                found = self._first_violation(t_search, self.horizon, lo, hi, strict_after=True)
            if found is None:
                return
            t_e, reason, idx = found
            if self.policy == "deadband" and reason != TRIGGER_LATE:
                reason = TRIGGER_DEADBAND
            seq += 1
            self._check_count(seq, t_e)
            y_e = self._measure(self.state_at(t_e))
            yield Event(seq, float(t_e), y_e, reason, idx)
            t_k, y_k = t_e, y_e

    def _check_count(self, seq: int, t: float) -> None:
        if seq > self.max_events:
            raise ZenoError(
                f"more than {self.max_events} events before t = {t:.6g} s: the event law is firing without "
                "bound (an output at zero with abs_threshold = 0?); set --abs-threshold or --min-inter-event"
            )

    def _sampled_events(self, y0: np.ndarray, *, predictive: bool = False) -> Iterator[Event]:
        """The sampled monitor: the plant read every ``h`` seconds, each reading through the event law
        on readings (:class:`~etpo.shared.readings.ReadingTrigger`, the sensor service's and the
        replay's own), in batches within one input piece (``states()`` is exact only within it). A
        ``predictive`` law's trigger checks the band of the sensor's replica of the observer."""
        from etpo.shared.predictive import replica_for

        deadband = self.deadband if self.policy == "deadband" else None
        sysm = self.design.system
        replica = replica_for(self.design) if predictive else None
        trigger = ReadingTrigger(self.design.law, sysm.r, sysm.m, deadband=deadband, predictor=replica)
        trigger.offer(Reading(0.0, y0))  # the initial event, already yielded
        h = self.h
        j, j_end = 1, int(np.floor(self.horizon / h + 1e-9))
        while j <= j_end:
            t0 = j * h
            p = self._piece(t0)
            k = min(_SAMPLED_CHUNK, j_end - j, max(0, int(np.floor(p.t1 / h + 1e-9)) - j))
            Y = self._noisy(p.seg.states(t0, h, k) @ self.C.T)
            ts = h * (j + np.arange(k + 1))
            i0 = 0
            while i0 < len(ts):
                found = trigger.offer_batch(ts[i0:], Y[i0:])
                if found is None:
                    break
                i, ev = found
                self._check_count(ev.seq, ev.t)
                yield ev
                i0 += i + 1
            j += k + 1

    def _band(self, y_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.policy == "deadband":
            return y_k - self.deadband, y_k + self.deadband
        return band(self.design.law, y_k)

    def _visible(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The band edges a sensor with the declared range ``[y_min, y_max]`` can see crossed: it reads
        ``y_max`` for every ``y >= y_max``, so an edge ``hi >= y_max`` is never crossed (``inf``), nor
        ``lo <= y_min`` (``-inf``). The exact monitor watches the true output, so it needs this; the
        sampled one compares saturated readings, which is the same."""
        b = self.design.uncertainty
        if b is None:
            return lo, hi
        return np.where(lo <= b.y_min, -np.inf, lo), np.where(hi >= b.y_max, np.inf, hi)

    def _measure(self, x: np.ndarray) -> np.ndarray:
        return self._noisy(self.C @ x)

    def _noisy(self, Y: np.ndarray) -> np.ndarray:
        """Readings of the true outputs ``Y`` (a row or rows): Gaussian noise, clipped to the declared
        bound with :attr:`clip_noise`, then at 0, then saturated at the declared sensor range."""
        if self.noise_std > 0:
            v = self.noise_std * self._rng.standard_normal(Y.shape)
            if self.clip_noise and self.design.uncertainty is not None:
                b = self.design.uncertainty.noise_bound(Y)
                v = np.clip(v, -b, b)
            Y = np.maximum(Y + v, 0.0)
        return self._saturated(Y)

    def _saturated(self, Y: np.ndarray) -> np.ndarray:
        """A sensor with the declared range ``[y_min, y_max]`` reads its limit beyond it (no range: ``Y``)."""
        b = self.design.uncertainty
        if b is None or (np.all(np.isneginf(b.y_min)) and np.all(np.isposinf(b.y_max))):
            return Y
        return np.clip(Y, b.y_min, b.y_max)

    def _first_violation(
        self, t_from: float, t_to: float, lo: np.ndarray, hi: np.ndarray, *, strict_after: bool = False
    ) -> tuple[float, int, int] | None:
        """First time in ``(t_from, t_to]`` where ``y`` leaves ``[lo, hi]``, with reason and output."""
        if t_to <= t_from:
            return None
        # A degenerate band (y_k = 0, no absolute term) is left immediately. Starting the search a
        # hair after t_k (1e-12 s, or a few ulps of t_k late in long runs) turns the mathematical
        # accumulation of events at t_k into a finite, geometric sequence instead of an infinite loop.
        t_start = t_from + (max(1e-12, 1e-14 * abs(t_from)) if strict_after else 0.0)
        for p in self._pieces:
            if p.t1 < t_start or p.t0 >= t_to:
                continue
            hit = self._scan_piece(p.seg, max(p.t0, t_start), min(p.t1, t_to), lo, hi)
            if hit is not None:
                return hit
        return None

    def _scan_piece(
        self, seg: Segment, a: float, b: float, lo: np.ndarray, hi: np.ndarray
    ) -> tuple[float, int, int] | None:
        C = self.C
        finite_hi = np.isfinite(hi)

        def margins(Y: np.ndarray) -> np.ndarray:
            # Columns: y_i - lo_i for every output, then hi_i - y_i for outputs with an upper edge.
            return np.hstack([Y - lo, (hi - Y)[:, finite_hi]])

        def margin_at(t: float, col: int) -> float:
            return float(margins((C @ seg.x(t))[None, :])[0, col])

        first = margins((C @ seg.x(a))[None, :])[0]
        if np.any(first < 0):
            col = int(np.argmin(first))
            return a, *self._classify(col, finite_hi)
        h = self._scan
        t0 = a
        while t0 < b:
            k = max(1, min(_CHUNK, int(np.ceil((b - t0) / h))))
            X = seg.states(t0, h, k)
            ts = t0 + h * np.arange(k + 1)
            if ts[-1] > b:  # the last scan point is the interval's end, not beyond it
                ts[-1] = b
                X[-1] = seg.x(b)
            Y = X @ C.T
            M = margins(Y)
            dM = np.hstack([seg.derivs(X) @ C.T, -(seg.derivs(X) @ C.T)[:, finite_hi]])
            for j in range(k):
                dt = ts[j + 1] - ts[j]
                neg = np.flatnonzero(M[j + 1] < 0)
                if neg.size == 0:
                    neg, ends = _hermite_dips(M[j], M[j + 1], dM[j], dM[j + 1], dt, ts[j], margin_at)
                    if neg.size == 0:
                        continue
                else:
                    ends = {int(c): ts[j + 1] for c in neg}
                roots = [
                    (brentq(margin_at, ts[j], ends[int(c)], args=(int(c),), xtol=1e-13, rtol=1e-15), int(c))
                    for c in neg
                ]
                t_root, col = min(roots)
                return float(t_root), *self._classify(col, finite_hi)
            t0 = float(ts[-1])
        return None

    def _classify(self, col: int, finite_hi: np.ndarray) -> tuple[int, int]:
        r = self.C.shape[0]
        if col < r:
            return TRIGGER_LOWER, col
        return TRIGGER_UPPER, int(np.flatnonzero(finite_hi)[col - r])


def _hermite_basis() -> tuple[np.ndarray, ...]:
    s = np.linspace(0.0, 1.0, 17)[1:-1, None]
    return s, 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2


_HERMITE = _hermite_basis()


def _hermite_dips(
    m0: np.ndarray, m1: np.ndarray, d0: np.ndarray, d1: np.ndarray, dt: float, t0: float, margin_at
) -> tuple[np.ndarray, dict[int, float]]:
    """Margins positive at both scan points that a cubic Hermite fit says dip below zero.

    Returns the columns whose true margin is negative at the fit's minimum, and that point
    (so Brent's method gets a bracket ``[t0, t_min]``).
    """
    s, h00, h10, h01, h11 = _HERMITE
    P = h00 * m0 + h10 * dt * d0 + h01 * m1 + h11 * dt * d1
    suspect = np.flatnonzero(P.min(axis=0) < 0)
    cols, ends = [], {}
    for c in suspect:
        t_min = t0 + float(s[int(np.argmin(P[:, c])), 0]) * dt
        if margin_at(t_min, int(c)) < 0:
            cols.append(int(c))
            ends[int(c)] = t_min
    return np.array(cols, dtype=int), ends


def tank_interval(design: Design) -> bool:
    """Whether ``design`` is the three tanks' interval model (a level box declared: sector bounds)."""
    b = design.uncertainty
    return "three_tank" in design.physical and b is not None and b.x_min is not None and b.x_max is not None


def bracket_guarantee(
    design: Design,
    *,
    policy: str,
    monitor: str,
    plant: str,
    noise_std: float,
    h: float | None = None,
    clip_noise: bool = False,
) -> list[str]:
    """Reasons why ``lower <= x <= upper`` is *not* guaranteed for a run; empty if it is.

    The guarantee needs: the event policy with the positivity-preserving rule (so that
    ``y(t_k)/(1+alpha) - delta <= y <= beta y(t_k) + delta`` between events), checked exactly on
    the noiseless linear plant, a gain with ``L >= 0`` and ``A - L C`` Metzler, and initial
    estimates ``xlow0 <= x0 <= xhat0``. ``LATE`` events (minimum inter-event time) are found only
    by running, so :func:`simulate` adds that note afterwards.

    A design with declared bounds (the robust observer, docs/design.md "Robust bracket") covers
    more: the sampled monitor when it declares ``sample_period`` a multiple of ``h`` (the observer
    cuts the bracket at every multiple of ``sample_period``, which must be a check), noise clipped to its declared
    bound (``clip_noise``; a Gaussian is unbounded), and the nonlinear three tanks when their
    interval model comes from a declared level box (the run must then stay in the box, which only
    running shows: :func:`simulate` checks it). Its gain must make ``A_lo - L C`` Metzler.
    """
    notes: list[str] = []
    law = design.law
    bounds = design.uncertainty if design.uncertainty is not None and design.uncertainty.needs_robust_observer else None
    period = bounds.sample_period if bounds is not None else 0.0
    notes.extend(law_notes(law, policy=policy, monitor=monitor, h=h, sample_period=period))
    if policy != "event" and not (policy == "periodic" and law.kind == "periodic"):
        notes.append(f"policy {policy!r}: the observer assumes the event law's band, which this policy does not keep")
    elif law.rule != "positive":
        notes.append("rule 'paper' has no upper band edge: y may exceed beta*y(t_k), so upper >= x is not guaranteed")
    if monitor == "sampled" and policy != "periodic":
        if bounds is None or bounds.sample_period <= 0:
            notes.append("sampled monitor: y can leave the band for up to h seconds before a check sees it")
        elif h is None or bounds.sample_period < h * (1 - 1e-9):
            notes.append(
                f"sampled monitor at h = {h} s, but the design's margin is for sample_period = "
                f"{bounds.sample_period:g} s: y can leave the widened band unseen"
            )
        elif abs(bounds.sample_period / h - round(bounds.sample_period / h)) > 1e-9 * bounds.sample_period / h:
            notes.append(
                f"sampled monitor at h = {h} s: the observer cuts its bracket at every multiple of sample_period = "
                f"{bounds.sample_period:g} s, which must be a check (a multiple of h)"
            )
    if noise_std > 0:
        if bounds is None or not np.any(bounds.noise_bound(np.ones(design.system.r))):
            notes.append("measurement noise: the transmitted samples are not the true output")
        elif not clip_noise:
            notes.append(
                "measurement noise is Gaussian, hence unbounded: the declared bound |v| <= v_abs + v_rel y does not "
                "cover it (clip it to the bound to model a bounded sensor)"
            )
    if plant != "linear" and not tank_interval(design):
        notes.append("nonlinear plant: the observer runs the linearised model")
    if bounds is not None and not (np.all(bounds.w_lo <= 0) and np.all(bounds.w_hi >= 0)):
        notes.append("the simulated plant has no disturbance (w = 0), which lies outside the declared [w_lo, w_hi]")
    L = design.L
    if np.any(L < 0):
        i, j = np.argwhere(L < 0)[0]
        notes.append(f"L[{i},{j}] = {L[i, j]:.6g} < 0")
    A_lo, name = (design.system.dense_A(), "A - L C") if bounds is None else (bounds.A_lo, "A_lo - L C")
    bad = metzler_violations(A_lo - L @ design.system.C)
    if bad:
        i, j, v = bad[0]
        notes.append(f"{name} is not Metzler: entry [{i},{j}] = {v:.6g} < 0")
    notes.extend(design.scenario.start_violations())
    return notes
